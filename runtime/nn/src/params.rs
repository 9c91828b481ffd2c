//! Named trainable parameters and a builder that creates (or views) them.
//!
//! A [`ParamStore`] owns `Var`s in creation order. Modules are built through a [`Vb`]: in
//! trainable mode it creates missing variables with the requested initialiser and hands out
//! the tracked tensor; in frozen mode it hands out `as_detached_tensor()` views, which share
//! storage with the variable (optimiser updates stay visible) but record no graph and get no
//! gradient, while gradients still flow *through* them to tracked inputs.

use std::collections::HashMap;

use candle_core::{DType, Device, Result, Tensor, Var};

use crate::precision::Precision;
use crate::rng::Rng;

/// How a new parameter is initialised.
#[derive(Clone, Copy, Debug)]
pub enum Init {
    /// U(-b, b).
    Uniform(f32),
    Const(f32),
}

#[derive(Default)]
pub struct ParamStore {
    vars: Vec<(String, Var)>,
    index: HashMap<String, usize>,
}

impl ParamStore {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn vars(&self) -> &[(String, Var)] {
        &self.vars
    }

    pub fn len(&self) -> usize {
        self.vars.len()
    }

    pub fn is_empty(&self) -> bool {
        self.vars.is_empty()
    }

    pub fn get(&self, name: &str) -> Option<&Var> {
        self.index.get(name).map(|&i| &self.vars[i].1)
    }

    pub fn num_params(&self) -> usize {
        self.vars.iter().map(|(_, v)| v.elem_count()).sum()
    }

    /// All variables whose name starts with `prefix`.
    pub fn vars_with_prefix(&self, prefix: &str) -> Vec<Var> {
        self.vars
            .iter()
            .filter(|(n, _)| n.starts_with(prefix))
            .map(|(_, v)| v.clone())
            .collect()
    }

    pub fn insert(&mut self, name: &str, var: Var) -> Result<()> {
        if self.index.contains_key(name) {
            candle_core::bail!("parameter {name} already exists");
        }
        self.index.insert(name.to_string(), self.vars.len());
        self.vars.push((name.to_string(), var));
        Ok(())
    }

    /// Name -> tensor copies of every parameter (for saving).
    pub fn to_tensors(&self) -> Result<Vec<(String, Tensor)>> {
        self.vars
            .iter()
            .map(|(n, v)| Ok((n.clone(), v.as_tensor().copy()?)))
            .collect()
    }

    /// Overwrites every parameter from `tensors` (in place), moving each onto the parameter's
    /// device. Every name must be present with the right shape; extra names under `prefix` are an
    /// error, others are ignored.
    pub fn load_from(&self, tensors: &HashMap<String, Tensor>, prefix: &str) -> Result<()> {
        for (name, var) in &self.vars {
            let key = format!("{prefix}{name}");
            let t = tensors
                .get(&key)
                .ok_or_else(|| candle_core::Error::Msg(format!("missing tensor {key}")))?;
            if t.dims() != var.dims() {
                candle_core::bail!(
                    "tensor {key}: shape {:?} in file, {:?} expected",
                    t.dims(),
                    var.dims()
                );
            }
            if t.dtype() != DType::F32 {
                candle_core::bail!("tensor {key}: dtype {:?}, f32 expected", t.dtype());
            }
            var.set(&t.to_device(var.device())?)?;
        }
        for key in tensors.keys() {
            if let Some(rest) = key.strip_prefix(prefix) {
                if !prefix.is_empty() && !self.index.contains_key(rest) {
                    candle_core::bail!("unexpected tensor {key}");
                }
            }
        }
        Ok(())
    }

