//! The RND explorer against the PyTorch fixture (scripts/explorer_fixtures.py): two optimiser steps
//! of the predictor (losses, weights, the update itself; the target unchanged), then two relabels
//! (double normalisation, running statistics).

use std::path::Path;

use candle_core::Tensor;
use reverie_explorer_common::testing::{dims, load_fixture, rel_err, with_out, Owned};
use reverie_explorer_common::to_vec;
use reverie_explorer_rnd::Rnd;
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
fn rnd_matches_torch() {
    let fx =
        load_fixture(&Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/rnd.safetensors"));
    let cfg = "obs_shape = [3, 16, 16]\ncnn_depth = 4\ncnn_kernels = [4, 4]\nhead_units = [12, 12]\nrep_dim = 6";
    let mut p = Rnd::create(cfg, &dims(4, 3, 8, 2, 0)).unwrap();
    p.set_params(&fx, "w.").unwrap();
    let batch = Owned::new().with_tensor("obs", &fx["in.obs"]);
    for step in ["loss1", "loss2"] {
        let m = p.train(&batch.inputs()).unwrap();
        let got = m.iter().find(|(k, _)| k == "rnd_loss").unwrap().1 as f32;
        check(step, &[got], &v(&fx[step]), 1e-5);
    }
    for (name, var) in p.params().vars() {
        let now = v(var.as_tensor());
        let w0 = v(&fx[&format!("w.pred.{name}")]);
        let w2 = v(&fx[&format!("w2.pred.{name}")]);
        check(&format!("{name} after 2 steps"), &now, &w2, 1e-5);
        let du: Vec<f32> = now.iter().zip(&w0).map(|(a, b)| a - b).collect();
        let dw: Vec<f32> = w2.iter().zip(&w0).map(|(a, b)| a - b).collect();
        if dw.iter().any(|&x| x != 0.0) {
            check(&format!("{name} update"), &du, &dw, 1e-3);
        }
    }
    for (name, var) in p.target_params().vars() {
        assert_eq!(
            v(var.as_tensor()),
            v(&fx[&format!("w.target.{name}")]),
            "target {name} moved"
        );
    }
    let (b, t) = (fx["reward2"].dims()[0], fx["reward2"].dims()[1]);
    for key in ["reward2", "reward3"] {
        let r = with_out(&[b, t], |o| p.relabel(&batch.inputs(), o)).unwrap();
        check(key, &r, &v(&fx[key]), 1e-5);
    }
    let (m, var, c) = p.running_stats();
    check(
        "running mean, var, count",
        &[m as f32, var as f32, c as f32],
        &v(&fx["rms_after"]),
        1e-5,
    );
}
