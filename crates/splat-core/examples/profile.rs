//! Runs one benchmark case in a loop and prints the best times, for `perf record` / `valgrind --tool=callgrind`:
//! `cargo run --release -p splat-core --example profile -- [N] [SIZE] [C] [ITERS]`.

use splat_core::{backward, forward, synthetic, Camera, Gaussians, Rendered, Settings, DEFAULT_MAX_PAIR_BYTES};
use std::time::Instant;

/// As the Python extension's (`QSGF_BLOCK_CACHE=0` to time the system allocator alone).
#[global_allocator]
static ALLOCATOR: splat_core::BlockCache = splat_core::BlockCache::new();

fn main() {
    let arg = |i: usize, d: usize| std::env::args().nth(i).and_then(|s| s.parse().ok()).unwrap_or(d);
    let (n, size, c, iters) = (arg(1, 20_000), arg(2, 128), arg(3, 6), arg(4, 50));
    let mut sc = synthetic::random_scene(n, c, 0.005, 0.02, 7);
    if std::env::var("SORTED").is_ok() {
        let mut idx: Vec<usize> = (0..n).collect();
        idx.sort_by(|&a, &b| sc.means[3 * a + 2].total_cmp(&sc.means[3 * b + 2]));
        let perm = |v: &Vec<f64>, k: usize| idx.iter().flat_map(|&i| v[k * i..k * i + k].to_vec()).collect::<Vec<f64>>();
        sc = synthetic::Scene {
            means: perm(&sc.means, 3),
            quats: perm(&sc.quats, 4),
            scales: perm(&sc.scales, 3),
            opacities: perm(&sc.opacities, 1),
            features: perm(&sc.features, c),
        };
    }
    let f32v = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
    let (m, q, s, o, f) = (f32v(&sc.means), f32v(&sc.quats), f32v(&sc.scales), f32v(&sc.opacities), f32v(&sc.features));
    let gs = Gaussians { means: &m, quats: &q, scales: &s, opacities: &o, features: &f, batch: 1, count: n, channels: c };
    let sz = size as f64;
    let cams = [Camera::looking_forward(sz, sz, sz / 2.0, sz / 2.0)];
    let st =
        Settings { width: size, height: size, near: 0.01, eps2d: 0.3, background: vec![0.0f32; c], max_pair_bytes: DEFAULT_MAX_PAIR_BYTES };
    let hw = size * size;
    let up = Rendered { features: vec![1.0f32; hw * c], alpha: vec![1.0; hw], depth: vec![1.0; hw] };
    let (mut tf, mut tb) = (f64::INFINITY, f64::INFINITY);
    let (mut pairs, mut visits, mut blends, mut chunks) = (0, 0, 0, 0);
    for _ in 0..iters {
        let t0 = Instant::now();
        let (_, state) = forward(&gs, &cams, &st).unwrap();
        let t1 = Instant::now();
        let g = backward(&gs, &cams, &st, &state, &up.view());
        let t2 = Instant::now();
        std::hint::black_box(g);
        (pairs, visits, blends, chunks) = (state.pairs(), state.visits(), state.blends(), state.chunks());
        tf = tf.min((t1 - t0).as_secs_f64());
        tb = tb.min((t2 - t1).as_secs_f64());
    }
    println!(
        "n={n} size={size} c={c} pairs={pairs} chunks={chunks}: best of {iters}: forward {:.3} ms, backward {:.3} ms",
        tf * 1e3,
        tb * 1e3
    );
    // Floating-point operations of the blending loops, counted from blend.rs (an FMA is 2), per
    // useful lane: per visited pixel (a pixel of a bounding box inside a tile), sigma (4), exp
    // (22), alpha (1), the lane's offset (1); per blend, the transmittance and weight (3), C
    // channels and the depth (2 C + 2); the reverse pass per blend, 42 + 4 C. The loops run
    // `chunks` x LANES lanes, `visits` of them useful. Projection, binning and the gradient
    // reduction are not counted.
    let fwd_flops = visits as f64 * 29.0 + blends as f64 * (5.0 + 2.0 * c as f64);
    let bwd_flops = blends as f64 * (42.0 + 4.0 * c as f64);
    println!(
        "visits={visits} blends={blends} ({:.0} % of the lanes useful): forward {:.1} ns per visit, backward {:.1} ns per blend; \
         blending {:.1} + {:.1} MFLOP, {:.2} GFLOP/s over the whole forward+backward",
        100.0 * visits as f64 / (chunks * splat_core::blend::LANES) as f64,
        tf * 1e9 / visits as f64,
        tb * 1e9 / blends as f64,
        fwd_flops / 1e6,
        bwd_flops / 1e6,
        (fwd_flops + bwd_flops) / (tf + tb) / 1e9
    );
}
