//! Behaviour of the LBS explorer: it learns the KL, rewards where the KL is high, its VJP matches
//! finite differences, its state round-trips, and it refuses bad inputs, configs and blobs.

use reverie_explorer_common::testing::{descriptor, dims, max_rel_err, with_grad, with_out, Owned};
use reverie_explorer_lbs::Lbs;
use reverie_nn::Rng;
use reverie_sdk::{
    Explorer, RV_CAP_REWARD, RV_CAP_REWARD_VJP, RV_CAP_STATE, RV_ERR_CONFIG,
    RV_ERR_INVALID_ARGUMENT, RV_ERR_STATE,
};

const S: u32 = 6;
const D: u32 = 4;
const F: usize = (S + D) as usize;
const CFG: &str = "layers = 2\nunits = 32\n[opt]\nlr = 3e-3\n";

/// A batch whose KL is 4 where feat[0] > 0 and 0 elsewhere.
fn batch(rng: &mut Rng, b: usize, t: usize) -> Owned {
    let feat = rng.normal_vec(b * t * F);
    let kl: Vec<f32> = feat
        .chunks(F)
        .map(|r| if r[0] > 0.0 { 4.0 } else { 0.0 })
        .collect();
    Owned::new()
        .with("feat", &[b, t, F], feat)
        .with("kl", &[b, t], kl)
}

fn metric(m: &[(String, f64)], name: &str) -> f64 {
    m.iter().find(|(n, _)| n == name).unwrap().1
}

#[test]
fn learns_the_kl_and_rewards_surprising_features() {
    let mut p = Lbs::create(CFG, &dims(S, D, 8, 2, 1)).unwrap();
    let mut rng = Rng::new(5);
    let data = batch(&mut rng, 8, 10);
    let first = metric(&p.train(&data.inputs()).unwrap(), "lbs_loss");
    let mut last = first;
    for _ in 0..150 {
        last = metric(&p.train(&data.inputs()).unwrap(), "lbs_loss");
    }
    // The loss includes ½ln 2π ≈ 0.919; the fit must take most of the rest away.
    assert!(
        last < 0.919 + 0.25 * (first - 0.919),
        "loss {first} -> {last}"
    );

    // Imagined features: half with feat[0] = +2 (high KL), half with −2.
    let (n, t) = (4, 3);
    let mut feat = rng.normal_vec(n * t * F);
    for (i, r) in feat.chunks_mut(F).enumerate() {
        r[0] = if i % 2 == 0 { 2.0 } else { -2.0 };
    }
    let im = Owned::new().with("feat", &[n, t, F], feat);
    let r = with_out(&[n, t], |o| p.reward(&im.inputs(), o)).unwrap();
    let hi: f32 = r.iter().step_by(2).sum::<f32>() / 6.0;
    let lo: f32 = r.iter().skip(1).step_by(2).sum::<f32>() / 6.0;
    assert!(hi > 3.0 && lo < 1.0, "reward high-KL {hi}, low-KL {lo}");
}

#[test]
fn vjp_matches_finite_differences() {
    let mut p = Lbs::create(CFG, &dims(S, D, 8, 2, 2)).unwrap();
    let mut rng = Rng::new(9);
    let (n, t) = (3, 4);
    let feat = rng.normal_vec(n * t * F);
    let g = rng.normal_vec(n * t);
    let im = Owned::new().with("feat", &[n, t, F], feat.clone());
    let got = with_grad("feat", &[n, t, F], &g, n, t, |gr, outs| {
        p.reward_vjp(&im.inputs(), gr, outs)
    })
    .unwrap();
    let mut objective = |x: &[f32]| -> f64 {
        let inp = Owned::new().with("feat", &[n, t, F], x.to_vec());
        let r = with_out(&[n, t], |o| p.reward(&inp.inputs(), o)).unwrap();
        r.iter()
            .zip(&g)
            .map(|(a, b)| (*a as f64) * (*b as f64))
            .sum()
    };
    let e = 1e-2f32;
    let mut fd = vec![0f32; feat.len()];
    for i in 0..feat.len() {
        let mut xp = feat.clone();
        xp[i] += e;
        let mut xm = feat.clone();
        xm[i] -= e;
        fd[i] = ((objective(&xp) - objective(&xm)) / (2.0 * e as f64)) as f32;
    }
    let err = max_rel_err(&got, &fd, 1e-2);
    assert!(err < 2e-2, "vjp vs finite differences: {err}");
}

