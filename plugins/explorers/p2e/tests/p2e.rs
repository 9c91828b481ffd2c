//! Behaviour of the Plan2Explore explorer: training makes the ensemble agree where it has seen
//! data (and not elsewhere), r_0 = 0, the VJP matches finite differences, state round-trips, and
//! bad inputs and configs are refused.

use reverie_explorer_common::testing::{descriptor, dims, max_rel_err, with_grad, with_out, Owned};
use reverie_explorer_p2e::P2e;
use reverie_nn::Rng;
use reverie_sdk::{
    Explorer, RvExplorerDims, RV_CAP_REWARD, RV_CAP_REWARD_VJP, RV_CAP_STATE, RV_ERR_CONFIG,
    RV_ERR_INVALID_ARGUMENT, RV_ERR_STATE,
};

const S: u32 = 4;
const D: u32 = 3;
const F: usize = (S + D) as usize;
const A: usize = 2;
const E: usize = 5;
const CFG: &str = "hidden = 32\n[opt]\nlr = 3e-3\n";

fn d(seed: u64) -> RvExplorerDims {
    dims(S, D, E as u32, A as u32, seed)
}

/// A batch whose next embedding is a fixed linear function of (feat_t, a_{t+1}).
fn batch(rng: &mut Rng, b: usize, t: usize, w: &[f32]) -> Owned {
    let feat = rng.normal_vec(b * t * F);
    let action = rng.uniform_vec(b * t * A, -1.0, 1.0);
    let mut embed = rng.normal_vec(b * t * E);
    for i in 0..b {
        for s in 1..t {
            let x: Vec<f32> = feat[(i * t + s - 1) * F..(i * t + s) * F]
                .iter()
                .chain(&action[(i * t + s) * A..(i * t + s + 1) * A])
                .copied()
                .collect();
            for e in 0..E {
                embed[(i * t + s) * E + e] = (0..F + A).map(|j| x[j] * w[j * E + e]).sum();
            }
        }
    }
    Owned::new()
        .with("feat", &[b, t, F], feat)
        .with("action", &[b, t, A], action)
        .with("embed", &[b, t, E], embed)
}

fn mean(v: &[f32]) -> f32 {
    v.iter().sum::<f32>() / v.len() as f32
}

#[test]
fn the_ensemble_agrees_where_it_was_trained_and_not_elsewhere() {
    let mut p = P2e::create(CFG, &d(1)).unwrap();
    let mut rng = Rng::new(3);
    let w = rng.normal_vec((F + A) * E);
    let data = batch(&mut rng, 16, 8, &w);
    let (n, t) = (16, 8);
    let seen = data.clone().without("embed");
    let mut ood = seen.clone();
    let far: Vec<f32> = seen.data("feat").iter().map(|x| x * 4.0 + 3.0).collect();
    ood = ood.with("feat", &[n, t, F], far);
    let before = with_out(&[n, t], |o| p.reward(&seen.inputs(), o)).unwrap();
    let first = p.train(&data.inputs()).unwrap()[0].1;
    let mut last = first;
    for _ in 0..200 {
        last = p.train(&data.inputs()).unwrap()[0].1;
    }
    assert!(last < 0.3 * first, "p2e_loss {first} -> {last}");
    let after = with_out(&[n, t], |o| p.reward(&seen.inputs(), o)).unwrap();
    let far = with_out(&[n, t], |o| p.reward(&ood.inputs(), o)).unwrap();
    for r in [&before, &after, &far] {
        assert!((0..n).all(|i| r[i * t] == 0.0), "r_0 must be 0");
        assert!(r.iter().all(|&x| x >= 0.0));
    }
    let (b, a, f) = (mean(&before), mean(&after), mean(&far));
    assert!(a < 0.5 * b, "disagreement on seen data {b} -> {a}");
    assert!(
        f > 5.0 * a,
        "disagreement far from the data {f} vs seen {a}"
    );
}

