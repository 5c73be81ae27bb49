//! Front-to-back alpha blending of C channels over one band of tiles (paper eq. 4), and
//! its exact reverse pass.
//!
//! Each tile walks its depth-sorted list once, Gaussian by Gaussian. A Gaussian visits the
//! pixels of its bounding box inside the tile, row by row, [`LANES`] neighbouring pixels at a
//! time: the lanes of a chunk are independent pixels, so every step is one vector operation
//! ([`crate::lanes`]: AVX2 + FMA intrinsics for `f32`, one scalar per lane for `f64` and
//! CPUs without FMA). Every pixel keeps its own transmittance, so the result equals the per-pixel
//! definition of the renderer contract: `a = min(o exp(-sigma), 0.99)` used iff
//! `o exp(-sigma) >= 1/255`; stop before a Gaussian if `T (1 - a) < 1e-4`;
//! `C = sum a_i T_i f_i + T_final bg`, `alpha = 1 - T_final`, `depth = sum a_i T_i z_i`.
//!
//! The forward pass records, for every chunk a (tile, Gaussian) pair visited, the bit mask
//! of the lanes it blended, and the `exp(-sigma)` of the chunks that blended; the reverse pass
//! walks the pairs back to front, replays those chunks from the records, and rebuilds
//! `T_i = T_{i+1} / (1 - a_i)` (well conditioned: `1 - a >= 0.01`). It writes one partial
//! gradient per pair; [`crate::backward`] reduces them per Gaussian in a fixed order. Sums
//! over the lanes of a pair are taken in lane order, so results are bit-identical across
//! runs and thread counts.
//!
//! A tile list names its Gaussians by index; the loops read each one's [`Splat`] and feature
//! row where they lie (one array per image, in input order) and ask for the Gaussian
//! [`PREFETCH_PAIRS`] places further down the list while they blend this one, so the reads
//! of a depth-sorted list do not wait on memory.

pub use crate::lanes::LANES;
use crate::lanes::{Lanes, Portable};
use crate::project::ALPHA_MIN;
use crate::real::{Real, Separate};
use crate::tiles::{Rect, TileBins, TILE};
use num_traits::{One, Zero};

/// Blending stops before a Gaussian that would take the transmittance below this.
pub const T_MIN: f64 = 1e-4;
/// Largest alpha a single Gaussian may have.
pub const ALPHA_MAX: f64 = 0.99;

/// Pixels of a tile: rows of `TILE / LANES` chunks.
const PIXELS: usize = TILE * TILE;
const _: () = assert!(TILE.is_multiple_of(LANES));

/// A projected Gaussian in the blending precision.
#[derive(Clone, Copy, Debug, Default)]
pub struct Splat<T> {
    pub u: T,
    pub v: T,
    pub conic: [T; 3],
    pub opacity: T,
    pub z: T,
    /// Pixel rectangle `[x0, x1) x [y0, y1)` of the bounding box, clipped to the image.
    pub rect: Rect,
}

/// Per-pair partial gradient layout: u, v, conic (3), opacity, z, then the C channels.
pub const PAIR_HEAD: usize = 7;

/// Chunks of record a band reserves per pair up front (a Gaussian of the QGFS scenes covers
/// ~4 chunks of each tile it touches); the records grow past it where pairs visit more.
pub const RESERVED_CHUNKS: usize = 6;

/// The most chunks one pair can visit: every chunk of its tile.
pub const CHUNKS_PER_TILE: usize = PIXELS / LANES;

/// Bytes the forward pass's records hold per pair for certain: its two offsets and the
/// reservation of [`RESERVED_CHUNKS`] masks and `exp(-sigma)` chunks.
pub const fn record_bytes_per_pair<T>() -> usize {
    2 * std::mem::size_of::<u32>() + RESERVED_CHUNKS * (1 + LANES * std::mem::size_of::<T>())
}

/// How far down a tile list the blending loops prefetch.
pub const PREFETCH_PAIRS: usize = 4;

