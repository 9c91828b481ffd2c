//! The tiny preset learns the point-mass task end to end from state observations: the
//! world-model loss falls and the episode return rises well above the random seed phase's. Runs
//! in-process through the library; the point-mass plugin is loaded from target/<profile>/
//! (`cargo build --workspace` first). The pixel twin is `train_smoke_pixels.rs`.

mod smoke;

#[test]
fn tiny_preset_learns_pointmass() {
    let tmp = tempfile::tempdir().unwrap();
    let (mut t, cfg) = smoke::trainer("tiny", FRAMES, tmp.path());
    let eval0 = t.evaluate().unwrap();
    t.run().unwrap();
    let eval1 = t.evaluate().unwrap();
    smoke::assert_learned(tmp.path(), &cfg, (eval0, eval1), MIN_RETURN, 2.0);
}

/// Frames of the smoke run (6,000 frames of updates after the 2,000 seed frames; the random
/// policy scores ~1-10 on this task, the reached target ~100-200) and the eval return the trained
/// actor must beat.
const FRAMES: u64 = 8_000;
/// With the fused kernels on, this seed's run measured eval 7.28 -> 21.18 (candle's reference ops had
/// reached 51.15: the kernels change the float rounding and with it the trajectory), so the bar sits at
/// 15: above every random-policy return seen (1-10), and the test also demands twice the untrained and
/// seed-phase returns.
const MIN_RETURN: f64 = 15.0;
