//! The precision of a model's matrix products: its Linears and its convolutions.
//!
//! [`Precision::Bf16`] gives those products PyTorch autocast's numerics: both operands rounded
//! to bfloat16 (round to nearest even), each product of two bf16 values exact in f32, the sums
//! accumulated in f32 and the result kept in f32. Everything autocast keeps in f32 stays f32:
//! layer norm, the GRU gates, softmax and log-softmax, the KL, losses, reductions, the
//! optimiser's moments and the master weights (which are rounded per product, never stored
//! in bf16).
//!
//! The numbers are the same on every CPU. [`engine`] says what computes them: the f32 FMA
//! units on operands rounded first (the only engine written so far), which is what a CPU
//! without AMX or AVX512-BF16 runs. [`bf16_hardware`] says what the CPU offers; the AMX and
//! AVX512-BF16 kernels are not written yet.

use std::sync::OnceLock;

use serde::{Deserialize, Serialize};

/// The arithmetic of the matrix products. The default, `fp32`, is exact f32 throughout.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Precision {
    #[default]
    #[serde(rename = "fp32")]
    Fp32,
    #[serde(rename = "bf16")]
    Bf16,
}

impl Precision {
    /// The spelling in configs and on the command line: `fp32` or `bf16`.
    pub fn as_str(self) -> &'static str {
        match self {
            Precision::Fp32 => "fp32",
            Precision::Bf16 => "bf16",
        }
    }
}

impl std::fmt::Display for Precision {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for Precision {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.trim().to_ascii_lowercase().as_str() {
            "fp32" | "f32" => Ok(Precision::Fp32),
            "bf16" => Ok(Precision::Bf16),
            _ => Err(format!(
                "precision `{s}`: expected fp32 (exact f32) or bf16 (bfloat16 products, f32 sums)"
            )),
        }
    }
}

/// `x` rounded to the nearest bfloat16 (ties to even), as an f32 whose low 16 bits are zero.
/// Values beyond bf16's largest finite value become ±inf, NaN stays NaN, as in
/// `vcvtneps2bf16`; subnormals are rounded, not flushed (as torch's conversion does).
#[inline(always)]
pub fn round_bf16(x: f32) -> f32 {
    let b = x.to_bits();
    let rounded = b.wrapping_add(0x7FFF + ((b >> 16) & 1)) & 0xFFFF_0000;
    // A NaN whose payload sits in the low bits would round to inf: keep it a (quiet) NaN.
    let nan = (b | 0x0040_0000) & 0xFFFF_0000;
    f32::from_bits(if x.is_nan() { nan } else { rounded })
}

/// `dst[i] = round_bf16(src[i])`.
pub fn round_into(dst: &mut [f32], src: &[f32]) {
    assert_eq!(dst.len(), src.len(), "round_into: lengths differ");
    for (d, &s) in dst.iter_mut().zip(src) {
        *d = round_bf16(s);
    }
}

/// Rounds every value of `v` to bf16 in place.
pub fn round_in_place(v: &mut [f32]) {
    for x in v {
        *x = round_bf16(*x);
    }
}

/// The bf16 instructions this CPU and kernel offer.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Bf16Hardware {
    /// AMX tiles with bf16 (`amx-tile`, `amx-bf16`), and Linux granted this process the
    /// tile-data state (`arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA)`).
    pub amx: bool,
    /// `vdpbf16ps` (AVX512-BF16).
    pub avx512_bf16: bool,
}

impl std::fmt::Display for Bf16Hardware {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let yes = |b: bool| if b { "yes" } else { "no" };
        write!(
            f,
            "AMX {}, AVX512-BF16 {}",
            yes(self.amx),
            yes(self.avx512_bf16)
        )
    }
}

/// What this CPU offers for bf16 (detected once; asking for AMX's tile-data permission is
/// part of the detection).
pub fn bf16_hardware() -> Bf16Hardware {
    static HW: OnceLock<Bf16Hardware> = OnceLock::new();
    *HW.get_or_init(detect)
}