/// What one image's blending reads.
pub struct FrameView<'a, T> {
    pub bins: &'a TileBins,
    /// One splat per Gaussian of the image, in input order (`bins.entries` index it).
    pub splats: &'a [Splat<T>],
    /// (N, C) row-major features, in the same order.
    pub features: &'a [T],
    pub channels: usize,
    pub background: &'a [T],
    pub width: usize,
    pub height: usize,
}

impl<T> FrameView<'_, T> {
    /// Splat and feature row of Gaussian `g`.
    #[inline(always)]
    fn gaussian(&self, g: u32, c: usize) -> (&Splat<T>, &[T]) {
        let g = g as usize;
        (&self.splats[g], &self.features[g * c..(g + 1) * c])
    }

    /// Asks for Gaussian `g`'s splat and feature row ahead of their use.
    #[inline(always)]
    fn prefetch(&self, g: u32, c: usize) {
        let (s, f) = self.gaussian(g, c);
        crate::prefetch(std::slice::from_ref(s));
        crate::prefetch(f);
    }
}

/// The blends of one band, grouped by pair: pair `j` of the band (in `entries` order) owns
/// `masks[offsets[j]..offsets[j + 1]]`, one mask per chunk of its bounding box in the tile
/// (rows top to bottom, chunks left to right; bit `i` set when lane `i` blended), or none
/// when the tile stopped before it. The chunks with a blend keep the `exp(-sigma)` of their
/// lanes for the reverse pass: pair `j`'s are `exps[LANES * exps_at[j]..LANES * exps_at[j + 1]]`.
#[derive(Clone, Debug, Default)]
pub struct BandRecords<T> {
    pub offsets: Vec<u32>,
    pub masks: Vec<u8>,
    pub exps_at: Vec<u32>,
    pub exps: Vec<T>,
    /// Pixels the band's Gaussians visited (inside their bounding boxes), blended or not:
    /// the forward pass's Gaussian-pixel evaluations, for cost per evaluation.
    pub visited: usize,
    /// Gaussian-pixel blends of the band.
    pub blended: usize,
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

/// One chunk of a Gaussian's footprint: the `LANES` pixels of row `py` of the tile from
/// tile column `c0` (a multiple of `LANES`), those inside its bounding box `valid`.
#[derive(Clone, Copy)]
struct Chunk<V: Lanes> {
    /// Tile-local index of the first lane's pixel.
    p0: usize,
    valid: V::Mask,
    /// Number of valid lanes.
    n: usize,
    /// Offsets of the lanes' pixel centres from the mean, and the row's.
    x: V,
    dy: V::T,
}

/// `exp(-sigma)` of a chunk's lanes, `sigma = 0.5 A dx^2 + B dx dy + 0.5 C dy^2`.
#[inline(always)]
fn chunk_exp<V: Lanes>(s: &Splat<V::T>, ch: &Chunk<V>) -> V {
    let half = V::T::of(0.5);
    let (ha, bdy, cdy) = (half * s.conic[0], s.conic[1] * ch.dy, half * s.conic[2] * ch.dy * ch.dy);
    let sigma = V::splat(ha).madd(ch.x, V::splat(bdy)).madd(ch.x, V::splat(cdy));
    V::splat(V::T::zero()).sub(sigma).exp()
}

/// Calls `f` on every chunk of pair `s` in tile `tile`, rows top to bottom. Chunks sit at
/// fixed positions of the tile, so a later chunk's loads find the same addresses as an
/// earlier chunk's stores (forwarded from the store buffer, not stalled on it).
#[inline(always)]
fn for_chunks<V: Lanes>(s: &Splat<V::T>, tile: &Rect, mut f: impl FnMut(Chunk<V>)) {
    let r = s.rect.intersect(tile);
    if r.is_empty() {
        return;
    }
    let ramp = V::ramp();
    let (lx0, lx1) = (r.x0 - tile.x0, r.x1 - tile.x0);
    for py in r.y0..r.y1 {
        let dy = V::T::of(py as f64 + 0.5) - s.v;
        for c0 in (lx0 / LANES * LANES..lx1).step_by(LANES) {
            let (lo, hi) = (lx0.max(c0) - c0, lx1.min(c0 + LANES) - c0);
            let base = V::T::of((tile.x0 + c0) as f64 + 0.5) - s.u;
            f(Chunk {
                p0: (py - tile.y0) * TILE + c0,
                valid: V::and_not(V::first(hi), V::first(lo)),
                n: hi - lo,
                x: V::splat(base).add(ramp),
                dy,
            });
        }
    }
}

/// A tile's worth of one quantity, aligned so that no chunk straddles a cache line.
#[derive(Clone, Copy)]
#[repr(C, align(64))]
struct Plane<T>([T; PIXELS]);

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
    ($c:expr, $f:path, $($arg:expr),*) => {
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
    forward_band_v::<Portable<T, Separate>>(frame, ty, out)
}

/// The loops compiled with AVX2 and FMA enabled, on the precision's fastest lanes
/// (everything below is inlined into them).
#[cfg(target_arch = "x86_64")]
mod fma {
    use super::*;

