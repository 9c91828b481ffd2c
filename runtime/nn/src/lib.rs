//! reverie-nn: candle building blocks shared by the reverie runtime and Rust plugins.
//!
//! Layers with (in, out) weights and PyTorch's default initialisation, a differentiable layer
//! norm and DreamerV2's LN-GRU cell (candle's fused norms have no backward), Adam with
//! global-norm clipping and decoupled multiplicative weight decay, stream / running-moment
//! normalisers, the distributions DreamerV2 needs, and a seeded RNG (candle's CPU RNG cannot be
//! seeded).

pub mod device;
pub mod dist;
pub mod kernels;
pub mod layers;
pub mod norm;
pub mod optim;
pub mod params;
pub mod precision;
pub mod rng;

pub use candle_core;
pub use layers::{Conv2d, ConvTranspose2d, LayerNorm, Linear, LnGru, Mlp, ScanLinear, ScanMlp};
pub use optim::{Adam, AdamConfig};
pub use params::{Init, ParamStore, Vb};
pub use precision::Precision;
pub use rng::{GivenNoise, Noise, Rng};
