//! Dyna-MPC through its C vtable, as the host drives it, on a toy model whose return is
//! `−scale · Σ_t ‖a_t − a*_t‖²` (the optimum a* is known).

use std::time::{Duration, Instant};

use reverie_planner_common::testing::{blob_prev_mean, max_abs_diff, planners, Toy, VtPlanner};
use reverie_planner_dyna_mpc::rv_plugin_entry;
use reverie_sdk::{
    RV_CAP_STATE, RV_ERR_CONFIG, RV_ERR_HOST, RV_ERR_INVALID_ARGUMENT, RV_ERR_STATE,
};

const ID: &str = "org.reverie.planner.dyna_mpc";
const A: usize = 2;
const H: usize = 5;
const LOW: [f32; A] = [-1.0, -1.0];
const HIGH: [f32; A] = [1.0, 1.0];

fn target() -> Vec<f32> {
    // a*_t inside the bounds, different at every step.
    vec![0.5, -0.3, 0.2, 0.6, -0.4, 0.1, 0.3, -0.6, -0.2, 0.4]
}

fn planner(config: &str, seed: u64) -> VtPlanner {
    VtPlanner::create(rv_plugin_entry, ID, config, &LOW, &HIGH, seed).unwrap()
}

/// A sharp quadratic (scale 100) whose policy proposes `policy`.
fn toy(policy: Vec<f32>) -> Toy {
    let mut t = Toy::new(A, H, target(), 100.0);
    t.policy = policy;
    t
}

fn neg(v: &[f32]) -> Vec<f32> {
    v.iter().map(|x| -x).collect()
}

#[test]
fn descriptor_declares_state_and_matches_the_manifest() {
    let p = planners(rv_plugin_entry);
    assert_eq!(p, vec![(ID.to_string(), RV_CAP_STATE)]);
    assert!(include_str!("../plugin.toml").contains(&format!("id = \"{ID}\"")));
}

#[test]
fn reference_defaults_call_the_host_as_the_reference_does_and_find_the_optimum() {
    let mut p = planner("", 1);
    let mut m = toy(neg(&target()));
    let a = p.plan(&mut m, false).unwrap();
    // 25 = int(0.05 · 512) sampled policy trajectories once per call, then 12 × evaluate of
    // 512 + 25 candidates over 5 steps.
    assert_eq!(m.rollout_calls, vec![(25, H, true)]);
    assert_eq!(m.evaluate_calls, vec![(537, H); 12]);
    let err = max_abs_diff(&a, &target()[..A]);
    eprintln!("first action error {err}");
    // The std floor (0.1) bounds how close one drawn elite gets.
    assert!(
        err < 0.15,
        "first action {a:?} vs a*_0 {:?} (error {err})",
        &target()[..A]
    );
    // The next steps, warm-started, as an env moves on: the optimum shifts by one step.
    for _ in 0..3 {
        m.target.rotate_left(A);
        let a = p.plan(&mut m, false).unwrap();
        assert!(
            max_abs_diff(&a, &m.target[..A]) < 0.15,
            "{a:?} vs {:?}",
            &m.target[..A]
        );
    }
}

/// The fewest iterations (1..=12) after which the first action is within `tol` of a*_0.
fn iterations_needed(policy: &[f32], tol: f32) -> Option<usize> {
    (1..=12).find(|&k| {
        let mut p = planner(&format!("iterations = {k}"), 7);
        let a = p.plan(&mut toy(policy.to_vec()), false).unwrap();
        max_abs_diff(&a, &target()[..A]) < tol
    })
}

#[test]
fn policy_proposals_at_the_optimum_find_it_in_fewer_iterations() {
    // Proposals equal to a*: the 25 copies are the best candidates with return 0 and outweigh
    // every Gaussian sample, so one iteration returns a*_0 itself.
    let mut p = planner("iterations = 1", 7);
    let a = p.plan(&mut toy(target()), false).unwrap();
    assert!(max_abs_diff(&a, &target()[..A]) < 1e-6, "{a:?}");
    let good = iterations_needed(&target(), 0.05).unwrap();
    let bad = iterations_needed(&neg(&target()), 0.05);
    eprintln!("iterations to within 0.05: {good} with a* proposals, {bad:?} without");
    assert_eq!(good, 1);
    assert!(
        bad.is_none_or(|b| b > good),
        "without good proposals: {bad:?}"
    );
}

