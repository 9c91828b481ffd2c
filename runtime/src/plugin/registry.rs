use super::manifest::MANIFEST_SUFFIX;
use super::{
    Descriptor, Env, Explorer, Kind, Library, Manifest, ManifestPlugin, Planner, PluginError,
};
use reverie_sdk::RvExplorerDims;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

/// The environment variable with extra plugin folders (`:`-separated), searched first.
pub const PLUGIN_PATH_VAR: &str = "REVERIE_PLUGIN_PATH";

/// The default search path: `REVERIE_PLUGIN_PATH`, then the running executable's folder, and that
/// folder's parent when it is cargo's `deps/` or `examples/` (so tests and benches find the
/// workspace's plugins), then the folder of the shared object holding this code and its sibling
/// `../plugins` (so a C host linked with `libreverie_c.so` finds the plugins of a bundle laid out
/// as `lib/` and `plugins/`, wherever it is moved). A folder already listed is not repeated.
pub fn default_search_path() -> Vec<PathBuf> {
    let mut dirs: Vec<PathBuf> = std::env::var_os(PLUGIN_PATH_VAR)
        .map(|v| {
            std::env::split_paths(&v)
                .filter(|p| !p.as_os_str().is_empty())
                .collect()
        })
        .unwrap_or_default();
    if let Some(exe_dir) = std::env::current_exe()
        .ok()
        .and_then(|e| e.parent().map(Path::to_path_buf))
    {
        let nested = matches!(
            exe_dir.file_name().and_then(|n| n.to_str()),
            Some("deps" | "examples")
        );
        if nested {
            if let Some(up) = exe_dir.parent() {
                dirs.push(up.to_path_buf());
            }
        }
        dirs.push(exe_dir);
    }
    if let Some(lib_dir) = runtime_object().and_then(|o| o.parent().map(Path::to_path_buf)) {
        let plugins = lib_dir.parent().map(|up| up.join("plugins"));
        for dir in std::iter::once(lib_dir).chain(plugins) {
            if !dirs.contains(&dir) {
                dirs.push(dir);
            }
        }
    }
    dirs
}

/// The file of the loaded object (the executable or a shared library such as `libreverie_c.so`)
/// that holds the runtime's code: the mapping of `/proc/self/maps` containing this function's
/// address. `None` where there is no `/proc` (not Linux).
fn runtime_object() -> Option<PathBuf> {
    let addr = runtime_object as fn() -> Option<PathBuf> as usize;
    let maps = std::fs::read_to_string("/proc/self/maps").ok()?;
    maps.lines().find_map(|line| {
        // `start-end perms offset dev inode path`, the path padded with spaces.
        let mut fields = line.splitn(6, ' ');
        let (start, end) = fields.next()?.split_once('-')?;
        let (start, end) = (
            usize::from_str_radix(start, 16).ok()?,
            usize::from_str_radix(end, 16).ok()?,
        );
        let path = fields.nth(4)?.trim_start();
        (start <= addr && addr < end && path.starts_with('/')).then(|| PathBuf::from(path))
    })
}

/// One plugin found through a manifest, before its library is loaded.
#[derive(Debug, Clone)]
pub struct Listed {
    /// What the manifest declares.
    pub plugin: ManifestPlugin,
    /// The library beside the manifest.
    pub library: PathBuf,
}

/// The plugins of a search path. Listing reads manifests only; libraries load on first use.
pub struct Registry {
    search_path: Vec<PathBuf>,
    listed: Vec<Listed>,
    skipped: Vec<PluginError>,
    unlisted: Vec<PathBuf>,
    loaded: Mutex<HashMap<PathBuf, Library>>,
}

