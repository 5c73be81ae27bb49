//! The scalar type of the per-pixel loops: `f32` or `f64`, the dtype of the caller's arrays.

use crate::lanes::{Lanes, Portable};
use num_traits::Float;
use std::fmt::Debug;
use std::ops::{AddAssign, MulAssign, SubAssign};

/// A float the rasterizer can run in. Per-Gaussian projection always runs in `f64`
/// (it is O(N) and keeps tiny covariances invertible); blending runs in `Self`.
pub trait Real: Float + AddAssign + SubAssign + MulAssign + Default + Debug + Send + Sync + 'static {
    fn of(x: f64) -> Self;
    fn to64(self) -> f64;
    /// `exp(self)` for the blending loops: inline (no call, so no register spills) where a
    /// fast accurate version exists, `std` otherwise.
    fn exp_blend<M: MulAdd>(self, m: M) -> Self;
    /// The lanes of the blending loops inside their AVX2 + FMA builds.
    type Fast: Lanes<T = Self>;
}

/// How `a * b + c` is computed: fused where the CPU has FMA (the blending loops are
/// compiled twice and picked at run time), separately otherwise.
pub trait MulAdd: Copy + Default {
    fn madd<T: Real>(self, a: T, b: T, c: T) -> T;
}

/// One rounding, one instruction; only used inside `#[target_feature(enable = "fma")]` code.
#[derive(Clone, Copy, Debug, Default)]
pub struct Fused;
impl MulAdd for Fused {
    #[inline(always)]
    fn madd<T: Real>(self, a: T, b: T, c: T) -> T {
        a.mul_add(b, c)
    }
}

/// A multiply then an add, for CPUs without FMA.
#[derive(Clone, Copy, Debug, Default)]
pub struct Separate;
impl MulAdd for Separate {
    #[inline(always)]
    fn madd<T: Real>(self, a: T, b: T, c: T) -> T {
        a * b + c
    }
}

impl Real for f32 {
    #[cfg(target_arch = "x86_64")]
    type Fast = crate::lanes::F32x8;
    #[cfg(not(target_arch = "x86_64"))]
    type Fast = Portable<f32, Fused>;
    #[inline(always)]
    fn of(x: f64) -> Self {
        x as f32
    }
    #[inline(always)]
    fn to64(self) -> f64 {
        self as f64
    }
    /// Cody-Waite reduction `x = n ln2 + r`, |r| <= ln2 / 2, and the Cephes minimax
    /// polynomial for `e^r` (about 1 ulp), scaled by `2^n` through the exponent bits.
    #[inline(always)]
    fn exp_blend<M: MulAdd>(self, m: M) -> Self {
        const LN2_HI: f32 = 0.693_359_4;
        const LN2_LO: f32 = -2.121_944_4e-4;
        let x = self.clamp(-87.0, 88.0);
        // Round to nearest through the 1.5 * 2^23 shifter (no libm call).
        const SHIFT: f32 = 12_582_912.0;
        let n = m.madd(x, std::f32::consts::LOG2_E, SHIFT) - SHIFT;
        let r = m.madd(n, -LN2_LO, m.madd(n, -LN2_HI, x));
        let p = 1.987_569_1e-4_f32;
        let p = m.madd(p, r, 1.398_199_9e-3);
        let p = m.madd(p, r, 8.333_452e-3);
        let p = m.madd(p, r, 4.166_579_6e-2);
        let p = m.madd(p, r, 1.666_666_5e-1);
        let p = m.madd(p, r, 0.5);
        let y = m.madd(p, r * r, r) + 1.0;
        y * f32::from_bits(((n as i32 + 127) as u32) << 23)
    }
}

impl Real for f64 {
    type Fast = Portable<f64, Fused>;
    #[inline(always)]
    fn of(x: f64) -> Self {
        x
    }
    #[inline(always)]
    fn to64(self) -> f64 {
        self
    }
    #[inline(always)]
    fn exp_blend<M: MulAdd>(self, _: M) -> Self {
        self.exp()
    }
}

#[cfg(test)]
mod tests {
    use super::{Fused, Real, Separate};

    #[test]
    fn f32_exp_is_within_two_ulp_of_f64_exp() {
        let mut worst = 0.0f64;
        for i in 0..=200_000 {
            let x = -87.0 + 175.0 * i as f64 / 200_000.0;
            let x32 = x as f32;
            let exact = (x32 as f64).exp();
            for approx in [x32.exp_blend(Separate), x32.exp_blend(Fused)] {
                worst = worst.max(((approx as f64) - exact).abs() / exact);
            }
        }
        assert!(worst < 2.0 * f32::EPSILON as f64, "worst relative error {worst}");
    }
}
