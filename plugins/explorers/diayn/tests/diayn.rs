//! Behaviour of the DIAYN explorer: the discriminator learns which skill produced a state and the
//! reward then favours the skill's own states, the VJP matches finite differences, skills are
//! uniform one-hots from the plugin's own RNG, the state round-trips (RNG included), and it refuses
//! bad inputs, configs and blobs.

use reverie_explorer_common::testing::{descriptor, dims, rel_err, with_grad, with_out, Owned};
use reverie_explorer_diayn::{choose_skill, Diayn, FLAGS};
use reverie_nn::Rng;
use reverie_sdk::{
    Explorer, RV_CAP_CONTEXT, RV_CAP_REGRESS_CONTEXT, RV_CAP_REWARD, RV_CAP_REWARD_VJP,
    RV_CAP_STATE, RV_ERR_CONFIG, RV_ERR_INVALID_ARGUMENT, RV_ERR_STATE,
};

const S: u32 = 6;
const D: u32 = 4;
const F: usize = (S + D) as usize;
const K: usize = 4;
const CFG: &str = "skill_dim = 4\nhidden = 32\n[opt]\nlr = 3e-3\n";

fn one_hot(z: usize) -> Vec<f32> {
    let mut v = vec![0.0; K];
    v[z] = 1.0;
    v
}

/// `b·t` states, each from skill `i % K` (feat[z] = 4 plus noise): skills are discriminable.
fn batch(rng: &mut Rng, b: usize, t: usize) -> Owned {
    let mut feat = rng.normal_vec(b * t * F);
    let mut context = Vec::new();
    for (i, r) in feat.chunks_mut(F).enumerate() {
        let z = i % K;
        r[z] += 4.0;
        context.extend(one_hot(z));
    }
    Owned::new()
        .with("feat", &[b, t, F], feat)
        .with("context", &[b, t, K], context)
}

fn metric(m: &[(String, f64)], name: &str) -> f64 {
    m.iter().find(|(n, _)| n == name).unwrap().1
}

#[test]
fn learns_the_skills_and_rewards_discriminable_states() {
    let mut p = Diayn::create(CFG, &dims(S, D, 8, 2, 1)).unwrap();
    assert_eq!(p.context_dim(), K as u32);
    let mut rng = Rng::new(5);
    let m0 = p.train(&batch(&mut rng, 8, 10).inputs()).unwrap();
    let first = metric(&m0, "diayn_loss");
    let mut m = m0;
    for _ in 0..150 {
        m = p.train(&batch(&mut rng, 8, 10).inputs()).unwrap();
    }
    let last = metric(&m, "diayn_loss");
    assert!(
        first > 0.8,
        "an untrained discriminator is near ln 4: {first}"
    );
    assert!(last < 0.1, "loss {first} -> {last}");
    assert!(metric(&m, "diayn_accuracy") >= 0.95, "{m:?}");
    assert!(metric(&m, "diayn_grad_norm") > 0.0);

    // Imagined: fresh states of skill n % K, rewarded with their own skill and with another.
    let (n, t) = (8, 3);
    let im = batch(&mut rng, n, t);
    let own = with_out(&[n, t], |o| p.reward(&im.inputs(), o)).unwrap();
    let shifted: Vec<f32> = (0..n * t).flat_map(|i| one_hot((i + 1) % K)).collect();
    let other = im.clone().with("context", &[n, t, K], shifted);
    let wrong = with_out(&[n, t], |o| p.reward(&other.inputs(), o)).unwrap();
    let ln_k = (K as f32).ln();
    // log q(z|s) − log(1/K) ≤ ln K, near it when q is sure of the right skill; another skill's
    // reward is negative (q below 1/K) for almost every state.
    assert!(own.iter().all(|&a| a <= ln_k + 1e-6), "{own:?}");
    let mean_own = own.iter().sum::<f32>() / own.len() as f32;
    assert!(
        mean_own > ln_k - 0.1,
        "mean reward of the own skill {mean_own}"
    );
    let above = own.iter().zip(&wrong).filter(|(a, b)| a > b).count();
    assert!(
        above >= n * t - 1,
        "own > other skill at {above} of {} states",
        n * t
    );
    assert!(
        wrong.iter().filter(|&&b| b < 0.0).count() >= n * t - 1,
        "{wrong:?}"
    );

    // The reward is the log-probability: Σ_z exp(r_z − ln K) = 1 over all skills of one state.
    let mut total = vec![0f64; n * t];
    for z in 0..K {
        let ctx: Vec<f32> = (0..n * t).flat_map(|_| one_hot(z)).collect();
        let im_z = im.clone().with("context", &[n, t, K], ctx);
        let r = with_out(&[n, t], |o| p.reward(&im_z.inputs(), o)).unwrap();
        for (s, &v) in total.iter_mut().zip(&r) {
            *s += ((v - ln_k) as f64).exp();
        }
    }
    assert!(total.iter().all(|s| (s - 1.0).abs() < 1e-5), "{total:?}");
}

