//! The explorer wrapper.

use super::{create_with, cstring, host, out_view, view, Handle, RawList};
use crate::plugin::library::{Descriptor, Vtable};
use crate::plugin::{Kind, PluginError};
use reverie_sdk::author::{TensorData, TensorRef};
use reverie_sdk::*;

/// A live explorer instance.
pub struct Explorer {
    h: Handle,
    vt: RvExplorerVtable,
}

// SAFETY: ABI rule: an instance may move between threads as long as calls are serial (`&mut self`).
unsafe impl Send for Explorer {}

impl Explorer {
    /// Creates an instance of the plugin `desc` describes (normally through [`super::Registry`]).
    pub fn create(
        desc: Descriptor,
        config_toml: &str,
        dims: RvExplorerDims,
    ) -> Result<Self, PluginError> {
        let Vtable::Explorer(vt) = desc.vtable else {
            return Err(PluginError::WrongKind {
                id: desc.id,
                expected: Kind::Explorer,
                actual: desc.kind,
            });
        };
        let cfg = cstring(config_toml, &desc.id, "the config")?;
        let dims = RvExplorerDims {
            struct_size: core::mem::size_of::<RvExplorerDims>() as u32,
            ..dims
        };
        let create = vt.create.expect("validated");
        // SAFETY: every pointer is valid during the call.
        let inst = create_with(&desc, |out, err, cap| unsafe {
            create(host(), cfg.as_ptr(), &dims, out, err, cap)
        })?;
        let h = Handle {
            desc,
            inst,
            last_error: vt.last_error.expect("validated"),
            destroy: vt.destroy.expect("validated"),
        };
        Ok(Self { h, vt })
    }

    /// The plugin's descriptor.
    pub fn descriptor(&self) -> &Descriptor {
        &self.h.desc
    }

