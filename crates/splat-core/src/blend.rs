//! Front-to-back alpha blending of C channels over one band of tiles (paper eq. 4), and
//! its exact reverse pass.
//!
//! Each tile walks its depth-sorted list once, Gaussian by Gaussian, and visits only the
//! pixels of the Gaussian's ellipse inside the tile, row by row; every pixel keeps its own
//! transmittance, so the result equals the per-pixel definition of the renderer contract:
//! `a = min(o exp(-sigma), 0.99)` used iff `o exp(-sigma) >= 1/255`; stop before a Gaussian
//! if `T (1 - a) < 1e-4`; `C = sum a_i T_i f_i + T_final bg`, `alpha = 1 - T_final`,
//! `depth = sum a_i T_i z_i`.
//!
//! The forward pass records, for every (tile, Gaussian) pair, the pixels it blended and their
//! `exp(-sigma)`; the reverse pass walks those records back to front, rebuilding
//! `T_i = T_{i+1} / (1 - a_i)` (well conditioned: `1 - a >= 0.01`) without evaluating any
//! pixel again, and writes one partial gradient per pair; [`crate::backward`] reduces them
//! per Gaussian in a fixed order.
//!
//! The Gaussians of each tile list are stored packed, one [`Splat`] and one feature row per
//! (tile, Gaussian) pair in list order, so the loops stream through memory instead of
//! waiting on a cache miss per pair.

use crate::project::ALPHA_MIN;
use crate::real::{MulAdd, Real, Separate};
use crate::tiles::{Rect, TileBins, TILE};

/// Blending stops before a Gaussian that would take the transmittance below this.
pub const T_MIN: f64 = 1e-4;
/// Largest alpha a single Gaussian may have.
pub const ALPHA_MAX: f64 = 0.99;

/// A projected Gaussian in the blending precision.
#[derive(Clone, Copy, Debug, Default)]
pub struct Splat<T> {
    pub u: T,
    pub v: T,
    pub conic: [T; 3],
    pub opacity: T,
    /// Pixels with `sigma > sigma_max` cannot reach 1/255: the row spans come from it, and
    /// the exact alpha test decides inside them.
    pub sigma_max: T,
    pub z: T,
    /// `1 / conic[0]`, for the row spans.
    pub inv_conic_a: T,
    /// Pixel rectangle `[x0, x1) x [y0, y1)` of the bounding box, clipped to the image.
    pub rect: Rect,
}

/// Per-pair partial gradient layout: u, v, conic (3), opacity, z, then the C channels.
pub const PAIR_HEAD: usize = 7;

/// What one image's blending reads.
pub struct FrameView<'a, T> {
    pub bins: &'a TileBins,
    /// One splat per (tile, Gaussian) pair, in `bins.entries` order.
    pub pairs: &'a [Splat<T>],
    /// (pairs, C) row-major features, in the same order.
    pub pair_features: &'a [T],
    pub channels: usize,
    pub background: &'a [T],
    pub width: usize,
    pub height: usize,
}

/// A pixel a Gaussian blended into: its index inside the tile and `exp(-sigma)` there.
#[derive(Clone, Copy, Debug, Default)]
pub struct Record<T> {
    pub e: T,
    pub pixel: u8,
}

/// The blends of one band, grouped by pair: pair `j` of the band (in `entries` order) owns
/// `items[offsets[j]..offsets[j + 1]]`.
#[derive(Clone, Debug, Default)]
pub struct BandRecords<T> {
    pub offsets: Vec<u32>,
    pub items: Vec<Record<T>>,
    /// Pixels the band's Gaussians visited (inside their row spans), blended or not: the
    /// forward pass's Gaussian-pixel evaluations, for cost per evaluation.
    pub visited: usize,
}