    /// Overwrites the parameters under any of `modules` (name prefixes such as `encoder.`) from
    /// `tensors`, each of which must be present with the right shape; the others keep their
    /// values. Returns how many were loaded.
    pub fn load_modules(
        &self,
        tensors: &HashMap<String, Tensor>,
        modules: &[&str],
    ) -> Result<usize> {
        let mut n = 0;
        for (name, var) in &self.vars {
            if !modules.iter().any(|m| name.starts_with(m)) {
                continue;
            }
            let t = tensors
                .get(name)
                .ok_or_else(|| candle_core::Error::Msg(format!("missing tensor {name}")))?;
            if t.dims() != var.dims() || t.dtype() != DType::F32 {
                candle_core::bail!(
                    "tensor {name}: {:?} {:?} in file, f32 {:?} expected",
                    t.dtype(),
                    t.dims(),
                    var.dims()
                );
            }
            var.set(&t.to_device(var.device())?)?;
            n += 1;
        }
        Ok(n)
    }

    /// Copies every parameter under `src` onto the same-named parameter under `dst`
    /// (e.g. critic -> slow critic).
    pub fn copy_prefix(&self, src: &str, dst: &str) -> Result<()> {
        for (name, var) in &self.vars {
            if let Some(rest) = name.strip_prefix(src) {
                let target = self
                    .get(&format!("{dst}{rest}"))
                    .ok_or_else(|| candle_core::Error::Msg(format!("no {dst}{rest}")))?;
                target.set(var.as_tensor())?;
            }
        }
        Ok(())
    }
}

/// Variable builder (see the module docs).
pub struct Vb<'a> {
    store: &'a mut ParamStore,
    rng: Option<&'a mut Rng>,
    prefix: String,
    frozen: bool,
    dev: Device,
    prec: Precision,
}

impl<'a> Vb<'a> {
    /// Creates missing variables with their initialisers; returns tracked tensors.
    pub fn trainable(store: &'a mut ParamStore, rng: &'a mut Rng, dev: &Device) -> Self {
        Vb {
            store,
            rng: Some(rng),
            prefix: String::new(),
            frozen: false,
            dev: dev.clone(),
            prec: Precision::Fp32,
        }
    }

    /// Views existing variables as detached tensors (missing ones are an error).
    pub fn frozen(store: &'a mut ParamStore, dev: &Device) -> Self {
        Vb {
            store,
            rng: None,
            prefix: String::new(),
            frozen: true,
            dev: dev.clone(),
            prec: Precision::Fp32,
        }
    }

    /// Modules built through this builder run their products at `prec` (default fp32).
    pub fn with_precision(mut self, prec: Precision) -> Self {
        self.prec = prec;
        self
    }

    pub fn device(&self) -> &Device {
        &self.dev
    }

    pub fn precision(&self) -> Precision {
        self.prec
    }

    /// A builder for the sub-module `name` (names are joined with '.').
    pub fn pp(&mut self, name: &str) -> Vb<'_> {
        let prefix = if self.prefix.is_empty() {
            name.to_string()
        } else {
            format!("{}.{name}", self.prefix)
        };
        Vb {
            store: self.store,
            rng: self.rng.as_deref_mut(),
            prefix,
            frozen: self.frozen,
            dev: self.dev.clone(),
            prec: self.prec,
        }
    }

    pub fn get(&mut self, name: &str, shape: &[usize], init: Init) -> Result<Tensor> {
        let full = if self.prefix.is_empty() {
            name.to_string()
        } else {
            format!("{}.{name}", self.prefix)
        };
        if let Some(v) = self.store.get(&full) {
            if v.dims() != shape {
                candle_core::bail!("parameter {full}: shape {:?} vs {:?}", v.dims(), shape);
            }
            return Ok(if self.frozen {
                v.as_detached_tensor()
            } else {
                v.as_tensor().clone()
            });
        }
        if self.frozen {
            candle_core::bail!("frozen view of missing parameter {full}");
        }
        let n: usize = shape.iter().product();
        let data = match init {
            Init::Const(c) => vec![c; n],
            Init::Uniform(b) => self
                .rng
                .as_deref_mut()
                .expect("trainable builder has an rng")
                .uniform_vec(n, -b, b),
        };
        let t = Tensor::from_vec(data, shape, &self.dev)?;
        let var = Var::from_tensor(&t)?;
        let out = var.as_tensor().clone();
        self.store.insert(&full, var)?;
        Ok(out)
    }
}
