//! The APT explorer: the blocked k-NN equals brute force (the same 12 distances), the reward is
//! highest for isolated states, and it matches the PyTorch fixture.

use std::path::Path;

use reverie_explorer_apt::knn::{knn_brute_force, knn_distances, knn_distances_blocked};
use reverie_explorer_apt::Apt;
use reverie_explorer_common::testing::{descriptor, dims, load_fixture, rel_err, with_out, Owned};
use reverie_explorer_common::to_vec;
use reverie_nn::Rng;
use reverie_sdk::{Explorer, RV_CAP_REWARD, RV_ERR_CONFIG, RV_ERR_INVALID_ARGUMENT};

/// Every returned distance within 1e-4 relative of brute force (self distance exactly 0).
fn assert_same(got: &[f32], want: &[f32], k: usize, what: &str) {
    assert_eq!(got.len(), want.len());
    for (i, (g, w)) in got.chunks(k).zip(want.chunks(k)).enumerate() {
        assert_eq!(
            g[0], 0.0,
            "{what}: row {i}: the point itself comes first at 0"
        );
        for (a, b) in g.iter().zip(w) {
            let e = (a - b).abs() as f64 / (b.abs() as f64).max(1e-6);
            assert!(
                e <= 1e-4 || (a - b).abs() < 1e-6,
                "{what}: row {i}: {g:?} vs {w:?}"
            );
        }
    }
}

#[test]
fn blocked_knn_equals_brute_force() {
    let mut rng = Rng::new(1);
    for &(n, d, k, rb, cb) in &[
        (700, 37, 12, 64, 100), // ragged row and column blocks
        (513, 200, 12, 256, 2048),
        (40, 3, 12, 7, 9),
        (15, 4, 15, 4, 4), // k = n
    ] {
        let x: Vec<f32> = rng.normal_vec(n * d).iter().map(|v| v.tanh()).collect();
        let got = knn_distances_blocked(&x, n, d, k, rb, cb);
        let want = knn_brute_force(&x, n, d, k, 0..n);
        assert_same(&got, &want, k, &format!("n {n} d {d} k {k}"));
    }
}

#[test]
fn knn_is_exact_far_from_the_origin_and_with_duplicates() {
    // An offset of 100 makes ‖x‖² ≈ 2·10⁵ without centring; duplicates have distance 0.
    let mut rng = Rng::new(2);
    let (n, d, k) = (300, 20, 12);
    let mut x: Vec<f32> = rng
        .normal_vec(n * d)
        .iter()
        .map(|v| 100.0 + 0.01 * v)
        .collect();
    let row5 = x[5 * d..6 * d].to_vec();
    x[7 * d..8 * d].copy_from_slice(&row5);
    let got = knn_distances(&x, n, d, k);
    let want = knn_brute_force(&x, n, d, k, 0..n);
    assert_same(&got, &want, k, "offset 100");
    assert_eq!(got[5 * k + 1], 0.0, "a duplicate is at distance 0");
}

#[test]
fn isolated_states_earn_the_most() {
    let mut p = Apt::create("", &dims(4, 3, 8, 2, 0)).unwrap();
    let mut rng = Rng::new(3);
    let (n, t, d) = (4, 8, 3);
    let mut deter: Vec<f32> = rng.normal_vec(n * t * d).iter().map(|v| 0.1 * v).collect();
    deter[17 * d..18 * d].copy_from_slice(&[3.0, -3.0, 3.0]); // one far-away state
    let im = Owned::new().with("deter", &[n, t, d], deter);
    let r = with_out(&[n, t], |o| p.reward(&im.inputs(), o)).unwrap();
    let best = (0..n * t).max_by(|&a, &b| r[a].total_cmp(&r[b])).unwrap();
    assert_eq!(best, 17, "{r:?}");
    assert!(r.iter().all(|&v| v > 0.0));
    // No learning: train accepts anything and reports nothing.
    assert!(p.train(&im.inputs()).unwrap().is_empty());
}

#[test]
fn apt_matches_torch() {
    let fx =
        load_fixture(&Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/apt.safetensors"));
    let deter = &fx["im.deter"];
    let (n, t, d) = (deter.dims()[0], deter.dims()[1], deter.dims()[2]);
    let x = to_vec(deter).unwrap();
    let knn = knn_distances(&x, n * t, d, 12);
    let e = rel_err(&knn, &to_vec(&fx["knn"]).unwrap());
    println!("knn distances: relative error {e:.2e}");
    assert!(e < 1e-6, "knn {e}");
    let mut p = Apt::create("", &dims(4, d as u32, 8, 2, 0)).unwrap();
    let im = Owned::new().with_tensor("deter", deter);
    let r = with_out(&[n, t], |o| p.reward(&im.inputs(), o)).unwrap();
    let e = rel_err(&r, &to_vec(&fx["reward0"]).unwrap());
    println!("reward: relative error {e:.2e}");
    assert!(e < 1e-6, "reward {e}");
}

#[test]
fn config_variants_and_refusals() {
    let p = Apt::create("", &dims(4, 3, 8, 2, 0)).unwrap();
    assert_eq!(
        (p.config().knn_k, p.config().knn_clip, p.config().knn_avg),
        (12, 0.0, true)
    );
    // k-th distance alone, and a clip that removes everything.
    let mut rng = Rng::new(4);
    let x = rng.normal_vec(20 * 3);
    let kth = Apt::create("knn_k = 3\nknn_avg = false", &dims(4, 3, 8, 2, 0)).unwrap();
    let dist = knn_distances(&x, 20, 3, 3);
    let r = kth.rewards(&x, 20).unwrap();
    for i in 0..20 {
        assert!((r[i] - (dist[i * 3 + 2] as f64).ln_1p() as f32).abs() < 1e-6);
    }
    let clipped = Apt::create("knn_clip = 100.0", &dims(4, 3, 8, 2, 0)).unwrap();
    assert!(clipped.rewards(&x, 20).unwrap().iter().all(|&v| v == 0.0));
    let e = Apt::create("knn_rms = true", &dims(4, 3, 8, 2, 0))
        .err()
        .unwrap();
    assert_eq!(e.status, RV_ERR_CONFIG);
    assert!(e.message.contains("knn_rms"), "{}", e.message);
    let mut p = Apt::create("", &dims(4, 3, 8, 2, 0)).unwrap();
    let few = Owned::new().with("deter", &[2, 3, 3], vec![0.0; 18]);
    let e = with_out(&[2, 3], |o| p.reward(&few.inputs(), o)).unwrap_err();
    assert_eq!(e.status, RV_ERR_INVALID_ARGUMENT);
    assert!(e.message.contains("knn_k = 12"), "{}", e.message);
    let bad = Owned::new().with("deter", &[4, 4, 2], vec![0.0; 32]);
    let e = with_out(&[4, 4], |o| p.reward(&bad.inputs(), o)).unwrap_err();
    assert!(
        e.message.contains("`deter`") && e.message.contains("[N, T, 3]"),
        "{}",
        e.message
    );
}

#[test]
fn descriptor_declares_reward_only() {
    let (id, flags, inputs) = descriptor(reverie_explorer_apt::rv_plugin_entry);
    assert_eq!(id, "org.reverie.explorer.apt");
    assert_eq!(flags, RV_CAP_REWARD);
    assert_eq!(inputs, ["deter"]);
    assert!(include_str!("../plugin.toml").contains(&format!("id = \"{id}\"")));
}