    #[target_feature(enable = "avx2,fma")]
    pub fn forward_band<T: Real>(frame: &FrameView<T>, ty: usize, out: BandOut<T>) {
        forward_band_v::<T::Fast>(frame, ty, out)
    }

    #[target_feature(enable = "avx2,fma")]
    pub fn backward_band<T: Real>(frame: &FrameView<T>, ty: usize, grad: BandGrad<T>, partials: &mut [T]) {
        backward_band_v::<T::Fast>(frame, ty, grad, partials)
    }
}

#[inline(always)]
fn forward_band_v<V: Lanes>(frame: &FrameView<V::T>, ty: usize, out: BandOut<V::T>) {
    dispatch_channels!(frame.channels, forward_band_c::<V, _>, frame, ty, out)
}

#[inline(always)]
fn forward_band_c<V: Lanes, C: Channels>(frame: &FrameView<V::T>, ty: usize, out: BandOut<V::T>, ch: C) {
    let c = ch.n();
    let bins = frame.bins;
    let one = V::T::one();
    let (alpha_min, alpha_max, t_min) = (V::splat(V::T::of(ALPHA_MIN)), V::splat(V::T::of(ALPHA_MAX)), V::splat(V::T::of(T_MIN)));
    let (zero_v, one_v, half_v) = (V::splat(V::T::zero()), V::splat(one), V::splat(V::T::of(0.5)));
    // Tile-local planes (one per channel for the features); `live` is 1 until the pixel's
    // transmittance stops.
    let mut trans = Plane([one; PIXELS]);
    let mut depth = Plane([V::T::zero(); PIXELS]);
    let mut live = Plane([one; PIXELS]);
    let mut acc = vec![Plane([V::T::zero(); PIXELS]); c];
    // A pair has at most one chunk per `LANES` pixels of the tile.
    let mut exps = [zero_v; PIXELS / LANES];
    let band_first_pair = bins.offsets[ty * bins.tiles_x];
    let band_pairs = bins.offsets[(ty + 1) * bins.tiles_x] - band_first_pair;
    let records = out.records;
    records.offsets.clear();
    records.offsets.resize(band_pairs + 1, 0);
    records.masks.clear();
    records.exps_at.clear();
    records.exps_at.resize(band_pairs + 1, 0);
    records.exps.clear();
    // Chunks whose exps are kept: every chunk stores its lanes at slot `kept` of `exps`, and
    // only one that blended moves `kept` on (no branch on the data); `exps` is cut to the
    // kept slots at the end of the band.
    let mut kept = 0usize;
    records.visited = 0;
    records.blended = 0;
    records.masks.reserve(band_pairs * RESERVED_CHUNKS);
    records.exps.resize(band_pairs * RESERVED_CHUNKS * LANES + LANES, V::T::zero());
    for tx in 0..bins.tiles_x {
        let tile = ty * bins.tiles_x + tx;
        let rect = bins.tile_rect(tile, frame.width, frame.height);
        let (first, end) = (bins.offsets[tile], bins.offsets[tile + 1]);
        let pair0 = first - band_first_pair;
        trans.0.fill(one);
        depth.0.fill(V::T::zero());
        live.0.fill(one);
        acc.iter_mut().for_each(|a| a.0.fill(V::T::zero()));
        let mut active = tile_pixels(&rect);
        let entries = &bins.entries[first..end];
        let mut processed = 0;
        for (k, &g) in entries.iter().enumerate() {
            if let Some(&ahead) = entries.get(k + PREFETCH_PAIRS) {
                frame.prefetch(ahead, c);
            }
            let (s, f) = frame.gaussian(g, c);
            records.offsets[pair0 + k] = records.masks.len() as u32;
            records.exps_at[pair0 + k] = kept as u32;
            processed = k + 1;
            let (opacity, z) = (V::splat(s.opacity), V::splat(s.z));
            // exp(-sigma) of all the pair's chunks first: they are independent, so the core
            // overlaps their long dependency chains instead of waiting on each in the blend.
            let mut n = 0;
            for_chunks(s, &rect, |chunk: Chunk<V>| {
                exps[n] = chunk_exp(s, &chunk);
                n += 1;
            });
            let mut next = exps.iter();
            for_chunks(s, &rect, |chunk: Chunk<V>| {
                let p = chunk.p0;
                let e = *next.next().expect("one exp(-sigma) per chunk");
                let t = V::load(&trans.0[p..]);
                let alive = V::load(&live.0[p..]);
                let a_raw = opacity.mul(e);
                let used = V::and(V::and(chunk.valid, alive.ge(half_v)), a_raw.ge(alpha_min));
                let a = a_raw.min(alpha_max);
                let t_next = t.mul(one_v.sub(a));
                let stopped = V::and(used, t_next.lt(t_min));
                let blend = V::and_not(used, stopped);
                // The lanes that do not blend get a = 0, so every update below leaves them
                // as they were (t (1 - 0) = t, x + 0 f = x: the inputs are finite) and each
                // plane is written with a plain store.
                let a_blend = V::select(blend, a, zero_v);
                let w = a_blend.mul(t);
                for (plane, &fc) in acc.iter_mut().zip(f) {
                    let old = V::load(&plane.0[p..]);
                    w.madd(V::splat(fc), old).store(&mut plane.0[p..]);
                }
                w.madd(z, V::load(&depth.0[p..])).store(&mut depth.0[p..]);
                t.mul(one_v.sub(a_blend)).store(&mut trans.0[p..]);
                alive.mul(V::select(stopped, zero_v, one_v)).store(&mut live.0[p..]);
                let (b, st) = (V::bits(blend), V::bits(stopped));
                active -= st.count_ones() as usize;
                records.visited += chunk.n;
                records.blended += b.count_ones() as usize;
                records.masks.push(b);
                if records.exps.len() < (kept + 1) * LANES {
                    records.exps.resize(2 * records.exps.len() + LANES, V::T::zero());
                }
                e.store(&mut records.exps[kept * LANES..]);
                kept += usize::from(b != 0);
            });
            if active == 0 {
                break;
            }
        }
        // Pairs after an early exit blended nothing.
        let len = records.masks.len() as u32;
        for o in &mut records.offsets[pair0 + processed..=pair0 + (end - first)] {
            *o = len;
        }
        for o in &mut records.exps_at[pair0 + processed..=pair0 + (end - first)] {
            *o = kept as u32;
        }
        let w = frame.width;
        for py in rect.y0..rect.y1 {
            for px in rect.x0..rect.x1 {
                let p = (py - rect.y0) * TILE + px - rect.x0;
                let o = (py - ty * TILE) * w + px;
                let t = trans.0[p];
                for ((dst, plane), &bg) in out.features[o * c..(o + 1) * c].iter_mut().zip(&acc).zip(frame.background) {
                    *dst = plane.0[p] + t * bg;
                }
                out.alpha[o] = one - t;
                out.depth[o] = depth.0[p];
                out.transmittance[o] = t;
            }
        }
    }
    records.exps.truncate(kept * LANES);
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
    backward_band_v::<Portable<T, Separate>>(frame, ty, grad, partials)
}

#[inline(always)]
fn backward_band_v<V: Lanes>(frame: &FrameView<V::T>, ty: usize, grad: BandGrad<V::T>, partials: &mut [V::T]) {
    dispatch_channels!(frame.channels, backward_band_c::<V, _>, frame, ty, grad, partials)
}

#[inline(always)]
fn backward_band_c<V: Lanes, C: Channels>(frame: &FrameView<V::T>, ty: usize, grad: BandGrad<V::T>, partials: &mut [V::T], ch: C) {
    let c = ch.n();
    let stride = PAIR_HEAD + c;
    let bins = frame.bins;
    let zero = V::T::zero();
    let (zero_v, one_v, half_v, alpha_max) =
        (V::splat(zero), V::splat(V::T::one()), V::splat(V::T::of(0.5)), V::splat(V::T::of(ALPHA_MAX)));
    let band_first_pair = bins.offsets[ty * bins.tiles_x];
    // Per pixel: the transmittance in front of the Gaussian being replayed, the suffix sum of
    // what lies behind it, and the upstream gradients (channel-major), padded as forward.
    let mut trans = Plane([zero; PIXELS]);
    let mut suffix = Plane([zero; PIXELS]);
    let mut g_out = vec![Plane([zero; PIXELS]); c];
    let mut g_depth = Plane([zero; PIXELS]);
    let mut g_feat = vec![zero_v; c];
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
                trans.0[p] = t;
                suffix.0[p] = t * s;
                for (plane, &g) in g_out.iter_mut().zip(go) {
                    plane.0[p] = g;
                }
                g_depth.0[p] = grad.depth[o];
            }
        }
        for pair in (first..end).rev() {
            if pair >= first + PREFETCH_PAIRS {
                frame.prefetch(bins.entries[pair - PREFETCH_PAIRS], c);
            }
            let j = pair - band_first_pair;
            // A pair without a chunk that blended has no exps: nothing to replay.
            if records.exps_at[j] == records.exps_at[j + 1] {
                continue;
            }
            let masks = &records.masks[records.offsets[j] as usize..records.offsets[j + 1] as usize];
            let (s, f) = frame.gaussian(bins.entries[pair], c);
            let (opacity, z) = (V::splat(s.opacity), V::splat(s.z));
            let (conic_a, conic_b, conic_c) = (V::splat(s.conic[0]), V::splat(s.conic[1]), V::splat(s.conic[2]));
            let (mut gu, mut gv, mut ga, mut gb, mut gc, mut gop, mut gz) = (zero_v, zero_v, zero_v, zero_v, zero_v, zero_v, zero_v);
            g_feat.fill(zero_v);
            let mut next = masks.iter();
            let mut exps = records.exps[LANES * records.exps_at[j] as usize..LANES * records.exps_at[j + 1] as usize].chunks_exact(LANES);
            for_chunks(s, &rect, |chunk: Chunk<V>| {
                let mask = *next.next().expect("one mask per chunk");
                if mask == 0 {
                    return;
                }
                let p = chunk.p0;
                let blend = V::from_bits(mask);
                let e = V::load(exps.next().expect("one exp(-sigma) per chunk that blended"));
                let a_raw = opacity.mul(e);
                let a = a_raw.min(alpha_max);
                let inv = one_v.div(one_v.sub(a));
                let t_behind = V::load(&trans.0[p..]);
                let t = t_behind.mul(inv);
                // The lanes that did not blend get w = 0, g_alpha = 0 and 1 / (1 - a) = 1:
                // every sum and plane below is left as it was (x + 0 y = x for finite y; a
                // non-finite upstream gradient poisons the sums, as it does in autograd).
                let wt = V::select(blend, a.mul(t), zero_v);
                let gd = V::load(&g_depth.0[p..]);
                let mut dot = gd.mul(z);
                for ((gf, &fc), go) in g_feat.iter_mut().zip(f).zip(&g_out) {
                    let go = V::load(&go.0[p..]);
                    dot = go.madd(V::splat(fc), dot);
                    *gf = wt.madd(go, *gf);
                }
                gz = wt.madd(gd, gz);
                let suf = V::load(&suffix.0[p..]);
                let g_alpha = t.mul(dot).sub(suf.mul(inv));
                wt.madd(dot, suf).store(&mut suffix.0[p..]);
                t_behind.mul(V::select(blend, inv, one_v)).store(&mut trans.0[p..]);
                // Lanes at the 0.99 clamp pass no gradient to opacity and sigma.
                let g_alpha = V::select(V::and(blend, a_raw.le(alpha_max)), g_alpha, zero_v);
                gop = g_alpha.madd(e, gop);
                let g_sigma = zero_v.sub(g_alpha).mul(a_raw);
                let (x, dy) = (chunk.x, V::splat(chunk.dy));
                ga = ga.add(g_sigma.mul(half_v).mul(x).mul(x));
                gc = gc.add(g_sigma.mul(half_v).mul(dy).mul(dy));
                gb = gb.add(g_sigma.mul(x).mul(dy));
                // d sigma / d u = -(A dx + B dy), d sigma / d v = -(B dx + C dy).
                gu = gu.sub(g_sigma.mul(conic_a.madd(x, conic_b.mul(dy))));
                gv = gv.sub(g_sigma.mul(conic_b.madd(x, conic_c.mul(dy))));
            });
            let at = (pair - band_first_pair) * stride;
            let dst = &mut partials[at..at + stride];
            for (d, v) in dst[..PAIR_HEAD].iter_mut().zip([gu, gv, ga, gb, gc, gop, gz]) {
                *d = v.sum();
            }
            for (d, v) in dst[PAIR_HEAD..].iter_mut().zip(&g_feat) {
                *d = v.sum();
            }
        }
    }
}