/// Mutable outputs of one band (tile row `ty`): rows `ty*TILE ..` of each image-sized array.
pub struct BandOut<'a, T> {
    pub features: &'a mut [T],
    pub alpha: &'a mut [T],
    pub depth: &'a mut [T],
    /// Final transmittance per pixel, kept for the backward pass.
    pub transmittance: &'a mut [T],
    /// Filled with this band's blends, for the backward pass.
    pub records: &'a mut BandRecords<T>,
}

/// The columns of row `py` (within `r`) whose pixel centres can satisfy
/// `sigma <= sigma_max`: the exact chord of the ellipse, widened by a small margin so that
/// every pixel the exact alpha test accepts in precision `T` is visited.
#[inline(always)]
fn row_span<T: Real>(s: &Splat<T>, r: &Rect, py: usize) -> (usize, usize) {
    let (a, b, c, tau) = (s.conic[0].to64(), s.conic[1].to64(), s.conic[2].to64(), s.sigma_max.to64());
    let dy = py as f64 + 0.5 - s.v.to64();
    // 0.5 a dx^2 + (b dy) dx + (0.5 c dy^2 - tau) <= 0.
    let disc = (b * dy) * (b * dy) - a * (c * dy * dy - 2.0 * tau);
    if disc < 0.0 {
        return (0, 0);
    }
    let inv_a = s.inv_conic_a.to64();
    let root = disc.sqrt() * inv_a;
    let margin = 1e-3 + 1e-5 * root;
    let centre = s.u.to64() - b * dy * inv_a - 0.5;
    // Columns px with lo <= px <= hi, clipped to r; `as` truncates toward zero, so shift
    // by the rect origin (>= 0 after clipping) before converting.
    let lo = (centre - root - margin).max(r.x0 as f64);
    let hi = (centre + root + margin).min(r.x1 as f64 - 0.5);
    if hi < lo {
        return (0, 0);
    }
    let x0 = lo as usize + usize::from(lo.fract() > 0.0);
    let x1 = hi as usize + 1;
    (x0, x1.max(x0))
}

/// One row of a Gaussian's footprint in a tile: local pixel indices `lo..hi`, the offset
/// `dx` of the first pixel centre from the mean, and `sigma(dx) = (ha dx + bdy) dx + cdy`.
struct Row<T> {
    lo: usize,
    hi: usize,
    dx: T,
    ha: T,
    bdy: T,
    cdy: T,
}

#[inline(always)]
fn row<T: Real>(s: &Splat<T>, r: &Rect, tile: &Rect, py: usize) -> Option<Row<T>> {
    let (x0, x1) = row_span(s, r, py);
    if x0 >= x1 {
        return None;
    }
    let half = T::of(0.5);
    let dy = T::of(py as f64 + 0.5) - s.v;
    let base = (py - tile.y0) * TILE - tile.x0;
    Some(Row {
        lo: base + x0,
        hi: base + x1,
        dx: T::of(x0 as f64 + 0.5) - s.u,
        ha: half * s.conic[0],
        bdy: s.conic[1] * dy,
        cdy: half * s.conic[2] * dy * dy,
    })
}

/// Channel count known at compile time for the common cases (so the per-pixel channel
/// loops unroll), at run time otherwise.
trait Channels: Copy {
    fn n(self) -> usize;
}
#[derive(Clone, Copy)]
struct Fixed<const N: usize>;
impl<const N: usize> Channels for Fixed<N> {
    #[inline(always)]
    fn n(self) -> usize {
        N
    }
}
#[derive(Clone, Copy)]
struct Dynamic(usize);
impl Channels for Dynamic {
    #[inline(always)]
    fn n(self) -> usize {
        self.0
    }
}

macro_rules! dispatch_channels {
    ($c:expr, $f:ident($($arg:expr),*)) => {
        match $c {
            1 => $f($($arg,)* Fixed::<1>),
            2 => $f($($arg,)* Fixed::<2>),
            3 => $f($($arg,)* Fixed::<3>),
            4 => $f($($arg,)* Fixed::<4>),
            6 => $f($($arg,)* Fixed::<6>),
            8 => $f($($arg,)* Fixed::<8>),
            16 => $f($($arg,)* Fixed::<16>),
            c => $f($($arg,)* Dynamic(c)),
        }
    };
}

