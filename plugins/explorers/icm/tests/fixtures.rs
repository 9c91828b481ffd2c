//! The ICM explorer against the PyTorch fixture (scripts/explorer_fixtures.py): relabelled rewards
//! before training, two optimiser steps (losses, weights, the update itself) and the relabel after.

use std::path::Path;

use candle_core::Tensor;
use reverie_explorer_common::testing::{dims, load_fixture, rel_err, with_out, Owned};
use reverie_explorer_common::to_vec;
use reverie_explorer_icm::Icm;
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
fn icm_matches_torch() {
    let fx =
        load_fixture(&Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/icm.safetensors"));
    let mut p = Icm::create("", &dims(4, 3, 6, 2, 0)).unwrap();
    p.set_params(&fx, "w.").unwrap();
    let batch = Owned::new()
        .with_tensor("embed", &fx["in.embed"])
        .with_tensor("action", &fx["in.action"]);
    let (b, t) = (fx["reward0"].dims()[0], fx["reward0"].dims()[1]);
    let r0 = with_out(&[b, t], |o| p.relabel(&batch.inputs(), o)).unwrap();
    check("relabel", &r0, &v(&fx["reward0"]), 1e-5);
    for step in ["loss1", "loss2"] {
        let m = p.train(&batch.inputs()).unwrap();
        let got = m.iter().find(|(k, _)| k == "icm_loss").unwrap().1 as f32;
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
    let r2 = with_out(&[b, t], |o| p.relabel(&batch.inputs(), o)).unwrap();
    check("relabel after 2 steps", &r2, &v(&fx["reward2"]), 1e-5);
}
