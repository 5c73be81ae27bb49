//! Eight floats processed as one: the vector type of the blending loops.
//!
//! [`Lanes`] is the few operations the loops of [`crate::blend`] need. [`Portable`] is its
//! reference, one scalar per lane in any [`Real`] and either multiply-add; [`F32x8`] is the
//! same arithmetic in AVX2 + FMA registers, bit for bit: lane `i` of every operation is the
//! scalar operation of `Portable<f32, Fused>` on lane `i` (the tests check it, `exp`
//! included). Sums over lanes are taken in lane order in both.

#[cfg(test)]
use crate::real::Fused;
use crate::real::{MulAdd, Real};
use std::marker::PhantomData;

/// Lanes per vector.
pub const LANES: usize = 8;

/// A vector of [`LANES`] values of `T`, with a lane mask type.
pub trait Lanes: Copy {
    type T: Real;
    type Mask: Copy;
    fn splat(x: Self::T) -> Self;
    /// Lanes `0..LANES` of `s` (which must hold at least that many).
    fn load(s: &[Self::T]) -> Self;
    fn store(self, s: &mut [Self::T]);
    /// `0, 1, ..., LANES - 1`.
    fn ramp() -> Self;
    fn add(self, b: Self) -> Self;
    fn sub(self, b: Self) -> Self;
    fn mul(self, b: Self) -> Self;
    fn div(self, b: Self) -> Self;
    /// `self * b + c`, fused or not as the type says.
    fn madd(self, b: Self, c: Self) -> Self;
    fn min(self, b: Self) -> Self;
    /// `exp(self)`, as [`Real::exp_blend`] computes it.
    fn exp(self) -> Self;
    fn lt(self, b: Self) -> Self::Mask;
    fn ge(self, b: Self) -> Self::Mask;
    fn le(self, b: Self) -> Self::Mask;
    /// `if mask { a } else { b }`, lane by lane.
    fn select(mask: Self::Mask, a: Self, b: Self) -> Self;
    /// Sum of the lanes, lane 0 first.
    fn sum(self) -> Self::T;
    fn and(a: Self::Mask, b: Self::Mask) -> Self::Mask;
    /// `a && !b`.
    fn and_not(a: Self::Mask, b: Self::Mask) -> Self::Mask;
    /// Bit `i` set where lane `i` is.
    fn bits(m: Self::Mask) -> u8;
    /// The mask of the set bits of `b`.
    fn from_bits(b: u8) -> Self::Mask;
    /// The first `n` lanes.
    fn first(n: usize) -> Self::Mask;
}

/// One scalar per lane: the reference implementation, for any precision and CPU.
#[derive(Clone, Copy, Debug)]
pub struct Portable<T, M>(pub [T; LANES], PhantomData<M>);

impl<T: Real, M: MulAdd> Portable<T, M> {
    #[inline(always)]
    fn map(f: impl FnMut(usize) -> T) -> Self {
        Portable(std::array::from_fn(f), PhantomData)
    }
}

