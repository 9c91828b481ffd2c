//! The C library's inverse hyperbolic functions, and NumPy's vector norm. NumPy's `arcsinh`/`arccosh`/`arctanh` call these
//! on CPUs without AVX-512 (with it, NumPy uses its own SIMD code, a few ulps away), while Rust's
//! `f64::asinh` etc. are computed by other formulas; calling libm keeps observations and rewards
//! as close to dm_control's as the platform allows (tests: within 1e-14, mostly bitwise).

mod sys {
    unsafe extern "C" {
        pub safe fn asinh(x: f64) -> f64;
        pub safe fn acosh(x: f64) -> f64;
        pub safe fn atanh(x: f64) -> f64;
    }
}

pub fn asinh(x: f64) -> f64 {
    sys::asinh(x)
}
pub fn acosh(x: f64) -> f64 {
    sys::acosh(x)
}
pub fn atanh(x: f64) -> f64 {
    sys::atanh(x)
}

/// `np.linalg.norm` of a 1-D float64 vector: `sqrt(x.dot(x))`, where the dot is OpenBLAS's
/// `ddot`, which on x86-64 with FMA accumulates x0² then fma(x_i, x_i, acc) (checked equal to
/// NumPy 2.4.6 on 20 000 quaternion draws).
pub fn dot_norm(x: &[f64]) -> f64 {
    let Some((first, rest)) = x.split_first() else {
        return 0.0;
    };
    let mut sq = first * first;
    for v in rest {
        sq = v.mul_add(*v, sq);
    }
    sq.sqrt()
}

#[cfg(test)]
mod tests {
    #[test]
    fn close_to_std() {
        for x in [-3.0, -0.5, 0.0, 0.25, 2.0, 1e3] {
            assert!((super::asinh(x) - f64::asinh(x)).abs() <= 1e-14 * x.abs().max(1.0));
        }
        assert!((super::acosh(10.0) - f64::acosh(10.0)).abs() < 1e-14);
        assert!((super::atanh(0.3) - f64::atanh(0.3)).abs() < 1e-15);
        assert_eq!(super::dot_norm(&[3.0, 4.0]), 5.0);
        assert_eq!(super::dot_norm(&[]), 0.0);
    }
}
