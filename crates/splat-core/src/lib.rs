//! splat-core: a tile-based CPU rasterizer of 3D Gaussians carrying any number of feature
//! channels, with exact gradients. Pure Rust (rayon, glam); no Python.
//!
//! The contract (docs/DESIGN.md, "The renderer contract"): EWA projection with `eps2d`
//! (paper eq. 2-3), opacity-aware tile culling that equals the 1/255 rule, depth-sorted
//! front-to-back blending (paper eq. 4) of C channels, alpha and expected depth outputs,
//! a background, and the 1e-4 transmittance stop.
//!
//! Projection and its backward pass run on four Gaussians at once (`project4`). Work is split
//! over (image, tile row) with rayon; inside a tile the blending loops run on
//! eight pixels of a row at once (`lanes`, `blend`). Gradients are written per (tile, Gaussian)
//! pair and summed per Gaussian in ascending tile order, so they are bit-identical across runs
//! and thread counts.

pub mod blend;
pub mod block_cache;
pub mod camera;
pub mod lanes;
pub mod project;
pub mod project4;
pub mod real;
pub mod synthetic;
pub mod tiles;

pub use blend::{Splat, ALPHA_MAX, T_MIN};
pub use block_cache::BlockCache;
pub use camera::Camera;
pub use project::{ProjectionGrad, ALPHA_MIN};
pub use real::Real;
pub use tiles::TILE;

use blend::{BandGrad, BandOut, BandRecords, FrameView, PAIR_HEAD};
use project4::Four;
use rayon::prelude::*;
use tiles::{Footprint, TileBins};

/// Default of [`Settings::max_pair_bytes`]: 8 GiB, room for ~34 million pairs in float32 at
/// C = 3, 1100 times the benchmark scene's 30k (benches/RESULTS.md), and the budget of the
/// output buffers too (python/qsgf/render.py, `MAX_OUTPUT_BYTES`). Fixed rather than a share
/// of the machine's memory, so that a call refused on one machine is refused on all.
pub const DEFAULT_MAX_PAIR_BYTES: u64 = 8 << 30;

/// The most (tile, Gaussian) pairs one image may have, whatever the limit: its record offsets
/// (up to [`blend::CHUNKS_PER_TILE`] chunks a pair) and slots are `u32`.
pub const MAX_IMAGE_PAIRS: u64 = u32::MAX as u64 / blend::CHUNKS_PER_TILE as u64;

/// Bytes a call allocates per (tile, Gaussian) pair for certain: its two tile-list entries
/// (`u32`), the forward records ([`blend::record_bytes_per_pair`]) and the partial gradient row
/// of the backward pass. Records past their reservation are not counted.
pub fn pair_bytes<T>(channels: usize) -> u64 {
    let bins = 2 * std::mem::size_of::<u32>() as u64;
    let records = blend::record_bytes_per_pair::<T>() as u64;
    let partials = (PAIR_HEAD as u64).saturating_add(channels as u64).saturating_mul(std::mem::size_of::<T>() as u64);
    bins.saturating_add(records).saturating_add(partials)
}

/// A call refused before its pair buffers were allocated: they would take more than
/// [`Settings::max_pair_bytes`], or one image has more than [`MAX_IMAGE_PAIRS`] pairs.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TooManyPairs {
    /// (tile, Gaussian) pairs of all images, and the bytes their buffers would take.
    pub pairs: u64,
    pub bytes: u64,
    /// The limit on `bytes`.
    pub limit: u64,
    /// The most pairs the call may have under the limit (`limit / pair_bytes`).
    pub max_pairs: u64,
    /// The image with the most pairs (the first of them), and its pairs.
    pub image: usize,
    pub image_pairs: u64,
}

impl TooManyPairs {
    /// One line: the figures, the limit (named `limit_name`) and what to do.
    pub fn message(&self, limit_name: &str) -> String {
        let image_max = self.max_pairs.min(MAX_IMAGE_PAIRS);
        let who = if self.image_pairs > image_max {
            format!("image {} needs {} tile-Gaussian pairs, over the {image_max} one image may have", self.image, self.image_pairs)
        } else {
            format!("the images need {} tile-Gaussian pairs together, over the {} one call may have", self.pairs, self.max_pairs)
        };
        let (side, raise) = if self.bytes > self.limit { ("above", ", or raise the limit") } else { ("within", "") };
        format!(
            "{who}: ~{} of work lists, {side} the limit of {} ({limit_name}); render fewer or smaller Gaussians or a smaller image{raise}",
            size(self.bytes),
            size(self.limit)
        )
    }
}