impl<T: Real, M: MulAdd> Lanes for Portable<T, M> {
    type T = T;
    type Mask = [bool; LANES];
    #[inline(always)]
    fn splat(x: T) -> Self {
        Self::map(|_| x)
    }
    #[inline(always)]
    fn load(s: &[T]) -> Self {
        Self::map(|i| s[i])
    }
    #[inline(always)]
    fn store(self, s: &mut [T]) {
        s[..LANES].copy_from_slice(&self.0);
    }
    #[inline(always)]
    fn ramp() -> Self {
        Self::map(|i| T::of(i as f64))
    }
    #[inline(always)]
    fn add(self, b: Self) -> Self {
        Self::map(|i| self.0[i] + b.0[i])
    }
    #[inline(always)]
    fn sub(self, b: Self) -> Self {
        Self::map(|i| self.0[i] - b.0[i])
    }
    #[inline(always)]
    fn mul(self, b: Self) -> Self {
        Self::map(|i| self.0[i] * b.0[i])
    }
    #[inline(always)]
    fn div(self, b: Self) -> Self {
        Self::map(|i| self.0[i] / b.0[i])
    }
    #[inline(always)]
    fn madd(self, b: Self, c: Self) -> Self {
        Self::map(|i| M::default().madd(self.0[i], b.0[i], c.0[i]))
    }
    #[inline(always)]
    fn min(self, b: Self) -> Self {
        Self::map(|i| self.0[i].min(b.0[i]))
    }
    #[inline(always)]
    fn exp(self) -> Self {
        Self::map(|i| self.0[i].exp_blend(M::default()))
    }
    #[inline(always)]
    fn lt(self, b: Self) -> [bool; LANES] {
        std::array::from_fn(|i| self.0[i] < b.0[i])
    }
    #[inline(always)]
    fn ge(self, b: Self) -> [bool; LANES] {
        std::array::from_fn(|i| self.0[i] >= b.0[i])
    }
    #[inline(always)]
    fn le(self, b: Self) -> [bool; LANES] {
        std::array::from_fn(|i| self.0[i] <= b.0[i])
    }
    #[inline(always)]
    fn select(m: [bool; LANES], a: Self, b: Self) -> Self {
        Self::map(|i| if m[i] { a.0[i] } else { b.0[i] })
    }
    #[inline(always)]
    fn sum(self) -> T {
        self.0.iter().fold(T::zero(), |acc, &x| acc + x)
    }
    #[inline(always)]
    fn and(a: [bool; LANES], b: [bool; LANES]) -> [bool; LANES] {
        std::array::from_fn(|i| a[i] && b[i])
    }
    #[inline(always)]
    fn and_not(a: [bool; LANES], b: [bool; LANES]) -> [bool; LANES] {
        std::array::from_fn(|i| a[i] && !b[i])
    }
    #[inline(always)]
    fn bits(m: [bool; LANES]) -> u8 {
        m.iter().enumerate().fold(0u8, |acc, (i, &b)| acc | (u8::from(b) << i))
    }
    #[inline(always)]
    fn from_bits(b: u8) -> [bool; LANES] {
        std::array::from_fn(|i| b >> i & 1 == 1)
    }
    #[inline(always)]
    fn first(n: usize) -> [bool; LANES] {
        std::array::from_fn(|i| i < n)
    }
}

/// Eight `f32` in an AVX register, computed as `Portable<f32, Fused>` computes them.
///
/// Its methods use AVX2 and FMA instructions: they may only run inside functions compiled
/// with `#[target_feature(enable = "avx2,fma")]` on a CPU that has both (they are inlined
/// into them), which is how [`crate::blend`] uses them.
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy, Debug)]
pub struct F32x8(std::arch::x86_64::__m256);

#[cfg(target_arch = "x86_64")]
mod avx {
    use super::{F32x8, Lanes, LANES};
    use std::arch::x86_64::*;