fn tile_pixels(rect: &Rect) -> usize {
    (rect.x1 - rect.x0) * (rect.y1 - rect.y0)
}

/// True when the FMA builds of the loops can run on this CPU.
fn has_fma() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("fma") && std::is_x86_feature_detected!("avx2")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Blends the tiles of band `ty`.
pub fn forward_band<T: Real>(frame: &FrameView<T>, ty: usize, out: BandOut<T>) {
    #[cfg(target_arch = "x86_64")]
    if has_fma() {
        // SAFETY: the CPU supports AVX2 and FMA, checked just above.
        return unsafe { fma::forward_band(frame, ty, out) };
    }
    forward_band_m(frame, ty, out, Separate)
}

/// The loops compiled with AVX2 and FMA enabled (everything below is inlined into them).
#[cfg(target_arch = "x86_64")]
mod fma {
    use super::*;
    use crate::real::Fused;

    #[target_feature(enable = "avx2,fma")]
    pub fn forward_band<T: Real>(frame: &FrameView<T>, ty: usize, out: BandOut<T>) {
        forward_band_m(frame, ty, out, Fused)
    }

    #[target_feature(enable = "avx2,fma")]
    pub fn backward_band<T: Real>(frame: &FrameView<T>, ty: usize, grad: BandGrad<T>, partials: &mut [T]) {
        backward_band_m(frame, ty, grad, partials, Fused)
    }
}

#[inline(always)]
fn forward_band_m<T: Real, M: MulAdd>(frame: &FrameView<T>, ty: usize, out: BandOut<T>, m: M) {
    dispatch_channels!(frame.channels, forward_band_c(frame, ty, out, m))
}

