//! The committed PyTorch fixtures (runtime/tests/fixtures, made by scripts/torch_fixtures.py),
//! shared by the tests that read them.
#![allow(dead_code)] // each test binary uses a part

use std::collections::HashMap;
use std::path::PathBuf;

use candle_core::{Device, Tensor};
use reverie::model::{Batch, ObsSpace};
use reverie::train::dreamer::{AgentConfig, Dreamer};
use reverie_nn::{GivenNoise, Rng};

/// The device the fixture tests run on: `REVERIE_TEST_DEVICE` (cpu, cuda, cuda:N; CUDA needs
/// `--features reverie/cuda`), default the CPU. On a GPU machine:
/// `REVERIE_TEST_DEVICE=cuda cargo test --release --features reverie/cuda --test reference_fixtures`.
pub fn device() -> Device {
    match std::env::var("REVERIE_TEST_DEVICE") {
        Ok(s) => {
            reverie_nn::device::parse(&s).unwrap_or_else(|e| panic!("REVERIE_TEST_DEVICE: {e}"))
        }
        Err(_) => Device::Cpu,
    }
}

pub struct Fixture {
    pub t: HashMap<String, Tensor>,
    pub meta: HashMap<String, String>,
}

impl Fixture {
    pub fn load(name: &str) -> Fixture {
        // The crate's folder where it was built; else from the repository root (a test binary
        // carried to a GPU machine runs there).
        let dir = [env!("CARGO_MANIFEST_DIR"), "runtime"]
            .map(|d| PathBuf::from(d).join("tests/fixtures"))
            .into_iter()
            .find(|d| d.is_dir())
            .unwrap_or_else(|| panic!("no runtime/tests/fixtures here or where this was built"));
        let path = dir.join(name);
        let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let (_, md) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
        let meta = md.metadata().clone().unwrap_or_default();
        let t = candle_core::safetensors::load_buffer(&bytes, &device()).unwrap();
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
        Dreamer::new(cfg, &obs, a, rng, &device()).unwrap()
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