    /// Trains on a replayed batch; returns the plugin's metrics.
    pub fn train(
        &mut self,
        inputs: &[(&str, TensorRef<'_>)],
    ) -> Result<Vec<(String, f64)>, PluginError> {
        let list = RawList::new(&self.h, inputs)?;
        let raw = list.as_raw();
        let mut items = vec![
            RvMetric {
                name: [0; RV_METRIC_NAME_LEN],
                value: 0.0
            };
            64
        ];
        let mut m = RvMetrics {
            struct_size: core::mem::size_of::<RvMetrics>() as u32,
            capacity: items.len() as u32,
            count: 0,
            items: items.as_mut_ptr(),
        };
        // SAFETY: buffers valid during the call.
        self.h.status("train", unsafe {
            (self.vt.train.expect("validated"))(self.h.inst, &raw, &mut m)
        })?;
        let n = (m.count as usize).min(items.len());
        Ok(items[..n]
            .iter()
            .map(|it| {
                let end = it
                    .name
                    .iter()
                    .position(|&c| c == 0)
                    .unwrap_or(RV_METRIC_NAME_LEN);
                let bytes: Vec<u8> = it.name[..end].iter().map(|&c| c as u8).collect();
                (String::from_utf8_lossy(&bytes).into_owned(), it.value)
            })
            .collect())
    }

    fn reward_call(
        &mut self,
        call: &'static str,
        f: Option<
            unsafe extern "C" fn(*mut RvInstance, *const RvTensorList, *const RvTensor) -> RvStatus,
        >,
        inputs: &[(&str, TensorRef<'_>)],
        shape: [usize; 2],
    ) -> Result<Vec<f32>, PluginError> {
        let f = f.ok_or_else(|| {
            self.h
                .input(format!("this explorer does not implement `{call}`"))
        })?;
        let list = RawList::new(&self.h, inputs)?;
        let raw = list.as_raw();
        let mut out = vec![0f32; shape[0] * shape[1]];
        let t = out_view(&[shape[0] as i64, shape[1] as i64], &mut out);
        // SAFETY: buffers valid during the call.
        self.h.status(call, unsafe { f(self.h.inst, &raw, &t) })?;
        self.h.finite(call, "reward", &out)?;
        Ok(out)
    }

    /// Intrinsic reward `[B, T]` for a replayed batch (`RV_CAP_RELABEL`).
    pub fn relabel(
        &mut self,
        inputs: &[(&str, TensorRef<'_>)],
        b: usize,
        t: usize,
    ) -> Result<Vec<f32>, PluginError> {
        self.reward_call("relabel", self.vt.relabel, inputs, [b, t])
    }

    /// Intrinsic reward `[N, T]` for imagined sequences (`RV_CAP_REWARD`).
    pub fn reward(
        &mut self,
        inputs: &[(&str, TensorRef<'_>)],
        n: usize,
        t: usize,
    ) -> Result<Vec<f32>, PluginError> {
        self.reward_call("reward", self.vt.reward, inputs, [n, t])
    }

    /// dL/dx for each input named in `wrt` (same shape as that input), given dL/dreward `[N, T]`.
    pub fn reward_vjp(
        &mut self,
        inputs: &[(&str, TensorRef<'_>)],
        grad_reward: &[f32],
        n: usize,
        t: usize,
        wrt: &[&str],
    ) -> Result<Vec<Vec<f32>>, PluginError> {
        let f = self.vt.reward_vjp.ok_or_else(|| {
            self.h
                .input("this explorer does not implement `reward_vjp`".into())
        })?;
        if grad_reward.len() != n * t {
            return Err(self.h.input(format!(
                "grad_reward has {} values, expected [{n}, {t}]",
                grad_reward.len()
            )));
        }
        let list = RawList::new(&self.h, inputs)?;
        let raw = list.as_raw();
        let g = view(&[n as i64, t as i64], TensorData::F32(grad_reward));
        let mut grads = Vec::with_capacity(wrt.len());
        for name in wrt {
            let (_, tr) = inputs.iter().find(|(n, _)| n == name).ok_or_else(|| {
                self.h
                    .input(format!("reward_vjp: `{name}` is not among the inputs"))
            })?;
            grads.push((
                cstring(name, &self.h.desc.id, "a gradient name")?,
                tr.shape.to_vec(),
                vec![0f32; tr.shape.iter().product::<i64>() as usize],
            ));
        }
        let items: Vec<RvNamedTensor> = grads
            .iter_mut()
            .map(|(c, s, d)| RvNamedTensor {
                name: c.as_ptr(),
                tensor: out_view(s, d),
            })
            .collect();
        let outs = RvTensorList {
            struct_size: core::mem::size_of::<RvTensorList>() as u32,
            count: items.len() as u32,
            items: items.as_ptr(),
        };
        // SAFETY: buffers valid during the call.
        self.h
            .status("reward_vjp", unsafe { f(self.h.inst, &raw, &g, &outs) })?;
        grads
            .into_iter()
            .map(|(_, _, d)| {
                self.h.finite("reward_vjp", "gradient", &d)?;
                Ok(d)
            })
            .collect()
    }

    /// Size of the policy context (0 without `RV_CAP_CONTEXT`).
    pub fn context_dim(&self) -> usize {
        // SAFETY: valid instance.
        self.vt
            .context_dim
            .map_or(0, |f| unsafe { f(self.h.inst) } as usize)
    }

    /// A fresh context for a new episode.
    pub fn sample_context(&mut self) -> Result<Vec<f32>, PluginError> {
        let f = self
            .vt
            .sample_context
            .ok_or_else(|| self.h.input("this explorer has no context".into()))?;
        let mut out = vec![0f32; self.context_dim()];
        let t = out_view(&[out.len() as i64], &mut out);
        // SAFETY: buffer valid during the call.
        self.h
            .status("sample_context", unsafe { f(self.h.inst, &t) })?;
        self.h.finite("sample_context", "context", &out)?;
        Ok(out)
    }

    /// The context that best solves the task of `inputs` (`feat` `[N, F]`, `reward` `[N]`,
    /// `log_lik` `[N, K]`; `RV_CAP_REGRESS_CONTEXT`).
    pub fn regress_context(
        &mut self,
        inputs: &[(&str, TensorRef<'_>)],
    ) -> Result<Vec<f32>, PluginError> {
        let f = self.vt.regress_context.ok_or_else(|| {
            self.h
                .input("this explorer does not implement `regress_context`".into())
        })?;
        let list = RawList::new(&self.h, inputs)?;
        let raw = list.as_raw();
        let mut out = vec![0f32; self.context_dim()];
        let t = out_view(&[out.len() as i64], &mut out);
        // SAFETY: buffers valid during the call.
        self.h
            .status("regress_context", unsafe { f(self.h.inst, &raw, &t) })?;
        self.h.finite("regress_context", "context", &out)?;
        Ok(out)
    }

    /// The plugin's state blob (`RV_CAP_STATE`).
    pub fn save(&self) -> Result<Vec<u8>, PluginError> {
        self.h.save(self.vt.save)
    }

    /// Restores a blob from [`save`](Self::save).
    pub fn load(&mut self, blob: &[u8]) -> Result<(), PluginError> {
        self.h.load(self.vt.load, blob)
    }
}
