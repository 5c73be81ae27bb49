//! Front-to-back alpha blending of C channels over one band of tiles (paper eq. 4), and
//! its exact reverse pass.
//!
//! Each tile walks its depth-sorted list once, Gaussian by Gaussian, and visits only the
//! pixels of the Gaussian's bounding box inside the tile; every pixel keeps its own
//! transmittance, so the result equals the per-pixel definition of the renderer contract:
//! `a = min(o exp(-sigma), 0.99)` used iff `o exp(-sigma) >= 1/255`; stop before a Gaussian
//! if `T (1 - a) < 1e-4`; `C = sum a_i T_i f_i + T_final bg`, `alpha = 1 - T_final`,
//! `depth = sum a_i T_i z_i`.
//!
//! The reverse pass walks the same lists back to front, rebuilding `T_i = T_{i+1} / (1 - a_i)`
//! (well conditioned: `1 - a >= 0.01`), and writes one partial gradient per (tile, Gaussian)
//! pair; [`crate::backward`] reduces them per Gaussian in a fixed order.

use crate::project::ALPHA_MIN;
use crate::real::Real;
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
    /// Prefilter: pixels with `sigma > sigma_max` cannot reach 1/255 (checked exactly after).
    pub sigma_max: T,
    pub z: T,
}

/// Per-pair partial gradient layout: u, v, conic (3), opacity, z, then the C channels.
pub const PAIR_HEAD: usize = 7;

/// What one image's blending reads.
pub struct FrameView<'a, T> {
    pub splats: &'a [Splat<T>],
    pub bins: &'a TileBins,
    /// (N, C) row-major features of this image's Gaussians.
    pub features: &'a [T],
    pub channels: usize,
    pub background: &'a [T],
    pub width: usize,
    pub height: usize,
}

/// Mutable outputs of one band (tile row `ty`): rows `ty*TILE ..` of each image-sized array.
pub struct BandOut<'a, T> {
    pub features: &'a mut [T],
    pub alpha: &'a mut [T],
    pub depth: &'a mut [T],
    /// Final transmittance per pixel, kept for the backward pass.
    pub transmittance: &'a mut [T],
    /// Per pixel, the tile-list position of the Gaussian it stopped before (list length if none).
    pub stop: &'a mut [u32],
}

#[inline(always)]
fn sigma_at<T: Real>(s: &Splat<T>, dx: T, dy: T) -> T {
    let half = T::of(0.5);
    half * (s.conic[0] * dx * dx + s.conic[2] * dy * dy) + s.conic[1] * dx * dy
}

fn tile_pixels(rect: &Rect) -> usize {
    (rect.x1 - rect.x0) * (rect.y1 - rect.y0)
}

