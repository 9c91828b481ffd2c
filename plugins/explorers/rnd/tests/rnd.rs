//! Behaviour of the RND explorer: the predictor learns the observations it sees, so they earn less
//! than novel ones; rewards are normalised by the running deviation; frames of 64×64 (reference
//! layout) and 32×32 work; state round-trips; bad inputs and configs are refused.

use reverie_explorer_common::testing::{descriptor, dims, with_out, Owned};
use reverie_explorer_rnd::{batch_norm_clamp, param_shapes, resolve, Rnd, RndConfig};
use reverie_nn::norm::RunningMeanStd;
use reverie_nn::Rng;
use reverie_sdk::{
    Explorer, RvExplorerDims, RV_CAP_RELABEL, RV_CAP_STATE, RV_ERR_CONFIG, RV_ERR_INVALID_ARGUMENT,
    RV_ERR_STATE,
};

const DS: usize = 6;
const STATE_CFG: &str = "obs_shape = [6]\nmlp_layers = 2\nmlp_units = 32\nhead_units = [32]\nrep_dim = 8\n[opt]\nlr = 3e-3\n";

fn d(seed: u64) -> RvExplorerDims {
    dims(4, 3, 8, 2, seed)
}

/// State observations on the line spanned by `dir`, plus a little noise.
fn on_line(rng: &mut Rng, b: usize, t: usize, dir: &[f32]) -> Owned {
    let mut obs = Vec::with_capacity(b * t * DS);
    for _ in 0..b * t {
        let s = rng.normal();
        for &x in dir {
            obs.push(0.5 * (s * x + 0.05 * rng.normal()).tanh());
        }
    }
    Owned::new().with("obs", &[b, t, DS], obs)
}

fn mean(v: &[f32]) -> f32 {
    v.iter().sum::<f32>() / v.len() as f32
}

#[test]
fn seen_observations_earn_less_than_novel_ones() {
    let mut p = Rnd::create(STATE_CFG, &d(1)).unwrap();
    let mut rng = Rng::new(2);
    let (b, t) = (8, 8);
    let dir_a: Vec<f32> = vec![1.0, 1.0, 0.0, 0.0, -1.0, 0.0];
    let dir_b: Vec<f32> = vec![0.0, 0.0, 1.0, -1.0, 0.0, 1.0];
    let seen = on_line(&mut rng, b, t, &dir_a);
    let novel = on_line(&mut rng, b, t, &dir_b);
    let first = p.train(&seen.inputs()).unwrap()[0].1;
    let mut last = first;
    for _ in 0..300 {
        last = p.train(&seen.inputs()).unwrap()[0].1;
    }
    assert!(last < 0.1 * first, "rnd_loss {first} -> {last}");
    let rs = with_out(&[b, t], |o| p.relabel(&seen.inputs(), o)).unwrap();
    let rn = with_out(&[b, t], |o| p.relabel(&novel.inputs(), o)).unwrap();
    assert!(
        rs.iter().chain(&rn).all(|&r| r > 0.0),
        "every step is rewarded, t = 0 included"
    );
    assert!(
        mean(&rn) > 3.0 * mean(&rs),
        "novel {} vs seen {}",
        mean(&rn),
        mean(&rs)
    );
    let m = p.train(&seen.inputs()).unwrap();
    let rm = m.iter().find(|(k, _)| k == "rnd_reward_mean").unwrap().1;
    assert!(
        (rm - mean(&rn) as f64).abs() < 1e-5,
        "rnd_reward_mean reports the last relabel"
    );
}

#[test]
fn rewards_are_normalised_by_the_running_deviation() {
    let mut p = Rnd::create(&format!("double_norm = false\n{STATE_CFG}"), &d(3)).unwrap();
    let mut rng = Rng::new(4);
    let mut rms = RunningMeanStd::default();
    for round in 0..3 {
        let data = on_line(&mut rng, 4, 5, &[1.0, 0.0, 1.0, 0.0, 1.0, 0.0]);
        p.train(&data.inputs()).unwrap();
        let r = with_out(&[4, 5], |o| p.relabel(&data.inputs(), o)).unwrap();
        // r · (√var + 1e-8) recovers the prediction errors the statistics were updated with.
        let (m, v, c) = p.running_stats();
        let errs: Vec<f32> = r
            .iter()
            .map(|x| (*x as f64 * (v.sqrt() + 1e-8)) as f32)
            .collect();
        rms.update(&errs);
        assert!(
            (rms.mean - m).abs() < 1e-6 * m.abs().max(1e-3),
            "round {round}: mean {m} vs {}",
            rms.mean
        );
        assert!(
            (rms.var - v).abs() < 1e-5 * v,
            "round {round}: var {v} vs {}",
            rms.var
        );
        assert!((rms.count - c).abs() < 1e-9);
    }
    assert!((p.running_stats().2 - (3.0 * 20.0 + 1e-4)).abs() < 1e-9);
}