#[cfg(all(test, target_arch = "x86_64"))]
mod tests {
    use super::*;
    use crate::lanes::F32x8;
    use crate::real::Fused;
    use crate::{bin_frame, project_frame, synthetic, Camera, FrameState, Gaussians, Settings, DEFAULT_MAX_PAIR_BYTES};

    /// Forward outputs, records and reverse-pass partials of every band of one image.
    struct Bands {
        outputs: Vec<f32>,
        masks: Vec<u8>,
        exps: Vec<f32>,
        partials: Vec<f32>,
    }

    fn bands<V: Lanes<T = f32>>(st: &FrameState<f32>, features: &[f32], s: &Settings<f32>, c: usize) -> Bands {
        let (w, h) = (s.width, s.height);
        let view = FrameView { bins: &st.bins, splats: &st.splats, features, channels: c, background: &s.background, width: w, height: h };
        let bins = &st.bins;
        let (mut outputs, mut masks, mut exps, mut partials) = (vec![], vec![], vec![], vec![]);
        for ty in 0..bins.tiles_y {
            let rows = (((ty + 1) * TILE).min(h) - ty * TILE) * w;
            let (mut f, mut a, mut d, mut t) = (vec![0.0; rows * c], vec![0.0; rows], vec![0.0; rows], vec![0.0; rows]);
            let mut records = BandRecords::default();
            forward_band_v::<V>(
                &view,
                ty,
                BandOut { features: &mut f, alpha: &mut a, depth: &mut d, transmittance: &mut t, records: &mut records },
            );
            // Upstream gradients that differ per pixel and channel.
            let g_f: Vec<f32> = (0..rows * c).map(|i| ((i * 7919) % 101) as f32 / 50.0 - 1.0).collect();
            let g_a: Vec<f32> = (0..rows).map(|i| ((i * 31) % 17) as f32 / 8.0 - 1.0).collect();
            let g_d: Vec<f32> = (0..rows).map(|i| ((i * 13) % 11) as f32 / 5.0 - 1.0).collect();
            let pairs = bins.offsets[(ty + 1) * bins.tiles_x] - bins.offsets[ty * bins.tiles_x];
            let mut part = vec![0.0; pairs * (PAIR_HEAD + c)];
            let grad = BandGrad { features: &g_f, alpha: &g_a, depth: &g_d, transmittance: &t, records: &records };
            backward_band_v::<V>(&view, ty, grad, &mut part);
            outputs.extend(f.iter().chain(&a).chain(&d));
            masks.extend(&records.masks);
            exps.extend(&records.exps);
            partials.extend(part);
        }
        Bands { outputs, masks, exps, partials }
    }

