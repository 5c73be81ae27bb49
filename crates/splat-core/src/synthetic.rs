//! Reproducible random scenes for tests and benchmarks (no `rand` dependency).

/// SplitMix64: a small, well-mixed deterministic generator.
pub struct SplitMix(u64);

impl SplitMix {
    pub fn new(seed: u64) -> Self {
        SplitMix(seed)
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [lo, hi).
    pub fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * ((self.next_u64() >> 11) as f64 / (1u64 << 53) as f64)
    }
}

/// Flat arrays of one scene of `n` Gaussians with `c` channels, in front of a camera at the
/// origin looking down +z: means in [-1, 1]^2 x [2, 4], log-uniform scales in
/// [`scale_lo`, `scale_hi`], opacities in [0.05, 1], features in [0, 1].
#[derive(Clone, Debug)]
pub struct Scene {
    pub means: Vec<f64>,
    pub quats: Vec<f64>,
    pub scales: Vec<f64>,
    pub opacities: Vec<f64>,
    pub features: Vec<f64>,
}

pub fn random_scene(n: usize, c: usize, scale_lo: f64, scale_hi: f64, seed: u64) -> Scene {
    let mut r = SplitMix::new(seed);
    let mut s = Scene {
        means: Vec::with_capacity(3 * n),
        quats: Vec::with_capacity(4 * n),
        scales: Vec::with_capacity(3 * n),
        opacities: Vec::with_capacity(n),
        features: Vec::with_capacity(c * n),
    };
    let (llo, lhi) = (scale_lo.ln(), scale_hi.ln());
    for _ in 0..n {
        s.means.extend([r.uniform(-1.0, 1.0), r.uniform(-1.0, 1.0), r.uniform(2.0, 4.0)]);
        s.quats.extend((0..4).map(|_| r.uniform(-1.0, 1.0)));
        s.scales.extend((0..3).map(|_| r.uniform(llo, lhi).exp()));
        s.opacities.push(r.uniform(0.05, 1.0));
        s.features.extend((0..c).map(|_| r.uniform(0.0, 1.0)));
    }
    s
}
