//! Tile binning: which Gaussians can touch which 16x16 tile, in front-to-back order.
//!
//! The Gaussians that reach the image are sorted once by (camera-space depth, index), then
//! appended in that order to each tile their opacity-aware bounding box overlaps, so every
//! tile's list comes out front to back. The same pass records, for every Gaussian, the
//! positions of its entries in ascending tile order, which the backward pass uses to reduce
//! per-tile gradients in a fixed order.

// `!(x >= y)` is meant: it is also true when x is NaN, which must be rejected too.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use crate::project::Projection;
use rayon::prelude::*;

/// Side of a square tile, in pixels.
pub const TILE: usize = 16;

/// Pixel rectangle `[x0, x1) x [y0, y1)`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Rect {
    pub x0: usize,
    pub x1: usize,
    pub y0: usize,
    pub y1: usize,
}

impl Rect {
    pub fn intersect(&self, other: &Rect) -> Rect {
        Rect { x0: self.x0.max(other.x0), x1: self.x1.min(other.x1), y0: self.y0.max(other.y0), y1: self.y1.min(other.y1) }
    }
    pub fn is_empty(&self) -> bool {
        self.x0 >= self.x1 || self.y0 >= self.y1
    }
}

/// The pixels whose centres lie inside the projection's bounding box, clipped to the image.
pub fn pixel_rect(p: &Projection, width: usize, height: usize) -> Rect {
    // Pixel i has centre i + 0.5: keep i with |i + 0.5 - u| <= r, i.e. i in [lo, hi].
    // Casts of non-negative floats truncate (floor) and saturate; no libm calls.
    let span = |centre: f64, r: f64, n: usize| -> (usize, usize) {
        let (lo, hi) = (centre - r - 0.5, centre + r - 0.5);
        if !(hi >= 0.0) || !(lo < n as f64) {
            return (0, 0);
        }
        let lo = lo.max(0.0);
        let first = lo as usize + usize::from((lo as usize as f64) < lo);
        let end = (hi as usize + 1).min(n);
        if end <= first {
            (0, 0)
        } else {
            (first, end)
        }
    };
    let (x0, x1) = span(p.u, p.radius[0], width);
    let (y0, y1) = span(p.v, p.radius[1], height);
    Rect { x0, x1, y0, y1 }
}

/// The tile lists of one image.
#[derive(Clone, Debug, Default)]
pub struct TileBins {
    pub tiles_x: usize,
    pub tiles_y: usize,
    /// `offsets[t]..offsets[t + 1]` indexes `entries` for tile `t = ty * tiles_x + tx`.
    pub offsets: Vec<usize>,
    /// Gaussian index of each (tile, Gaussian) pair, depth-sorted within each tile.
    pub entries: Vec<u32>,
    /// `slot_offsets[g]..slot_offsets[g + 1]` indexes `slots`: the positions in `entries` of
    /// Gaussian `g`'s pairs, in ascending tile order.
    pub slot_offsets: Vec<usize>,
    pub slots: Vec<u32>,
}

impl TileBins {
    pub fn tile_rect(&self, tile: usize, width: usize, height: usize) -> Rect {
        let (tx, ty) = (tile % self.tiles_x, tile / self.tiles_x);
        Rect { x0: tx * TILE, x1: ((tx + 1) * TILE).min(width), y0: ty * TILE, y1: ((ty + 1) * TILE).min(height) }
    }
}

/// Where one Gaussian lands in an image.
#[derive(Clone, Copy, Debug, Default)]
pub struct Footprint {
    /// Its pixels ([`pixel_rect`]); empty when it cannot reach the image.
    pub rect: Rect,
    /// Camera-space depth of its mean (positive).
    pub z: f64,
}

impl Footprint {
    pub fn of(p: &Projection, width: usize, height: usize) -> Self {
        Footprint { rect: pixel_rect(p, width, height), z: p.z }
    }
}

/// Tile columns `tx0..tx1` and rows `ty0..ty1` a non-empty pixel rectangle overlaps.
fn tile_span(r: &Rect) -> (usize, usize, usize, usize) {
    (r.x0 / TILE, (r.x1 - 1) / TILE + 1, r.y0 / TILE, (r.y1 - 1) / TILE + 1)
}

/// Number of tiles a pixel rectangle overlaps: its (tile, Gaussian) pairs; None on overflow.
pub fn tiles_of(r: &Rect) -> Option<u64> {
    if r.is_empty() {
        return Some(0);
    }
    let (tx0, tx1, ty0, ty1) = tile_span(r);
    ((tx1 - tx0) as u64).checked_mul((ty1 - ty0) as u64)
}

/// Number of (tile, Gaussian) pairs `bin` makes of these footprints, without allocating;
/// `u64::MAX` if it overflows.
pub fn pairs(footprints: &[Footprint]) -> u64 {
    footprints.par_iter().map(|f| tiles_of(&f.rect)).try_reduce(|| 0, |a, b| a.checked_add(b)).unwrap_or(u64::MAX)
}

