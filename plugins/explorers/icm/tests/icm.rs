//! Behaviour of the ICM explorer: the forward model learns the batch's dynamics, the relabelled
//! reward is lower on familiar transitions than on novel ones, r[:, 0] = 1 (quirk Q4), the init is
//! orthogonal, state round-trips, and bad inputs and configs are refused.

use reverie_explorer_common::testing::{descriptor, dims, with_out, Owned};
use reverie_explorer_common::to_vec;
use reverie_explorer_icm::{Icm, FLAGS};
use reverie_nn::Rng;
use reverie_sdk::{Explorer, RvExplorerDims, RV_ERR_CONFIG, RV_ERR_INVALID_ARGUMENT, RV_ERR_STATE};

const E: usize = 6;
const A: usize = 2;
const CFG: &str = "hidden = 32\n[opt]\nlr = 3e-3\n";

fn d(seed: u64) -> RvExplorerDims {
    dims(4, 3, E as u32, A as u32, seed)
}

/// Sequences with e_{t+1} = tanh(M·[e_t, a_{t+1}]).
fn rollouts(rng: &mut Rng, b: usize, t: usize, m: &[f32]) -> Owned {
    let action = rng.uniform_vec(b * t * A, -1.0, 1.0);
    let mut embed = vec![0f32; b * t * E];
    for i in 0..b {
        let e0 = rng.normal_vec(E);
        embed[i * t * E..(i * t + 1) * E].copy_from_slice(&e0);
        for s in 1..t {
            let x: Vec<f32> = embed[(i * t + s - 1) * E..(i * t + s) * E]
                .iter()
                .chain(&action[(i * t + s) * A..(i * t + s + 1) * A])
                .copied()
                .collect();
            for o in 0..E {
                let v: f32 = (0..E + A).map(|j| m[o * (E + A) + j] * x[j]).sum();
                embed[(i * t + s) * E + o] = v.tanh() * 2.0;
            }
        }
    }
    Owned::new()
        .with("embed", &[b, t, E], embed)
        .with("action", &[b, t, A], action)
}

fn mean_after_first(r: &[f32], t: usize) -> f32 {
    let v: Vec<f32> = r
        .chunks(t)
        .flat_map(|row| row[1..].iter().copied())
        .collect();
    v.iter().sum::<f32>() / v.len() as f32
}

#[test]
fn familiar_transitions_earn_less_than_novel_ones() {
    let mut p = Icm::create(CFG, &d(1)).unwrap();
    let mut rng = Rng::new(2);
    let m = rng.normal_vec(E * (E + A));
    let other = rng.normal_vec(E * (E + A));
    let (b, t) = (16, 10);
    let data = rollouts(&mut rng, b, t, &m);
    let novel = rollouts(&mut rng, b, t, &other);
    let before = with_out(&[b, t], |o| p.relabel(&data.inputs(), o)).unwrap();
    let first = p.train(&data.inputs()).unwrap()[0].1;
    let mut last = first;
    for _ in 0..300 {
        last = p.train(&data.inputs()).unwrap()[0].1;
    }
    assert!(last < 0.3 * first, "icm_loss {first} -> {last}");
    let after = with_out(&[b, t], |o| p.relabel(&data.inputs(), o)).unwrap();
    let new = with_out(&[b, t], |o| p.relabel(&novel.inputs(), o)).unwrap();
    for r in [&before, &after, &new] {
        assert!(
            r.chunks(t).all(|row| row[0] == 1.0),
            "quirk Q4: r[:, 0] = 1"
        );
        assert!(r.iter().all(|&x| x >= 0.0));
    }
    let (rb, ra, rn) = (
        mean_after_first(&before, t),
        mean_after_first(&after, t),
        mean_after_first(&new, t),
    );
    assert!(
        ra < 0.5 * rb,
        "reward on the trained transitions {rb} -> {ra}"
    );
    assert!(rn > 2.0 * ra, "novel transitions {rn} vs familiar {ra}");
}

