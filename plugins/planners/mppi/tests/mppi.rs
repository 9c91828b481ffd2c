//! MPPI through its C vtable, as the host drives it, on a toy model whose return is
//! `−scale · Σ_t ‖a_t − a*_t‖²` (the optimum a* is known).

use reverie_planner_common::testing::{blob_prev_mean, max_abs_diff, planners, Toy, VtPlanner};
use reverie_planner_mppi::rv_plugin_entry;
use reverie_sdk::{RV_CAP_STATE, RV_ERR_CONFIG, RV_ERR_STATE};

const ID: &str = "org.reverie.planner.mppi";
const A: usize = 2;
const H: usize = 15;
const LOW: [f32; A] = [-1.0, -1.0];
const HIGH: [f32; A] = [1.0, 1.0];

fn target() -> Vec<f32> {
    (0..H * A).map(|i| 0.6 * ((i as f32) * 0.7).sin()).collect()
}

fn planner(config: &str, seed: u64) -> VtPlanner {
    VtPlanner::create(rv_plugin_entry, ID, config, &LOW, &HIGH, seed).unwrap()
}

/// Mean over the Gaussian candidates of the first `evaluate`, per `[H, A]` entry.
fn sample_mean(m: &Toy) -> Vec<f32> {
    let c = m.first_candidates.as_ref().unwrap();
    let n = c.len() / (H * A);
    let mut mean = vec![0f32; H * A];
    for s in c.chunks_exact(H * A) {
        for (m, x) in mean.iter_mut().zip(s) {
            *m += x / n as f32;
        }
    }
    mean
}

#[test]
fn descriptor_declares_state_and_matches_the_manifest() {
    assert_eq!(
        planners(rv_plugin_entry),
        vec![(ID.to_string(), RV_CAP_STATE)]
    );
    assert!(include_str!("../plugin.toml").contains(&format!("id = \"{ID}\"")));
}

#[test]
fn defaults_score_1000_samples_over_15_steps_without_the_policy_and_find_the_optimum() {
    let mut p = planner("", 1);
    let mut m = Toy::new(A, H, target(), 100.0);
    let a = p.plan(&mut m, false).unwrap();
    assert!(
        m.rollout_calls.is_empty(),
        "mppi never asks the host policy"
    );
    assert_eq!(m.evaluate_calls, vec![(1000, H); 12]);
    let err = max_abs_diff(&a, &target()[..A]);
    eprintln!("first action error {err}");
    assert!(
        err < 0.15,
        "first action {a:?} vs a*_0 {:?} (error {err})",
        &target()[..A]
    );
}

#[test]
fn warm_start_shifts_the_kept_mean_and_reset_clears_it() {
    let cfg = "init_std = 0.3\nmax_std = 0.3";
    let mut p = planner(cfg, 3);
    let mut m = Toy::new(A, H, target(), 100.0);
    p.plan(&mut m, false).unwrap();
    assert!(
        max_abs_diff(&sample_mean(&m), &[0.0; H * A]) < 0.05,
        "cold start is not zero"
    );
    let kept = blob_prev_mean(&p.save().unwrap()).expect("a warm start is kept");
    assert!(
        kept.iter().any(|v| v.abs() > 0.2),
        "the kept mean moved: {kept:?}"
    );
    m.clear();
    p.plan(&mut m, false).unwrap();
    let mut shifted = kept[A..].to_vec();
    shifted.extend([0.0; A]);
    let d = max_abs_diff(&sample_mean(&m), &shifted);
    assert!(
        d < 0.05,
        "the second call starts from the shifted mean (off by {d})"
    );
    p.reset().unwrap();
    assert!(blob_prev_mean(&p.save().unwrap()).is_none());
    m.clear();
    p.plan(&mut m, false).unwrap();
    assert!(
        max_abs_diff(&sample_mean(&m), &[0.0; H * A]) < 0.05,
        "after reset the mean is zero"
    );
}

#[test]
fn explore_noise_stays_within_the_bounds() {
    let t: Vec<f32> = (0..H).flat_map(|_| [1.0, -1.0]).collect();
    let mut m = Toy::new(A, H, t, 100.0);
    let mut p = planner("iterations = 3", 11);
    let mut at_bound = 0;
    for _ in 0..30 {
        let a = p.plan(&mut m, true).unwrap();
        assert!(a.iter().all(|x| (-1.0..=1.0).contains(x)), "{a:?}");
        at_bound += a.iter().filter(|x| x.abs() == 1.0).count();
    }
    assert!(at_bound > 10, "{at_bound}");
}

#[test]
fn save_and_load_restore_the_exact_next_action() {
    let mut m = Toy::new(A, H, target(), 100.0);
    let mut p = planner("iterations = 3", 5);
    for _ in 0..2 {
        p.plan(&mut m, true).unwrap();
    }
    let blob = p.save().unwrap();
    let next = p.plan(&mut m, true).unwrap();
    let mut q = planner("iterations = 3", 77);
    q.load(&blob).unwrap();
    assert_eq!(q.plan(&mut m, true).unwrap(), next);
    // A dyna-mpc blob (another id) is refused.
    let mut other = blob.clone();
    other[16..16 + 4].copy_from_slice(b"xxxx");
    assert_eq!(q.load(&other).unwrap_err().0, RV_ERR_STATE);
}

#[test]
fn config_errors_name_the_key() {
    for (cfg, key) in [
        ("elites = 2000", "elites"),
        ("horizon = 0", "horizon"),
        ("unknown = true", "unknown"),
        ("temperature = -1.0", "temperature"),
    ] {
        let (st, msg) = VtPlanner::create(rv_plugin_entry, ID, cfg, &LOW, &HIGH, 0)
            .err()
            .unwrap();
        assert_eq!(st, RV_ERR_CONFIG);
        assert!(msg.contains(key) && msg.contains("mppi"), "{cfg}: {msg}");
    }
}
