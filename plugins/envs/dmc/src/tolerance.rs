//! `dm_control.utils.rewards.tolerance`, with every sigmoid, written from the formulas in the
//! task notes §2 (docs/task-notes.md). The arithmetic follows dm_control's order of operations
//! so that rewards match dm_control's to the last bit where libm agrees.

use std::f64::consts::PI;

/// The sigmoid that shapes the reward outside the bounds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Sigmoid {
    Gaussian,
    Hyperbolic,
    LongTail,
    Reciprocal,
    Cosine,
    Linear,
    Quadratic,
    TanhSquared,
}

impl Sigmoid {
    /// Parses dm_control's sigmoid names (`"gaussian"`, `"long_tail"`, ...).
    pub fn parse(name: &str) -> Result<Self, ToleranceError> {
        Ok(match name {
            "gaussian" => Self::Gaussian,
            "hyperbolic" => Self::Hyperbolic,
            "long_tail" => Self::LongTail,
            "reciprocal" => Self::Reciprocal,
            "cosine" => Self::Cosine,
            "linear" => Self::Linear,
            "quadratic" => Self::Quadratic,
            "tanh_squared" => Self::TanhSquared,
            _ => return Err(ToleranceError::UnknownSigmoid(name.to_string())),
        })
    }

    /// Sigmoids whose value at the margin may be 0 (they reach 0 at a finite distance).
    fn allows_zero(self) -> bool {
        matches!(self, Self::Cosine | Self::Linear | Self::Quadratic)
    }
}

/// Invalid arguments, as dm_control raises them (`ValueError`).
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum ToleranceError {
    #[error("tolerance: lower bound {lower} is above upper bound {upper}")]
    BadBounds { lower: f64, upper: f64 },
    #[error("tolerance: margin must be non-negative, got {0}")]
    NegativeMargin(f64),
    #[error("tolerance: value_at_margin {value} is out of range for sigmoid {sigmoid:?}")]
    BadValueAtMargin { value: f64, sigmoid: Sigmoid },
    #[error("tolerance: unknown sigmoid {0:?}")]
    UnknownSigmoid(String),
}

/// `_sigmoids(x, value_at_1, sigmoid)`: a function with S(0) = 1 and S(1) = `value_at_1`.
pub fn sigmoid(x: f64, value_at_1: f64, kind: Sigmoid) -> Result<f64, ToleranceError> {
    let ok = if kind.allows_zero() {
        (0.0..1.0).contains(&value_at_1)
    } else {
        value_at_1 > 0.0 && value_at_1 < 1.0
    };
    if !ok {
        return Err(ToleranceError::BadValueAtMargin {
            value: value_at_1,
            sigmoid: kind,
        });
    }
    let v = value_at_1;
    Ok(match kind {
        Sigmoid::Gaussian => {
            let scale = (-2.0 * v.ln()).sqrt();
            let xs = x * scale;
            (-0.5 * (xs * xs)).exp()
        }
        Sigmoid::Hyperbolic => {
            let scale = crate::libm::acosh(1.0 / v);
            1.0 / (x * scale).cosh()
        }
        Sigmoid::LongTail => {
            let scale = (1.0 / v - 1.0).sqrt();
            let xs = x * scale;
            1.0 / (xs * xs + 1.0)
        }
        Sigmoid::Reciprocal => {
            let scale = 1.0 / v - 1.0;
            1.0 / (x.abs() * scale + 1.0)
        }
        Sigmoid::Cosine => {
            let scale = (2.0 * v - 1.0).acos() / PI;
            let xs = x * scale;
            if xs.abs() < 1.0 {
                (1.0 + (PI * xs).cos()) / 2.0
            } else {
                0.0
            }
        }
        Sigmoid::Linear => {
            let scale = 1.0 - v;
            let xs = x * scale;
            if xs.abs() < 1.0 {
                1.0 - xs
            } else {
                0.0
            }
        }
        Sigmoid::Quadratic => {
            let scale = (1.0 - v).sqrt();
            let xs = x * scale;
            if xs.abs() < 1.0 {
                1.0 - xs * xs
            } else {
                0.0
            }
        }
        Sigmoid::TanhSquared => {
            let scale = crate::libm::atanh((1.0 - v).sqrt());
            let t = (x * scale).tanh();
            1.0 - t * t
        }
    })
}

