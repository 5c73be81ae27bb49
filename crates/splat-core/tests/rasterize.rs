//! End-to-end checks of the rasterizer on tiny scenes: a closed-form image, gradients
//! against central finite differences in f64, and bit-identical gradients across thread
//! counts.

use splat_core::{backward, forward, synthetic, Camera, Gaussians, Rendered, Settings, DEFAULT_MAX_PAIR_BYTES};

fn settings(w: usize, h: usize, c: usize) -> Settings<f64> {
    Settings {
        width: w,
        height: h,
        near: 0.01,
        eps2d: 0.3,
        background: (0..c).map(|i| 0.1 * i as f64).collect(),
        max_pair_bytes: DEFAULT_MAX_PAIR_BYTES,
    }
}

#[test]
fn single_isotropic_gaussian_matches_closed_form() {
    // One Gaussian on the optical axis: Sigma' = (f s / z)^2 I + eps I.
    let (f, z, s, o, eps) = (40.0, 2.0, 0.05, 0.7, 0.3);
    let means = [0.0, 0.0, z];
    let quats = [1.0, 0.0, 0.0, 0.0];
    let scales = [s, s, s];
    let opac = [o];
    let feats = [0.25, 1.0];
    let gs =
        Gaussians { means: &means, quats: &quats, scales: &scales, opacities: &opac, features: &feats, batch: 1, count: 1, channels: 2 };
    let (w, h) = (21, 17);
    let (cx, cy) = (10.3, 8.6);
    let cams = [Camera::looking_forward(f, f, cx, cy)];
    let st = Settings { width: w, height: h, near: 0.01, eps2d: eps, background: vec![0.5, 0.0], max_pair_bytes: DEFAULT_MAX_PAIR_BYTES };
    let (img, _) = forward(&gs, &cams, &st).unwrap();
    let var = (f * s / z).powi(2) + eps;
    for y in 0..h {
        for x in 0..w {
            let (dx, dy) = (x as f64 + 0.5 - cx, y as f64 + 0.5 - cy);
            let a_raw = o * (-0.5 * (dx * dx + dy * dy) / var).exp();
            let a = if a_raw >= 1.0 / 255.0 { a_raw.min(0.99) } else { 0.0 };
            let p = y * w + x;
            assert!((img.alpha[p] - a).abs() < 1e-12);
            assert!((img.features[2 * p] - (a * 0.25 + (1.0 - a) * 0.5)).abs() < 1e-12);
            assert!((img.features[2 * p + 1] - a).abs() < 1e-12);
            assert!((img.depth[p] - a * z).abs() < 1e-12);
        }
    }
}

struct Case {
    scene: synthetic::Scene,
    n: usize,
    c: usize,
    w: usize,
    h: usize,
}

fn case(n: usize, c: usize, seed: u64) -> Case {
    Case { scene: synthetic::random_scene(n, c, 0.05, 0.3, seed), n, c, w: 23, h: 19 }
}

fn gaussians<'a>(s: &'a synthetic::Scene, n: usize, c: usize) -> Gaussians<'a, f64> {
    Gaussians {
        means: &s.means,
        quats: &s.quats,
        scales: &s.scales,
        opacities: &s.opacities,
        features: &s.features,
        batch: 1,
        count: n,
        channels: c,
    }
}

/// Loss = sum of outputs weighted by fixed pseudo-random weights.
fn weights(cs: &Case) -> Rendered<f64> {
    let mut r = synthetic::SplitMix::new(99);
    let hw = cs.w * cs.h;
    Rendered {
        features: (0..hw * cs.c).map(|_| r.uniform(-1.0, 1.0)).collect(),
        alpha: (0..hw).map(|_| r.uniform(-1.0, 1.0)).collect(),
        depth: (0..hw).map(|_| r.uniform(-1.0, 1.0)).collect(),
    }
}

