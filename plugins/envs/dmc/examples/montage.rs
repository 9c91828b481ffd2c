//! Writes docs/dmc-montage.png: the 12 tasks after the fixture's 40 agent steps, three rows —
//! this plugin (default look), dm_control 1.0.50 (the fixture frames), this plugin with
//! `render = "fast"` — each 64×64 frame scaled 2×.
//!
//! `cargo run -p reverie-env-dmc --example montage [-- OUT.png]`

use std::path::PathBuf;

use mujoco_rs::renderer::png;
use reverie_env_dmc::{DmcConfig, DmcEnv, Domain, ObsOut, RenderMode, Task};

#[derive(serde::Deserialize)]
struct Fx {
    seed: u64,
    size: u32,
    init: Init,
    actions: Vec<Vec<f32>>,
    frames: Frames,
}
#[derive(serde::Deserialize)]
struct Init {
    qpos: Vec<f64>,
    qvel: Vec<f64>,
}
#[derive(serde::Deserialize)]
struct Frames {
    last: String,
}

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

fn read_png(name: &str) -> Vec<u8> {
    let f = std::fs::File::open(fixtures().join(name)).expect("fixture png");
    let mut r = png::Decoder::new(std::io::BufReader::new(f))
        .read_info()
        .expect("png");
    let mut buf = vec![0; r.output_buffer_size().expect("size")];
    let info = r.next_frame(&mut buf).expect("frame");
    buf.truncate(info.buffer_size());
    buf
}

fn rust_frame(task: Task, fx: &Fx, mode: RenderMode) -> Vec<u8> {
    let mut env = DmcEnv::new(DmcConfig {
        task: task.name().into(),
        seed: fx.seed,
        image_size: fx.size,
        render: mode,
        ..DmcConfig::default()
    })
    .expect("env");
    let mut px = vec![0u8; (fx.size * fx.size * 3) as usize];
    // Jaco from its seed (as tests/parity.rs: the fixture's state is the seed's first episode,
    // and a seeded reset also leaves the solver's warm start as dm_control's).
    if task.domain() == Domain::Jaco {
        env.reset(ObsOut::default()).expect("reset");
    } else {
        env.reset_to_state(&fx.init.qpos, &fx.init.qvel, ObsOut::default())
            .expect("reset");
    }
    for a in &fx.actions {
        env.step(a, ObsOut::default()).expect("step");
    }
    env.render_into(&mut px).expect("render");
    px
}

fn main() {
    let out = std::env::args()
        .nth(1)
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../docs/dmc-montage.png")
        });
    const S: usize = 64;
    const K: usize = 2;
    let (cols, rows) = (Task::ALL.len(), 3);
    let (w, h) = (cols * S * K, rows * S * K);
    let mut img = vec![0u8; w * h * 3];
    for (c, task) in Task::ALL.into_iter().enumerate() {
        let text = std::fs::read_to_string(fixtures().join(format!("{}.json", task.name())))
            .expect("fixture");
        let fx: Fx = serde_json::from_str(&text).expect("fixture json");
        assert_eq!(fx.size as usize, S);
        let frames = [
            rust_frame(task, &fx, RenderMode::Default),
            read_png(&fx.frames.last),
            rust_frame(task, &fx, RenderMode::Fast),
        ];
        for (r, f) in frames.iter().enumerate() {
            for y in 0..S * K {
                for x in 0..S * K {
                    let src = ((y / K) * S + x / K) * 3;
                    let dst = ((r * S * K + y) * w + c * S * K + x) * 3;
                    img[dst..dst + 3].copy_from_slice(&f[src..src + 3]);
                }
            }
        }
        eprintln!("{}", task.name());
    }
    let file = std::fs::File::create(&out).expect("create montage");
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), w as u32, h as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    enc.set_compression(png::Compression::High);
    enc.write_header()
        .expect("png header")
        .write_image_data(&img)
        .expect("png data");
    println!("wrote {} ({w}x{h})", out.display());
}
