//! The tiny-pixels preset learns the point-mass task end to end from 32×32 frames: the
//! world-model loss falls, the eval return rises well above the random policy's and the untrained
//! actor's, and the model's prediction of the mass's pixels (the numbers behind the open-loop
//! strip) improves. Its own test binary, so that it has the machine to itself (two training tests
//! in one process share candle's thread pools and slow each other down).
//!
//! It fails when the pixel path is broken: planted on 2026-12-18 in `train::obs` (the one
//! frame-to-input conversion of acting and training), reading the HWC frame as if it were CHW (a
//! channel-order bug) and dropping the −0.5 shift (a scaling bug) each failed it within 44 s, at
//! the mass-pixel check: the replayed model inputs no longer hold the mass's colour where the
//! frame shows the mass.

mod smoke;

use reverie::train::run::{Trainer, OPEN_LOOP_CONTEXT};
use reverie_env_pointmass::{BACKGROUND_RGB, MASS_RGB};
use reverie_nn::Rng;

/// The model's squared error on the mass's pixels (where the real frame shows the mass colour),
/// over the observed context steps and over the open-loop steps, each as a fraction of the
/// error of a frame without the mass (the mass colour against the mean background): 1 means the
/// model does not draw the mass at all, 0 a perfect drawing.
fn mass_error(t: &Trainer, raw: &reverie::replay::RawBatch) -> (f64, f64) {
    let (real, pred) = t.open_loop(raw, &mut Rng::new(7)).unwrap();
    let (b, len, c, h, w) = real.dims5().unwrap();
    let (real, pred) = (
        real.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
        pred.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
    );
    let mass = MASS_RGB.map(|v| v as f32 / 255.0 - 0.5);
    // The mean of the two background stripes.
    let [s0, s1] = BACKGROUND_RGB;
    let bg: [f32; 3] = std::array::from_fn(|ch| (s0[ch] as f32 + s1[ch] as f32) / 510.0 - 0.5);
    let absent: f32 = (0..3).map(|ch| (mass[ch] - bg[ch]).powi(2)).sum();
    let (mut err, mut n) = ([0f64; 2], [0usize; 2]);
    for f in 0..b * len {
        let part = usize::from(f % len >= OPEN_LOOP_CONTEXT);
        for p in 0..h * w {
            let at = |v: &[f32], ch: usize| v[(f * c + ch) * h * w + p];
            if (0..3).all(|ch| (at(&real, ch) - mass[ch]).abs() < 1e-3) {
                err[part] += (0..3)
                    .map(|ch| (at(&pred, ch).clamp(-0.5, 0.5) - mass[ch]).powi(2) as f64)
                    .sum::<f64>();
                n[part] += 1;
            }
        }
    }
    assert!(n[0] > 0 && n[1] > 0, "no mass pixels in the sampled frames");
    (
        err[0] / (n[0] as f64 * absent as f64),
        err[1] / (n[1] as f64 * absent as f64),
    )
}

#[test]
fn tiny_pixels_preset_learns_pointmass_from_pixels() {
    let tmp = tempfile::tempdir().unwrap();
    let (mut t, cfg) = smoke::trainer("tiny-pixels", PIXEL_EARLY_FRAMES, tmp.path());
    t.cfg.train.num_eval_episodes = PIXEL_EVAL_EPISODES;
    let eval0 = t.evaluate().unwrap();
    t.run().unwrap();
    // The same replayed sequences (of the seed phase) are predicted early and at the end.
    let raw = t
        .replay
        .sample(&mut Rng::new(99), 8, cfg.train.batch_length)
        .unwrap();
    let (ctx0, open0) = mass_error(&t, &raw);
    t.cfg.train.num_train_frames = PIXEL_FRAMES;
    t.run().unwrap();
    let (ctx1, open1) = mass_error(&t, &raw);
    let eval1 = t.evaluate().unwrap();
    eprintln!(
        "mass-pixel error (fraction of an absent mass): context {ctx0:.3} -> {ctx1:.3}, \
         open loop {open0:.3} -> {open1:.3}"
    );
    smoke::assert_learned(
        tmp.path(),
        &cfg,
        (eval0, eval1),
        MIN_PIXEL_RETURN,
        PIXEL_RISE,
    );
    assert!(
        ctx1 < MAX_CONTEXT_ERROR && ctx1 < 0.5 * ctx0,
        "the model does not draw the mass it observes: error {ctx0:.3} -> {ctx1:.3}"
    );
    assert!(
        open1 < 0.8 * open0,
        "the open-loop prediction of the mass did not improve: {open0:.3} -> {open1:.3}"
    );
}

/// The pixel run: measured early after the first 80 updates, then trained on to 2,000 updates. With
/// the preset's wide reward the random policy (the seed phase) scores ~43 and the untrained actor
/// ~10. Measured over 10 eval episodes: 75.2 (2 threads), 71.7 (1 thread) and 61.3 (a planted
/// acting-path offset); release runs of the preset 63-96 from 6k to 12k frames
/// (docs/results/dreamer/README.md); over 30 episodes 66.3 (2 threads). RL trajectories diverge
/// with float rounding and single episodes range 0-170, so the eval runs 30 episodes and the bar,
/// 1.2x the random policy (~52), sits below every trained eval seen.
const PIXEL_EARLY_FRAMES: u64 = 2_400;
const PIXEL_FRAMES: u64 = 12_000;
const PIXEL_EVAL_EPISODES: u32 = 30;
const MIN_PIXEL_RETURN: f64 = 50.0;
const PIXEL_RISE: f64 = 1.2;
/// The mass's reconstructed pixels must be much closer to the mass than to the background
/// (measured 0.83 -> 0.14-0.16; open loop 0.86 -> 0.26-0.47).
const MAX_CONTEXT_ERROR: f64 = 0.3;
