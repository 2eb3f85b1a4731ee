//! Elementary functions written so that loops over slices vectorise.
//!
//! `f32::exp` is a call into libm per element: a loop over a cost volume cannot be vectorised
//! through it, and the disparity softmax of the stereo network spent more time in `expf`
//! than in arithmetic. [`exp_f32`] is branch-free arithmetic on `f32` and `u32` only (range
//! reduction, a degree-6 polynomial, the exponent assembled from bits), so the compiler
//! inlines it and turns a loop of it into vector code. [`Element::fast_exp`](crate::tensor::Element::fast_exp)
//! (crate::tensor::Element::fast_exp) uses it for `f32`; `f64` — the gradient checks — keeps
//! libm's `exp`.

/// `eˣ` for `f32`, within 2 ulp of the correctly rounded value on `[−87.3, 88.3]`, without
/// branches or calls.
///
/// `x = n·ln 2 + r` with `n = round(x·log₂e)` and `|r| ≤ ln 2 / 2` (ln 2 split in a high part
/// exact in f32 and a low part, Cody–Waite), `eʳ ≈ 1 + r + r²·P(r)` (Cephes' `expf`
/// minimax coefficients), `eˣ = 2ⁿ·eʳ` with `2ⁿ` built in the exponent bits. Outside the
/// range: `x > 88.376` gives `+∞` (the true value overflows from 88.723, so 3.4e38-sized
/// results within that last 0.35 are `+∞` here), `x < −87.337` gives `0` (results that
/// would be subnormal flush to zero); NaN gives NaN.
#[inline(always)]
pub fn exp_f32(x: f32) -> f32 {
    const HI: f32 = 88.376_26;
    const LO: f32 = -87.336_55;
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4; // 0.693359375, 9 bits: n·LN2_HI is exact
    const LN2_LO: f32 = -2.121_944_4e-4;
    // 1.5·2²³: adding it rounds to an integer held in the low mantissa bits
    const ROUND: f32 = 12_582_912.0;
    let xc = x.clamp(LO, HI);
    let t = xc * LOG2E + ROUND;
    let n = t - ROUND;
    let r = (xc - n * LN2_HI) - n * LN2_LO;
    let mut p = 1.987_569_1e-4_f32;
    p = p * r + 1.398_2e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 0.166_666_65;
    p = p * r + 0.5;
    let er = p * (r * r) + r + 1.0;
    // t's bits are 0x4B40_0000 + n (|n| < 2²²): 2ⁿ has biased exponent n + 127
    let pow2 = f32::from_bits(t.to_bits().wrapping_sub(0x4B40_0000 - 127) << 23);
    let y = er * pow2;
    let y = if x > HI { f32::INFINITY } else { y };
    let y = if x < LO { 0.0 } else { y };
    if x.is_nan() { x } else { y }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Distance in units in the last place between two finite positive floats.
    fn ulps(a: f32, b: f32) -> u32 {
        a.to_bits().abs_diff(b.to_bits())
    }

    #[test]
    fn exp_f32_is_within_two_ulp_of_the_f64_value() {
        let mut worst = 0;
        let mut x = -87.3f32;
        while x < 88.3 {
            let want = (x as f64).exp() as f32;
            let got = exp_f32(x);
            worst = worst.max(ulps(got, want));
            x += 0.000_731;
        }
        assert!(worst <= 2, "exp_f32: {worst} ulp");
        for x in [0.0f32, 1e-30, -1e-30, 0.5, -0.5, 1.0, -1.0, 10.0, -10.0] {
            assert!(
                ulps(exp_f32(x), (x as f64).exp() as f32) <= 2,
                "exp_f32({x})"
            );
        }
        assert_eq!(exp_f32(0.0), 1.0);
    }

    #[test]
    fn exp_f32_saturates_and_propagates_nan() {
        assert_eq!(exp_f32(89.0), f32::INFINITY);
        assert_eq!(exp_f32(f32::INFINITY), f32::INFINITY);
        assert_eq!(exp_f32(-88.0), 0.0);
        assert_eq!(exp_f32(f32::NEG_INFINITY), 0.0);
        assert!(exp_f32(f32::NAN).is_nan());
    }
}