#[test]
fn scale_multiplies_reward_and_gradient() {
    let mut rng = Rng::new(3);
    let (n, t) = (3, 4);
    let im = batch(&mut rng, n, t);
    let g = rng.normal_vec(n * t);
    let mut one = Diayn::create("skill_dim = 4\nhidden = 16", &dims(S, D, 8, 2, 6)).unwrap();
    let mut two = Diayn::create(
        "skill_dim = 4\nhidden = 16\nscale = 2.0",
        &dims(S, D, 8, 2, 6),
    )
    .unwrap();
    let r1 = with_out(&[n, t], |o| one.reward(&im.inputs(), o)).unwrap();
    let r2 = with_out(&[n, t], |o| two.reward(&im.inputs(), o)).unwrap();
    let g1 = with_grad("feat", &[n, t, F], &g, n, t, |gr, o| {
        one.reward_vjp(&im.inputs(), gr, o)
    })
    .unwrap();
    let g2 = with_grad("feat", &[n, t, F], &g, n, t, |gr, o| {
        two.reward_vjp(&im.inputs(), gr, o)
    })
    .unwrap();
    for (a, b) in r1.iter().zip(&r2) {
        assert!((2.0 * a - b).abs() < 1e-5, "{a} {b}");
    }
    for (a, b) in g1.iter().zip(&g2) {
        assert!((2.0 * a - b).abs() < 1e-5, "{a} {b}");
    }
    assert!(g1.iter().any(|&v| v != 0.0));
}

#[test]
fn vjp_matches_finite_differences() {
    let mut p = Diayn::create(CFG, &dims(S, D, 8, 2, 2)).unwrap();
    let mut rng = Rng::new(9);
    let (n, t) = (3, 4);
    let im = batch(&mut rng, n, t);
    let feat = im.data("feat").to_vec();
    let g = rng.normal_vec(n * t);
    let got = with_grad("feat", &[n, t, F], &g, n, t, |gr, outs| {
        p.reward_vjp(&im.inputs(), gr, outs)
    })
    .unwrap();
    let mut objective = |x: &[f32]| -> f64 {
        let inp = im.clone().with("feat", &[n, t, F], x.to_vec());
        let r = with_out(&[n, t], |o| p.reward(&inp.inputs(), o)).unwrap();
        r.iter()
            .zip(&g)
            .map(|(a, b)| (*a as f64) * (*b as f64))
            .sum()
    };
    // ReLU kinks: a small step, and the error over all elements rather than the worst one.
    let e = 1e-3f32;
    let mut fd = vec![0f32; feat.len()];
    for i in 0..feat.len() {
        let mut xp = feat.clone();
        xp[i] += e;
        let mut xm = feat.clone();
        xm[i] -= e;
        fd[i] = ((objective(&xp) - objective(&xm)) / (2.0 * e as f64)) as f32;
    }
    let err = rel_err(&got, &fd);
    println!("vjp vs finite differences: relative error {err:.2e}");
    assert!(err < 5e-3, "vjp vs finite differences: {err}");
}