#[test]
fn batch_norm_normalises_each_channel_and_clamps() {
    let mut rng = Rng::new(5);
    let (rows, c, s) = (4, 2, 9);
    let mut x = rng.normal_vec(rows * c * s);
    x[0] = 1000.0; // an outlier: clamped
    for v in x.iter_mut().skip(s).step_by(2 * s) {
        *v += 3.0; // channel 1 has another mean
    }
    let y = batch_norm_clamp(&x, rows, c, s);
    assert_eq!(y[0], 5.0);
    let z = batch_norm_clamp(&rng.normal_vec(rows * c * s), rows, c, s);
    for ch in 0..c {
        let vals: Vec<f64> = (0..rows)
            .flat_map(|r| {
                z[(r * c + ch) * s..(r * c + ch + 1) * s]
                    .iter()
                    .map(|&v| v as f64)
            })
            .collect();
        let m = vals.iter().sum::<f64>() / vals.len() as f64;
        let v = vals.iter().map(|x| (x - m).powi(2)).sum::<f64>() / vals.len() as f64;
        assert!(
            m.abs() < 1e-5 && (v - 1.0).abs() < 1e-3,
            "channel {ch}: mean {m} var {v}"
        );
    }
}

#[test]
fn frames_of_64_and_32_pixels() {
    // The reference layout: 64×64×3, depth 48, [4, 4, 4, 4] → 1536, head 1536, 1536, 512, the
    // sizes taken from a reference world model's embedding (1536).
    let mut reference = RndConfig {
        obs_shape: vec![3, 64, 64],
        ..Default::default()
    };
    resolve(&mut reference, &dims(32, 200, 1536, 6, 0)).unwrap();
    assert_eq!(
        (reference.cnn_depth, &reference.cnn_kernels[..]),
        (48, &[4; 4][..])
    );
    let shapes = param_shapes(&reference).unwrap();
    let get = |n: &str| shapes.iter().find(|(k, _)| k == n).unwrap().1.clone();
    assert_eq!(get("conv3.weight"), [384, 192, 4, 4]);
    assert_eq!(get("fc0.weight"), [1536, 1536]);
    assert_eq!(get("fc1.weight"), [1536, 1536]);
    assert_eq!(get("fc2.weight"), [1536, 512]);
    // 32×32 point-mass frames with [4, 4, 4] train and relabel.
    let cfg = "obs_shape = [3, 32, 32]\ncnn_depth = 4\ncnn_kernels = [4, 4, 4]\nhead_units = [16, 16]\nrep_dim = 8";
    let mut p = Rnd::create(cfg, &d(6)).unwrap();
    assert_eq!(
        p.params().get("fc0.weight").unwrap().dims(),
        &[16 * 2 * 2, 16]
    );
    let mut rng = Rng::new(7);
    let (b, t) = (2, 3);
    let obs = Owned::new().with(
        "obs",
        &[b, t, 3, 32, 32],
        rng.uniform_vec(b * t * 3 * 32 * 32, -0.5, 0.5),
    );
    let l0 = p.train(&obs.inputs()).unwrap()[0].1;
    for _ in 0..20 {
        p.train(&obs.inputs()).unwrap();
    }
    let l1 = p.train(&obs.inputs()).unwrap()[0].1;
    assert!(l1 < l0, "rnd_loss {l0} -> {l1}");
    let r = with_out(&[b, t], |o| p.relabel(&obs.inputs(), o)).unwrap();
    assert!(r.iter().all(|&x| x > 0.0 && x.is_finite()));
    // [4, 4, 4, 4] does not fit 32×32: the error names the key and a fitting list.
    let e = Rnd::create("obs_shape = [3, 32, 32]\ncnn_kernels = [4, 4, 4, 4]", &d(6))
        .err()
        .unwrap();
    assert_eq!(e.status, RV_ERR_CONFIG);
    assert!(
        e.message.contains("cnn_kernels") && e.message.contains("[4, 4, 4]"),
        "{}",
        e.message
    );
}