#[test]
fn warm_start_shifts_the_kept_mean_and_reset_clears_it() {
    // A tiny std makes the Gaussian candidates the mean itself (to ~1e-3), so the first
    // evaluate of a call shows the mean the call started from.
    let cfg = "init_std = 0.001\nmin_std = 0.001\nmax_std = 0.001";
    let mut p = planner(cfg, 3);
    let mut m = toy(target());
    let n = 537;
    let gauss = |m: &Toy| m.first_candidates.clone().unwrap()[..512 * H * A].to_vec();

    p.plan(&mut m, false).unwrap();
    assert!(
        max_abs_diff(&gauss(&m), &vec![0.0; 512 * H * A]) < 0.01,
        "cold start is not zero"
    );
    let cands = m.first_candidates.clone().unwrap();
    assert_eq!(cands.len(), n * H * A);
    assert_eq!(
        &cands[512 * H * A..512 * H * A + H * A],
        &target()[..],
        "policy proposals follow the samples"
    );
    let kept = blob_prev_mean(&p.save().unwrap()).expect("a warm start is kept");
    assert!(
        kept.iter().any(|v| v.abs() > 0.1),
        "the kept mean moved: {kept:?}"
    );

    m.clear();
    p.plan(&mut m, false).unwrap();
    let mut shifted = kept[A..].to_vec();
    shifted.extend([0.0; A]);
    for s in gauss(&m).chunks_exact(H * A) {
        assert!(
            max_abs_diff(s, &shifted) < 0.01,
            "{s:?} vs shifted {shifted:?}"
        );
    }

    p.reset().unwrap();
    assert!(
        blob_prev_mean(&p.save().unwrap()).is_none(),
        "reset drops the warm start"
    );
    m.clear();
    p.plan(&mut m, false).unwrap();
    assert!(
        max_abs_diff(&gauss(&m), &vec![0.0; 512 * H * A]) < 0.01,
        "after reset the mean is zero"
    );
}

#[test]
fn explore_noise_stays_within_the_bounds() {
    let low = [-0.5, -1.0, 0.0];
    let high = [0.5, 0.2, 1.0];
    // The optimum on the bounds: half the noise would leave them.
    let t: Vec<f32> = (0..H).flat_map(|_| [0.5, -1.0, 0.5]).collect();
    let mut m = Toy::new(3, H, t, 100.0);
    m.policy = vec![0.0; 3 * H];
    let mut p = VtPlanner::create(rv_plugin_entry, ID, "iterations = 3", &low, &high, 11).unwrap();
    let mut q = VtPlanner::create(rv_plugin_entry, ID, "iterations = 3", &low, &high, 11).unwrap();
    let (mut at_bound, mut differs) = (0, 0);
    for _ in 0..40 {
        let a = p.plan(&mut m, true).unwrap();
        let e = q.plan(&mut m, false).unwrap();
        for i in 0..3 {
            assert!((low[i]..=high[i]).contains(&a[i]), "{a:?}");
            assert!((low[i]..=high[i]).contains(&e[i]), "{e:?}");
            at_bound += (a[i] == low[i] || a[i] == high[i]) as usize;
        }
        differs += (a != e) as usize;
    }
    assert!(
        at_bound > 10,
        "noise pushed actions past the bounds only {at_bound} times"
    );
    assert!(differs > 30, "explore mode adds noise");
}

#[test]
fn save_and_load_restore_the_exact_next_action() {
    let mut m = toy(neg(&target()));
    let mut p = planner("iterations = 4", 5);
    for _ in 0..3 {
        p.plan(&mut m, true).unwrap();
    }
    let blob = p.save().unwrap();
    let next = p.plan(&mut m, true).unwrap();
    let after = p.plan(&mut m, false).unwrap();
    let mut q = planner("iterations = 4", 99);
    q.load(&blob).unwrap();
    assert_eq!(q.plan(&mut m, true).unwrap(), next);
    assert_eq!(q.plan(&mut m, false).unwrap(), after);

    // Refused blobs leave the instance as it was.
    let mut r = planner("iterations = 4\nhorizon = 4", 5);
    let (st, msg) = r.load(&blob).unwrap_err();
    assert_eq!(st, RV_ERR_STATE);
    assert!(msg.contains("horizon"), "{msg}");
    let (st, msg) = q.load(&blob[..blob.len() - 1]).unwrap_err();
    assert_eq!(st, RV_ERR_STATE, "{msg}");
    let (st, _) = q.load(b"not a planner blob at all").unwrap_err();
    assert_eq!(st, RV_ERR_STATE);
    let mut other = blob.clone();
    other[16] = b'x'; // first byte of the id
    let (st, msg) = q.load(&other).unwrap_err();
    assert_eq!(st, RV_ERR_STATE);
    assert!(msg.contains("written by"), "{msg}");
}

#[test]
fn same_seed_same_actions_other_seed_other_actions() {
    let mut m = toy(neg(&target()));
    let (mut a, mut b, mut c) = (planner("", 2), planner("", 2), planner("", 3));
    let run = |p: &mut VtPlanner, m: &mut Toy| {
        (0..3).map(|_| p.plan(m, true).unwrap()).collect::<Vec<_>>()
    };
    let (x, y, z) = (
        run(&mut a, &mut m),
        run(&mut b, &mut m),
        run(&mut c, &mut m),
    );
    assert_eq!(x, y);
    assert_ne!(x, z);
}