#[test]
fn skills_are_uniform_one_hots_from_the_seed() {
    let mut p = Diayn::create("", &dims(S, D, 8, 2, 11)).unwrap();
    assert_eq!(p.context_dim(), 50);
    let mut counts = [0usize; 50];
    let mut z = vec![7f32; 50];
    let mut first = Vec::new();
    for i in 0..20_000 {
        p.sample_context(&mut z).unwrap();
        assert_eq!(z.iter().filter(|&&v| v == 1.0).count(), 1);
        assert_eq!(z.iter().filter(|&&v| v == 0.0).count(), 49);
        let s = z.iter().position(|&v| v == 1.0).unwrap();
        counts[s] += 1;
        if i < 10 {
            first.push(s);
        }
    }
    // 400 expected per skill; 5 standard deviations ≈ ±100.
    assert!(
        counts.iter().all(|&c| (300..=500).contains(&c)),
        "{counts:?}"
    );
    // The same seed draws the same skills; another seed others.
    let mut again = Diayn::create("", &dims(S, D, 8, 2, 11)).unwrap();
    let mut other = Diayn::create("", &dims(S, D, 8, 2, 12)).unwrap();
    let draw = |p: &mut Diayn| -> Vec<usize> {
        (0..10)
            .map(|_| {
                let mut z = vec![0f32; 50];
                p.sample_context(&mut z).unwrap();
                z.iter().position(|&v| v == 1.0).unwrap()
            })
            .collect()
    };
    assert_eq!(draw(&mut again), first);
    assert_ne!(draw(&mut other), first);
    let e = p.sample_context(&mut [0.0; 49]).unwrap_err();
    assert_eq!(e.status, RV_ERR_INVALID_ARGUMENT);
    assert!(e.message.contains("context_dim is 50"), "{}", e.message);
}

#[test]
fn state_round_trips_weights_moments_counters_and_the_skill_rng() {
    let d = dims(S, D, 8, 2, 3);
    let mut a = Diayn::create(CFG, &d).unwrap();
    let mut rng = Rng::new(1);
    let data = batch(&mut rng, 4, 5);
    let mut z = vec![0f32; K];
    for _ in 0..3 {
        a.train(&data.inputs()).unwrap();
        a.sample_context(&mut z).unwrap();
    }
    let blob = a.save().unwrap();
    let mut b = Diayn::create(CFG, &dims(S, D, 8, 2, 99)).unwrap();
    b.load(&blob).unwrap();
    assert!(b.save().unwrap() == blob, "save after load differs");
    // Same next step (moments and step count restored), same rewards, same next skills.
    assert_eq!(
        a.train(&data.inputs()).unwrap(),
        b.train(&data.inputs()).unwrap()
    );
    let im = batch(&mut rng, 2, 3);
    let ra = with_out(&[2, 3], |o| a.reward(&im.inputs(), o)).unwrap();
    let rb = with_out(&[2, 3], |o| b.reward(&im.inputs(), o)).unwrap();
    assert_eq!(ra, rb);
    for _ in 0..5 {
        let (mut za, mut zb) = (vec![0f32; K], vec![0f32; K]);
        a.sample_context(&mut za).unwrap();
        b.sample_context(&mut zb).unwrap();
        assert_eq!(za, zb);
    }

    // Refusals: another number of skills, another hidden width, a truncated blob, another
    // version, another plugin's blob.
    let mut c = Diayn::create("skill_dim = 5\nhidden = 32", &d).unwrap();
    let e = c.load(&blob).unwrap_err();
    assert_eq!(e.status, RV_ERR_STATE);
    assert!(e.message.contains("fc3"), "{}", e.message);
    let mut c = Diayn::create("skill_dim = 4\nhidden = 16", &d).unwrap();
    assert_eq!(c.load(&blob).unwrap_err().status, RV_ERR_STATE);
    let e = b.load(&blob[..blob.len() - 3]).unwrap_err();
    assert_eq!(e.status, RV_ERR_STATE);
    let mut v2 = blob.clone();
    v2[8] = 2;
    let e = b.load(&v2).unwrap_err();
    assert!(e.message.contains("version 2"), "{}", e.message);
    let other = reverie_explorer_common::encode_state(
        "org.reverie.explorer.aps",
        1,
        &[],
        Default::default(),
    )
    .unwrap();
    let e = b.load(&other).unwrap_err();
    assert!(
        e.message.contains("org.reverie.explorer.aps"),
        "{}",
        e.message
    );
}