#[inline(always)]
fn forward_band_c<T: Real, M: MulAdd, C: Channels>(frame: &FrameView<T>, ty: usize, out: BandOut<T>, m: M, ch: C) {
    let c = ch.n();
    let bins = frame.bins;
    let (alpha_min, alpha_max, t_min) = (T::of(ALPHA_MIN), T::of(ALPHA_MAX), T::of(T_MIN));
    let mut trans = [T::one(); TILE * TILE];
    let mut depth = [T::zero(); TILE * TILE];
    let mut stop = [0u32; TILE * TILE];
    let mut acc = vec![T::zero(); TILE * TILE * c];
    let band_first_pair = bins.offsets[ty * bins.tiles_x];
    let band_pairs = bins.offsets[(ty + 1) * bins.tiles_x] - band_first_pair;
    let records = out.records;
    records.offsets.clear();
    records.offsets.resize(band_pairs + 1, 0);
    records.items.clear();
    records.visited = 0;
    // A Gaussian of the QGFS scenes blends ~10 pixels per tile it touches.
    records.items.reserve(band_pairs * 16);
    for tx in 0..bins.tiles_x {
        let tile = ty * bins.tiles_x + tx;
        let rect = bins.tile_rect(tile, frame.width, frame.height);
        let (first, end) = (bins.offsets[tile], bins.offsets[tile + 1]);
        let list_len = (end - first) as u32;
        let pair0 = first - band_first_pair;
        trans.fill(T::one());
        depth.fill(T::zero());
        stop.fill(list_len);
        acc.fill(T::zero());
        let mut active = tile_pixels(&rect);
        let splats = &frame.pairs[first..end];
        let features = frame.pair_features[first * c..end * c].chunks_exact(c);
        let mut processed = 0;
        for (k, (s, f)) in splats.iter().zip(features).enumerate() {
            records.offsets[pair0 + k] = records.items.len() as u32;
            processed = k + 1;
            let r = s.rect.intersect(&rect);
            for py in r.y0..r.y1 {
                let Some(rw) = row(s, &r, &rect, py) else { continue };
                records.visited += rw.hi - rw.lo;
                let mut dx = rw.dx;
                let pixels = trans[rw.lo..rw.hi]
                    .iter_mut()
                    .zip(&mut stop[rw.lo..rw.hi])
                    .zip(&mut depth[rw.lo..rw.hi])
                    .zip(acc[rw.lo * c..rw.hi * c].chunks_exact_mut(c));
                for (p, (((t, st), d), a_px)) in (rw.lo..rw.hi).zip(pixels) {
                    let x = dx;
                    dx += T::one();
                    if *st != list_len {
                        continue;
                    }
                    let sigma = m.madd(m.madd(rw.ha, x, rw.bdy), x, rw.cdy);
                    let e = (-sigma).exp_blend(m);
                    let a_raw = s.opacity * e;
                    if a_raw < alpha_min {
                        continue;
                    }
                    let a = a_raw.min(alpha_max);
                    let t_next = *t * (T::one() - a);
                    if t_next < t_min {
                        *st = k as u32;
                        active -= 1;
                        continue;
                    }
                    let w = a * *t;
                    for (o, &fi) in a_px.iter_mut().zip(f) {
                        *o = m.madd(w, fi, *o);
                    }
                    *d = m.madd(w, s.z, *d);
                    *t = t_next;
                    records.items.push(Record { e, pixel: p as u8 });
                }
            }
            if active == 0 {
                break;
            }
        }
        // Pairs after an early exit blended nothing.
        let len = records.items.len() as u32;
        for o in &mut records.offsets[pair0 + processed..=pair0 + (end - first)] {
            *o = len;
        }
        let w = frame.width;
        for py in rect.y0..rect.y1 {
            for px in rect.x0..rect.x1 {
                let p = (py - rect.y0) * TILE + px - rect.x0;
                let o = (py - ty * TILE) * w + px;
                let t = trans[p];
                for ch in 0..c {
                    out.features[o * c + ch] = acc[p * c + ch] + t * frame.background[ch];
                }
                out.alpha[o] = T::one() - t;
                out.depth[o] = depth[p];
                out.transmittance[o] = t;
            }
        }
    }
}

/// Upstream gradients and saved forward state of one band.
pub struct BandGrad<'a, T> {
    pub features: &'a [T],
    pub alpha: &'a [T],
    pub depth: &'a [T],
    pub transmittance: &'a [T],
    pub records: &'a BandRecords<T>,
}

/// Reverse pass of band `ty`; `partials` holds `(PAIR_HEAD + C)` values for every pair of
/// the band's tiles, starting at the band's first pair, and must come in zeroed.
pub fn backward_band<T: Real>(frame: &FrameView<T>, ty: usize, grad: BandGrad<T>, partials: &mut [T]) {
    #[cfg(target_arch = "x86_64")]
    if has_fma() {
        // SAFETY: the CPU supports AVX2 and FMA, checked just above.
        return unsafe { fma::backward_band(frame, ty, grad, partials) };
    }
    backward_band_m(frame, ty, grad, partials, Separate)
}

#[inline(always)]
fn backward_band_m<T: Real, M: MulAdd>(frame: &FrameView<T>, ty: usize, grad: BandGrad<T>, partials: &mut [T], m: M) {
    dispatch_channels!(frame.channels, backward_band_c(frame, ty, grad, partials, m))
}

