//! The C API's overhead per step: `rv_agent_step` — the exported function a C host
//! calls, with its argument checks, handle lookup, per-agent lock and panic guard — against
//! `Agent::step` on a second agent opened from the same checkpoint with the same seed, fed the
//! same observation. Steps alternate between the two, each timed alone; the median step of each
//! round of `--steps`, then the median over rounds.
//!
//!     cargo bench -p reverie-capi --bench step -- CHECKPOINT... [--rounds 15] [--steps 1000]
//!
//! Threads: RAYON_NUM_THREADS. Prints one JSON line per checkpoint.

use std::ffi::CString;
use std::time::Instant;

use reverie::model::ObsSpace;
use reverie::{Agent, AgentOptions, Observation};
use reverie_c::{rv_agent_close, rv_agent_open, rv_agent_options_default, rv_agent_step};
use reverie_c::{RvAgentHandle, RvAgentObs, RvAgentOptions};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn main() {
    let argv: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| a != "--bench")
        .collect();
    let (mut rounds, mut steps, mut files) = (15usize, 1000usize, Vec::new());
    let mut it = argv.into_iter();
    while let Some(a) = it.next() {
        match a.as_str() {
            "--rounds" => rounds = it.next().expect("--rounds N").parse().expect("--rounds N"),
            "--steps" => steps = it.next().expect("--steps N").parse().expect("--steps N"),
            _ => files.push(a),
        }
    }
    if files.is_empty() {
        eprintln!("usage: step CHECKPOINT... [--rounds N] [--steps N]");
        std::process::exit(2);
    }
    for file in files {
        let opts = AgentOptions {
            planner: Some("actor".into()),
            ..Default::default()
        };
        let mut agent = Agent::open(&file, opts).expect("Agent::open");
        let (state, frame);
        let (obs, c_obs) = match agent.spec().obs {
            ObsSpace::State { dim } => {
                state = vec![0.1f32; dim];
                let c = RvAgentObs {
                    struct_size: size_of::<RvAgentObs>() as u32,
                    pixels: std::ptr::null(),
                    pixels_len: 0,
                    state: state.as_ptr(),
                    state_len: state.len(),
                };
                (Observation::State(&state), c)
            }
            ObsSpace::Pixels {
                height,
                width,
                channels,
            } => {
                frame = (0..height * width * channels)
                    .map(|i| (i * 7 % 251) as u8)
                    .collect::<Vec<u8>>();
                let c = RvAgentObs {
                    struct_size: size_of::<RvAgentObs>() as u32,
                    pixels: frame.as_ptr(),
                    pixels_len: frame.len(),
                    state: std::ptr::null(),
                    state_len: 0,
                };
                (Observation::Pixels(&frame), c)
            }
        };
        let action_dim = agent.spec().action_dim;
        let path = CString::new(file.clone()).unwrap();
        let planner = CString::new("actor").unwrap();
        let mut o = RvAgentOptions {
            struct_size: size_of::<RvAgentOptions>() as u32,
            ..unsafe { std::mem::zeroed() }
        };
        let mut h: RvAgentHandle = 0;
        let mut action = vec![0.0f32; action_dim];
        // SAFETY: stamped structs, NUL-terminated strings and buffers of the lengths passed.
        unsafe {
            assert_eq!(rv_agent_options_default(&mut o), 0);
            o.planner = planner.as_ptr();
            assert_eq!(
                rv_agent_open(path.as_ptr(), &o, &mut h, std::ptr::null_mut(), 0),
                0
            );
        }
        let c_step = |action: &mut [f32]| {
            // SAFETY: as above.
            let s = unsafe { rv_agent_step(h, &c_obs, action.as_mut_ptr(), action.len()) };
            assert_eq!(s, 0, "rv_agent_step");
        };
        for _ in 0..50 {
            agent.step(obs).unwrap();
            c_step(&mut action);
        }
        let (mut c_s, mut rust_s) = (Vec::new(), Vec::new());
        for _ in 0..rounds {
            let (mut c_t, mut rust_t) = (Vec::new(), Vec::new());
            for _ in 0..steps {
                let t = Instant::now();
                c_step(&mut action);
                c_t.push(t.elapsed().as_secs_f64());
                let t = Instant::now();
                std::hint::black_box(agent.step(obs).unwrap());
                rust_t.push(t.elapsed().as_secs_f64());
            }
            c_s.push(median(c_t));
            rust_s.push(median(rust_t));
        }
        assert_eq!(rv_agent_close(h), 0);
        let (c_us, rust_us) = (median(c_s) * 1e6, median(rust_s) * 1e6);
        println!(
            "{{\"checkpoint\": \"{file}\", \"threads\": \"{}\", \"c_step_us\": {c_us:.3}, \"rust_step_us\": {rust_us:.3}, \"overhead_us\": {:.3}, \"overhead_pct\": {:.2}, \"rounds\": {rounds}, \"steps\": {steps}}}",
            std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "default".into()),
            c_us - rust_us,
            100.0 * (c_us - rust_us) / rust_us
        );
    }
}
