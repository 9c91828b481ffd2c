//! Observation pre-processing: env observations and replayed batches to model inputs (pixels HWC
//! u8 → CHW f32 in [−0.5, 0.5], the reference's pre-processing; states as they are).

use anyhow::Result;
use candle_core::{Device, Tensor};

use crate::model::{Batch, ObsSpace};
use crate::plugin::EnvObs;
use crate::replay::RawBatch;

/// Converts an env observation to the model's input (1, ...): pixels HWC u8 → CHW in
/// [−0.5, 0.5] (reference notes §5.1), or the state vector.
pub fn obs_tensor(obs: &EnvObs, space: &ObsSpace, dev: &Device) -> Result<Tensor> {
    Ok(match space {
        ObsSpace::Pixels {
            height,
            width,
            channels,
        } => {
            let v = hwc_to_chw(&obs.pixels, *height, *width, *channels);
            Tensor::from_vec(v, (1, *channels, *height, *width), dev)?
        }
        ObsSpace::State { dim } => Tensor::from_vec(obs.state.clone(), (1, *dim), dev)?,
    })
}

fn hwc_to_chw(px: &[u8], h: usize, w: usize, c: usize) -> Vec<f32> {
    let mut out = vec![0f32; px.len()];
    hwc_to_chw_into(px, h, w, c, &mut out);
    out
}

/// [`obs_tensor`]'s pixel conversion into a caller's buffer of `h·w·c` values.
pub fn hwc_to_chw_into(px: &[u8], h: usize, w: usize, c: usize, out: &mut [f32]) {
    for y in 0..h {
        for x in 0..w {
            for ch in 0..c {
                out[(ch * h + y) * w + x] = px[(y * w + x) * c + ch] as f32 / 255.0 - 0.5;
            }
        }
    }
}

/// A sampled host batch as model tensors.
pub fn batch_tensors(
    raw: &RawBatch,
    space: &ObsSpace,
    action_dim: usize,
    dev: &Device,
) -> Result<Batch> {
    let (b, t) = (raw.batch, raw.length);
    let obs = match space {
        ObsSpace::Pixels {
            height,
            width,
            channels,
        } => {
            let frame = height * width * channels;
            let mut v = Vec::with_capacity(raw.pixels.len());
            for f in raw.pixels.chunks_exact(frame) {
                v.extend(hwc_to_chw(f, *height, *width, *channels));
            }
            Tensor::from_vec(v, (b, t, *channels, *height, *width), dev)?
        }
        ObsSpace::State { dim } => Tensor::from_vec(raw.state.clone(), (b, t, *dim), dev)?,
    };
    Ok(Batch {
        obs,
        action: Tensor::from_vec(raw.action.clone(), (b, t, action_dim), dev)?,
        reward: Tensor::from_vec(raw.reward.clone(), (b, t), dev)?,
        is_first: Tensor::from_vec(raw.is_first.clone(), (b, t), dev)?,
        context: match raw.context.len() / (b * t).max(1) {
            0 => None,
            k => Some(Tensor::from_vec(raw.context.clone(), (b, t, k), dev)?),
        },
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The acting path (`obs_tensor`) and the training path (`batch_tensors`) turn the same HWC
    /// frame into the same CHW input in [−0.5, 0.5] (a divergence between the two once slipped
    /// past the pixel smoke test: the actor tolerated its offset).
    #[test]
    fn acting_and_training_see_a_frame_alike() {
        let (h, w, c) = (2, 3, 3);
        let pixels: Vec<u8> = (0..h * w * c).map(|i| (i * 15) as u8).collect();
        let space = ObsSpace::Pixels {
            height: h,
            width: w,
            channels: c,
        };
        let dev = Device::Cpu;
        let obs = EnvObs {
            pixels: pixels.clone(),
            state: vec![],
        };
        let acting = obs_tensor(&obs, &space, &dev).unwrap();
        let raw = RawBatch {
            batch: 1,
            length: 1,
            pixels: pixels.clone(),
            state: vec![],
            action: vec![0.0; 2],
            reward: vec![0.0],
            is_first: vec![1.0],
            context: vec![],
        };
        let training = batch_tensors(&raw, &space, 2, &dev).unwrap().obs;
        assert_eq!(training.dims(), &[1, 1, c, h, w]);
        let a: Vec<f32> = acting.flatten_all().unwrap().to_vec1().unwrap();
        let t: Vec<f32> = training.flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(a, t);
        // Channel ch of pixel (y, x) is byte (y·W + x)·C + ch, scaled to v/255 − 0.5.
        for (y, x, ch) in [(0, 0, 0), (1, 2, 1), (0, 1, 2)] {
            let byte = pixels[(y * w + x) * c + ch];
            assert_eq!(a[(ch * h + y) * w + x], byte as f32 / 255.0 - 0.5);
        }
    }
}
