//! The committed PyTorch fixtures (runtime/tests/fixtures, made by scripts/torch_fixtures.py),
//! shared by the tests that read them.
#![allow(dead_code)] // each test binary uses a part

use std::collections::HashMap;
use std::path::PathBuf;

use candle_core::{Device, Tensor};
use reverie::model::{Batch, ObsSpace};
use reverie::train::dreamer::{AgentConfig, Dreamer};
use reverie_nn::{GivenNoise, Rng};

pub struct Fixture {
    pub t: HashMap<String, Tensor>,
    pub meta: HashMap<String, String>,
}

impl Fixture {
    pub fn load(name: &str) -> Fixture {
        let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("tests/fixtures")
            .join(name);
        let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let (_, md) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
        let meta = md.metadata().clone().unwrap_or_default();
        let t = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu).unwrap();
        Fixture { t, meta }
    }

    pub fn get(&self, k: &str) -> &Tensor {
        self.t
            .get(k)
            .unwrap_or_else(|| panic!("fixture has no {k}"))
    }

    pub fn scalar(&self, k: &str) -> f32 {
        self.get(k).flatten_all().unwrap().to_vec1::<f32>().unwrap()[0]
    }

    /// The recorded noise tensors `noise.0`, `noise.1`, ... in order.
    pub fn noise(&self) -> GivenNoise {
        let mut v = Vec::new();
        while let Some(t) = self.t.get(&format!("noise.{}", v.len())) {
            v.push(t.clone());
        }
        GivenNoise::new(v)
    }

    pub fn config(&self) -> AgentConfig {
        serde_json::from_str(&self.meta["config"]).unwrap()
    }

    /// An agent with `cfg` and the fixture's observation space and action size, random weights.
    pub fn agent_with(&self, cfg: &AgentConfig, rng: &mut Rng) -> Dreamer {
        let obs: ObsSpace = serde_json::from_str(&self.meta["obs_space"]).unwrap();
        let a: usize = self.meta["action_dim"].parse().unwrap();
        Dreamer::new(cfg, &obs, a, rng, &Device::Cpu).unwrap()
    }

    /// The agent with the fixture's weights.
    pub fn agent(&self) -> Dreamer {
        let agent = self.agent_with(&self.config(), &mut Rng::new(0));
        agent.store.load_from(&self.t, "w.").unwrap();
        agent
    }

    /// The world-model fixtures' input batch.
    pub fn batch(&self) -> Batch {
        Batch {
            obs: self.get("in.obs").clone(),
            action: self.get("in.action").clone(),
            reward: self.get("in.reward").clone(),
            is_first: self.get("in.is_first").clone(),
            context: None,
        }
    }
}

/// ‖got − want‖ / ‖want‖ (absolute when want = 0).
pub fn rel_err(got: &Tensor, want: &Tensor) -> f32 {
    assert_eq!(got.dims(), want.dims(), "shape");
    let d = (got - want).unwrap().sqr().unwrap().sum_all().unwrap();
    let n = want.sqr().unwrap().sum_all().unwrap();
    let d = d.to_scalar::<f32>().unwrap().sqrt();
    let n = n.to_scalar::<f32>().unwrap().sqrt();
    if n == 0.0 {
        d
    } else {
        d / n
    }
}