#[test]
fn relabel_follows_the_definition() {
    // With zero weights f ≡ 0, so r_t = log(1 + scale·‖e_{t+1}‖).
    let mut p = Icm::create("scale = 0.5", &d(3)).unwrap();
    let zeros: std::collections::HashMap<String, candle_core::Tensor> = p
        .params()
        .vars()
        .iter()
        .map(|(n, v)| (n.clone(), v.as_tensor().zeros_like().unwrap()))
        .collect();
    p.set_params(&zeros, "").unwrap();
    let mut rng = Rng::new(4);
    let (b, t) = (2, 3);
    let embed = rng.normal_vec(b * t * E);
    let data = Owned::new().with("embed", &[b, t, E], embed.clone()).with(
        "action",
        &[b, t, A],
        rng.uniform_vec(b * t * A, -1.0, 1.0),
    );
    let r = with_out(&[b, t], |o| p.relabel(&data.inputs(), o)).unwrap();
    for i in 0..b {
        assert_eq!(r[i * t], 1.0);
        for s in 1..t {
            let n: f32 = embed[(i * t + s) * E..(i * t + s + 1) * E]
                .iter()
                .map(|x| x * x)
                .sum::<f32>()
                .sqrt();
            assert!((r[i * t + s] - (0.5 * n).ln_1p()).abs() < 1e-6);
        }
    }
    // T = 1: only the Q4 entry.
    let one = Owned::new()
        .with("embed", &[2, 1, E], vec![0.5; 2 * E])
        .with("action", &[2, 1, A], vec![0.0; 2 * A]);
    assert_eq!(
        with_out(&[2, 1], |o| p.relabel(&one.inputs(), o)).unwrap(),
        [1.0, 1.0]
    );
    let e = p.train(&one.inputs()).unwrap_err();
    assert!(e.message.contains("at least 2"), "{}", e.message);
}

#[test]
fn init_is_orthogonal_with_zero_biases() {
    let p = Icm::create("", &d(5)).unwrap();
    let w = p.params().get("fc1.weight").unwrap().as_tensor().clone();
    assert_eq!(w.dims(), &[E + A, E]);
    // (E + A) × E with E + A > E: orthonormal columns.
    let wtw = to_vec(&w.t().unwrap().matmul(&w).unwrap()).unwrap();
    for i in 0..E {
        for j in 0..E {
            let want = if i == j { 1.0 } else { 0.0 };
            assert!((wtw[i * E + j] - want).abs() < 1e-5);
        }
    }
    let b = to_vec(p.params().get("fc1.bias").unwrap().as_tensor()).unwrap();
    assert!(b.iter().all(|&x| x == 0.0));
}

#[test]
fn state_round_trips() {
    let mut a = Icm::create("hidden = 8", &d(6)).unwrap();
    let mut rng = Rng::new(7);
    let m = rng.normal_vec(E * (E + A));
    let data = rollouts(&mut rng, 3, 4, &m);
    for _ in 0..3 {
        a.train(&data.inputs()).unwrap();
    }
    let blob = a.save().unwrap();
    let mut b = Icm::create("hidden = 8", &d(60)).unwrap();
    b.load(&blob).unwrap();
    assert!(b.save().unwrap() == blob);
    assert_eq!(
        a.train(&data.inputs()).unwrap(),
        b.train(&data.inputs()).unwrap()
    );
    let ra = with_out(&[3, 4], |o| a.relabel(&data.inputs(), o)).unwrap();
    let rb = with_out(&[3, 4], |o| b.relabel(&data.inputs(), o)).unwrap();
    assert_eq!(ra, rb);
    let mut c = Icm::create("hidden = 7", &d(6)).unwrap();
    assert_eq!(c.load(&blob).unwrap_err().status, RV_ERR_STATE);
    assert_eq!(b.load(&blob[..40]).unwrap_err().status, RV_ERR_STATE);
}

#[test]
fn refuses_bad_inputs_and_configs() {
    let e = Icm::create("scale = -1.0", &d(1)).err().unwrap();
    assert_eq!(e.status, RV_ERR_CONFIG);
    let e = Icm::create("inverse = true", &d(1)).err().unwrap();
    assert!(e.message.contains("inverse"), "{}", e.message);
    let mut p = Icm::create("", &d(1)).unwrap();
    assert_eq!(p.config().scale, 1.0);
    let mut rng = Rng::new(1);
    let m = rng.normal_vec(E * (E + A));
    let data = rollouts(&mut rng, 2, 3, &m);
    let e = p
        .train(&data.clone().without("action").inputs())
        .unwrap_err();
    assert_eq!(e.status, RV_ERR_INVALID_ARGUMENT);
    assert!(
        e.message.contains("`action`") && e.message.contains("[B, T, 2]"),
        "{}",
        e.message
    );
    let bad = data.with("embed", &[2, 3, E + 1], vec![0.0; 2 * 3 * (E + 1)]);
    let e = p.train(&bad.inputs()).unwrap_err();
    assert!(
        e.message.contains("`embed`") && e.message.contains("[B, T, 6]"),
        "{}",
        e.message
    );
}

#[test]
fn descriptor_declares_relabel_state_and_its_inputs() {
    let (id, flags, inputs) = descriptor(reverie_explorer_icm::rv_plugin_entry);
    assert_eq!(id, "org.reverie.explorer.icm");
    assert_eq!(flags, FLAGS);
    assert_eq!(inputs, ["embed", "action"]);
    assert!(include_str!("../plugin.toml").contains(&format!("id = \"{id}\"")));
}