/// Bins the Gaussians of one image, one footprint each. Allocates two `u32` per (tile,
/// Gaussian) pair: the caller bounds them first ([`pairs`]).
pub fn bin(footprints: &[Footprint], width: usize, height: usize) -> TileBins {
    let tiles_x = width.div_ceil(TILE);
    let tiles_y = height.div_ceil(TILE);
    let n_tiles = tiles_x * tiles_y;
    let rect = |g: usize| &footprints[g].rect;

    // Each Gaussian's pair count (its slots) and each tile's, beside the front-to-back order of
    // the Gaussians.
    let count = || {
        let mut slot_offsets = vec![0usize; footprints.len() + 1];
        for (g, r) in footprints.iter().map(|f| &f.rect).enumerate() {
            let n = if r.is_empty() {
                0
            } else {
                let (tx0, tx1, ty0, ty1) = tile_span(r);
                (tx1 - tx0) * (ty1 - ty0)
            };
            slot_offsets[g + 1] = slot_offsets[g] + n;
        }
        let mut offsets = vec![0usize; n_tiles + 1];
        for r in footprints.iter().map(|f| &f.rect).filter(|r| !r.is_empty()) {
            let (tx0, tx1, ty0, ty1) = tile_span(r);
            for ty in ty0..ty1 {
                for c in &mut offsets[ty * tiles_x + tx0 + 1..ty * tiles_x + tx1 + 1] {
                    *c += 1;
                }
            }
        }
        for t in 0..n_tiles {
            offsets[t + 1] += offsets[t];
        }
        (slot_offsets, offsets)
    };
    // Depths are positive (>= near), so their IEEE bit patterns order like the numbers; the
    // stable sort of the Gaussians in index order orders them by (depth, index).
    let depth_order = || {
        let mut order: Vec<(u64, u32)> =
            footprints.par_iter().enumerate().filter(|(_, f)| !f.rect.is_empty()).map(|(g, f)| (f.z.to_bits(), g as u32)).collect();
        radix_sort(&mut order);
        order
    };
    let ((slot_offsets, offsets), order) = rayon::join(count, depth_order);
    let n_pairs = slot_offsets[footprints.len()];
    debug_assert_eq!(n_pairs, offsets[n_tiles]);
    let mut entries = vec![0u32; n_pairs];
    let mut slots = vec![0u32; n_pairs];
    let mut fill = offsets[..n_tiles].to_vec();
    for (k, &(_, g)) in order.iter().enumerate() {
        // Depth order visits the Gaussians' rects and slots at random: ask for them ahead.
        if let Some(&(_, ahead)) = order.get(k + 16) {
            crate::prefetch(std::slice::from_ref(rect(ahead as usize)));
            crate::prefetch(std::slice::from_ref(&slot_offsets[ahead as usize]));
        }
        let (tx0, tx1, ty0, ty1) = tile_span(rect(g as usize));
        let mut slot = slot_offsets[g as usize];
        for ty in ty0..ty1 {
            for t in ty * tiles_x + tx0..ty * tiles_x + tx1 {
                entries[fill[t]] = g;
                slots[slot] = fill[t] as u32;
                fill[t] += 1;
                slot += 1;
            }
        }
    }
    TileBins { tiles_x, tiles_y, offsets, entries, slot_offsets, slots }
}

