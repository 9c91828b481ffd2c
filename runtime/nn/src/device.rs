//! Which device the networks run on, from a user's spelling: `cpu`, `cuda` (GPU 0) or `cuda:N`.
//!
//! The device is a property of a process, never of a checkpoint: parameters are saved from any
//! device as plain safetensors and loaded onto whichever device the model was built on
//! ([`crate::ParamStore::load_from`] moves them). CUDA needs a build with the `cuda` feature;
//! without it `cuda` is refused with the command that builds it.

use candle_core::{Device, DeviceLocation};

/// The device `spec` names. Errors name the accepted spellings, or how to get CUDA.
pub fn parse(spec: &str) -> Result<Device, String> {
    let spec = spec.trim();
    if spec.eq_ignore_ascii_case("cpu") {
        return Ok(Device::Cpu);
    }
    let ordinal = match spec.to_ascii_lowercase().as_str() {
        "cuda" => 0,
        s => match s.strip_prefix("cuda:").map(str::parse::<usize>) {
            Some(Ok(n)) => n,
            _ => {
                return Err(format!(
                    "device `{spec}`: expected cpu, cuda or cuda:N (N the GPU's ordinal)"
                ))
            }
        },
    };
    cuda(ordinal)
}

/// CUDA GPU `ordinal`; without the `cuda` feature, the error that says how to build it.
#[cfg(feature = "cuda")]
pub fn cuda(ordinal: usize) -> Result<Device, String> {
    Device::new_cuda(ordinal).map_err(|e| {
        format!(
            "device cuda:{ordinal}: {e} (is a GPU with that ordinal visible, and its driver's \
             libcuda loadable? `nvidia-smi` lists them)"
        )
    })
}

/// CUDA GPU `ordinal`; without the `cuda` feature, the error that says how to build it.
#[cfg(not(feature = "cuda"))]
pub fn cuda(ordinal: usize) -> Result<Device, String> {
    Err(format!(
        "device cuda:{ordinal}: this build has no CUDA backend; build it with `cargo build \
         --release --features cuda` after `bash scripts/setup-cuda.sh` (README, \"On a GPU\")"
    ))
}

/// The spelling [`parse`] takes for `dev`: `cpu`, `cuda:N` (or `metal:N`).
pub fn label(dev: &Device) -> String {
    match dev.location() {
        DeviceLocation::Cpu => "cpu".into(),
        DeviceLocation::Cuda { gpu_id } => format!("cuda:{gpu_id}"),
        DeviceLocation::Metal { gpu_id } => format!("metal:{gpu_id}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cpu_parses_in_any_case_and_labels_back() {
        for s in ["cpu", "CPU", " cpu "] {
            let d = parse(s).unwrap();
            assert!(d.is_cpu());
            assert_eq!(label(&d), "cpu");
        }
    }

    #[test]
    fn malformed_devices_name_the_spellings() {
        for s in ["gpu", "cuda:", "cuda:x", "cuda:-1", "cuda0", ""] {
            let e = parse(s).unwrap_err();
            assert!(e.contains("expected cpu, cuda or cuda:N"), "{s}: {e}");
        }
    }

    #[cfg(not(feature = "cuda"))]
    #[test]
    fn cuda_without_the_feature_says_how_to_build_it() {
        for (s, n) in [("cuda", 0), ("cuda:1", 1), ("CUDA:0", 0)] {
            let e = parse(s).unwrap_err();
            assert!(e.starts_with(&format!("device cuda:{n}:")), "{e}");
            assert!(e.contains("--features cuda"), "{e}");
            assert!(e.contains("setup-cuda.sh"), "{e}");
        }
    }
}
