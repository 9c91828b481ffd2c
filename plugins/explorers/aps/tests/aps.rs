//! Behaviour of the APS explorer: skills are unit vectors from the plugin's own RNG, φ learns to
//! point along the skill that produced a state (and the task term then rewards it), the entropy
//! term rewards isolated states and is divided by the running mean of the k-NN distances, the
//! state round-trips (running mean and RNG included), and it refuses bad inputs, configs and blobs.

use reverie_explorer_aps::{Aps, FLAGS};
use reverie_explorer_common::testing::{descriptor, dims, with_out, Owned};
use reverie_nn::Rng;
use reverie_sdk::{
    Explorer, RV_CAP_CONTEXT, RV_CAP_REGRESS_CONTEXT, RV_CAP_REWARD, RV_CAP_STATE,
    RV_CAP_SUCCESSOR_FEATURES, RV_ERR_CONFIG, RV_ERR_INVALID_ARGUMENT, RV_ERR_STATE,
};

const S: u32 = 6;
const D: u32 = 4;
const F: usize = (S + D) as usize;
const K: usize = 5;
const CFG: &str = "hidden = 32\n[opt]\nlr = 3e-3\n";

fn unit(rng: &mut Rng) -> Vec<f32> {
    let z = rng.normal_vec(K);
    let n = z.iter().map(|v| v * v).sum::<f32>().sqrt();
    z.iter().map(|v| v / n).collect()
}

/// `b·t` states whose first K features are 3·z plus noise, z the state's (unit) skill.
fn batch(rng: &mut Rng, b: usize, t: usize) -> Owned {
    let mut feat = rng.normal_vec(b * t * F);
    let mut context = Vec::new();
    for r in feat.chunks_mut(F) {
        let z = unit(rng);
        for (x, zi) in r.iter_mut().zip(&z) {
            *x = 3.0 * zi + 0.3 * *x;
        }
        context.extend(z);
    }
    Owned::new()
        .with("feat", &[b, t, F], feat)
        .with("context", &[b, t, K], context)
}

fn metric(m: &[(String, f64)], name: &str) -> Option<f64> {
    m.iter().find(|(n, _)| n == name).map(|x| x.1)
}

#[test]
fn skills_are_unit_gaussian_directions_from_the_seed() {
    let mut p = Aps::create("", &dims(S, D, 8, 2, 11)).unwrap();
    assert_eq!(p.context_dim(), 5);
    let (mut sum, mut sq) = ([0f64; K], [0f64; K]);
    let mut z = vec![0f32; K];
    let mut first = Vec::new();
    let draws = 20_000;
    for i in 0..draws {
        p.sample_context(&mut z).unwrap();
        let n: f32 = z.iter().map(|v| v * v).sum::<f32>().sqrt();
        assert!((n - 1.0).abs() < 1e-6, "norm {n}");
        for d in 0..K {
            sum[d] += z[d] as f64;
            sq[d] += (z[d] as f64).powi(2);
        }
        if i < 3 {
            first.push(z.clone());
        }
    }
    // Uniform on the sphere: every component has mean 0 and E[z_i²] = 1/K (σ of the means ≈ 0.003).
    for d in 0..K {
        assert!((sum[d] / draws as f64).abs() < 0.02, "mean {d}: {sum:?}");
        assert!(
            (sq[d] / draws as f64 - 0.2).abs() < 0.01,
            "second moment {d}: {sq:?}"
        );
    }
    let draw3 = |p: &mut Aps| -> Vec<Vec<f32>> {
        (0..3)
            .map(|_| {
                let mut z = vec![0f32; K];
                p.sample_context(&mut z).unwrap();
                z
            })
            .collect()
    };
    assert_eq!(
        draw3(&mut Aps::create("", &dims(S, D, 8, 2, 11)).unwrap()),
        first
    );
    assert_ne!(
        draw3(&mut Aps::create("", &dims(S, D, 8, 2, 12)).unwrap()),
        first
    );
    let e = p.sample_context(&mut [0.0; 4]).unwrap_err();
    assert_eq!(e.status, RV_ERR_INVALID_ARGUMENT);
    assert!(e.message.contains("context_dim is 5"), "{}", e.message);
}