/// `rewards.tolerance(x, bounds=(lower, upper), margin, sigmoid, value_at_margin)`:
/// 1 inside the bounds, `sigmoid(distance / margin)` outside (0 when `margin == 0`).
pub fn tolerance(
    x: f64,
    (lower, upper): (f64, f64),
    margin: f64,
    kind: Sigmoid,
    value_at_margin: f64,
) -> Result<f64, ToleranceError> {
    if lower > upper {
        return Err(ToleranceError::BadBounds { lower, upper });
    }
    if margin < 0.0 {
        return Err(ToleranceError::NegativeMargin(margin));
    }
    let in_bounds = lower <= x && x <= upper;
    if margin == 0.0 {
        return Ok(if in_bounds { 1.0 } else { 0.0 });
    }
    // dm_control evaluates the sigmoid (and so validates value_at_margin) even in bounds.
    let d = if x < lower { lower - x } else { x - upper } / margin;
    let s = sigmoid(d, value_at_margin, kind)?;
    Ok(if in_bounds { 1.0 } else { s })
}

/// dm_control's default `value_at_margin`.
pub const DEFAULT_VALUE_AT_MARGIN: f64 = 0.1;

#[cfg(test)]
mod tests {
    use super::*;

    fn tol(x: f64, kind: &str, v: f64) -> f64 {
        tolerance(x, (0.0, 0.0), 1.0, Sigmoid::parse(kind).unwrap(), v).unwrap()
    }

    /// The golden table of task notes §9 (bounds (0, 0), margin 1, v = 0.1), to the 11-12
    /// significant digits it is printed with.
    #[test]
    fn golden_table_v01() {
        let ds = [0.0, 0.25, 0.5, 1.0, 1.5, 2.0];
        let table: [(&str, [f64; 6]); 8] = [
            (
                "gaussian",
                [
                    1.0,
                    0.86596432336,
                    0.56234132519,
                    0.1,
                    0.0056234132519,
                    0.0001,
                ],
            ),
            (
                "hyperbolic",
                [
                    1.0,
                    0.773220646937,
                    0.426401432711,
                    0.1,
                    0.022442180669,
                    0.00502512562814,
                ],
            ),
            (
                "long_tail",
                [
                    1.0,
                    0.64,
                    0.307692307692,
                    0.1,
                    0.0470588235294,
                    0.027027027027,
                ],
            ),
            (
                "reciprocal",
                [
                    1.0,
                    0.307692307692,
                    0.181818181818,
                    0.1,
                    0.0689655172414,
                    0.0526315789474,
                ],
            ),
            (
                "cosine",
                [1.0, 0.905621092588, 0.658113883008, 0.1, 0.0, 0.0],
            ),
            ("linear", [1.0, 0.775, 0.55, 0.1, 0.0, 0.0]),
            ("quadratic", [1.0, 0.94375, 0.775, 0.1, 0.0, 0.0]),
            (
                "tanh_squared",
                [
                    1.0,
                    0.818794519513,
                    0.480506146704,
                    0.1,
                    0.016948538743,
                    0.00277008310249,
                ],
            ),
        ];
        for (name, want) in table {
            for (d, w) in ds.iter().zip(want) {
                for x in [*d, -*d] {
                    let got = tol(x, name, 0.1);
                    // The table prints 12 significant digits: compare relative to that.
                    let err = (got - w).abs() / w.abs().max(1e-300);
                    assert!(
                        err < 5e-11 || (w == 0.0 && got == 0.0),
                        "{name} d={x}: got {got:.15}, want {w}"
                    );
                }
            }
        }
    }

