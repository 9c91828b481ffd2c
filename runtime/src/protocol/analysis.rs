//! The paper's analyses on oracle trajectories (§4.3): episodes of an oracle agent (a checkpoint
//! that does the task, served noise-free through the step API) recorded as the replay records
//! them, and the latent dynamics discrepancy (paper Eq. 1) of a pre-trained and a fine-tuned world
//! model along them:
//!
//! E_(z_t, a_t) [ D_JS( p_FT(z_t+1 | z_t, a_t) ‖ p_PT(z_t+1 | z_t, a_t) ) ],
//!
//! z_t the fine-tuned posterior's state (deter h_t and stochastic sample) on the oracle's
//! observations, a_t the oracle's action. Both priors are stepped from the same (h_t, z_t): each
//! model's GRU and prior head, so the divergence is that of the two transition models alone. The
//! latent is a product of independent categoricals (groups × classes); the JS divergence of two
//! products has no closed form (it would sum over classes^groups outcomes), so per step it is the
//! mean over groups of each group's JS divergence (nats, at most ln 2), then the mean over steps.

use std::path::{Path, PathBuf};

use anyhow::{bail, ensure, Context, Result};
use candle_core::{Device, Tensor};
use reverie_nn::Rng;

use super::scores::js_divergence;
use crate::agent::{resolve_checkpoint, Agent, AgentOptions, Observation};
use crate::checkpoint;
use crate::model::{ObsSpace, State};
use crate::plugin::Registry;
use crate::replay::RawBatch;
use crate::train::dreamer::Dreamer;
use crate::train::explore::ExplorerHost;
use crate::train::obs::batch_tensors;
use crate::train::Config;

/// A checkpoint's learner, for reading its world model.
pub struct Learner {
    pub file: PathBuf,
    pub cfg: Config,
    pub obs: ObsSpace,
    pub action_dim: usize,
    pub dreamer: Dreamer,
}

impl Learner {
    /// Opens a checkpoint (an `agent.safetensors`, its folder, or a run folder: its newest).
    pub fn open(path: &Path) -> Result<Learner> {
        let file = resolve_checkpoint(path).map_err(|e| anyhow::anyhow!("{e}"))?;
        let name = file.display().to_string();
        let loaded = checkpoint::load(&file)?;
        checkpoint::check_version(&loaded).with_context(|| name.clone())?;
        let cfg: Config = serde_json::from_str(loaded.meta("config")?)
            .with_context(|| format!("{name}: metadata `config`"))?;
        let obs: ObsSpace = serde_json::from_str(loaded.meta("obs_space")?)
            .with_context(|| format!("{name}: metadata `obs_space`"))?;
        let action_dim: usize = loaded
            .meta("action_dim")?
            .parse()
            .with_context(|| format!("{name}: metadata `action_dim`"))?;
        let mut dreamer =
            Dreamer::new(&cfg.agent, &obs, action_dim, &mut Rng::new(0), &Device::Cpu)
                .with_context(|| format!("{name}: its config does not build a model"))?;
        dreamer
            .load_parameters(&loaded.tensors)
            .with_context(|| name.clone())?;
        Ok(Learner {
            file,
            cfg,
            obs,
            action_dim,
            dreamer,
        })
    }
}

/// One oracle episode as the replay holds it: o_0..o_T, the action that led to each (zeros
/// first), is_first, and its return.
pub struct Episode {
    pub raw: RawBatch,
    pub ret: f64,
}

