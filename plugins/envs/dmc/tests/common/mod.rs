//! Loading the dm_control fixture written by `scripts/record_dmc_fixture.py`.
#![allow(dead_code)]

use std::path::PathBuf;

use serde::Deserialize;

#[derive(Deserialize, Debug)]
pub struct State {
    pub qpos: Vec<f64>,
    pub qvel: Vec<f64>,
}

#[derive(Deserialize, Debug)]
pub struct Frames {
    pub first: String,
    pub last: String,
}

#[derive(Deserialize, Debug)]
pub struct Fixture {
    pub task: String,
    pub seed: u64,
    pub action_repeat: u32,
    pub camera: u32,
    pub size: u32,
    pub seeded_inits: Vec<State>,
    pub init: State,
    pub obs0: Vec<f64>,
    pub actions: Vec<Vec<f32>>,
    pub ctrl: Vec<Vec<f64>>,
    pub rewards: Vec<f64>,
    pub obs: Vec<Vec<f64>>,
    pub frames: Frames,
}

pub fn fixture_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

pub fn load(task: &str) -> Fixture {
    let path = fixture_dir().join(format!("{task}.json"));
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// Largest |a - b| / max(1, |b|) over two equal-length slices.
pub fn max_rel_err(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs() / y.abs().max(1.0))
        .fold(0.0, f64::max)
}

/// Largest |a - b| over two equal-length slices.
pub fn max_abs_err(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

/// Decodes a fixture PNG into RGB bytes.
#[cfg(feature = "render")]
pub fn read_png(name: &str) -> (u32, u32, Vec<u8>) {
    use mujoco_rs::renderer::png;
    let path = fixture_dir().join(name);
    let file = std::fs::File::open(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut dec = png::Decoder::new(std::io::BufReader::new(file));
    dec.set_transformations(png::Transformations::EXPAND);
    let mut reader = dec.read_info().expect("png header");
    let mut buf = vec![0; reader.output_buffer_size().expect("png size")];
    let info = reader.next_frame(&mut buf).expect("png frame");
    buf.truncate(info.buffer_size());
    assert_eq!(info.color_type, png::ColorType::Rgb, "{name}: expected RGB");
    (info.width, info.height, buf)
}

/// Frame difference: (mean |Δ| per channel value, PSNR in dB, fraction of values that differ).
pub fn frame_diff(a: &[u8], b: &[u8]) -> (f64, f64, f64) {
    assert_eq!(a.len(), b.len());
    let (mut abs, mut sq, mut ne) = (0.0f64, 0.0f64, 0usize);
    for (x, y) in a.iter().zip(b) {
        let d = *x as f64 - *y as f64;
        abs += d.abs();
        sq += d * d;
        ne += (x != y) as usize;
    }
    let n = a.len() as f64;
    let mse = sq / n;
    let psnr = if mse == 0.0 {
        f64::INFINITY
    } else {
        10.0 * (255.0f64 * 255.0 / mse).log10()
    };
    (abs / n, psnr, ne as f64 / n)
}