#[test]
fn phi_learns_the_skill_direction_and_the_task_term_rewards_it() {
    let mut p = Aps::create(CFG, &dims(S, D, 8, 2, 1)).unwrap();
    let mut rng = Rng::new(5);
    let m0 = p.train(&batch(&mut rng, 8, 10).inputs()).unwrap();
    let first = metric(&m0, "aps_loss").unwrap();
    // No reward call yet: no reward metrics.
    assert!(metric(&m0, "aps_task_reward").is_none());
    let mut m = m0;
    for _ in 0..200 {
        m = p.train(&batch(&mut rng, 8, 10).inputs()).unwrap();
    }
    let last = metric(&m, "aps_loss").unwrap();
    // −mean cos(z, φ): ≈ 0 for an untrained φ, −1 when φ̂ = z.
    assert!(first.abs() < 0.5, "untrained loss {first}");
    assert!(last < -0.9, "loss {first} -> {last}");

    // Imagined states of one skill per start; the task term is cos(z, φ) ≈ 1 with the state's
    // own skill and ≈ −1 with the opposite one.
    let (n, t) = (4, 6);
    let im = batch(&mut rng, n, t);
    let (ent, task) = p
        .reward_terms(im.data("feat"), im.data("context"), n * t)
        .unwrap();
    let mean_task = task.iter().sum::<f32>() / task.len() as f32;
    assert!(mean_task > 0.9, "{task:?}");
    let neg: Vec<f32> = im.data("context").iter().map(|v| -v).collect();
    let flipped = im.clone().with("context", &[n, t, K], neg);
    // reward = entropy term + task term, from the same state of the running mean.
    let before = p.save().unwrap();
    let (ent2, task2) = p
        .reward_terms(flipped.data("feat"), flipped.data("context"), n * t)
        .unwrap();
    let rms_after = p.knn_rms();
    p.load(&before).unwrap();
    let r = with_out(&[n, t], |o| p.reward(&flipped.inputs(), o)).unwrap();
    assert_eq!(
        p.knn_rms(),
        rms_after,
        "reward moves the running mean as reward_terms"
    );
    assert!(task2.iter().zip(&task).all(|(a, b)| (a + b).abs() < 1e-6));
    for i in 0..n * t {
        assert!(ent[i] > 0.0 && ent2[i] > 0.0);
        assert_eq!(r[i], ent2[i] + task2[i], "state {i}");
    }
    // Metrics of the latest reward call reach the next train call.
    let m = p.train(&batch(&mut rng, 2, 3).inputs()).unwrap();
    let mt = metric(&m, "aps_task_reward").unwrap();
    let me = metric(&m, "aps_entropy_reward").unwrap();
    let want_me = ent2.iter().map(|&v| v as f64).sum::<f64>() / ent2.len() as f64;
    assert!(
        (mt - (-mean_task as f64)).abs() < 1e-5,
        "{mt} vs {}",
        -mean_task
    );
    assert!((me - want_me).abs() < 1e-6, "{me} vs {want_me}");
    assert_eq!(metric(&m, "aps_knn_mean").unwrap(), p.knn_rms().0);
}

/// `regress_context`'s inputs for replayed steps of `data` (flattened) with rewards `reward`.
fn regress(data: &Owned, reward: Vec<f32>) -> Owned {
    let n = reward.len();
    Owned::new()
        .with("feat", &[n, F], data.data("feat").to_vec())
        .with("reward", &[n], reward)
        .with("log_lik", &[n, K], vec![0.0; n * K])
}