fn loss(cs: &Case, scene: &synthetic::Scene, wts: &Rendered<f64>) -> f64 {
    let cams = [Camera::looking_forward(12.0, 11.0, 11.0, 9.5)];
    let (img, _) = forward(&gaussians(scene, cs.n, cs.c), &cams, &settings(cs.w, cs.h, cs.c)).unwrap();
    let dot = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f64>();
    dot(&img.features, &wts.features) + dot(&img.alpha, &wts.alpha) + dot(&img.depth, &wts.depth)
}

/// Which parameter array of a scene a finite difference perturbs.
type FieldOf = fn(&mut synthetic::Scene) -> &mut Vec<f64>;

#[test]
fn gradients_match_central_differences() {
    for seed in 0..3 {
        let cs = case(12, 3, seed);
        let wts = weights(&cs);
        let cams = [Camera::looking_forward(12.0, 11.0, 11.0, 9.5)];
        let st = settings(cs.w, cs.h, cs.c);
        let gs = gaussians(&cs.scene, cs.n, cs.c);
        let (_, state) = forward(&gs, &cams, &st).unwrap();
        let g = backward(&gs, &cams, &st, &state, &wts.view());
        let h = 1e-6;
        let fields: [(&str, FieldOf, &Vec<f64>); 5] = [
            ("means", |s| &mut s.means, &g.means),
            ("quats", |s| &mut s.quats, &g.quats),
            ("scales", |s| &mut s.scales, &g.scales),
            ("opacities", |s| &mut s.opacities, &g.opacities),
            ("features", |s| &mut s.features, &g.features),
        ];
        for (name, field, analytic) in fields {
            for (i, &value) in analytic.iter().enumerate() {
                let mut plus = cs.scene.clone();
                field(&mut plus)[i] += h;
                let mut minus = cs.scene.clone();
                field(&mut minus)[i] -= h;
                let numeric = (loss(&cs, &plus, &wts) - loss(&cs, &minus, &wts)) / (2.0 * h);
                assert!(
                    (value - numeric).abs() <= 1e-5 * (1.0 + numeric.abs()),
                    "seed {seed} {name}[{i}]: analytic {value} vs numeric {numeric}"
                );
            }
        }
    }
}

#[test]
fn gradients_are_identical_across_thread_counts() {
    let sc = synthetic::random_scene(3000, 6, 0.01, 0.05, 5);
    let gs = Gaussians {
        means: &sc.means,
        quats: &sc.quats,
        scales: &sc.scales,
        opacities: &sc.opacities,
        features: &sc.features,
        batch: 2,
        count: 1500,
        channels: 6,
    };
    let cams = [Camera::looking_forward(64.0, 64.0, 32.0, 32.0), Camera::looking_forward(50.0, 70.0, 30.0, 28.0)];
    let st = Settings { width: 64, height: 56, near: 0.01, eps2d: 0.3, background: vec![0.0; 6], max_pair_bytes: DEFAULT_MAX_PAIR_BYTES };
    let mut r = synthetic::SplitMix::new(1);
    let n = 2 * 64 * 56;
    let up = Rendered {
        features: (0..n * 6).map(|_| r.uniform(-1.0, 1.0)).collect(),
        alpha: (0..n).map(|_| r.uniform(-1.0, 1.0)).collect(),
        depth: (0..n).map(|_| r.uniform(-1.0, 1.0)).collect(),
    };
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        pool.install(|| {
            let (img, state) = forward(&gs, &cams, &st).unwrap();
            (img.features, backward(&gs, &cams, &st, &state, &up.view()))
        })
    };
    let (img1, g1) = run(1);
    let (img4, g4) = run(4);
    let (_, g4b) = run(4);
    assert_eq!(img1, img4);
    for (a, b) in [(&g1, &g4), (&g4, &g4b)] {
        assert_eq!(a.means, b.means);
        assert_eq!(a.quats, b.quats);
        assert_eq!(a.scales, b.scales);
        assert_eq!(a.opacities, b.opacities);
        assert_eq!(a.features, b.features);
    }
    assert!(g1.means.iter().any(|&x| x != 0.0));
}