impl Registry {
    /// Reads every manifest in `search_path` (missing folders are skipped). A malformed manifest
    /// or one whose library is missing is set aside (see [`skipped`](Self::skipped)) so that one
    /// broken plugin does not hide the others; an id declared twice is an error.
    pub fn discover(search_path: Vec<PathBuf>) -> Result<Self, PluginError> {
        let mut listed: Vec<Listed> = Vec::new();
        let mut skipped: Vec<PluginError> = Vec::new();
        let mut seen_libraries: Vec<PathBuf> = Vec::new();
        let mut unlisted: Vec<PathBuf> = Vec::new();
        for dir in &search_path {
            let Ok(read) = std::fs::read_dir(dir) else {
                continue;
            };
            let files: Vec<PathBuf> = read.filter_map(|e| e.ok().map(|e| e.path())).collect();
            let named = |p: &PathBuf, f: &dyn Fn(&str) -> bool| {
                p.file_name().and_then(|n| n.to_str()).is_some_and(f)
            };
            let mut manifests: Vec<PathBuf> = files
                .iter()
                .filter(|p| named(p, &|n| n.ends_with(MANIFEST_SUFFIX)))
                .cloned()
                .collect();
            manifests.sort();
            // Libraries without a manifest are not loaded (listing runs no plugin code) but are
            // named, so a dropped-in plugin is not silently ignored: those that export the entry
            // point, read from their dynamic symbols (a library that is not ELF, or cannot be
            // read, is named too; loading it says more).
            let ext = format!(".{}", std::env::consts::DLL_EXTENSION);
            let mut bare: Vec<PathBuf> = files
                .iter()
                .filter(|p| named(p, &|n| n.starts_with("lib") && n.ends_with(&ext)))
                .filter(|p| !Manifest::path_for_library(p).exists())
                .filter(|p| {
                    !matches!(
                        super::elf::exports(p, reverie_sdk::RV_ENTRY_SYMBOL),
                        Ok(Some(false))
                    )
                })
                .cloned()
                .collect();
            bare.sort();
            unlisted.extend(bare);
            for mpath in manifests {
                let library = Manifest::library_for(&mpath).expect("suffix checked");
                let canonical = library.canonicalize().unwrap_or_else(|_| library.clone());
                if seen_libraries.contains(&canonical) {
                    continue; // the same folder reached twice through the search path
                }
                if !library.exists() {
                    skipped.push(PluginError::Manifest {
                        path: mpath,
                        reason: format!(
                            "its library {} is missing; build the plugin (`cargo build --workspace`) or delete the manifest",
                            library.display()
                        ),
                    });
                    continue;
                }
                let manifest = match Manifest::read(&mpath) {
                    Ok(m) => m,
                    Err(e) => {
                        skipped.push(e);
                        continue;
                    }
                };
                for plugin in manifest.plugins {
                    if let Some(prev) = listed.iter().find(|l| l.plugin.id == plugin.id) {
                        return Err(PluginError::DuplicateId {
                            id: plugin.id,
                            first: prev.library.clone(),
                            second: library,
                        });
                    }
                    listed.push(Listed {
                        plugin,
                        library: library.clone(),
                    });
                }
                seen_libraries.push(canonical);
            }
        }
        Ok(Self {
            search_path,
            listed,
            skipped,
            unlisted,
            loaded: Mutex::new(HashMap::new()),
        })
    }

    /// Libraries in the search path that export `rv_plugin_entry` but have no manifest (not
    /// loaded; `reverie plugins add` makes one). Libraries that do not export it are not plugins
    /// and are not named.
    pub fn unlisted(&self) -> &[PathBuf] {
        &self.unlisted
    }

    /// [`discover`](Self::discover) over [`default_search_path`].
    pub fn discover_default() -> Result<Self, PluginError> {
        Self::discover(default_search_path())
    }

    /// The folders searched.
    pub fn search_path(&self) -> &[PathBuf] {
        &self.search_path
    }

    /// Every plugin the manifests declare, in search order.
    pub fn listed(&self) -> &[Listed] {
        &self.listed
    }

    /// Manifests that were set aside, with the reason for each.
    pub fn skipped(&self) -> &[PluginError] {
        &self.skipped
    }

    /// Loads (once) and returns the library at `path`.
    pub fn library(&self, path: &Path) -> Result<Library, PluginError> {
        let mut loaded = self.loaded.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(l) = loaded.get(path) {
            return Ok(l.clone());
        }
        let lib = Library::load(path)?;
        loaded.insert(path.to_path_buf(), lib.clone());
        Ok(lib)
    }