impl std::fmt::Display for TooManyPairs {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.message("Settings::max_pair_bytes"))
    }
}

impl std::error::Error for TooManyPairs {}

/// Bytes in the largest binary unit that keeps them >= 1, one decimal.
fn size(bytes: u64) -> String {
    let units = ["KiB", "MiB", "GiB", "TiB", "PiB", "EiB"];
    match (1..=units.len()).rev().find(|&k| bytes >> (10 * k) > 0) {
        Some(k) => format!("{:.1} {}", bytes as f64 / (1u64 << (10 * k)) as f64, units[k - 1]),
        None => format!("{bytes} bytes"),
    }
}

/// Refuses a call whose images have these pair counts when [`TooManyPairs`] says so.
fn check_pairs<T>(pairs: &[u64], channels: usize, limit: u64) -> Result<(), TooManyPairs> {
    let total = pairs.iter().fold(0u64, |a, &p| a.saturating_add(p));
    let per_pair = pair_bytes::<T>(channels);
    let bytes = total.saturating_mul(per_pair);
    let (image, image_pairs) = pairs.iter().copied().enumerate().fold((0, 0), |m, (b, p)| if p > m.1 { (b, p) } else { m });
    if bytes <= limit && image_pairs <= MAX_IMAGE_PAIRS {
        return Ok(());
    }
    Err(TooManyPairs { pairs: total, bytes, limit, max_pairs: limit / per_pair, image, image_pairs })
}

/// B scenes of N Gaussians each, row-major, activated (scales > 0, opacities in [0, 1]).
#[derive(Clone, Copy, Debug)]
pub struct Gaussians<'a, T> {
    pub means: &'a [T],
    /// Quaternions (w, x, y, z), not necessarily normalised.
    pub quats: &'a [T],
    pub scales: &'a [T],
    pub opacities: &'a [T],
    pub features: &'a [T],
    pub batch: usize,
    pub count: usize,
    pub channels: usize,
}

impl<'a, T: Real> Gaussians<'a, T> {
    /// Gaussians `g0 .. g0 + WIDTH` of scene `b` as lanes, and their opacities; lanes past the
    /// last Gaussian repeat it with opacity 0 (culled).
    fn four(&self, b: usize, g0: usize) -> (Four, [f64; project4::WIDTH]) {
        let at = |i: usize| b * self.count + (g0 + i).min(self.count - 1);
        let lanes = |v: &[T], k: usize, d: usize| std::array::from_fn(|i| v[at(i) * d + k].to64());
        let four = Four {
            mean: std::array::from_fn(|k| lanes(self.means, k, 3)),
            quat: std::array::from_fn(|k| lanes(self.quats, k, 4)),
            scale: std::array::from_fn(|k| lanes(self.scales, k, 3)),
        };
        let opacity = std::array::from_fn(|i| if g0 + i < self.count { self.opacities[at(i)].to64() } else { 0.0 });
        (four, opacity)
    }
    fn frame_features(&self, b: usize) -> &'a [T] {
        let n = self.count * self.channels;
        &self.features[b * n..(b + 1) * n]
    }
}

/// Image size and projection settings shared by all images of a batch.
#[derive(Clone, Debug)]
pub struct Settings<T> {
    pub width: usize,
    pub height: usize,
    /// Gaussians whose camera-space depth is below `near` are skipped.
    pub near: f64,
    /// Added to the diagonal of every screen-space covariance.
    pub eps2d: f64,
    /// One value per channel, blended as `(1 - alpha) * background`.
    pub background: Vec<T>,
    /// The most bytes the call's (tile, Gaussian) pair buffers may take ([`pair_bytes`] a
    /// pair); [`DEFAULT_MAX_PAIR_BYTES`] unless the caller knows better.
    pub max_pair_bytes: u64,
}

/// Rendered images, row-major: features (B, H, W, C), alpha and depth (B, H, W).
#[derive(Clone, Debug)]
pub struct Rendered<T> {
    pub features: Vec<T>,
    pub alpha: Vec<T>,
    pub depth: Vec<T>,
}

/// Gradients of the loss with respect to the three outputs, laid out as [`Rendered`].
#[derive(Clone, Copy, Debug)]
pub struct Upstream<'a, T> {
    pub features: &'a [T],
    pub alpha: &'a [T],
    pub depth: &'a [T],
}