    #[target_feature(enable = "avx2,fma")]
    fn avx_bands(st: &FrameState<f32>, features: &[f32], s: &Settings<f32>, c: usize) -> Bands {
        bands::<F32x8>(st, features, s, c)
    }

    /// The AVX2 loops give the portable loops' bits (same blends, same outputs, same
    /// partial gradients), over partial tiles and every channel-count dispatch; the portable
    /// loops without FMA, as CPUs without it run them, agree to float32 rounding.
    #[test]
    fn avx_loops_equal_the_portable_loops() {
        if !has_fma() {
            eprintln!("skipped: this CPU has no AVX2 + FMA");
            return;
        }
        for (c, n) in [(1, 800), (6, 1500), (5, 600), (16, 400)] {
            let sc = synthetic::random_scene(n, c, 0.005, 0.06, c as u64);
            let f32v = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
            let (m, q, sc_, o, f) = (f32v(&sc.means), f32v(&sc.quats), f32v(&sc.scales), f32v(&sc.opacities), f32v(&sc.features));
            let gs = Gaussians { means: &m, quats: &q, scales: &sc_, opacities: &o, features: &f, batch: 1, count: n, channels: c };
            let (w, h) = (61, 45);
            let cam = Camera::looking_forward(50.0, 50.0, 30.0, 22.0);
            let s = Settings {
                width: w,
                height: h,
                near: 0.01,
                eps2d: 0.3,
                background: (0..c).map(|i| 0.1 * i as f32).collect(),
                max_pair_bytes: DEFAULT_MAX_PAIR_BYTES,
            };
            let (splats, footprints) = project_frame(&gs, 0, &cam, &s);
            let st = bin_frame(splats, &footprints, &s);
            // SAFETY: the CPU has AVX2 and FMA, checked above.
            let avx = unsafe { avx_bands(&st, &f, &s, c) };
            let fused = bands::<Portable<f32, Fused>>(&st, &f, &s, c);
            assert!(avx.masks.iter().any(|&b| b != 0), "C = {c}: the scene blends nothing");
            assert_eq!(avx.masks, fused.masks, "C = {c}: masks");
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&avx.exps), bits(&fused.exps), "C = {c}: exp(-sigma)");
            assert_eq!(bits(&avx.outputs), bits(&fused.outputs), "C = {c}: outputs");
            assert_eq!(bits(&avx.partials), bits(&fused.partials), "C = {c}: partial gradients");
            let separate = bands::<Portable<f32, Separate>>(&st, &f, &s, c);
            assert_eq!(avx.masks, separate.masks, "C = {c}: masks without FMA");
            for (what, a, b) in [("outputs", &avx.outputs, &separate.outputs), ("partials", &avx.partials, &separate.partials)] {
                let scale = a.iter().fold(1e-3f32, |m, x| m.max(x.abs()));
                let worst = a.iter().zip(b.iter()).fold(0.0f32, |m, (x, y)| m.max((x - y).abs()));
                assert!(worst <= 1e-4 * scale, "C = {c}: {what} without FMA differ by {worst} (scale {scale})");
            }
        }
    }
}