#[test]
fn refuses_bad_inputs_and_configs() {
    let p = Diayn::create("", &dims(S, D, 8, 2, 4)).unwrap();
    assert_eq!(p.config().skill_dim, 50);
    assert_eq!(p.config().scale, 1.0);
    assert_eq!(p.params().get("fc1.weight").unwrap().dims(), [F, F]);
    assert_eq!(p.params().get("fc3.weight").unwrap().dims(), [F, 50]);
    let mut p = Diayn::create(CFG, &dims(S, D, 8, 2, 4)).unwrap();
    let mut rng = Rng::new(2);
    let data = batch(&mut rng, 2, 3);
    let e = p
        .train(&data.clone().without("context").inputs())
        .unwrap_err();
    assert_eq!(e.status, RV_ERR_INVALID_ARGUMENT);
    assert!(e.message.contains("`context`"), "{}", e.message);
    let bad = data.clone().with("context", &[2, 3, 5], vec![0.0; 30]);
    let e = p.train(&bad.inputs()).unwrap_err();
    assert!(
        e.message.contains("`context`") && e.message.contains("[B, T, 4]"),
        "{}",
        e.message
    );
    let bad = data
        .clone()
        .with("feat", &[2, 3, F - 1], vec![0.0; 2 * 3 * (F - 1)]);
    let e = p.train(&bad.inputs()).unwrap_err();
    assert!(e.message.contains("[B, T, 10]"), "{}", e.message);
    let bad = data.clone().with("context", &[2, 2, K], {
        let mut c = Vec::new();
        (0..4).for_each(|_| c.extend(one_hot(0)));
        c
    });
    let e = p.train(&bad.inputs()).unwrap_err();
    assert!(e.message.contains("leading"), "{}", e.message);
    // A context that is not one-hot (zeros at [1, 2], a continuous skill) is refused, in
    // train and reward alike, naming the step.
    let mut ctx = data.data("context").to_vec();
    ctx[5 * K..6 * K].fill(0.0);
    let zero = data.clone().with("context", &[2, 3, K], ctx);
    let e = p.train(&zero.inputs()).unwrap_err();
    assert_eq!(e.status, RV_ERR_INVALID_ARGUMENT);
    assert!(
        e.message.contains("[1, 2]") && e.message.contains("one-hot"),
        "{}",
        e.message
    );
    let soft = data
        .clone()
        .with("context", &[2, 3, K], vec![0.25; 2 * 3 * K]);
    let e = with_out(&[2, 3], |o| p.reward(&soft.inputs(), o)).unwrap_err();
    assert!(e.message.contains("[0, 0]"), "{}", e.message);
    // Output shapes and gradient names.
    let e = with_out(&[2, 4], |o| p.reward(&data.inputs(), o)).unwrap_err();
    assert!(e.message.contains("reward"), "{}", e.message);
    let g = vec![0f32; 6];
    let e = with_grad("context", &[2, 3, K], &g, 2, 3, |gr, o| {
        p.reward_vjp(&data.inputs(), gr, o)
    })
    .unwrap_err();
    assert!(e.message.contains("`feat` only"), "{}", e.message);
    // Configs.
    for (cfg, key) in [
        ("skills = 3", "skills"),
        ("skill_dim = 1", "skill_dim"),
        ("hidden = 0", "hidden"),
        ("scale = inf", "scale"),
        ("[opt]\nlr_ = 1.0", "lr_"),
    ] {
        let e = Diayn::create(cfg, &dims(S, D, 8, 2, 4)).err().unwrap();
        assert_eq!(e.status, RV_ERR_CONFIG, "{cfg}");
        assert!(e.message.contains(key), "{cfg}: {}", e.message);
    }
}

