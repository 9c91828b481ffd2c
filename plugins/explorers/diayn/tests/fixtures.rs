//! The DIAYN explorer against the PyTorch fixture (scripts/explorer_fixtures.py): rewards, the VJP,
//! two optimiser steps (losses, weights, the update itself) and the reward after them.

use std::path::Path;

use candle_core::Tensor;
use reverie_explorer_common::testing::{dims, load_fixture, rel_err, with_grad, with_out, Owned};
use reverie_explorer_common::to_vec;
use reverie_explorer_diayn::Diayn;
use reverie_sdk::Explorer;

fn v(t: &Tensor) -> Vec<f32> {
    to_vec(t).unwrap()
}

fn check(what: &str, got: &[f32], want: &[f32], tol: f64) {
    let e = rel_err(got, want);
    println!("{what}: relative error {e:.2e}");
    assert!(e < tol, "{what}: relative error {e:.3e} > {tol:e}");
}

#[test]
fn diayn_matches_torch() {
    let fx = load_fixture(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/diayn.safetensors"),
    );
    let mut p = Diayn::create("skill_dim = 5\nhidden = 12", &dims(6, 4, 8, 2, 0)).unwrap();
    p.set_params(&fx, "w.").unwrap();

    let im = Owned::new()
        .with_tensor("feat", &fx["im.feat"])
        .with_tensor("context", &fx["im.context"]);
    let (n, t) = (fx["reward0"].dims()[0], fx["reward0"].dims()[1]);
    let r0 = with_out(&[n, t], |o| p.reward(&im.inputs(), o)).unwrap();
    check("reward", &r0, &v(&fx["reward0"]), 1e-5);

    let g = v(&fx["grad_r"]);
    let fdims = fx["im.feat"].dims().to_vec();
    let d0 = with_grad("feat", &fdims, &g, n, t, |gr, outs| {
        p.reward_vjp(&im.inputs(), gr, outs)
    })
    .unwrap();
    check("dL/dfeat", &d0, &v(&fx["dfeat0"]), 1e-5);

    let batch = Owned::new()
        .with_tensor("feat", &fx["in.feat"])
        .with_tensor("context", &fx["in.context"]);
    for step in ["loss1", "loss2"] {
        let m = p.train(&batch.inputs()).unwrap();
        let got = m.iter().find(|(k, _)| k == "diayn_loss").unwrap().1 as f32;
        check(step, &[got], &v(&fx[step]), 1e-5);
        if step == "loss1" {
            // Accuracy of the discriminator before the step, as the reference logs it.
            let acc = m.iter().find(|(k, _)| k == "diayn_accuracy").unwrap().1 as f32;
            assert_eq!(acc, v(&fx["accuracy1"])[0], "accuracy");
        }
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
    let r2 = with_out(&[n, t], |o| p.reward(&im.inputs(), o)).unwrap();
    check("reward after 2 steps", &r2, &v(&fx["reward2"]), 1e-5);
}