impl<T> Rendered<T> {
    pub fn view(&self) -> Upstream<'_, T> {
        Upstream { features: &self.features, alpha: &self.alpha, depth: &self.depth }
    }
}

/// What the backward pass needs from the forward pass of one image.
#[derive(Clone, Debug)]
pub struct FrameState<T> {
    pub bins: TileBins,
    /// Every Gaussian's splat (a default one where it was culled), in input order.
    pub splats: Vec<Splat<T>>,
    pub transmittance: Vec<T>,
    /// One record list per band (tile row).
    pub records: Vec<BandRecords<T>>,
}

/// What the backward pass needs from the forward pass.
#[derive(Clone, Debug)]
pub struct ForwardState<T> {
    pub frames: Vec<FrameState<T>>,
}

impl<T> ForwardState<T> {
    /// Number of (tile, Gaussian) pairs over all images: the work the blending loops see.
    pub fn pairs(&self) -> usize {
        self.frames.iter().map(|f| f.bins.entries.len()).sum()
    }

    /// Gaussian-pixel evaluations of the forward pass (pixels of the bounding boxes visited).
    pub fn visits(&self) -> usize {
        self.frames.iter().flat_map(|f| &f.records).map(|r| r.visited).sum()
    }

    /// Chunks of `blend::LANES` pixels the forward pass evaluated (`visits` of their lanes
    /// inside the bounding boxes).
    pub fn chunks(&self) -> usize {
        self.frames.iter().flat_map(|f| &f.records).map(|r| r.masks.len()).sum()
    }

    /// Blends of the forward pass, which the backward pass replays.
    pub fn blends(&self) -> usize {
        self.frames.iter().flat_map(|f| &f.records).map(|r| r.blended).sum()
    }
}

/// Gradients with respect to the inputs, shaped as the inputs.
#[derive(Clone, Debug)]
pub struct Gradients<T> {
    pub means: Vec<T>,
    pub quats: Vec<T>,
    pub scales: Vec<T>,
    pub opacities: Vec<T>,
    pub features: Vec<T>,
}

/// Every Gaussian's splat and footprint in image `b` (default ones where it is culled).
fn project_frame<T: Real>(gs: &Gaussians<T>, b: usize, cam: &Camera, s: &Settings<T>) -> (Vec<Splat<T>>, Vec<Footprint>) {
    let mut splats = vec![Splat::<T>::default(); gs.count];
    let mut footprints = vec![Footprint::default(); gs.count];
    splats.par_chunks_mut(project4::WIDTH).zip(footprints.par_chunks_mut(project4::WIDTH)).enumerate().for_each(
        |(k, (splats, footprints))| {
            let g0 = k * project4::WIDTH;
            let (four, opacity) = gs.four(b, g0);
            let projections = project4::project(&four, opacity, cam, s.eps2d, s.near);
            for (i, (splat, footprint)) in splats.iter_mut().zip(footprints.iter_mut()).enumerate() {
                if let Some(p) = &projections[i] {
                    *footprint = Footprint::of(p, s.width, s.height);
                    let (u, v, conic, z) = (T::of(p.u), T::of(p.v), p.conic.map(T::of), T::of(p.z));
                    *splat = Splat { u, v, conic, opacity: gs.opacities[b * gs.count + g0 + i], z, rect: footprint.rect };
                }
            }
        },
    );
    (splats, footprints)
}

/// The tile lists of one projected image, and its per-pixel state (allocates its pairs).
fn bin_frame<T: Real>(splats: Vec<Splat<T>>, footprints: &[Footprint], s: &Settings<T>) -> FrameState<T> {
    let bins = tiles::bin(footprints, s.width, s.height);
    let records = (0..bins.tiles_y).map(|_| BandRecords::default()).collect();
    FrameState { bins, splats, transmittance: vec![T::one(); s.width * s.height], records }
}

fn frame_view<'a, T: Real>(gs: &Gaussians<'a, T>, b: usize, st: &'a FrameState<T>, s: &'a Settings<T>) -> FrameView<'a, T> {
    FrameView {
        bins: &st.bins,
        splats: &st.splats,
        features: gs.frame_features(b),
        channels: gs.channels,
        background: &s.background,
        width: s.width,
        height: s.height,
    }
}