#[test]
fn the_task_skill_is_the_direction_the_rewarded_states_were_reached_by() {
    let mut p = Aps::create(CFG, &dims(S, D, 8, 2, 1)).unwrap();
    let mut rng = Rng::new(9);
    for _ in 0..200 {
        p.train(&batch(&mut rng, 8, 10).inputs()).unwrap();
    }
    // Replayed states of random skills, rewarded by how far their skill points along `goal`:
    // the least-squares skill is (nearly) `goal`.
    let goal = unit(&mut rng);
    let data = batch(&mut rng, 64, 10);
    let reward: Vec<f32> = data
        .data("context")
        .chunks_exact(K)
        .map(|z| z.iter().zip(&goal).map(|(a, b)| a * b).sum::<f32>())
        .collect();
    let mut w = vec![0f32; K];
    p.regress_context(&regress(&data, reward.clone()).inputs(), &mut w)
        .unwrap();
    let norm = w.iter().map(|v| v * v).sum::<f32>().sqrt();
    let cos: f32 = w.iter().zip(&goal).map(|(a, b)| a * b).sum();
    assert!((norm - 1.0).abs() < 1e-5, "norm {norm}");
    assert!(cos > 0.95, "cos(w, goal) = {cos}, w {w:?}");
    // A positive scale of the rewards changes nothing; their negation flips the skill.
    let scaled: Vec<f32> = reward.iter().map(|r| 7.0 * r).collect();
    let neg: Vec<f32> = reward.iter().map(|r| -r).collect();
    let mut w2 = vec![0f32; K];
    p.regress_context(&regress(&data, scaled).inputs(), &mut w2)
        .unwrap();
    for (a, b) in w.iter().zip(&w2) {
        assert!((a - b).abs() < 1e-5, "{w:?} vs {w2:?}");
    }
    p.regress_context(&regress(&data, neg).inputs(), &mut w2)
        .unwrap();
    for (a, b) in w.iter().zip(&w2) {
        assert!((a + b).abs() < 1e-5, "{w:?} vs {w2:?}");
    }
    // No reward at all: no direction; a fresh unit skill instead of the reference's NaN.
    let n = 640;
    p.regress_context(&regress(&data, vec![0.0; n]).inputs(), &mut w2)
        .unwrap();
    let norm = w2.iter().map(|v| v * v).sum::<f32>().sqrt();
    assert!((norm - 1.0).abs() < 1e-5, "{w2:?}");
    // Inputs that disagree on N are refused by name.
    let bad = regress(&data, vec![1.0; n]).with("reward", &[n - 1], vec![1.0; n - 1]);
    let e = p.regress_context(&bad.inputs(), &mut w2).unwrap_err();
    assert_eq!(e.status, RV_ERR_INVALID_ARGUMENT);
    assert!(e.message.contains("disagree on N"), "{}", e.message);
}

#[test]
fn entropy_term_rewards_isolated_states() {
    let mut p = Aps::create("hidden = 32", &dims(S, D, 8, 2, 3)).unwrap();
    let mut rng = Rng::new(3);
    let (n, t) = (4, 8);
    let mut feat: Vec<f32> = rng.normal_vec(n * t * F).iter().map(|v| 0.1 * v).collect();
    feat[17 * F..18 * F].fill(5.0); // one far-away state
    let ctx: Vec<f32> = (0..n * t).flat_map(|_| unit(&mut rng)).collect();
    let (ent, _) = p.reward_terms(&feat, &ctx, n * t).unwrap();
    let best = (0..n * t)
        .max_by(|&a, &b| ent[a].total_cmp(&ent[b]))
        .unwrap();
    assert_eq!(best, 17, "{ent:?}");
}

