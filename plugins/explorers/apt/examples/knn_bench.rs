//! Times APT's k-NN at the reference scale (40,000 imagined states × 200 dims, k = 12) beside a
//! brute-force reference (all distances computed directly) on a subset of query rows, extrapolated
//! to all rows, and checks that both give the same distances on that subset.
//!
//! cargo run --release -p reverie-explorer-apt --example knn_bench [-- N D SUBSET]
//! Threads: RAYON_NUM_THREADS (the blocked version splits rows over rayon's pool).

use std::time::Instant;

use reverie_explorer_apt::knn::{knn_brute_force, knn_distances};
use reverie_nn::Rng;

fn main() {
    let args: Vec<usize> = std::env::args()
        .skip(1)
        .map(|a| a.parse().expect("N D SUBSET"))
        .collect();
    let n = args.first().copied().unwrap_or(40_000);
    let d = args.get(1).copied().unwrap_or(200);
    let sub = args.get(2).copied().unwrap_or(500).min(n);
    let k = 12;
    let mut rng = Rng::new(0);
    // deter-like: GRU states in (−1, 1).
    let x: Vec<f32> = rng.normal_vec(n * d).iter().map(|v| v.tanh()).collect();
    let threads = rayon::current_num_threads();

    let t0 = Instant::now();
    let fast = knn_distances(&x, n, d, k);
    let blocked = t0.elapsed().as_secs_f64();

    let t0 = Instant::now();
    let slow = knn_brute_force(&x, n, d, k, 0..sub);
    let brute_sub = t0.elapsed().as_secs_f64();
    let brute_all = brute_sub * n as f64 / sub as f64;

    let mut worst = 0f64;
    for (a, b) in fast[..sub * k].iter().zip(&slow) {
        let e = (a - b).abs() as f64 / (b.abs() as f64).max(1e-6);
        if (a - b).abs() >= 1e-6 {
            worst = worst.max(e);
        }
    }
    println!("apt knn: {n} points x {d} dims, k = {k}, {threads} rayon thread(s)");
    println!("  blocked GEMM + top-k (all {n} rows):        {blocked:8.3} s");
    println!("  brute force ({sub} rows, {brute_sub:.3} s) extrapolated to {n}: {brute_all:8.3} s");
    println!(
        "  brute force / blocked:                      {:8.1}x",
        brute_all / blocked
    );
    println!("  max relative difference on the {sub} rows:     {worst:.2e}");
    assert!(worst <= 1e-4, "blocked and brute force disagree");
}