    /// The validated descriptor of plugin `id`, loading its library.
    pub fn descriptor(&self, id: &str) -> Result<Descriptor, PluginError> {
        let listed = self
            .listed
            .iter()
            .find(|l| l.plugin.id == id)
            .ok_or_else(|| PluginError::NotFound {
                id: id.into(),
                searched: self
                    .search_path
                    .iter()
                    .map(|p| p.display().to_string())
                    .collect::<Vec<_>>()
                    .join(":"),
            })?;
        let lib = self.library(&listed.library)?;
        Ok(lib
            .plugins
            .into_iter()
            .find(|p| p.id == id)
            .expect("manifest checked against the library"))
    }

    fn of_kind(&self, id: &str, expected: Kind) -> Result<Descriptor, PluginError> {
        let d = self.descriptor(id)?;
        if d.kind != expected {
            return Err(PluginError::WrongKind {
                id: id.into(),
                expected,
                actual: d.kind,
            });
        }
        Ok(d)
    }

    /// Creates an explorer instance.
    pub fn explorer(
        &self,
        id: &str,
        config_toml: &str,
        dims: RvExplorerDims,
    ) -> Result<Explorer, PluginError> {
        Explorer::create(self.of_kind(id, Kind::Explorer)?, config_toml, dims)
    }

    /// Creates a planner instance for actions within `[low, high]`.
    pub fn planner(
        &self,
        id: &str,
        config_toml: &str,
        low: &[f32],
        high: &[f32],
        seed: u64,
    ) -> Result<Planner, PluginError> {
        Planner::create(
            self.of_kind(id, Kind::Planner)?,
            config_toml,
            low,
            high,
            seed,
        )
    }

    /// Creates an environment instance.
    pub fn env(&self, id: &str, config_toml: &str) -> Result<Env, PluginError> {
        Env::create(self.of_kind(id, Kind::Env)?, config_toml)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plugin::elf::tests::shared_library;

    const ENTRY: &str =
        "const void *rv_plugin_entry(unsigned v, unsigned *o) { (void)v; (void)o; return 0; }\n";

    /// Only a library that exports `rv_plugin_entry` and has no manifest is named as unlisted: a
    /// library that exports no entry (as `libreverie_c.so`) is not a plugin, and a plugin with
    /// its manifest is listed from the manifest. None of them is loaded.
    #[test]
    fn only_entry_exporting_libraries_without_a_manifest_are_unlisted() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        shared_library(d, "libhelper.so", "int helper(void) { return 1; }\n");
        let bare = shared_library(d, "libbare.so", ENTRY);
        let with = shared_library(d, "libwith.so", ENTRY);
        std::fs::write(
            Manifest::path_for_library(&with),
            "abi_version = 1\n\n[[plugins]]\nid = \"org.example.with\"\nkind = \"env\"\n\
             version = \"0.1.0\"\n",
        )
        .unwrap();
        let r = Registry::discover(vec![d.to_path_buf()]).unwrap();
        assert_eq!(r.unlisted(), [bare], "libhelper.so is no plugin candidate");
        let ids: Vec<&str> = r.listed().iter().map(|l| l.plugin.id.as_str()).collect();
        assert_eq!(ids, ["org.example.with"]);
        assert!(r.skipped().is_empty(), "{:?}", r.skipped());
    }

    /// The workspace's own C API library, when built beside the tests, is no plugin candidate.
    #[test]
    fn the_c_api_library_is_not_a_plugin_candidate() {
        let Some(lib) = default_search_path()
            .into_iter()
            .map(|d| d.join(format!("libreverie_c.{}", std::env::consts::DLL_EXTENSION)))
            .find(|p| p.exists())
        else {
            eprintln!("libreverie_c is not built here; nothing to check");
            return;
        };
        let found = crate::plugin::elf::exports(&lib, reverie_sdk::RV_ENTRY_SYMBOL).unwrap();
        assert_eq!(found, Some(false), "{}", lib.display());
    }
}