/// `n` episodes of `oracle` (noise-free actor) on the env `env` (plugin id, config TOML; `None`:
/// the oracle's own, as trained), seeded `seed`, `seed + 1`, ...
pub fn oracle_episodes(
    registry: &Registry,
    oracle: &Path,
    env: Option<(&str, &str)>,
    n: usize,
    seed: u64,
) -> Result<Vec<Episode>> {
    let mut agent = Agent::open(
        oracle,
        AgentOptions {
            planner: Some("actor".into()),
            seed,
            ..Default::default()
        },
    )
    .map_err(|e| anyhow::anyhow!("the oracle {}: {e}", oracle.display()))?;
    let spec = agent.spec().clone();
    let (env, env_config) = env.unwrap_or((&spec.env, &spec.env_config));
    let mut out = Vec::with_capacity(n);
    for i in 0..n {
        let mut cfg: toml::Table = toml::from_str(env_config)?;
        cfg.insert(
            "seed".into(),
            toml::Value::Integer((seed + i as u64) as i64),
        );
        let mut e = registry.env(env, &toml::to_string(&cfg)?)?;
        let mut obs = e.observation_buffers();
        e.reset(&mut obs)?;
        agent.reset().map_err(|e| anyhow::anyhow!("{e}"))?;
        let a_dim = spec.action_dim;
        let mut raw = RawBatch {
            batch: 1,
            length: 0,
            pixels: vec![],
            state: vec![],
            action: vec![],
            reward: vec![],
            is_first: vec![],
            context: vec![],
        };
        let push = |raw: &mut RawBatch, obs: &crate::plugin::EnvObs, a: &[f32], r: f32| {
            raw.pixels.extend_from_slice(&obs.pixels);
            raw.state.extend_from_slice(&obs.state);
            raw.action.extend_from_slice(a);
            raw.reward.push(r);
            raw.is_first.push(if raw.length == 0 { 1.0 } else { 0.0 });
            raw.length += 1;
        };
        push(&mut raw, &obs, &vec![0.0; a_dim], 0.0);
        let mut ret = 0.0;
        loop {
            let o = if obs.pixels.is_empty() {
                Observation::State(&obs.state)
            } else {
                Observation::Pixels(&obs.pixels)
            };
            let a = agent
                .step(o)
                .map_err(|e| anyhow::anyhow!("the oracle's step: {e}"))?
                .to_vec();
            let s = e.step(&a, &mut obs)?;
            ret += s.reward as f64;
            push(&mut raw, &obs, &a, s.reward);
            if s.is_last {
                break;
            }
        }
        out.push(Episode { raw, ret });
    }
    Ok(out)
}

/// Mean over groups of the JS divergence of two (steps, groups, classes) logit tensors: (steps).
fn js_per_step(p: &Tensor, q: &Tensor) -> Result<Vec<f64>> {
    // Softmax in f64 (the logits' largest subtracted first).
    let soft = |l: &[f32]| -> Vec<f64> {
        let m = l.iter().copied().fold(f32::NEG_INFINITY, f32::max) as f64;
        let e: Vec<f64> = l.iter().map(|&x| (x as f64 - m).exp()).collect();
        let z: f64 = e.iter().sum();
        e.into_iter().map(|x| x / z).collect()
    };
    let (p, q) = (p.to_vec3::<f32>()?, q.to_vec3::<f32>()?);
    Ok(p.iter()
        .zip(&q)
        .map(|(ps, qs)| {
            let js: f64 = ps
                .iter()
                .zip(qs)
                .map(|(a, b)| js_divergence(&soft(a), &soft(b)))
                .sum();
            js / ps.len() as f64
        })
        .collect())
}