#[test]
fn distances_are_divided_by_their_running_mean() {
    // At initialisation φ has zero biases, so φ(c·x) = c·φ(x) (ReLU is positively homogeneous):
    // scaling the states scales every k-NN distance. Divided by the running mean, a fresh
    // instance gives the same entropy term for x and 10·x; without the division it does not.
    let d = dims(S, D, 8, 2, 4);
    let mut rng = Rng::new(4);
    let (n, t) = (4, 6);
    let im = batch(&mut rng, n, t);
    let x = im.data("feat").to_vec();
    let x10: Vec<f32> = x.iter().map(|v| 10.0 * v).collect();
    let ctx = im.data("context").to_vec();
    let terms = |cfg: &str, feat: &[f32]| {
        Aps::create(cfg, &d)
            .unwrap()
            .reward_terms(feat, &ctx, n * t)
            .unwrap()
    };
    let (a, ta) = terms("hidden = 32", &x);
    let (b, tb) = terms("hidden = 32", &x10);
    for i in 0..n * t {
        assert!((a[i] - b[i]).abs() < 1e-5, "{i}: {} vs {}", a[i], b[i]);
        assert!((ta[i] - tb[i]).abs() < 1e-5);
    }
    let (c, _) = terms("hidden = 32\nknn_rms = false", &x);
    let (e, _) = terms("hidden = 32\nknn_rms = false", &x10);
    let mean = |v: &[f32]| v.iter().sum::<f32>() / v.len() as f32;
    assert!(mean(&e) > mean(&c) + 1.0, "{} vs {}", mean(&e), mean(&c));

    // The running mean averages all N·T·k distances of every call (self-distances included),
    // starting from M = 0, count 1e-4, and is updated before it divides.
    let mut p = Aps::create("hidden = 32", &d).unwrap();
    p.reward_terms(&x, &ctx, n * t).unwrap();
    let (m1, _, c1) = p.knn_rms();
    assert!((c1 - (1e-4 + (n * t * 12) as f64)).abs() < 1e-9, "{c1}");
    p.reward_terms(&x10, &ctx, n * t).unwrap();
    let (m2, _, c2) = p.knn_rms();
    assert!((c2 - (1e-4 + 2.0 * (n * t * 12) as f64)).abs() < 1e-9);
    // Second batch's distances are 10× the first's: the mean moves to ≈ (m1 + 10·m1)/2.
    assert!((m2 / m1 - 5.5).abs() < 1e-3, "{m1} -> {m2}");
    // The clip applies after the division: every normalised distance is far below 1e4.
    let (z, _) = terms("hidden = 32\nknn_clip = 1e4", &x);
    assert!(z.iter().all(|&v| v == 0.0));
}

#[test]
fn state_round_trips_weights_moments_running_mean_and_the_skill_rng() {
    let d = dims(S, D, 8, 2, 3);
    let mut a = Aps::create(CFG, &d).unwrap();
    let mut rng = Rng::new(1);
    let data = batch(&mut rng, 4, 5);
    let im = batch(&mut rng, 3, 5);
    let mut z = vec![0f32; K];
    for _ in 0..3 {
        a.train(&data.inputs()).unwrap();
        with_out(&[3, 5], |o| a.reward(&im.inputs(), o)).unwrap();
        a.sample_context(&mut z).unwrap();
    }
    let blob = a.save().unwrap();
    let mut b = Aps::create(CFG, &dims(S, D, 8, 2, 99)).unwrap();
    b.load(&blob).unwrap();
    assert!(b.save().unwrap() == blob, "save after load differs");
    assert_eq!(a.knn_rms(), b.knn_rms());
    // Same next rewards (weights and running mean restored), same next step, same next skills.
    let ra = with_out(&[3, 5], |o| a.reward(&im.inputs(), o)).unwrap();
    let rb = with_out(&[3, 5], |o| b.reward(&im.inputs(), o)).unwrap();
    assert_eq!(ra, rb);
    assert_eq!(
        a.train(&data.inputs()).unwrap(),
        b.train(&data.inputs()).unwrap()
    );
    for _ in 0..5 {
        let (mut za, mut zb) = (vec![0f32; K], vec![0f32; K]);
        a.sample_context(&mut za).unwrap();
        b.sample_context(&mut zb).unwrap();
        assert_eq!(za, zb);
    }

    // Refusals: another skill size, another hidden width, a truncated blob, another version,
    // another plugin's blob.
    let mut c = Aps::create("skill_dim = 4\nhidden = 32", &d).unwrap();
    let e = c.load(&blob).unwrap_err();
    assert_eq!(e.status, RV_ERR_STATE);
    assert!(e.message.contains("fc3"), "{}", e.message);
    let mut c = Aps::create("hidden = 16", &d).unwrap();
    assert_eq!(c.load(&blob).unwrap_err().status, RV_ERR_STATE);
    let e = b.load(&blob[..blob.len() - 3]).unwrap_err();
    assert_eq!(e.status, RV_ERR_STATE);
    let mut v2 = blob.clone();
    v2[8] = 2;
    let e = b.load(&v2).unwrap_err();
    assert!(e.message.contains("version 2"), "{}", e.message);
    let other = reverie_explorer_common::encode_state(
        "org.reverie.explorer.diayn",
        1,
        &[],
        Default::default(),
    )
    .unwrap();
    let e = b.load(&other).unwrap_err();
    assert!(
        e.message.contains("org.reverie.explorer.diayn"),
        "{}",
        e.message
    );
}