/// Blends the tiles of band `ty`.
pub fn forward_band<T: Real>(frame: &FrameView<T>, ty: usize, out: BandOut<T>) {
    let c = frame.channels;
    let bins = frame.bins;
    let (alpha_min, alpha_max, t_min) = (T::of(ALPHA_MIN), T::of(ALPHA_MAX), T::of(T_MIN));
    let mut trans = [T::one(); TILE * TILE];
    let mut depth = [T::zero(); TILE * TILE];
    let mut stop = [0u32; TILE * TILE];
    let mut acc = vec![T::zero(); TILE * TILE * c];
    for tx in 0..bins.tiles_x {
        let tile = ty * bins.tiles_x + tx;
        let rect = bins.tile_rect(tile, frame.width, frame.height);
        let list = &bins.entries[bins.offsets[tile]..bins.offsets[tile + 1]];
        let list_len = list.len() as u32;
        trans.fill(T::one());
        depth.fill(T::zero());
        stop.fill(list_len);
        acc.fill(T::zero());
        let mut active = tile_pixels(&rect);
        for (k, &g) in list.iter().enumerate() {
            let g = g as usize;
            let s = &frame.splats[g];
            let r = frame.bins.rects[g].intersect(&rect);
            let f = &frame.features[g * c..(g + 1) * c];
            for py in r.y0..r.y1 {
                let dy = T::of(py as f64 + 0.5) - s.v;
                let row = (py - rect.y0) * TILE;
                for px in r.x0..r.x1 {
                    let p = row + px - rect.x0;
                    if stop[p] != list_len {
                        continue;
                    }
                    let dx = T::of(px as f64 + 0.5) - s.u;
                    let sigma = sigma_at(s, dx, dy);
                    if sigma > s.sigma_max {
                        continue;
                    }
                    let a_raw = s.opacity * (-sigma).exp();
                    if a_raw < alpha_min {
                        continue;
                    }
                    let a = a_raw.min(alpha_max);
                    let t = trans[p];
                    let t_next = t * (T::one() - a);
                    if t_next < t_min {
                        stop[p] = k as u32;
                        active -= 1;
                        continue;
                    }
                    let w = a * t;
                    for (o, &fi) in acc[p * c..(p + 1) * c].iter_mut().zip(f) {
                        *o += w * fi;
                    }
                    depth[p] += w * s.z;
                    trans[p] = t_next;
                }
            }
            if active == 0 {
                break;
            }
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
                out.stop[o] = stop[p];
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
    pub stop: &'a [u32],
}

/// Reverse pass of band `ty`; `partials` holds `(PAIR_HEAD + C)` values for every pair of
/// the band's tiles, starting at the band's first pair, and must come in zeroed.
pub fn backward_band<T: Real>(frame: &FrameView<T>, ty: usize, grad: BandGrad<T>, partials: &mut [T]) {
    let c = frame.channels;
    let stride = PAIR_HEAD + c;
    let bins = frame.bins;
    let (alpha_min, alpha_max) = (T::of(ALPHA_MIN), T::of(ALPHA_MAX));
    let half = T::of(0.5);
    let band_first_pair = bins.offsets[ty * bins.tiles_x];
    let mut trans = [T::zero(); TILE * TILE];
    let mut suffix = [T::zero(); TILE * TILE];
    let mut stop = [0u32; TILE * TILE];
    let mut g_out = vec![T::zero(); TILE * TILE * c];
    let mut g_depth = [T::zero(); TILE * TILE];
    let mut g_feat = vec![T::zero(); c];
    let w = frame.width;
    for tx in 0..bins.tiles_x {
        let tile = ty * bins.tiles_x + tx;
        let rect = bins.tile_rect(tile, frame.width, frame.height);
        let first = bins.offsets[tile];
        let list = &bins.entries[first..bins.offsets[tile + 1]];
        let mut last = 0u32;
        for py in rect.y0..rect.y1 {
            for px in rect.x0..rect.x1 {
                let p = (py - rect.y0) * TILE + px - rect.x0;
                let o = (py - ty * TILE) * w + px;
                let t = grad.transmittance[o];
                let go = &grad.features[o * c..(o + 1) * c];
                // d out / d T_final = bg (features) and -1 (alpha).
                let mut s = -grad.alpha[o];
                for ch in 0..c {
                    s += go[ch] * frame.background[ch];
                }
                trans[p] = t;
                suffix[p] = t * s;
                stop[p] = grad.stop[o];
                last = last.max(stop[p]);
                g_out[p * c..(p + 1) * c].copy_from_slice(go);
                g_depth[p] = grad.depth[o];
            }
        }
        for k in (0..last as usize).rev() {
            let g = list[k] as usize;
            let s = &frame.splats[g];
            let r = frame.bins.rects[g].intersect(&rect);
            let f = &frame.features[g * c..(g + 1) * c];
            let (mut gu, mut gv, mut ga, mut gb, mut gc, mut gop, mut gz) =
                (T::zero(), T::zero(), T::zero(), T::zero(), T::zero(), T::zero(), T::zero());
            g_feat.fill(T::zero());
            for py in r.y0..r.y1 {
                let dy = T::of(py as f64 + 0.5) - s.v;
                let row = (py - rect.y0) * TILE;
                for px in r.x0..r.x1 {
                    let p = row + px - rect.x0;
                    if k as u32 >= stop[p] {
                        continue;
                    }
                    let dx = T::of(px as f64 + 0.5) - s.u;
                    let sigma = sigma_at(s, dx, dy);
                    if sigma > s.sigma_max {
                        continue;
                    }
                    let e = (-sigma).exp();
                    let a_raw = s.opacity * e;
                    if a_raw < alpha_min {
                        continue;
                    }
                    let a = a_raw.min(alpha_max);
                    let one_minus = T::one() - a;
                    let t = trans[p] / one_minus;
                    let w = a * t;
                    let gop_pix = &g_out[p * c..(p + 1) * c];
                    let mut dot = g_depth[p] * s.z;
                    for ch in 0..c {
                        dot += gop_pix[ch] * f[ch];
                        g_feat[ch] += w * gop_pix[ch];
                    }
                    gz += w * g_depth[p];
                    let g_alpha = t * dot - suffix[p] / one_minus;
                    suffix[p] += w * dot;
                    trans[p] = t;
                    if a_raw <= alpha_max {
                        gop += g_alpha * e;
                        let g_sigma = -g_alpha * a_raw;
                        ga += g_sigma * half * dx * dx;
                        gc += g_sigma * half * dy * dy;
                        gb += g_sigma * dx * dy;
                        // d sigma / d u = -(A dx + B dy), d sigma / d v = -(B dx + C dy).
                        gu -= g_sigma * (s.conic[0] * dx + s.conic[1] * dy);
                        gv -= g_sigma * (s.conic[1] * dx + s.conic[2] * dy);
                    }
                }
            }
            let at = (first + k - band_first_pair) * stride;
            let dst = &mut partials[at..at + stride];
            dst[..PAIR_HEAD].copy_from_slice(&[gu, gv, ga, gb, gc, gop, gz]);
            dst[PAIR_HEAD..].copy_from_slice(&g_feat);
        }
    }
}
