//! World-model configuration with the reference defaults (reference notes §1.1, §1.2).

use reverie_nn::AdamConfig;
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct RssmConfig {
    pub deter: usize,
    pub hidden: usize,
    pub stoch: usize,
    pub discrete: usize,
    /// LayerNorm epsilon inside the GRU. The spec does not give it; the reference is PyTorch and
    /// builds `nn.LayerNorm(3·deter)`, whose default is 1e-5 (danijar's TF code has 1e-3).
    pub ln_eps: f64,
}

impl Default for RssmConfig {
    fn default() -> Self {
        RssmConfig {
            deter: 200,
            hidden: 200,
            stoch: 32,
            discrete: 32,
            ln_eps: 1e-5,
        }
    }
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct EncoderConfig {
    pub cnn_depth: usize,
    pub cnn_kernels: Vec<usize>,
    pub mlp_layers: usize,
    pub mlp_units: usize,
}

impl Default for EncoderConfig {
    fn default() -> Self {
        EncoderConfig {
            cnn_depth: 48,
            cnn_kernels: vec![4, 4, 4, 4],
            mlp_layers: 4,
            mlp_units: 400,
        }
    }
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct DecoderConfig {
    pub cnn_depth: usize,
    pub cnn_kernels: Vec<usize>,
    pub mlp_layers: usize,
    pub mlp_units: usize,
}

impl Default for DecoderConfig {
    fn default() -> Self {
        DecoderConfig {
            cnn_depth: 48,
            cnn_kernels: vec![5, 5, 6, 6],
            mlp_layers: 4,
            mlp_units: 400,
        }
    }
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct MlpConfig {
    pub layers: usize,
    pub units: usize,
}

impl Default for MlpConfig {
    fn default() -> Self {
        MlpConfig {
            layers: 4,
            units: 400,
        }
    }
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct KlConfig {
    pub free: f64,
    pub balance: f64,
    /// Free nats on the batch mean (true in the reference) rather than per step.
    pub free_avg: bool,
}

impl Default for KlConfig {
    fn default() -> Self {
        KlConfig {
            free: 1.0,
            balance: 0.8,
            free_avg: true,
        }
    }
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct LossScales {
    pub kl: f64,
    pub obs: f64,
    pub reward: f64,
}

impl Default for LossScales {
    fn default() -> Self {
        LossScales {
            kl: 1.0,
            obs: 1.0,
            reward: 1.0,
        }
    }
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ModelConfig {
    pub encoder: EncoderConfig,
    pub decoder: DecoderConfig,
    pub rssm: RssmConfig,
    pub reward_head: MlpConfig,
    pub kl: KlConfig,
    pub loss_scales: LossScales,
    /// Whether the reward loss trains the representation (`grad_heads` contains `reward`).
    /// Reference pre-training (incl. the supervised Dreamer oracle): false; fine-tuning: true.
    pub reward_grad: bool,
    /// Keep the decoder's weights fixed (the model optimiser leaves them out): the paper's
    /// fine-tuning for the latent dynamics discrepancy (§4.3), so that the latent space keeps its
    /// mapping to observations and the pre-trained and fine-tuned dynamics can be compared.
    pub freeze_decoder: bool,
    pub opt: AdamConfig,
}

impl Default for ModelConfig {
    fn default() -> Self {
        ModelConfig {
            encoder: EncoderConfig::default(),
            decoder: DecoderConfig::default(),
            rssm: RssmConfig::default(),
            reward_head: MlpConfig::default(),
            kl: KlConfig::default(),
            loss_scales: LossScales::default(),
            reward_grad: false,
            freeze_decoder: false,
            opt: AdamConfig::with_lr(3e-4),
        }
    }
}