#[test]
fn refuses_bad_inputs_and_configs() {
    let p = Aps::create("", &dims(S, D, 8, 2, 4)).unwrap();
    let c = p.config();
    assert_eq!(
        (c.skill_dim, c.knn_k, c.knn_avg, c.knn_rms, c.knn_clip),
        (5, 12, true, true, 1e-4)
    );
    assert_eq!(p.params().get("fc1.weight").unwrap().dims(), [F, F]);
    assert_eq!(p.params().get("fc3.weight").unwrap().dims(), [F, K]);
    let mut p = Aps::create(CFG, &dims(S, D, 8, 2, 4)).unwrap();
    let mut rng = Rng::new(2);
    let data = batch(&mut rng, 2, 6);
    let e = p
        .train(&data.clone().without("context").inputs())
        .unwrap_err();
    assert_eq!(e.status, RV_ERR_INVALID_ARGUMENT);
    assert!(e.message.contains("`context`"), "{}", e.message);
    let bad = data.clone().with("context", &[2, 6, 4], vec![0.0; 48]);
    let e = with_out(&[2, 6], |o| p.reward(&bad.inputs(), o)).unwrap_err();
    assert!(
        e.message.contains("`context`") && e.message.contains("[N, T, 5]"),
        "{}",
        e.message
    );
    let bad = data.clone().with("context", &[2, 5, K], vec![0.0; 50]);
    let e = p.train(&bad.inputs()).unwrap_err();
    assert!(e.message.contains("leading"), "{}", e.message);
    let e = with_out(&[2, 5], |o| p.reward(&data.inputs(), o)).unwrap_err();
    assert!(e.message.contains("reward"), "{}", e.message);
    // Fewer imagined states than neighbours.
    let few = batch(&mut rng, 2, 5);
    let e = with_out(&[2, 5], |o| p.reward(&few.inputs(), o)).unwrap_err();
    assert_eq!(e.status, RV_ERR_INVALID_ARGUMENT);
    assert!(e.message.contains("knn_k = 12"), "{}", e.message);
    assert_eq!(
        p.knn_rms().2,
        1e-4,
        "a refused call leaves the running mean alone"
    );
    for (cfg, key) in [
        ("knn_rmss = true", "knn_rmss"),
        ("skill_dim = 0", "skill_dim"),
        ("hidden = 0", "hidden"),
        ("knn_k = 0", "knn_k"),
        ("knn_clip = -1.0", "knn_clip"),
        ("[opt]\nlr_ = 1.0", "lr_"),
    ] {
        let e = Aps::create(cfg, &dims(S, D, 8, 2, 4)).err().unwrap();
        assert_eq!(e.status, RV_ERR_CONFIG, "{cfg}");
        assert!(e.message.contains(key), "{cfg}: {}", e.message);
    }
}

#[test]
fn same_seed_same_weights_other_seed_other_weights() {
    let a = Aps::create(CFG, &dims(S, D, 8, 2, 7)).unwrap();
    let b = Aps::create(CFG, &dims(S, D, 8, 2, 7)).unwrap();
    let c = Aps::create(CFG, &dims(S, D, 8, 2, 8)).unwrap();
    assert!(a.save().unwrap() == b.save().unwrap());
    assert!(a.save().unwrap() != c.save().unwrap());
}

#[test]
fn descriptor_declares_reward_context_state_and_successor_features() {
    let (id, flags, inputs) = descriptor(reverie_explorer_aps::rv_plugin_entry);
    assert_eq!(id, "org.reverie.explorer.aps");
    assert_eq!(
        flags,
        RV_CAP_REWARD
            | RV_CAP_CONTEXT
            | RV_CAP_STATE
            | RV_CAP_SUCCESSOR_FEATURES
            | RV_CAP_REGRESS_CONTEXT
    );
    assert_eq!(flags, FLAGS);
    assert_eq!(inputs, ["feat", "context"]);
    let manifest = include_str!("../plugin.toml");
    assert!(manifest.contains(&format!("id = \"{id}\"")));
}