#[inline(always)]
fn backward_band_c<T: Real, M: MulAdd, C: Channels>(frame: &FrameView<T>, ty: usize, grad: BandGrad<T>, partials: &mut [T], m: M, ch: C) {
    let c = ch.n();
    let stride = PAIR_HEAD + c;
    let bins = frame.bins;
    let alpha_max = T::of(ALPHA_MAX);
    let half = T::of(0.5);
    let band_first_pair = bins.offsets[ty * bins.tiles_x];
    let mut trans = [T::zero(); TILE * TILE];
    let mut suffix = [T::zero(); TILE * TILE];
    let mut g_out = vec![T::zero(); TILE * TILE * c];
    let mut g_depth = [T::zero(); TILE * TILE];
    let mut g_feat = vec![T::zero(); c];
    let records = grad.records;
    let w = frame.width;
    for tx in 0..bins.tiles_x {
        let tile = ty * bins.tiles_x + tx;
        let rect = bins.tile_rect(tile, frame.width, frame.height);
        let (first, end) = (bins.offsets[tile], bins.offsets[tile + 1]);
        for py in rect.y0..rect.y1 {
            for px in rect.x0..rect.x1 {
                let p = (py - rect.y0) * TILE + px - rect.x0;
                let o = (py - ty * TILE) * w + px;
                let t = grad.transmittance[o];
                let go = &grad.features[o * c..(o + 1) * c];
                // d out / d T_final = bg (features) and -1 (alpha).
                let s = go.iter().zip(frame.background).fold(-grad.alpha[o], |acc, (&g, &bg)| acc + g * bg);
                trans[p] = t;
                suffix[p] = t * s;
                g_out[p * c..(p + 1) * c].copy_from_slice(go);
                g_depth[p] = grad.depth[o];
            }
        }
        let (x_base, y_base) = (rect.x0 as f64 + 0.5, rect.y0 as f64 + 0.5);
        for pair in (first..end).rev() {
            let j = pair - band_first_pair;
            let blends = &records.items[records.offsets[j] as usize..records.offsets[j + 1] as usize];
            if blends.is_empty() {
                continue;
            }
            let s = &frame.pairs[pair];
            let f = &frame.pair_features[pair * c..(pair + 1) * c];
            let (mut gu, mut gv, mut ga, mut gb, mut gc, mut gop, mut gz) =
                (T::zero(), T::zero(), T::zero(), T::zero(), T::zero(), T::zero(), T::zero());
            g_feat.fill(T::zero());
            for rec in blends {
                let p = rec.pixel as usize;
                let x = T::of(x_base + (p % TILE) as f64) - s.u;
                let dy = T::of(y_base + (p / TILE) as f64) - s.v;
                let e = rec.e;
                let a_raw = s.opacity * e;
                let a = a_raw.min(alpha_max);
                let inv_one_minus = T::one() / (T::one() - a);
                let t = trans[p] * inv_one_minus;
                let w = a * t;
                let gop_pix = &g_out[p * c..(p + 1) * c];
                let mut dot = g_depth[p] * s.z;
                for ((gf, &go_c), &f_c) in g_feat.iter_mut().zip(gop_pix).zip(f) {
                    dot = m.madd(go_c, f_c, dot);
                    *gf = m.madd(w, go_c, *gf);
                }
                gz = m.madd(w, g_depth[p], gz);
                let g_alpha = t * dot - suffix[p] * inv_one_minus;
                suffix[p] = m.madd(w, dot, suffix[p]);
                trans[p] = t;
                if a_raw <= alpha_max {
                    gop = m.madd(g_alpha, e, gop);
                    let g_sigma = -g_alpha * a_raw;
                    ga += g_sigma * half * x * x;
                    gc += g_sigma * half * dy * dy;
                    gb += g_sigma * x * dy;
                    // d sigma / d u = -(A dx + B dy), d sigma / d v = -(B dx + C dy).
                    gu -= g_sigma * m.madd(s.conic[0], x, s.conic[1] * dy);
                    gv -= g_sigma * m.madd(s.conic[1], x, s.conic[2] * dy);
                }
            }
            let at = (pair - band_first_pair) * stride;
            let dst = &mut partials[at..at + stride];
            dst[..PAIR_HEAD].copy_from_slice(&[gu, gv, ga, gb, gc, gop, gz]);
            dst[PAIR_HEAD..].copy_from_slice(&g_feat);
        }
    }
}
