//! Cost of one call through the C ABI versus the same call made directly in Rust.
//!
//! Workload: one state-only step of the `pointmass` env (a few dozen flops, so the boundary
//! dominates). The ABI side goes through `reverie::plugin::Env` (host checks, vtable, SDK shim with
//! `catch_unwind`, plugin checks); the direct side calls `PointMass::step` on the linked rlib.
//! Rounds alternate the two sides; each figure is the median over rounds of the mean per call.
//!
//! Run: `cargo bench -p reverie --bench abi_call`

use reverie::plugin::Registry;
use reverie_env_pointmass::PointMass;
use reverie_sdk::{Env as _, ObsBuffers};
use std::time::Instant;

const CALLS: usize = 20_000;
const ROUNDS: usize = 15;
const CONFIG: &str = "image_size = 0\nmax_steps = 1000000000";

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let registry = Registry::discover_default()?;
    let mut abi_env = registry.env("org.reverie.env.pointmass", CONFIG)?;
    let mut abi_obs = abi_env.observation_buffers();
    abi_env.reset(&mut abi_obs)?;
    let mut direct = PointMass::create(CONFIG)?;
    let mut state = [0f32; 6];
    direct.reset(&mut ObsBuffers {
        pixels: None,
        state: Some(&mut state),
    })?;

    let action = [0.3f32, -0.2];
    let (mut t_abi, mut t_direct) = (Vec::new(), Vec::new());
    for _ in 0..ROUNDS {
        let t = Instant::now();
        for _ in 0..CALLS {
            std::hint::black_box(direct.step(
                std::hint::black_box(&action),
                &mut ObsBuffers {
                    pixels: None,
                    state: Some(&mut state),
                },
            )?);
        }
        t_direct.push(t.elapsed().as_secs_f64() * 1e9 / CALLS as f64);
        let t = Instant::now();
        for _ in 0..CALLS {
            std::hint::black_box(abi_env.step(std::hint::black_box(&action), &mut abi_obs)?);
        }
        t_abi.push(t.elapsed().as_secs_f64() * 1e9 / CALLS as f64);
    }
    let (abi, direct) = (median(t_abi), median(t_direct));
    println!("abi_call/pointmass_step: direct {direct:.1} ns, through the ABI {abi:.1} ns, ratio {:.2}x, overhead {:.1} ns per call ({ROUNDS} interleaved rounds x {CALLS} calls, medians)", abi / direct, abi - direct);
    Ok(())
}
