fn main() {
    reverie_sdk::build::install_manifest()
}
