//! Forward and forward+backward timings of the rasterizer over N, image size and channels.
//! Scenes: `synthetic::random_scene` with scales in [0.005, 0.02] (a few pixels each at
//! 128^2, like the unprojected depth points QGFS renders), camera fx = fy = image width.

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use splat_core::{backward, forward, synthetic, Camera, Gaussians, Rendered, Settings, DEFAULT_MAX_PAIR_BYTES};
use std::time::Duration;

fn to32(v: &[f64]) -> Vec<f32> {
    v.iter().map(|&x| x as f32).collect()
}

fn bench(cr: &mut Criterion) {
    let mut group = cr.benchmark_group("rasterize_f32");
    group.sample_size(10).warm_up_time(Duration::from_millis(300)).measurement_time(Duration::from_secs(2));
    for &n in &[5_000usize, 20_000, 100_000] {
        for &size in &[128usize, 256] {
            for &c in &[3usize, 6, 16] {
                let sc = synthetic::random_scene(n, c, 0.005, 0.02, 7);
                let (m, q, s, o, f) = (to32(&sc.means), to32(&sc.quats), to32(&sc.scales), to32(&sc.opacities), to32(&sc.features));
                let gs = Gaussians { means: &m, quats: &q, scales: &s, opacities: &o, features: &f, batch: 1, count: n, channels: c };
                let sz = size as f64;
                let cams = [Camera::looking_forward(sz, sz, sz / 2.0, sz / 2.0)];
                let st = Settings {
                    width: size,
                    height: size,
                    near: 0.01,
                    eps2d: 0.3,
                    background: vec![0.0f32; c],
                    max_pair_bytes: DEFAULT_MAX_PAIR_BYTES,
                };
                let id = format!("n{n}_{size}px_c{c}");
                group.bench_function(BenchmarkId::new("forward", &id), |bch| bch.iter(|| forward(&gs, &cams, &st).unwrap()));
                let hw = size * size;
                let up = Rendered { features: vec![1.0f32; hw * c], alpha: vec![1.0; hw], depth: vec![1.0; hw] };
                group.bench_function(BenchmarkId::new("forward_backward", &id), |bch| {
                    bch.iter(|| {
                        let (_, state) = forward(&gs, &cams, &st).unwrap();
                        backward(&gs, &cams, &st, &state, &up.view())
                    })
                });
            }
        }
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