/// Sorts by the keys, keeping items with equal keys in their order (LSD radix sort, a byte
/// per pass; bytes that all keys share are skipped).
fn radix_sort(items: &mut Vec<(u64, u32)>) {
    let mut counts = [[0usize; 256]; 8];
    for &(key, _) in items.iter() {
        for (d, c) in counts.iter_mut().enumerate() {
            c[(key >> (8 * d)) as usize & 255] += 1;
        }
    }
    let mut out = vec![(0u64, 0u32); items.len()];
    for (d, c) in counts.iter().enumerate() {
        if c.contains(&items.len()) {
            continue;
        }
        let mut at = [0usize; 256];
        for b in 1..256 {
            at[b] = at[b - 1] + c[b - 1];
        }
        for &item in items.iter() {
            let b = (item.0 >> (8 * d)) as usize & 255;
            out[at[b]] = item;
            at[b] += 1;
        }
        std::mem::swap(items, &mut out);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synthetic::SplitMix;

    #[test]
    fn radix_sort_orders_by_key_then_position() {
        let mut rng = SplitMix::new(3);
        for n in [0, 1, 2, 255, 1000] {
            // Few distinct keys (many ties) spread over all eight bytes, and one shared byte.
            let mut items: Vec<(u64, u32)> =
                (0..n).map(|i| (((rng.next_u64() % 37) * 0x0101_0101_0101_0101) & !0xff00, i as u32)).collect();
            let mut expected = items.clone();
            expected.sort_by_key(|&(k, i)| (k, i));
            radix_sort(&mut items);
            assert_eq!(items, expected, "n = {n}");
        }
    }

    fn splat(u: f64, v: f64, r: f64, z: f64) -> Option<Projection> {
        Some(Projection { u, v, conic: [1.0, 0.0, 1.0], z, radius: [r, r], sigma_max: 1.0 })
    }

    #[test]
    fn pixel_rect_keeps_exactly_the_centres_inside() {
        // Centre 10.0, radius 2.0: centres 8.5 .. 11.5 are pixels 8..=11.
        let r = pixel_rect(&splat(10.0, 10.0, 2.0, 1.0).unwrap(), 100, 100);
        assert_eq!((r.x0, r.x1, r.y0, r.y1), (8, 12, 8, 12));
        // Clipped at the image border; entirely outside gives an empty rect.
        let r = pixel_rect(&splat(1.0, 99.0, 3.0, 1.0).unwrap(), 100, 100);
        assert_eq!((r.x0, r.x1, r.y0, r.y1), (0, 4, 96, 100));
        assert!(pixel_rect(&splat(-10.0, 50.0, 3.0, 1.0).unwrap(), 100, 100).is_empty());
    }

    #[test]
    fn pairs_count_the_tiles_each_rect_overlaps() {
        // A 48 x 32 image: 3 x 2 tiles of 16 px.
        let fp = |x0, x1, y0, y1| Footprint { rect: Rect { x0, x1, y0, y1 }, z: 1.0 };
        let footprints = [
            fp(0, 16, 0, 16),   // tile 0 exactly: 1
            fp(15, 17, 15, 17), // across both boundaries: 2 x 2 = 4
            fp(16, 32, 0, 1),   // ends on a boundary: 1
            fp(0, 48, 0, 32),   // the whole image: 6
            fp(47, 48, 31, 32), // the last pixel: 1
            fp(5, 5, 0, 10),    // empty: 0
            fp(0, 17, 16, 32),  // 2 x 1 = 2
        ];
        let expected = [1, 4, 1, 6, 1, 0, 2];
        for (f, &n) in footprints.iter().zip(&expected) {
            assert_eq!(tiles_of(&f.rect), Some(n), "{:?}", f.rect);
        }
        assert_eq!(pairs(&footprints), 15);
        let bins = bin(&footprints, 48, 32);
        assert_eq!(bins.entries.len(), 15);
        let per_tile: Vec<usize> = bins.offsets.windows(2).map(|w| w[1] - w[0]).collect();
        assert_eq!(per_tile, [3, 3, 1, 3, 3, 2]);
        // The reported scene: 100 000 Gaussians over all of a 512 x 512 image (32 x 32 tiles).
        assert_eq!(pairs(&vec![fp(0, 512, 0, 512); 100_000]), 102_400_000);
        // Past u64: a rect's product is None, the sum saturates.
        let wide = fp(0, 1 << 36, 0, 1 << 35); // 2^32 x 2^31 tiles
        assert_eq!(tiles_of(&wide.rect), Some(1 << 63));
        assert_eq!(pairs(&[wide, wide]), u64::MAX);
        assert_eq!(tiles_of(&Rect { x0: 0, x1: usize::MAX, y0: 0, y1: usize::MAX }), None);
    }

    #[test]
    fn lists_are_depth_sorted_and_slots_point_back() {
        let projections = [
            splat(8.0, 8.0, 3.0, 3.0),   // tile 0 only
            splat(16.0, 16.0, 2.0, 1.0), // tiles 0, 1, 3, 4 (3x2 grid of 16px tiles)
            None,                        // skipped
            splat(40.0, 20.0, 1.0, 2.0), // tile 5
            splat(20.0, 8.0, 1.0, 1.0),  // tile 1, same depth as 1: tie by index
            splat(-50.0, 8.0, 1.0, 0.5), // outside
        ];
        let footprints: Vec<Footprint> = projections.iter().map(|p| p.map(|p| Footprint::of(&p, 48, 32)).unwrap_or_default()).collect();
        assert_eq!(pairs(&footprints), 7); // 1 + 4 + 1 + 1
        let bins = bin(&footprints, 48, 32);
        assert_eq!((bins.tiles_x, bins.tiles_y), (3, 2));
        let list = |t: usize| bins.entries[bins.offsets[t]..bins.offsets[t + 1]].to_vec();
        assert_eq!(list(0), vec![1, 0]);
        assert_eq!(list(1), vec![1, 4]);
        assert_eq!(list(2), Vec::<u32>::new());
        assert_eq!(list(3), vec![1]);
        assert_eq!(list(4), vec![1]);
        assert_eq!(list(5), vec![3]);
        let tile_of = |pos: usize| (0..6).find(|&t| bins.offsets[t] <= pos && pos < bins.offsets[t + 1]).unwrap();
        for g in 0..projections.len() {
            let slots = &bins.slots[bins.slot_offsets[g]..bins.slot_offsets[g + 1]];
            for &slot in slots {
                assert_eq!(bins.entries[slot as usize] as usize, g);
            }
            assert!(slots.windows(2).all(|w| tile_of(w[0] as usize) < tile_of(w[1] as usize)), "slots of {g} in tile order");
        }
        assert_eq!(bins.slots[bins.slot_offsets[1]..bins.slot_offsets[2]].len(), 4);
        assert_eq!(bins.slot_offsets[2], bins.slot_offsets[3]);
        assert_eq!(bins.slot_offsets[5], bins.slot_offsets[6]);
        assert_eq!(bins.slots.len(), bins.entries.len());
    }
}