    #[test]
    fn golden_table_v0() {
        let cases: [(&str, [f64; 4]); 3] = [
            ("cosine", [0.853553390593, 0.5, 0.0, 0.0]),
            ("linear", [0.75, 0.5, 0.0, 0.0]),
            ("quadratic", [0.9375, 0.75, 0.0, 0.0]),
        ];
        for (name, want) in cases {
            for (d, w) in [0.25, 0.5, 1.0, 1.5].iter().zip(want) {
                let got = tol(*d, name, 0.0);
                assert!(
                    (got - w).abs() < 5e-12,
                    "{name} v=0 d={d}: got {got}, want {w}"
                );
            }
        }
    }

    #[test]
    fn value_at_margin_is_exact_and_in_bounds_is_one() {
        for name in [
            "gaussian",
            "hyperbolic",
            "long_tail",
            "reciprocal",
            "cosine",
            "linear",
            "quadratic",
            "tanh_squared",
        ] {
            let k = Sigmoid::parse(name).unwrap();
            let at = tolerance(3.0, (1.0, 2.0), 1.0, k, 0.3).unwrap();
            assert!((at - 0.3).abs() < 1e-12, "{name}: {at}");
            assert_eq!(tolerance(1.5, (1.0, 2.0), 1.0, k, 0.3).unwrap(), 1.0);
            assert_eq!(tolerance(1.0, (1.0, 2.0), 1.0, k, 0.3).unwrap(), 1.0);
        }
    }

    /// The task spot checks of task notes §9.
    #[test]
    fn task_spot_checks() {
        let inf = f64::INFINITY;
        let standing = tolerance(0.9, (1.2, inf), 0.6, Sigmoid::Gaussian, 0.1).unwrap();
        assert_eq!(standing, 0.5623413251903492);
        let mv = tolerance(0.25, (1.0, inf), 0.5, Sigmoid::Linear, 0.5).unwrap();
        assert_eq!(mv, 0.25);
        let spin = tolerance(2.5, (5.0, inf), 5.0, Sigmoid::Linear, 0.0).unwrap();
        assert_eq!(spin, 0.5);
        let upright = tolerance(0.0, (1.0, inf), 2.0, Sigmoid::Linear, 0.0).unwrap();
        assert_eq!(upright, 0.5);
        let jump = tolerance(0.3, (1.0, inf), 1.0, Sigmoid::Linear, 0.5).unwrap();
        assert!((jump - 0.65).abs() < 1e-15, "{jump}");
        let jaco = tolerance(0.10, (0.0, 0.05), 0.05, Sigmoid::Gaussian, 0.1).unwrap();
        assert!((jaco - 0.1).abs() < 1e-15, "{jaco}");
    }

    #[test]
    fn margin_zero_is_a_step() {
        let k = Sigmoid::Gaussian;
        assert_eq!(tolerance(0.5, (0.0, 1.0), 0.0, k, 0.1).unwrap(), 1.0);
        assert_eq!(tolerance(1.5, (0.0, 1.0), 0.0, k, 0.1).unwrap(), 0.0);
        // value_at_margin is ignored when margin == 0.
        assert_eq!(tolerance(1.5, (0.0, 1.0), 0.0, k, 7.0).unwrap(), 0.0);
    }

    #[test]
    fn bad_arguments_are_errors() {
        let k = Sigmoid::Gaussian;
        assert!(matches!(
            tolerance(0.0, (1.0, 0.0), 1.0, k, 0.1),
            Err(ToleranceError::BadBounds { .. })
        ));
        assert!(matches!(
            tolerance(0.0, (0.0, 1.0), -1.0, k, 0.1),
            Err(ToleranceError::NegativeMargin(_))
        ));
        for v in [0.0, 1.0, -0.1, 1.5] {
            assert!(
                tolerance(2.0, (0.0, 1.0), 1.0, k, v).is_err(),
                "gaussian v={v}"
            );
        }
        assert!(tolerance(2.0, (0.0, 1.0), 1.0, Sigmoid::Linear, 0.0).is_ok());
        assert!(tolerance(2.0, (0.0, 1.0), 1.0, Sigmoid::Linear, 1.0).is_err());
        assert!(matches!(
            Sigmoid::parse("logistic"),
            Err(ToleranceError::UnknownSigmoid(_))
        ));
    }
}