#[test]
fn same_seed_same_weights_other_seed_other_weights() {
    let a = Diayn::create(CFG, &dims(S, D, 8, 2, 7)).unwrap();
    let b = Diayn::create(CFG, &dims(S, D, 8, 2, 7)).unwrap();
    let c = Diayn::create(CFG, &dims(S, D, 8, 2, 8)).unwrap();
    assert!(a.save().unwrap() == b.save().unwrap());
    assert!(a.save().unwrap() != c.save().unwrap());
}

#[test]
fn descriptor_declares_reward_vjp_context_state_and_its_inputs() {
    let (id, flags, inputs) = descriptor(reverie_explorer_diayn::rv_plugin_entry);
    assert_eq!(id, "org.reverie.explorer.diayn");
    assert_eq!(
        flags,
        RV_CAP_REWARD | RV_CAP_REWARD_VJP | RV_CAP_CONTEXT | RV_CAP_STATE | RV_CAP_REGRESS_CONTEXT
    );
    assert_eq!(flags, FLAGS);
    assert_eq!(inputs, ["feat", "context"]);
    let manifest = include_str!("../plugin.toml");
    assert!(manifest.contains(&format!("id = \"{id}\"")));
}

#[test]
fn the_task_skill_is_scored_by_mean_return_times_mean_log_likelihood() {
    // Three skills over four steps; mean log-likelihoods -2, -1 (skill 1 explains the actions
    // best), -3; per-step products would pick skill 2 (its only likely step has the reward).
    let log_lik = [
        -2.0, -1.0, -0.1, //
        -2.0, -1.0, -5.0, //
        -2.0, -1.0, -4.0, //
        -2.0, -1.0, -2.9,
    ];
    let reward = [5.0, 0.0, 0.0, 0.0];
    assert_eq!(choose_skill(&reward, &log_lik, 3), 1);
    // Q7: the score is mean(return) · mean(log-lik), so a negative mean return picks the skill
    // under which the replayed actions are least likely.
    let neg = [-5.0, 0.0, 0.0, 0.0];
    assert_eq!(choose_skill(&neg, &log_lik, 3), 2);
    // No reward: every score is 0 and the first skill wins, as torch's argmax.
    assert_eq!(choose_skill(&[0.0; 4], &log_lik, 3), 0);

    // Through the explorer call: a one-hot of the chosen skill, bad inputs refused by name.
    let mut p = Diayn::create(CFG, &dims(S, D, 8, 2, 1)).unwrap();
    let n = 4;
    let mut ll = vec![-1.0f32; n * K];
    for row in ll.chunks_exact_mut(K) {
        row[2] = -0.5;
    }
    let inputs = Owned::new()
        .with("feat", &[n, F], vec![0.0; n * F])
        .with("reward", &[n], vec![1.0; n])
        .with("log_lik", &[n, K], ll);
    let mut out = vec![0f32; K];
    p.regress_context(&inputs.inputs(), &mut out).unwrap();
    assert_eq!(out, one_hot(2));
    let e = p
        .regress_context(&inputs.clone().without("log_lik").inputs(), &mut out)
        .unwrap_err();
    assert_eq!(e.status, RV_ERR_INVALID_ARGUMENT);
    assert!(e.message.contains("`log_lik`"), "{}", e.message);
}
