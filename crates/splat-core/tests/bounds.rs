//! The bound on (tile, Gaussian) pairs: a call over `Settings::max_pair_bytes` is refused
//! with its exact pair count before any pair buffer is allocated. An allocator that records
//! the largest block asked for shows what the call allocated (one test, so nothing else runs
//! beside it in this binary).

use splat_core::{forward, pair_bytes, Camera, Gaussians, Settings, Splat, TooManyPairs, DEFAULT_MAX_PAIR_BYTES, TILE};
use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

struct Largest;

static LARGEST: AtomicUsize = AtomicUsize::new(0);

// SAFETY: every call is passed on to the system allocator unchanged.
unsafe impl GlobalAlloc for Largest {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        LARGEST.fetch_max(layout.size(), Ordering::Relaxed);
        System.alloc(layout)
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        LARGEST.fetch_max(layout.size(), Ordering::Relaxed);
        System.alloc_zeroed(layout)
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        LARGEST.fetch_max(new_size, Ordering::Relaxed);
        System.realloc(ptr, layout, new_size)
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        System.dealloc(ptr, layout)
    }
}

#[global_allocator]
static ALLOCATOR: Largest = Largest;

/// `batch` scenes of `n` Gaussians that each cover all of a `size` x `size` image (scale 50
/// at depth 2); scene `b` keeps the first `n >> b` of them, the others have opacity 0.
struct Big {
    means: Vec<f32>,
    quats: Vec<f32>,
    scales: Vec<f32>,
    opacities: Vec<f32>,
    features: Vec<f32>,
    n: usize,
    batch: usize,
    cams: Vec<Camera>,
    settings: Settings<f32>,
}

impl Big {
    fn new(n: usize, batch: usize, size: usize) -> Self {
        let m = n * batch;
        let f = size as f64 / 2.0;
        Big {
            means: [0.0, 0.0, 2.0].repeat(m),
            quats: [1.0, 0.0, 0.0, 0.0].repeat(m),
            scales: vec![50.0; 3 * m],
            opacities: (0..m).map(|i| if i % n < n >> (i / n) { 0.5 } else { 0.0 }).collect(),
            features: vec![1.0; m],
            n,
            batch,
            cams: vec![Camera::looking_forward(f, f, f, f); batch],
            settings: Settings { width: size, height: size, near: 0.01, eps2d: 0.3, background: vec![0.0], max_pair_bytes: 0 },
        }
    }
    fn gaussians(&self) -> Gaussians<'_, f32> {
        Gaussians {
            means: &self.means,
            quats: &self.quats,
            scales: &self.scales,
            opacities: &self.opacities,
            features: &self.features,
            batch: self.batch,
            count: self.n,
            channels: 1,
        }
    }
    /// Forward at `limit`: the state's pairs or the refusal, and the largest block allocated.
    fn forward(&mut self, limit: u64) -> (Result<usize, TooManyPairs>, usize) {
        self.settings.max_pair_bytes = limit;
        LARGEST.store(0, Ordering::Relaxed);
        let out = forward(&self.gaussians(), &self.cams, &self.settings).map(|(_, state)| state.pairs());
        (out, LARGEST.load(Ordering::Relaxed))
    }
}

#[test]
fn calls_over_the_limit_are_refused_before_allocating_pairs() {
    let per_pair = pair_bytes::<f32>(1);
    // 2 images of 64 x 64 (16 tiles): 10 and 5 Gaussians, 240 pairs. At exactly their bytes
    // the call renders; one byte less and it is refused, with the figures.
    let mut small = Big::new(10, 2, 64);
    let bytes = 240 * per_pair;
    assert_eq!(small.forward(bytes).0, Ok(240));
    let err = small.forward(bytes - 1).0.unwrap_err();
    let max_pairs = (bytes - 1) / per_pair;
    assert_eq!(err, TooManyPairs { pairs: 240, bytes, limit: bytes - 1, max_pairs, image: 0, image_pairs: 160 });
    let message = err.to_string();
    assert!(message.starts_with("the images need 240 tile-Gaussian pairs together, over the 239 one call may have: "), "{message}");
    assert!(message.contains("above the limit of") && message.contains("(Settings::max_pair_bytes)"), "{message}");
    assert!(message.ends_with("or raise the limit"), "{message}");
    assert_eq!(small.forward(DEFAULT_MAX_PAIR_BYTES).0, Ok(240));

    // 200 Gaussians over a 1024 x 1024 image: 200 x 4096 = 819 200 pairs, ~200 MB of
    // buffers. Refused at 1 MiB, and nothing the size of even one band's share of them (the
    // record offsets of a tile row, 4 bytes a pair) was allocated.
    let mut big = Big::new(200, 1, 1024);
    let (out, largest) = big.forward(1 << 20);
    let err = out.unwrap_err();
    assert_eq!((err.pairs, err.image, err.image_pairs), (819_200, 0, 819_200));
    assert_eq!((err.bytes, err.limit, err.max_pairs), (819_200 * per_pair, 1 << 20, (1 << 20) / per_pair));
    let band_offsets = 200 * (1024 / TILE) * 4;
    assert!(largest < band_offsets, "a refused call allocated a block of {largest} bytes");
    assert!(largest >= 200 * std::mem::size_of::<Splat<f32>>(), "the splats ({largest} bytes) were counted");
    let message = err.to_string();
    assert!(message.starts_with("image 0 needs 819200 tile-Gaussian pairs, over the 4262 one image may have: ~"), "{message}");
    assert!(message.contains("192.2 MiB of work lists, above the limit of 1.0 MiB (Settings::max_pair_bytes)"), "{message}");
}