/// The networks copy the world model's encoder, whatever its depth: under the `cpu` preset (64×64
/// frames, `cnn_depth = 16`, kernels [4, 4, 4, 4], so a 16·8·2·2 = 512 embedding) the first
/// convolution has 16 channels, not 48, and the head is 512 wide; a state world model's MLP
/// encoder (its embedding is its width) is copied as well. An embedding no depth of the kernels
/// gives is refused, naming the keys to set.
#[test]
fn the_cnn_copies_the_world_models_depth() {
    let mut px = dims(256, 128, 16 * 8 * 2 * 2, 6, 1);
    (px.obs_channels, px.obs_height, px.obs_width) = (3, 64, 64);
    let p = Rnd::create("", &px).unwrap();
    assert_eq!(p.config().cnn_depth, 16);
    let shape = |n: &str| p.params().get(n).unwrap().dims().to_vec();
    assert_eq!(shape("conv0.weight"), [16, 3, 4, 4]);
    assert_eq!(shape("conv3.weight"), [128, 64, 4, 4]);
    assert_eq!(shape("fc0.weight"), [512, 512]);
    assert_eq!(shape("fc1.weight"), [512, 512]);
    assert_eq!(shape("fc2.weight"), [512, 512]);
    // Set by hand, the depth is the config's.
    let p = Rnd::create("cnn_depth = 8", &px).unwrap();
    assert_eq!(p.params().get("conv0.weight").unwrap().dims(), [8, 3, 4, 4]);
    // A state world model: 2 × 64 ELU layers (embedding 64).
    let mut st = dims(64, 64, 64, 2, 1);
    st.obs_state_dim = 6;
    let p = Rnd::create("mlp_layers = 2", &st).unwrap();
    assert_eq!(p.params().get("enc1.weight").unwrap().dims(), [64, 64]);
    assert_eq!(p.params().get("fc0.weight").unwrap().dims(), [64, 64]);
    // 500 is no depth of [4, 4, 4, 4] on 64×64 frames (32 per unit of depth).
    px.embed_dim = 500;
    let e = Rnd::create("", &px).err().unwrap();
    assert_eq!(e.status, RV_ERR_CONFIG);
    assert!(
        e.message.contains("cnn_kernels") && e.message.contains("cnn_depth"),
        "{}",
        e.message
    );
}

#[test]
fn state_round_trips_weights_target_and_statistics() {
    let mut a = Rnd::create(STATE_CFG, &d(8)).unwrap();
    let mut rng = Rng::new(9);
    let data = on_line(&mut rng, 3, 4, &[1.0; DS]);
    for _ in 0..2 {
        a.train(&data.inputs()).unwrap();
        with_out(&[3, 4], |o| a.relabel(&data.inputs(), o)).unwrap();
    }
    let blob = a.save().unwrap();
    let mut b = Rnd::create(STATE_CFG, &d(80)).unwrap();
    b.load(&blob).unwrap();
    assert!(b.save().unwrap() == blob);
    assert_eq!(a.running_stats(), b.running_stats());
    assert_eq!(
        a.train(&data.inputs()).unwrap(),
        b.train(&data.inputs()).unwrap()
    );
    let ra = with_out(&[3, 4], |o| a.relabel(&data.inputs(), o)).unwrap();
    let rb = with_out(&[3, 4], |o| b.relabel(&data.inputs(), o)).unwrap();
    assert_eq!(ra, rb);
    let mut c = Rnd::create(&STATE_CFG.replace("rep_dim = 8", "rep_dim = 9"), &d(8)).unwrap();
    let e = c.load(&blob).unwrap_err();
    assert_eq!(e.status, RV_ERR_STATE);
    assert!(e.message.contains("fc1.weight"), "{}", e.message);
}

#[test]
fn refuses_bad_inputs_and_configs() {
    let mut p = Rnd::create(STATE_CFG, &d(1)).unwrap();
    let bad = Owned::new().with("obs", &[2, 3, 5], vec![0.0; 30]);
    let e = p.train(&bad.inputs()).unwrap_err();
    assert_eq!(e.status, RV_ERR_INVALID_ARGUMENT);
    assert!(
        e.message.contains("`obs`") && e.message.contains("[B, T, 6]"),
        "{}",
        e.message
    );
    let e = p.train(&Owned::new().inputs()).unwrap_err();
    assert!(
        e.message.contains("missing input tensor `obs`"),
        "{}",
        e.message
    );
    let e = Rnd::create("obs_shape = [3, 64]", &d(1)).err().unwrap();
    assert!(e.message.contains("obs_shape"), "{}", e.message);
    // Without `obs_shape` the host's dims give it; a host that gave none is told to set it.
    let e = Rnd::create("", &d(1)).err().unwrap();
    assert!(e.message.contains("set `obs_shape`"), "{}", e.message);
    let mut px = d(1);
    (px.obs_channels, px.obs_height, px.obs_width) = (3, 32, 32);
    assert!(Rnd::create("cnn_depth = 4\nhead_units = [8]\nrep_dim = 4", &px).is_ok());
    let e = Rnd::create("rnd_scale = 2.0", &d(1)).err().unwrap();
    assert!(e.message.contains("rnd_scale"), "{}", e.message);
}

#[test]
fn descriptor_declares_relabel_state_and_its_inputs() {
    let (id, flags, inputs) = descriptor(reverie_explorer_rnd::rv_plugin_entry);
    assert_eq!(id, "org.reverie.explorer.rnd");
    assert_eq!(flags, RV_CAP_RELABEL | RV_CAP_STATE);
    assert_eq!(inputs, ["obs"]);
    assert!(include_str!("../plugin.toml").contains(&format!("id = \"{id}\"")));
}