    // SAFETY (every block below): the intrinsics need AVX, AVX2 and FMA, which the callers'
    // `target_feature` guarantees (see `F32x8`); loads and stores touch `LANES` floats of a
    // slice checked to hold them.
    impl Lanes for F32x8 {
        type T = f32;
        type Mask = __m256;
        #[inline(always)]
        fn splat(x: f32) -> Self {
            unsafe { F32x8(_mm256_set1_ps(x)) }
        }
        #[inline(always)]
        fn load(s: &[f32]) -> Self {
            let s = &s[..LANES];
            unsafe { F32x8(_mm256_loadu_ps(s.as_ptr())) }
        }
        #[inline(always)]
        fn store(self, s: &mut [f32]) {
            let s = &mut s[..LANES];
            unsafe { _mm256_storeu_ps(s.as_mut_ptr(), self.0) }
        }
        #[inline(always)]
        fn ramp() -> Self {
            unsafe { F32x8(_mm256_setr_ps(0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0)) }
        }
        #[inline(always)]
        fn add(self, b: Self) -> Self {
            unsafe { F32x8(_mm256_add_ps(self.0, b.0)) }
        }
        #[inline(always)]
        fn sub(self, b: Self) -> Self {
            unsafe { F32x8(_mm256_sub_ps(self.0, b.0)) }
        }
        #[inline(always)]
        fn mul(self, b: Self) -> Self {
            unsafe { F32x8(_mm256_mul_ps(self.0, b.0)) }
        }
        #[inline(always)]
        fn div(self, b: Self) -> Self {
            unsafe { F32x8(_mm256_div_ps(self.0, b.0)) }
        }
        #[inline(always)]
        fn madd(self, b: Self, c: Self) -> Self {
            unsafe { F32x8(_mm256_fmadd_ps(self.0, b.0, c.0)) }
        }
        #[inline(always)]
        fn min(self, b: Self) -> Self {
            // f32::min returns the other operand when one is NaN; minps returns its second
            // operand when either is.
            unsafe {
                let m = _mm256_min_ps(b.0, self.0);
                F32x8(_mm256_blendv_ps(m, b.0, _mm256_cmp_ps::<_CMP_UNORD_Q>(self.0, self.0)))
            }
        }
        /// [`crate::real::Real::exp_blend`] of `f32`, instruction for instruction.
        #[inline(always)]
        fn exp(self) -> Self {
            unsafe {
                let s = |x: f32| _mm256_set1_ps(x);
                // As f32::clamp, NaN stays NaN: maxps and minps return their second operand then.
                let x = _mm256_min_ps(s(88.0), _mm256_max_ps(s(-87.0), self.0));
                let n = _mm256_sub_ps(_mm256_fmadd_ps(x, s(std::f32::consts::LOG2_E), s(12_582_912.0)), s(12_582_912.0));
                let r = _mm256_fmadd_ps(n, s(2.121_944_4e-4), _mm256_fmadd_ps(n, s(-0.693_359_4), x));
                let mut p = _mm256_fmadd_ps(s(1.987_569_1e-4), r, s(1.398_199_9e-3));
                p = _mm256_fmadd_ps(p, r, s(8.333_452e-3));
                p = _mm256_fmadd_ps(p, r, s(4.166_579_6e-2));
                p = _mm256_fmadd_ps(p, r, s(1.666_666_5e-1));
                p = _mm256_fmadd_ps(p, r, s(0.5));
                let y = _mm256_add_ps(_mm256_fmadd_ps(p, _mm256_mul_ps(r, r), r), s(1.0));
                let e = _mm256_slli_epi32::<23>(_mm256_add_epi32(_mm256_cvttps_epi32(n), _mm256_set1_epi32(127)));
                F32x8(_mm256_mul_ps(y, _mm256_castsi256_ps(e)))
            }
        }
        #[inline(always)]
        fn lt(self, b: Self) -> __m256 {
            unsafe { _mm256_cmp_ps::<_CMP_LT_OQ>(self.0, b.0) }
        }
        #[inline(always)]
        fn ge(self, b: Self) -> __m256 {
            unsafe { _mm256_cmp_ps::<_CMP_GE_OQ>(self.0, b.0) }
        }
        #[inline(always)]
        fn le(self, b: Self) -> __m256 {
            unsafe { _mm256_cmp_ps::<_CMP_LE_OQ>(self.0, b.0) }
        }
        #[inline(always)]
        fn select(m: __m256, a: Self, b: Self) -> Self {
            unsafe { F32x8(_mm256_blendv_ps(b.0, a.0, m)) }
        }
        #[inline(always)]
        fn sum(self) -> f32 {
            let mut v = [0.0f32; LANES];
            self.store(&mut v);
            v.iter().fold(0.0, |acc, &x| acc + x)
        }
        #[inline(always)]
        fn and(a: __m256, b: __m256) -> __m256 {
            unsafe { _mm256_and_ps(a, b) }
        }
        #[inline(always)]
        fn and_not(a: __m256, b: __m256) -> __m256 {
            unsafe { _mm256_andnot_ps(b, a) }
        }
        #[inline(always)]
        fn bits(m: __m256) -> u8 {
            unsafe { _mm256_movemask_ps(m) as u8 }
        }
        #[inline(always)]
        fn from_bits(b: u8) -> __m256 {
            unsafe {
                let bit = _mm256_setr_epi32(1, 2, 4, 8, 16, 32, 64, 128);
                _mm256_castsi256_ps(_mm256_cmpeq_epi32(_mm256_and_si256(_mm256_set1_epi32(i32::from(b)), bit), bit))
            }
        }
        #[inline(always)]
        fn first(n: usize) -> __m256 {
            unsafe {
                let lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
                _mm256_castsi256_ps(_mm256_cmpgt_epi32(_mm256_set1_epi32(n.min(LANES) as i32), lane))
            }
        }
    }
}