#[test]
fn vjp_matches_finite_differences_and_skips_the_last_step() {
    let mut p = P2e::create("hidden = 8", &d(2)).unwrap();
    let mut rng = Rng::new(4);
    let (n, t) = (2, 4);
    let feat = rng.normal_vec(n * t * F);
    let im = Owned::new().with("feat", &[n, t, F], feat.clone()).with(
        "action",
        &[n, t, A],
        rng.uniform_vec(n * t * A, -1.0, 1.0),
    );
    let g = rng.normal_vec(n * t);
    let got = with_grad("feat", &[n, t, F], &g, n, t, |gr, o| {
        p.reward_vjp(&im.inputs(), gr, o)
    })
    .unwrap();
    let mut objective = |x: &[f32]| -> f64 {
        let inp = im.clone().with("feat", &[n, t, F], x.to_vec());
        let r = with_out(&[n, t], |o| p.reward(&inp.inputs(), o)).unwrap();
        r.iter().zip(&g).map(|(a, b)| *a as f64 * *b as f64).sum()
    };
    let e = 1e-2f32;
    let fd: Vec<f32> = (0..feat.len())
        .map(|i| {
            let mut xp = feat.clone();
            xp[i] += e;
            let mut xm = feat.clone();
            xm[i] -= e;
            ((objective(&xp) - objective(&xm)) / (2.0 * e as f64)) as f32
        })
        .collect();
    let err = max_rel_err(&got, &fd, 1e-2);
    assert!(err < 2e-2, "vjp vs finite differences: {err}");
    for i in 0..n {
        let last = &got[(i * t + t - 1) * F..(i * t + t) * F];
        assert!(
            last.iter().all(|&x| x == 0.0),
            "feat[:, T-1] feeds no reward"
        );
    }
    assert!(got.iter().any(|&x| x != 0.0));
    // Only `feat` gradients are offered.
    let e = with_grad("action", &[n, t, A], &g, n, t, |gr, o| {
        p.reward_vjp(&im.inputs(), gr, o)
    })
    .unwrap_err();
    assert!(e.message.contains("`feat` only"), "{}", e.message);
}

#[test]
fn state_round_trips() {
    let mut a = P2e::create("hidden = 8", &d(5)).unwrap();
    let mut rng = Rng::new(6);
    let w = rng.normal_vec((F + A) * E);
    let data = batch(&mut rng, 3, 5, &w);
    for _ in 0..3 {
        a.train(&data.inputs()).unwrap();
    }
    let blob = a.save().unwrap();
    let mut b = P2e::create("hidden = 8", &d(77)).unwrap();
    b.load(&blob).unwrap();
    assert!(b.save().unwrap() == blob);
    assert_eq!(
        a.train(&data.inputs()).unwrap(),
        b.train(&data.inputs()).unwrap()
    );
    let im = data.clone().without("embed");
    let ra = with_out(&[3, 5], |o| a.reward(&im.inputs(), o)).unwrap();
    let rb = with_out(&[3, 5], |o| b.reward(&im.inputs(), o)).unwrap();
    assert_eq!(ra, rb);
    let mut c = P2e::create("hidden = 9", &d(5)).unwrap();
    assert_eq!(c.load(&blob).unwrap_err().status, RV_ERR_STATE);
    let mut c = P2e::create("hidden = 8\nmodels = 4", &d(5)).unwrap();
    let e = c.load(&blob).unwrap_err();
    assert!(e.message.contains("m4"), "{}", e.message);
}

#[test]
fn refuses_bad_inputs_and_configs() {
    let p = P2e::create("", &d(1)).unwrap();
    assert_eq!(p.config().models, 5);
    assert_eq!(p.params().get("m0.fc1.weight").unwrap().dims(), &[F + A, E]);
    let e = P2e::create("models = 1", &d(1)).err().unwrap();
    assert_eq!(e.status, RV_ERR_CONFIG);
    assert!(e.message.contains("models"), "{}", e.message);
    let e = P2e::create("ensemble = 3", &d(1)).err().unwrap();
    assert!(e.message.contains("ensemble"), "{}", e.message);
    let mut p = P2e::create("hidden = 4", &d(1)).unwrap();
    let mut rng = Rng::new(1);
    let w = rng.normal_vec((F + A) * E);
    let data = batch(&mut rng, 2, 3, &w);
    let e = p
        .train(&data.clone().without("embed").inputs())
        .unwrap_err();
    assert_eq!(e.status, RV_ERR_INVALID_ARGUMENT);
    assert!(
        e.message.contains("`embed`") && e.message.contains("[B, T, 5]"),
        "{}",
        e.message
    );
    let e = p.train(&batch(&mut rng, 2, 1, &w).inputs()).unwrap_err();
    assert!(e.message.contains("at least 2"), "{}", e.message);
    let bad = data.with("action", &[2, 3, 3], vec![0.0; 18]);
    let e = p.train(&bad.inputs()).unwrap_err();
    assert!(e.message.contains("`action`"), "{}", e.message);
}

#[test]
fn descriptor_declares_reward_vjp_state_and_its_inputs() {
    let (id, flags, inputs) = descriptor(reverie_explorer_p2e::rv_plugin_entry);
    assert_eq!(id, "org.reverie.explorer.p2e");
    assert_eq!(flags, RV_CAP_REWARD | RV_CAP_REWARD_VJP | RV_CAP_STATE);
    assert_eq!(inputs, ["feat", "action", "embed"]);
    assert!(include_str!("../plugin.toml").contains(&format!("id = \"{id}\"")));
}
