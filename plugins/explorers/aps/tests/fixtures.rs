//! The APS explorer against the PyTorch fixture (scripts/explorer_fixtures.py): the two reward
//! terms and the running mean of the k-NN distances over three reward calls, two optimiser steps
//! (losses, weights, the update itself) and the reward after them.

use std::path::Path;

use candle_core::Tensor;
use reverie_explorer_aps::Aps;
use reverie_explorer_common::testing::{dims, load_fixture, rel_err, with_out, Owned};
use reverie_explorer_common::to_vec;
use reverie_sdk::Explorer;

fn v(t: &Tensor) -> Vec<f32> {
    to_vec(t).unwrap()
}

fn check(what: &str, got: &[f32], want: &[f32], tol: f64) {
    let e = rel_err(got, want);
    println!("{what}: relative error {e:.2e}");
    assert!(e < tol, "{what}: relative error {e:.3e} > {tol:e}");
}

fn reward_of(p: &mut Aps, im: &Owned, n: usize, t: usize) -> Vec<f32> {
    with_out(&[n, t], |o| p.reward(&im.inputs(), o)).unwrap()
}

#[test]
fn aps_matches_torch() {
    let fx =
        load_fixture(&Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/aps.safetensors"));
    let mut p = Aps::create("hidden = 12", &dims(6, 4, 8, 2, 0)).unwrap();
    p.set_params(&fx, "w.").unwrap();
    let (n, t) = (fx["reward0"].dims()[0], fx["reward0"].dims()[1]);

    // First call: the two terms apart, and the running mean after it.
    let (ent, task) = p
        .reward_terms(&v(&fx["im.feat"]), &v(&fx["im.context"]), n * t)
        .unwrap();
    check("entropy term", &ent, &v(&fx["entropy0"]), 1e-5);
    check("task term", &task, &v(&fx["task0"]), 1e-5);
    let (m, s, c) = p.knn_rms();
    check(
        "running mean, var, count",
        &[m as f32, s as f32, c as f32],
        &v(&fx["rms0"]),
        1e-6,
    );

    // Second call on other states: the running mean carries over.
    let im2 = Owned::new()
        .with_tensor("feat", &fx["im2.feat"])
        .with_tensor("context", &fx["im2.context"]);
    check(
        "reward, 2nd call",
        &reward_of(&mut p, &im2, n, t),
        &v(&fx["reward1"]),
        1e-5,
    );

    let batch = Owned::new()
        .with_tensor("feat", &fx["in.feat"])
        .with_tensor("context", &fx["in.context"]);
    for step in ["loss1", "loss2"] {
        let m = p.train(&batch.inputs()).unwrap();
        let got = m.iter().find(|(k, _)| k == "aps_loss").unwrap().1 as f32;
        check(step, &[got], &v(&fx[step]), 1e-5);
    }
    for (name, var) in p.params().vars() {
        let now = v(var.as_tensor());
        let w0 = v(&fx[&format!("w.{name}")]);
        let w2 = v(&fx[&format!("w2.{name}")]);
        check(&format!("{name} after 2 steps"), &now, &w2, 1e-5);
        let du: Vec<f32> = now.iter().zip(&w0).map(|(a, b)| a - b).collect();
        let dw: Vec<f32> = w2.iter().zip(&w0).map(|(a, b)| a - b).collect();
        check(&format!("{name} update"), &du, &dw, 1e-3);
    }
    let im = Owned::new()
        .with_tensor("feat", &fx["im.feat"])
        .with_tensor("context", &fx["im.context"]);
    check(
        "reward after 2 steps (3rd call)",
        &reward_of(&mut p, &im, n, t),
        &v(&fx["reward2"]),
        1e-5,
    );
    let (m, s, c) = p.knn_rms();
    check(
        "running mean, var, count after 3 calls",
        &[m as f32, s as f32, c as f32],
        &v(&fx["rms_after"]),
        1e-6,
    );
}