#[test]
fn state_round_trips_weights_moments_and_counters() {
    let d = dims(S, D, 8, 2, 3);
    let mut a = Lbs::create(CFG, &d).unwrap();
    let mut rng = Rng::new(1);
    let data = batch(&mut rng, 4, 5);
    for _ in 0..3 {
        a.train(&data.inputs()).unwrap();
    }
    let blob = a.save().unwrap();
    let mut b = Lbs::create(CFG, &dims(S, D, 8, 2, 99)).unwrap();
    b.load(&blob).unwrap();
    assert!(b.save().unwrap() == blob, "save after load differs");
    // Same next step (moments and step count restored) and same rewards.
    let la = a.train(&data.inputs()).unwrap();
    let lb = b.train(&data.inputs()).unwrap();
    assert_eq!(la, lb);
    let im = Owned::new().with("feat", &[2, 3, F], rng.normal_vec(2 * 3 * F));
    let ra = with_out(&[2, 3], |o| a.reward(&im.inputs(), o)).unwrap();
    let rb = with_out(&[2, 3], |o| b.reward(&im.inputs(), o)).unwrap();
    assert_eq!(ra, rb);

    // Refusals: another shape of network, a truncated blob, another version.
    let mut c = Lbs::create("units = 16\nlayers = 2", &d).unwrap();
    let e = c.load(&blob).unwrap_err();
    assert_eq!(e.status, RV_ERR_STATE);
    assert!(e.message.contains("l0.weight"), "{}", e.message);
    let e = b.load(&blob[..blob.len() - 3]).unwrap_err();
    assert_eq!(e.status, RV_ERR_STATE);
    let mut v2 = blob.clone();
    v2[8] = 2;
    let e = b.load(&v2).unwrap_err();
    assert!(e.message.contains("version 2"), "{}", e.message);
}

#[test]
fn refuses_bad_inputs_and_configs() {
    let mut p = Lbs::create("", &dims(S, D, 8, 2, 4)).unwrap();
    assert_eq!(p.config().units, 400);
    assert_eq!(p.config().layers, 4);
    let mut rng = Rng::new(2);
    let data = batch(&mut rng, 2, 3);
    let e = p.train(&data.clone().without("kl").inputs()).unwrap_err();
    assert_eq!(e.status, RV_ERR_INVALID_ARGUMENT);
    assert!(e.message.contains("`kl`"), "{}", e.message);
    let bad = data
        .clone()
        .with("feat", &[2, 3, F - 1], vec![0.0; 2 * 3 * (F - 1)]);
    let e = p.train(&bad.inputs()).unwrap_err();
    assert!(
        e.message.contains("`feat`") && e.message.contains("[B, T, 10]"),
        "{}",
        e.message
    );
    let bad = data.with("kl", &[2, 4], vec![0.0; 8]);
    let e = p.train(&bad.inputs()).unwrap_err();
    assert!(e.message.contains("leading"), "{}", e.message);
    let e = Lbs::create("unit = 3", &dims(S, D, 8, 2, 4)).err().unwrap();
    assert_eq!(e.status, RV_ERR_CONFIG);
    assert!(e.message.contains("unit"), "{}", e.message);
    let e = Lbs::create("[opt]\nlr_ = 1.0", &dims(S, D, 8, 2, 4))
        .err()
        .unwrap();
    assert!(e.message.contains("lr_"), "{}", e.message);
}

#[test]
fn same_seed_same_weights_other_seed_other_weights() {
    let a = Lbs::create(CFG, &dims(S, D, 8, 2, 7)).unwrap();
    let b = Lbs::create(CFG, &dims(S, D, 8, 2, 7)).unwrap();
    let c = Lbs::create(CFG, &dims(S, D, 8, 2, 8)).unwrap();
    assert!(a.save().unwrap() == b.save().unwrap());
    assert!(a.save().unwrap() != c.save().unwrap());
}

#[test]
fn descriptor_declares_reward_vjp_state_and_its_inputs() {
    let (id, flags, inputs) = descriptor(reverie_explorer_lbs::rv_plugin_entry);
    assert_eq!(id, "org.reverie.explorer.lbs");
    assert_eq!(flags, RV_CAP_REWARD | RV_CAP_REWARD_VJP | RV_CAP_STATE);
    assert_eq!(inputs, ["feat", "kl"]);
    let manifest = include_str!("../plugin.toml");
    assert!(manifest.contains(&format!("id = \"{id}\"")));
}