/// Paper Eq. 1 on each episode: the mean per-step JS divergence (nats) of the fine-tuned and the
/// pre-trained prior from the fine-tuned posterior along the episode.
pub fn dynamics_discrepancy(
    pt: &Learner,
    ft: &Learner,
    episodes: &[Episode],
    seed: u64,
) -> Result<Vec<f64>> {
    ensure!(
        pt.obs == ft.obs && pt.action_dim == ft.action_dim,
        "{} and {} see different observations or actions: a fine-tune is compared with the \
         snapshot it started from",
        pt.file.display(),
        ft.file.display()
    );
    ensure!(
        pt.cfg.agent.model.rssm == ft.cfg.agent.model.rssm,
        "{} and {} have different RSSMs: a fine-tune is compared with the snapshot it started from",
        pt.file.display(),
        ft.file.display()
    );
    let mut noise = Rng::new(seed);
    let (pw, fw) = (&pt.dreamer.wm_frozen, &ft.dreamer.wm_frozen);
    let mut out = Vec::with_capacity(episodes.len());
    for ep in episodes {
        let t = ep.raw.length;
        if t < 2 {
            bail!("an oracle episode of {t} step(s): nothing to step from");
        }
        let batch = batch_tensors(&ep.raw, &ft.obs, ft.action_dim, &Device::Cpu)?;
        let embed = fw.embed(&batch.obs)?;
        let post = fw
            .rssm
            .observe(&embed, &batch.action, &batch.is_first, &mut noise)?;
        // From (h_t, z_t), t = 0..T−2, with a_(t+1) (the action taken at o_t).
        let from = State {
            stoch: post.stoch.squeeze(0)?.narrow(0, 0, t - 1)?,
            deter: post.deter.squeeze(0)?.narrow(0, 0, t - 1)?,
        };
        let action = batch.action.squeeze(0)?.narrow(0, 1, t - 1)?;
        let prior = |w: &crate::model::WorldModel| -> Result<Tensor> {
            let deter = w.rssm.deter_step(&from, &action)?;
            Ok(w.rssm.prior_logits(&deter)?)
        };
        let js = js_per_step(&prior(fw)?, &prior(pw)?)?;
        out.push(js.iter().sum::<f64>() / js.len() as f64);
    }
    Ok(out)
}

/// The intrinsic reward a pre-training snapshot's explorer (restored as it was) gives each
/// oracle episode: the mean over the episode's steps after the first, on the snapshot's world
/// model (paper Table 1's x). Returns the explorer's id and the per-episode means.
pub fn intrinsic_rewards(
    registry: &Registry,
    snapshot: &Path,
    pt: &Learner,
    episodes: &[Episode],
    seed: u64,
) -> Result<(String, Vec<f64>)> {
    let wm = &pt.dreamer.wm_frozen;
    let mut x = ExplorerHost::from_snapshot(registry, snapshot, wm, seed, &Device::Cpu, true)?;
    let mut noise = Rng::new(seed);
    let mut out = Vec::with_capacity(episodes.len());
    for ep in episodes {
        let batch = batch_tensors(&ep.raw, &pt.obs, pt.action_dim, &Device::Cpu)?;
        let r = x
            .replayed_rewards(&batch, wm, &mut noise)?
            .squeeze(0)?
            .to_vec1::<f32>()?;
        out.push(r[1..].iter().map(|&v| v as f64).sum::<f64>() / (r.len() - 1) as f64);
    }
    Ok((x.descriptor().id.clone(), out))
}

/// The per-step JS divergence helper's contract, on logits with known distributions.
#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn js_per_step_is_the_mean_over_groups() {
        // Step 0: group 0 equal (JS 0), group 1 disjoint-ish; step 1: both groups equal.
        let big = 30.0f32;
        let p = Tensor::from_vec(
            vec![0.0, 0.0, big, 0.0, 1.0, 2.0, 1.0, 2.0],
            (2, 2, 2),
            &Device::Cpu,
        )
        .unwrap();
        let q = Tensor::from_vec(
            vec![0.0, 0.0, 0.0, big, 1.0, 2.0, 1.0, 2.0],
            (2, 2, 2),
            &Device::Cpu,
        )
        .unwrap();
        let js = js_per_step(&p, &q).unwrap();
        // Disjoint one-hots have JS ln 2; the mean over two groups is ln 2 / 2.
        assert!(
            (js[0] - std::f64::consts::LN_2 / 2.0).abs() < 1e-6,
            "{js:?}"
        );
        assert!(js[1].abs() < 1e-9, "{js:?}");
    }
}