/// Renders B images; `cameras[b]` views scene `b`. Inputs must be validated by the caller
/// (lengths consistent with `batch`, `count`, `channels`; `background.len() == channels`).
/// Counts the (tile, Gaussian) pairs of all images after projection, and refuses the call
/// (`TooManyPairs`) before allocating them or the images when their buffers, those of the
/// backward pass included, would exceed `s.max_pair_bytes`.
///
/// # Panics
/// If `channels`, `width` or `height` is 0.
pub fn forward<T: Real>(gs: &Gaussians<T>, cameras: &[Camera], s: &Settings<T>) -> Result<(Rendered<T>, ForwardState<T>), TooManyPairs> {
    let (w, h, c) = (s.width, s.height, gs.channels);
    assert!(c > 0 && w > 0 && h > 0, "channels, width and height must be positive");
    let projected: Vec<_> = (0..gs.batch).into_par_iter().map(|b| project_frame(gs, b, &cameras[b], s)).collect();
    let pairs: Vec<u64> = projected.iter().map(|(_, footprints)| tiles::pairs(footprints)).collect();
    check_pairs::<T>(&pairs, c, s.max_pair_bytes)?;
    let mut frames: Vec<FrameState<T>> = projected.into_par_iter().map(|(splats, footprints)| bin_frame(splats, &footprints, s)).collect();
    let mut out = Rendered {
        features: vec![T::zero(); gs.batch * h * w * c],
        alpha: vec![T::zero(); gs.batch * h * w],
        depth: vec![T::zero(); gs.batch * h * w],
    };
    let band = TILE * w;
    out.features
        .par_chunks_mut(h * w * c)
        .zip(out.alpha.par_chunks_mut(h * w))
        .zip(out.depth.par_chunks_mut(h * w))
        .zip(frames.par_iter_mut())
        .enumerate()
        .for_each(|(b, (((feat, alpha), depth), st))| {
            let FrameState { bins, splats, transmittance, records } = st;
            let view =
                FrameView { bins, splats, features: gs.frame_features(b), channels: c, background: &s.background, width: w, height: h };
            feat.par_chunks_mut(band * c)
                .zip(alpha.par_chunks_mut(band))
                .zip(depth.par_chunks_mut(band))
                .zip(transmittance.par_chunks_mut(band))
                .zip(records.par_iter_mut())
                .enumerate()
                .for_each(|(ty, ((((features, alpha), depth), transmittance), records))| {
                    blend::forward_band(&view, ty, BandOut { features, alpha, depth, transmittance, records });
                });
        });
    Ok((out, ForwardState { frames }))
}

/// How many Gaussians ahead the gradient reduction asks for its partials: each Gaussian's
/// pairs lie in different bands of a buffer far larger than the caches, so waiting for each
/// load in turn would leave the core idle on memory.
const PREFETCH_AHEAD: usize = 8;

/// Hints that `values` will be read soon (every cache line it spans).
#[inline(always)]
pub(crate) fn prefetch<T>(values: &[T]) {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
        let bytes = std::mem::size_of_val(values);
        let start = values.as_ptr() as *const i8;
        // SAFETY: a prefetch reads nothing and cannot fault; SSE is in every x86_64 target.
        unsafe {
            let mut at = 0;
            while at < bytes {
                _mm_prefetch::<_MM_HINT_T0>(start.wrapping_add(at));
                at += 64;
            }
            if bytes > 0 {
                _mm_prefetch::<_MM_HINT_T0>(start.wrapping_add(bytes - 1));
            }
        }
    }
}

