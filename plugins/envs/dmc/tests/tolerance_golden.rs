//! `rewards.tolerance` against dm_control's own outputs at full precision (fixture
//! `tolerance.json`, written by scripts/record_dmc_fixture.py): every sigmoid, four values at the
//! margin, three bound/margin settings, points inside, at and beyond the bounds.
//!
//! Compared to an absolute 1e-14 (values lie in [0, 1]; `1 - tanh²` cancels), and most are
//! bitwise equal (1067 of 1134 on the development machine): on AVX-512 CPUs NumPy evaluates `exp`,
//! `log`, `arccosh`, `cosh`, ... with its own SIMD (SVML) code, which can be a few ulps away from
//! glibc's, which this port uses (and NumPy too, on CPUs without AVX-512).

use reverie_env_dmc::tolerance::{tolerance, Sigmoid};

#[test]
fn tolerance_equals_dm_control() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/tolerance.json");
    let cases: Vec<serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    assert!(cases.len() > 1000);
    let num = |v: &serde_json::Value| match v.as_str() {
        Some("inf") => f64::INFINITY,
        _ => v.as_f64().unwrap(),
    };
    let mut bitwise = 0;
    for c in &cases {
        let c = c.as_array().unwrap();
        let sig = Sigmoid::parse(c[0].as_str().unwrap()).unwrap();
        let (v, lo, hi, margin, x, want) = (
            num(&c[1]),
            num(&c[2]),
            num(&c[3]),
            num(&c[4]),
            num(&c[5]),
            num(&c[6]),
        );
        let got = tolerance(x, (lo, hi), margin, sig, v).unwrap();
        bitwise += (got.to_bits() == want.to_bits()) as usize;
        assert!(
            got == want || (got - want).abs() <= 1e-14,
            "{sig:?} v={v} bounds=({lo},{hi}) margin={margin} x={x}: {got:e} vs dm_control {want:e}"
        );
    }
    eprintln!(
        "{bitwise} of {} cases bitwise equal, the rest within 1e-14",
        cases.len()
    );
    assert!(
        bitwise * 10 >= cases.len() * 9,
        "only {bitwise} of {} bitwise",
        cases.len()
    );
}