#[cfg(target_arch = "x86_64")]
fn detect() -> Bf16Hardware {
    use std::arch::x86_64::{__cpuid, __cpuid_count};
    let leaf7 = (__cpuid(0).eax >= 7).then(|| __cpuid_count(7, 0));
    let amx_cpu = leaf7.is_some_and(|l| l.edx & (1 << 22) != 0 && l.edx & (1 << 24) != 0);
    Bf16Hardware {
        amx: amx_cpu && request_tile_data(),
        avx512_bf16: std::arch::is_x86_feature_detected!("avx512bf16"),
    }
}

#[cfg(not(target_arch = "x86_64"))]
fn detect() -> Bf16Hardware {
    Bf16Hardware {
        amx: false,
        avx512_bf16: false,
    }
}

/// Asks Linux for the AMX tile-data state once per process; without it the first tile
/// instruction raises SIGILL. False where the kernel refuses (or is not Linux).
#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
fn request_tile_data() -> bool {
    extern "C" {
        fn syscall(number: i64, ...) -> i64;
    }
    const SYS_ARCH_PRCTL: i64 = 158;
    const ARCH_REQ_XCOMP_PERM: i64 = 0x1023;
    const XFEATURE_XTILEDATA: i64 = 18;
    // SAFETY: arch_prctl with ARCH_REQ_XCOMP_PERM only changes this process's permitted
    // xsave features; it reads no memory of ours.
    unsafe { syscall(SYS_ARCH_PRCTL, ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA) == 0 }
}

#[cfg(all(target_arch = "x86_64", not(target_os = "linux")))]
fn request_tile_data() -> bool {
    false
}

/// What computes products at `prec` in this build on this CPU, for logs and run records.
pub fn engine(prec: Precision) -> String {
    match prec {
        Precision::Fp32 => "fp32 products".into(),
        Precision::Bf16 => format!(
            "bf16 products on the f32 FMA units from rounded operands (the AMX and AVX512-BF16 \
             kernels are not written yet; this CPU: {})",
            bf16_hardware()
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rounding_is_to_nearest_even_and_keeps_specials() {
        // 1 + 2^-8 lies halfway between bf16 neighbours 1 and 1 + 2^-7: ties go to the even 1.
        assert_eq!(round_bf16(1.0 + 2f32.powi(-8)), 1.0);
        // (1 + 2^-7) + 2^-8 is halfway to 1 + 2^-6: ties go to the even 1 + 2^-6.
        assert_eq!(round_bf16(1.0 + 3.0 * 2f32.powi(-8)), 1.0 + 2f32.powi(-6));
        // Just above halfway rounds up.
        assert_eq!(
            round_bf16(1.0 + 2f32.powi(-8) + 2f32.powi(-20)),
            1.0 + 2f32.powi(-7)
        );
        assert_eq!(round_bf16(-3.0), -3.0);
        assert_eq!(round_bf16(0.0).to_bits(), 0);
        assert_eq!(round_bf16(-0.0).to_bits(), (-0.0f32).to_bits());
        assert_eq!(round_bf16(f32::INFINITY), f32::INFINITY);
        assert_eq!(round_bf16(f32::MAX), f32::INFINITY);
        assert!(round_bf16(f32::NAN).is_nan());
        assert!(round_bf16(f32::from_bits(0x7F80_0001)).is_nan());
        // Every result is a bf16 (low half zero) within half an ulp: 2^-8 of the binade's
        // lower end, so at most 2^-8 relative.
        let mut x = 0.3f32;
        for _ in 0..10_000 {
            x = (x * 1.618_034 + 0.1).fract() * 1e3 - 500.0;
            let r = round_bf16(x);
            assert_eq!(r.to_bits() & 0xFFFF, 0);
            assert!((r - x).abs() <= x.abs() * 2f32.powi(-8), "{x} -> {r}");
        }
    }

    #[test]
    fn precision_parses_its_spellings_and_names_them_when_wrong() {
        assert_eq!("bf16".parse::<Precision>(), Ok(Precision::Bf16));
        assert_eq!(" FP32".parse::<Precision>(), Ok(Precision::Fp32));
        let e = "fp16".parse::<Precision>().unwrap_err();
        assert!(
            e.contains("fp16") && e.contains("bf16") && e.contains("fp32"),
            "{e}"
        );
        assert_eq!(Precision::default(), Precision::Fp32);
    }
}