#[test]
fn config_errors_name_the_key() {
    let cases = [
        ("samplez = 3", "samplez"),
        ("elites = 600", "elites"),
        ("elites = 0", "elites"),
        ("iterations = 0", "iterations"),
        ("samples = 0", "samples"),
        ("horizon = 0", "horizon"),
        ("temperature = 0.0", "temperature"),
        ("momentum = 1.0", "momentum"),
        ("mixture_coef = 1.5", "mixture_coef"),
        ("min_std = 0.0", "min_std"),
        ("min_std = 3.0", "max_std"),
        ("init_std = -1.0", "init_std"),
        ("samples = \"many\"", "samples"),
    ];
    for (cfg, key) in cases {
        let (st, msg) = VtPlanner::create(rv_plugin_entry, ID, cfg, &LOW, &HIGH, 0)
            .err()
            .unwrap();
        assert_eq!(st, RV_ERR_CONFIG, "{cfg}: {msg}");
        assert!(
            msg.contains(key) && msg.contains("dyna-mpc"),
            "{cfg}: {msg}"
        );
    }
    // The defaults spelt out are accepted, as is an empty config.
    let full =
        "iterations = 12\nsamples = 512\nmixture_coef = 0.05\nelites = 64\ntemperature = 0.5\n\
                momentum = 0.1\nmin_std = 0.1\nmax_std = 2.0\ninit_std = 2.0\nhorizon = 5\n";
    planner(full, 0);
    planner("# nothing\n", 0);
}

#[test]
fn bad_bounds_and_host_failures_are_errors() {
    let (st, msg) = VtPlanner::create(rv_plugin_entry, ID, "", &[0.0, 1.0], &[1.0, 1.0], 0)
        .err()
        .unwrap();
    assert_eq!(st, RV_ERR_INVALID_ARGUMENT, "{msg}");
    let mut p = planner("iterations = 2", 0);
    let mut m = toy(target());
    m.fail = true;
    let (st, msg) = p.plan(&mut m, false).unwrap_err();
    assert_eq!(st, RV_ERR_HOST, "{msg}");
    assert!(msg.contains("evaluate"), "{msg}");
    // A model with another action size is refused.
    let mut wrong = Toy::new(3, H, vec![0.0; 3 * H], 1.0);
    let (st, _) = p.plan(&mut wrong, false).unwrap_err();
    assert_eq!(st, RV_ERR_INVALID_ARGUMENT);
    // A host that answers a different horizon than asked fails as a host error.
    let mut short = Toy::new(A, 3, vec![0.0; 3 * A], 1.0);
    let (st, _) = p.plan(&mut short, false).unwrap_err();
    assert_eq!(st, RV_ERR_HOST);
}

#[test]
fn a_budget_every_iteration_fits_in_changes_nothing() {
    let (mut free, mut timed) = (planner("", 3), planner("", 3));
    let (mut m1, mut m2) = (toy(neg(&target())), toy(neg(&target())));
    m2.budget = Some(Duration::from_secs(60));
    for _ in 0..3 {
        assert_eq!(
            free.plan(&mut m1, true).unwrap(),
            timed.plan(&mut m2, true).unwrap()
        );
    }
    assert_eq!(m2.evaluate_calls.len(), 36);
}

#[test]
fn the_budget_stops_refining_and_the_action_is_the_current_mean() {
    let mut p = planner("", 5);
    let mut m = toy(neg(&target()));
    m.evaluate_delay = Duration::from_millis(4);
    let budget = Duration::from_millis(25);
    m.budget = Some(budget);
    let mut longest = Duration::ZERO;
    for call in 0..4 {
        m.clear();
        let t = Instant::now();
        let a = p.plan(&mut m, false).unwrap();
        longest = longest.max(t.elapsed());
        let done = m.evaluate_calls.len();
        eprintln!("call {call}: {done} iterations in {:?}", t.elapsed());
        assert!(
            (1..12).contains(&done),
            "{done} iterations in a 25 ms budget"
        );
        // The warm start keeps the mean the action came from.
        let mean = blob_prev_mean(&p.save().unwrap()).expect("a warm start");
        assert_eq!(a, mean[..A]);
    }
    // Each 4 ms iteration starts only if it ends within the budget (sleep overruns on a busy
    // machine are the slack).
    assert!(longest < budget * 2, "a call took {longest:?}");
}

#[test]
fn when_no_iteration_fits_the_action_is_the_policy_mean() {
    let mut p = planner("", 9);
    let mut m = toy(vec![0.25, -0.75, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
    m.evaluate_delay = Duration::from_millis(3);
    p.plan(&mut m, false).unwrap(); // learns what an iteration costs
    m.clear();
    m.budget = Some(Duration::from_micros(100));
    let a = p.plan(&mut m, false).unwrap();
    assert!(m.evaluate_calls.is_empty(), "{:?}", m.evaluate_calls);
    assert_eq!(m.rollout_calls.last(), Some(&(1, 1, false)));
    assert_eq!(a, vec![0.25, -0.75]);
}