/// Gradients of a loss with respect to the inputs of [`forward`], given its gradients with
/// respect to the three outputs.
pub fn backward<T: Real>(
    gs: &Gaussians<T>,
    cameras: &[Camera],
    s: &Settings<T>,
    state: &ForwardState<T>,
    grad: &Upstream<T>,
) -> Gradients<T> {
    let (w, h, c, n) = (s.width, s.height, gs.channels, gs.count);
    let stride = PAIR_HEAD + c;
    let mut grads = Gradients {
        means: vec![T::zero(); gs.batch * n * 3],
        quats: vec![T::zero(); gs.batch * n * 4],
        scales: vec![T::zero(); gs.batch * n * 3],
        opacities: vec![T::zero(); gs.batch * n],
        features: vec![T::zero(); gs.batch * n * c],
    };
    let per_frame: Vec<_> = state
        .frames
        .par_iter()
        .enumerate()
        .map(|(b, st)| {
            let view = frame_view(gs, b, st, s);
            let bins = &st.bins;
            let mut partials = vec![T::zero(); bins.entries.len() * stride];
            // Split the pair buffer at band boundaries: band ty owns its tiles' pairs.
            let mut chunks = Vec::with_capacity(bins.tiles_y);
            let mut rest = partials.as_mut_slice();
            for ty in 0..bins.tiles_y {
                let len = bins.offsets[(ty + 1) * bins.tiles_x] - bins.offsets[ty * bins.tiles_x];
                let (head, tail) = rest.split_at_mut(len * stride);
                chunks.push(head);
                rest = tail;
            }
            let px = |ty: usize, k: usize| (ty * TILE * w * k)..(((ty + 1) * TILE).min(h) * w * k);
            let off = b * h * w;
            chunks.into_par_iter().enumerate().for_each(|(ty, chunk)| {
                let rows = px(ty, 1);
                let frows = px(ty, c);
                let g = BandGrad {
                    features: &grad.features[off * c..][frows],
                    alpha: &grad.alpha[off..][rows.clone()],
                    depth: &grad.depth[off..][rows.clone()],
                    transmittance: &st.transmittance[rows],
                    records: &st.records[ty],
                };
                blend::backward_band(&view, ty, g, chunk);
            });
            partials
        })
        .collect();

    // Per image, per four Gaussians: sum each one's pair partials in ascending tile order, then
    // chain the four through the projection's backward pass at once.
    let lanes = project4::WIDTH;
    if n == 0 {
        return grads;
    }
    grads
        .means
        .par_chunks_mut(3 * n)
        .zip(grads.quats.par_chunks_mut(4 * n))
        .zip(grads.scales.par_chunks_mut(3 * n))
        .zip(grads.opacities.par_chunks_mut(n))
        .zip(grads.features.par_chunks_mut(c * n))
        .enumerate()
        .for_each(|(b, ((((g_mean, g_quat), g_scale), g_op), g_feat))| {
            let bins = &state.frames[b].bins;
            let partials = &per_frame[b];
            let slots = |g: usize| &bins.slots[bins.slot_offsets[g]..bins.slot_offsets[g + 1]];
            g_mean
                .par_chunks_mut(3 * lanes)
                .zip(g_quat.par_chunks_mut(4 * lanes))
                .zip(g_scale.par_chunks_mut(3 * lanes))
                .zip(g_op.par_chunks_mut(lanes))
                .zip(g_feat.par_chunks_mut(c * lanes))
                .enumerate()
                .for_each_init(
                    || vec![0.0f64; lanes * stride],
                    |sums, (k, ((((g_mean, g_quat), g_scale), g_op), g_feat))| {
                        let g0 = k * lanes;
                        for g in g0 + PREFETCH_AHEAD..(g0 + PREFETCH_AHEAD + lanes).min(n) {
                            for &slot in slots(g) {
                                prefetch(&partials[slot as usize * stride..(slot as usize + 1) * stride]);
                            }
                        }
                        sums.fill(0.0);
                        let here = g_op.len();
                        for (i, sum) in sums.chunks_exact_mut(stride).take(here).enumerate() {
                            for &slot in slots(g0 + i) {
                                let p = &partials[slot as usize * stride..(slot as usize + 1) * stride];
                                for (acc, v) in sum.iter_mut().zip(p) {
                                    *acc += v.to64();
                                }
                            }
                        }
                        let touched = |i: usize| !slots(g0 + i).is_empty();
                        if !(0..here).any(touched) {
                            return;
                        }
                        let pg: [ProjectionGrad; project4::WIDTH] = std::array::from_fn(|i| {
                            let sum = &sums[i * stride..(i + 1) * stride];
                            ProjectionGrad { u: sum[0], v: sum[1], conic: [sum[2], sum[3], sum[4]], z: sum[6] }
                        });
                        let (four, _) = gs.four(b, g0);
                        let gg = project4::project_backward(&four, &cameras[b], s.eps2d, s.near, &pg);
                        let cast = |dst: &mut [T], src: &[f64]| dst.iter_mut().zip(src).for_each(|(d, &s)| *d = T::of(s));
                        for i in (0..here).filter(|&i| touched(i)) {
                            let sum = &sums[i * stride..(i + 1) * stride];
                            g_op[i] = T::of(sum[5]);
                            cast(&mut g_feat[i * c..(i + 1) * c], &sum[PAIR_HEAD..]);
                            cast(&mut g_mean[3 * i..3 * i + 3], &gg[i].mean);
                            cast(&mut g_quat[4 * i..4 * i + 4], &gg[i].quat);
                            cast(&mut g_scale[3 * i..3 * i + 3], &gg[i].scale);
                        }
                    },
                );
        });
    grads
}