#[cfg(all(test, target_arch = "x86_64"))]
mod tests {
    use super::*;

    /// Every operation of `F32x8`, lane by lane, equals `Portable<f32, Fused>` bit for bit.
    #[target_feature(enable = "avx2,fma")]
    fn compare_all() {
        type P = Portable<f32, Fused>;
        let mut rng = crate::synthetic::SplitMix::new(5);
        let mut vals: Vec<f32> = (0..4000).map(|_| rng.uniform(-120.0, 120.0) as f32).collect();
        vals.extend([0.0, -0.0, 87.5, -87.5, 1e-30, -1e-30, f32::NAN, 1.0, 0.99, 1.0 / 255.0]);
        let same = |what: &str, p: P, v: F32x8| {
            let mut got = [0.0f32; LANES];
            v.store(&mut got);
            for (i, (x, y)) in p.0.iter().zip(&got).enumerate() {
                assert!(x.to_bits() == y.to_bits() || (x.is_nan() && y.is_nan()), "{what} lane {i}: {x} vs {y}");
            }
        };
        for w in vals.windows(3 * LANES).step_by(LANES) {
            let (a, b, c) = (&w[..LANES], &w[LANES..2 * LANES], &w[2 * LANES..]);
            let (pa, pb, pc) = (P::load(a), P::load(b), P::load(c));
            let (va, vb, vc) = (F32x8::load(a), F32x8::load(b), F32x8::load(c));
            same("add", pa.add(pb), va.add(vb));
            same("sub", pa.sub(pb), va.sub(vb));
            same("mul", pa.mul(pb), va.mul(vb));
            same("div", pa.div(pb), va.div(vb));
            same("madd", pa.madd(pb, pc), va.madd(vb, vc));
            same("min", pa.min(pb), va.min(vb));
            same("exp", pa.exp(), va.exp());
            same("exp(-x/20)", pa.mul(P::splat(-0.05)).exp(), va.mul(F32x8::splat(-0.05)).exp());
            for (name, pm, vm) in [("lt", pa.lt(pb), va.lt(vb)), ("ge", pa.ge(pb), va.ge(vb)), ("le", pa.le(pb), va.le(vb))] {
                assert_eq!(P::bits(pm), F32x8::bits(vm), "{name}");
                same(name, P::select(pm, pa, pc), F32x8::select(vm, va, vc));
            }
            assert_eq!(pa.sum().to_bits(), va.sum().to_bits());
        }
        for b in 0..=255u8 {
            assert_eq!(F32x8::bits(F32x8::from_bits(b)), b);
            assert_eq!(P::bits(P::from_bits(b)), b);
            let (x, y) = (F32x8::from_bits(b), F32x8::from_bits(b.rotate_left(3)));
            assert_eq!(F32x8::bits(F32x8::and(x, y)), b & b.rotate_left(3));
            assert_eq!(F32x8::bits(F32x8::and_not(x, y)), b & !b.rotate_left(3));
        }
        for n in 0..=LANES + 2 {
            assert_eq!(F32x8::bits(F32x8::first(n)), P::bits(P::first(n)));
        }
        same("ramp", P::ramp(), F32x8::ramp());
    }

    #[test]
    fn f32x8_equals_the_portable_lanes_bit_for_bit() {
        if !(std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")) {
            eprintln!("skipped: this CPU has no AVX2 + FMA");
            return;
        }
        // SAFETY: the CPU has AVX2 and FMA, checked just above.
        unsafe { compare_all() }
    }
}
