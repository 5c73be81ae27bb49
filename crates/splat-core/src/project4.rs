//! The projection of [`crate::project`] (paper eq. 2-3) and its backward pass on four
//! Gaussians at once, each step one AVX instruction on four `f64` lanes. CPUs without AVX
//! (and other architectures) run the scalar functions of [`crate::project`] lane by lane.
//!
//! The scalar functions are the reference: lane `i` gives their result for Gaussian `i` to
//! rounding (the same arithmetic, in another order where glam's matrix products include the
//! zeros of the Jacobian), and culls the same Gaussians. The tests check one against the
//! other.

use crate::camera::Camera;
use crate::project::{GaussianGrad, Projection, ProjectionGrad};

/// Gaussians per call.
pub const WIDTH: usize = 4;

/// Four Gaussians' 3D parameters, lane `i` of every array being Gaussian `i`.
#[derive(Clone, Copy, Debug, Default)]
pub struct Four {
    pub mean: [[f64; WIDTH]; 3],
    /// Quaternion (w, x, y, z), not necessarily normalised.
    pub quat: [[f64; WIDTH]; 4],
    pub scale: [[f64; WIDTH]; 3],
}

impl Four {
    /// Gaussian `i`'s mean, quaternion and scales.
    pub fn lane(&self, i: usize) -> (glam::DVec3, glam::DVec4, glam::DVec3) {
        let (m, q, s) = (&self.mean, &self.quat, &self.scale);
        (
            glam::DVec3::new(m[0][i], m[1][i], m[2][i]),
            glam::DVec4::new(q[0][i], q[1][i], q[2][i], q[3][i]),
            glam::DVec3::new(s[0][i], s[1][i], s[2][i]),
        )
    }
}

/// [`crate::project::project`] of four Gaussians.
pub fn project(g: &Four, opacity: [f64; WIDTH], cam: &Camera, eps2d: f64, near: f64) -> [Option<Projection>; WIDTH] {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx") {
        // SAFETY: the CPU supports AVX, checked just above.
        return unsafe { avx::project(g, opacity, cam, eps2d, near) };
    }
    std::array::from_fn(|i| {
        let (m, q, s) = g.lane(i);
        crate::project::project(m, q, s, opacity[i], cam, eps2d, near)
    })
}

/// [`crate::project::project_backward`] of four Gaussians.
pub fn project_backward(g: &Four, cam: &Camera, eps2d: f64, near: f64, grad: &[ProjectionGrad; WIDTH]) -> [GaussianGrad; WIDTH] {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx") {
        // SAFETY: the CPU supports AVX, checked just above.
        return unsafe { avx::project_backward(g, cam, eps2d, near, grad) };
    }
    std::array::from_fn(|i| {
        let (m, q, s) = g.lane(i);
        crate::project::project_backward(m, q, s, cam, eps2d, near, &grad[i])
    })
}

/// The four-lane arithmetic. Everything in it is inlined into its two `target_feature` entry
/// points, so it only runs on CPUs with AVX.
#[cfg(target_arch = "x86_64")]
mod avx {
    // `!(x >= y)` is meant: it is also true when x is NaN, which must be rejected too.
    #![allow(clippy::neg_cmp_op_on_partial_ord)]

    use super::*;
    use crate::project::ALPHA_MIN;
    use std::arch::x86_64::*;
    use std::ops::{Add, Div, Mul, Neg, Sub};

    /// `[e(0), e(1), e(2)]` (and `[e(0), .., e(3)]`) written out: closures handed to
    /// `std::array::from_fn` were left as calls that pass the registers through memory.
    macro_rules! by3 {
        (|$k:ident| $e:expr) => {
            [
                {
                    let $k = 0;
                    $e
                },
                {
                    let $k = 1;
                    $e
                },
                {
                    let $k = 2;
                    $e
                },
            ]
        };
    }
    macro_rules! by4 {
        (|$k:ident| $e:expr) => {
            [
                {
                    let $k = 0;
                    $e
                },
                {
                    let $k = 1;
                    $e
                },
                {
                    let $k = 2;
                    $e
                },
                {
                    let $k = 3;
                    $e
                },
            ]
        };
    }

    #[target_feature(enable = "avx")]
    pub fn project(g: &Four, opacity: [f64; WIDTH], cam: &Camera, eps2d: f64, near: f64) -> [Option<Projection>; WIDTH] {
        project_lanes(g, opacity, cam, eps2d, near)
    }

    #[target_feature(enable = "avx")]
    pub fn project_backward(g: &Four, cam: &Camera, eps2d: f64, near: f64, grad: &[ProjectionGrad; WIDTH]) -> [GaussianGrad; WIDTH] {
        project_backward_lanes(g, cam, eps2d, near, grad)
    }

    /// Four `f64` lanes in one AVX register.
    #[derive(Clone, Copy)]
    struct D4(__m256d);

    macro_rules! lanewise {
        ($trait:ident, $f:ident, $intrinsic:ident) => {
            impl $trait for D4 {
                type Output = D4;
                #[inline(always)]
                fn $f(self, b: D4) -> D4 {
                    // SAFETY: only reached from the AVX entry points above.
                    unsafe { D4($intrinsic(self.0, b.0)) }
                }
            }
        };
    }
    lanewise!(Add, add, _mm256_add_pd);
    lanewise!(Sub, sub, _mm256_sub_pd);
    lanewise!(Mul, mul, _mm256_mul_pd);
    lanewise!(Div, div, _mm256_div_pd);

    impl Neg for D4 {
        type Output = D4;
        #[inline(always)]
        fn neg(self) -> D4 {
            // SAFETY: as above. Flipping the sign bit is exactly `-x`.
            unsafe { D4(_mm256_xor_pd(self.0, _mm256_set1_pd(-0.0))) }
        }
    }

    impl D4 {
        #[inline(always)]
        fn splat(x: f64) -> D4 {
            // SAFETY: as above.
            unsafe { D4(_mm256_set1_pd(x)) }
        }
        #[inline(always)]
        fn load(x: &[f64; WIDTH]) -> D4 {
            // SAFETY: as above; `x` holds four values.
            unsafe { D4(_mm256_loadu_pd(x.as_ptr())) }
        }
        #[inline(always)]
        fn lanes(self) -> [f64; WIDTH] {
            let mut out = [0.0; WIDTH];
            // SAFETY: as above; `out` holds four values.
            unsafe { _mm256_storeu_pd(out.as_mut_ptr(), self.0) };
            out
        }
        #[inline(always)]
        fn sqrt(self) -> D4 {
            // SAFETY: as above.
            unsafe { D4(_mm256_sqrt_pd(self.0)) }
        }
    }

    type V3 = [D4; 3];

    #[inline(always)]
    fn dot(a: &V3, b: &V3) -> D4 {
        a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
    }

    #[inline(always)]
    fn scaled(a: &V3, s: D4) -> V3 {
        [a[0] * s, a[1] * s, a[2] * s]
    }

    #[inline(always)]
    fn plus(a: &V3, b: &V3) -> V3 {
        [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
    }

    /// Rows of the camera rotation `W` as constants (`w[i][j]` is row `i`, column `j`).
    #[inline(always)]
    fn camera_rows(cam: &Camera) -> [[D4; 3]; 3] {
        by3!(|i| by3!(|j| D4::splat(cam.rotation.col(j)[i])))
    }

    /// The matrix of columns `m` times `v`.
    #[inline(always)]
    fn columns_times(m: &[V3; 3], v: &V3) -> V3 {
        by3!(|i| m[0][i] * v[0] + m[1][i] * v[1] + m[2][i] * v[2])
    }

    /// `W v` and `W^T v`.
    #[inline(always)]
    fn rotate(w: &[[D4; 3]; 3], v: &V3) -> V3 {
        by3!(|i| w[i][0] * v[0] + w[i][1] * v[1] + w[i][2] * v[2])
    }
    #[inline(always)]
    fn rotate_back(w: &[[D4; 3]; 3], v: &V3) -> V3 {
        by3!(|i| w[0][i] * v[0] + w[1][i] * v[1] + w[2][i] * v[2])
    }

    /// What the forward and backward passes share (see `project::Geometry`): with `M = R S` and
    /// the rows `j0, j1` of the Jacobian `J`, `p_i = M^T W^T j_i` and the screen covariance is
    /// `[[p0.p0, p0.p1], [p0.p1, p1.p1]] + eps2d I`.
    struct Geometry {
        p: V3,
        q_unit: [D4; 4],
        q_norm: D4,
        scale: V3,
        /// Columns of the rotation and of `M`.
        rot: [V3; 3],
        m: [V3; 3],
        jw0: V3,
        jw1: V3,
        p0: V3,
        p1: V3,
        cov2d: [D4; 3],
        det: D4,
        /// Lanes whose geometry is defined (in front of `near`, non-zero quaternion, invertible
        /// screen covariance).
        valid: [bool; WIDTH],
    }

    #[inline(always)]
    fn geometry(g: &Four, w: &[[D4; 3]; 3], cam: &Camera, eps2d: f64, near: f64) -> Geometry {
        let t = [D4::splat(cam.translation.x), D4::splat(cam.translation.y), D4::splat(cam.translation.z)];
        let (mean, scale) = (by3!(|k| D4::load(&g.mean[k])), by3!(|k| D4::load(&g.scale[k])));
        let p = plus(&rotate(w, &mean), &t);
        let [qw, qx, qy, qz] = by4!(|k| D4::load(&g.quat[k]));
        let q_norm = (qw * qw + qx * qx + qy * qy + qz * qz).sqrt();
        let q_unit = [qw / q_norm, qx / q_norm, qy / q_norm, qz / q_norm];
        let [w_, x, y, z] = q_unit;
        let (one, two) = (D4::splat(1.0), D4::splat(2.0));
        let rot = [
            [one - two * (y * y + z * z), two * (x * y + w_ * z), two * (x * z - w_ * y)],
            [two * (x * y - w_ * z), one - two * (x * x + z * z), two * (y * z + w_ * x)],
            [two * (x * z + w_ * y), two * (y * z - w_ * x), one - two * (x * x + y * y)],
        ];
        let m: [V3; 3] = by3!(|k| scaled(&rot[k], scale[k]));
        let (fx, fy) = (D4::splat(cam.fx), D4::splat(cam.fy));
        let iz = one / p[2];
        let iz2 = one / (p[2] * p[2]);
        // j0 = (fx / z, 0, -fx x / z^2), j1 = (0, fy / z, -fy y / z^2); W^T j: column i of W
        // dotted with j, without the zero terms.
        let (j0x, j0z) = (fx * iz, -(fx * p[0]) * iz2);
        let (j1y, j1z) = (fy * iz, -(fy * p[1]) * iz2);
        let jw0: V3 = by3!(|i| w[0][i] * j0x + w[2][i] * j0z);
        let jw1: V3 = by3!(|i| w[1][i] * j1y + w[2][i] * j1z);
        let p0: V3 = by3!(|k| dot(&m[k], &jw0));
        let p1: V3 = by3!(|k| dot(&m[k], &jw1));
        let eps = D4::splat(eps2d);
        let a = dot(&p0, &p0) + eps;
        let b = dot(&p0, &p1);
        let c = dot(&p1, &p1) + eps;
        let det = a * c - b * b;
        let (pz, qn, dt) = (p[2].lanes(), q_norm.lanes(), det.lanes());
        let valid = std::array::from_fn(|i| pz[i] >= near && qn[i] > 0.0 && dt[i] > 0.0);
        Geometry { p, q_unit, q_norm, scale, rot, m, jw0, jw1, p0, p1, cov2d: [a, b, c], det, valid }
    }

    #[inline(always)]
    fn project_lanes(g: &Four, opacity: [f64; WIDTH], cam: &Camera, eps2d: f64, near: f64) -> [Option<Projection>; WIDTH] {
        let w = camera_rows(cam);
        let geo = geometry(g, &w, cam, eps2d, near);
        let [a, b, c] = geo.cov2d;
        let u = D4::splat(cam.fx) * geo.p[0] / geo.p[2] + D4::splat(cam.cx);
        let v = D4::splat(cam.fy) * geo.p[1] / geo.p[2] + D4::splat(cam.cy);
        let conic = [(c / geo.det).lanes(), (-b / geo.det).lanes(), (a / geo.det).lanes()];
        let (a, c, u, v, z) = (a.lanes(), c.lanes(), u.lanes(), v.lanes(), geo.p[2].lanes());
        std::array::from_fn(|i| {
            let o = opacity[i];
            if !(o >= ALPHA_MIN) || !geo.valid[i] {
                return None;
            }
            let sigma_max = (255.0 * o).ln();
            let widen = |var: f64| (2.0 * sigma_max * var).sqrt() * (1.0 + 1e-6) + 1e-3;
            let radius = [widen(a[i]), widen(c[i])];
            if !(radius[0].is_finite() && radius[1].is_finite()) {
                return None;
            }
            Some(Projection { u: u[i], v: v[i], conic: [conic[0][i], conic[1][i], conic[2][i]], z: z[i], radius, sigma_max })
        })
    }

    #[inline(always)]
    fn project_backward_lanes(g: &Four, cam: &Camera, eps2d: f64, near: f64, grad: &[ProjectionGrad; WIDTH]) -> [GaussianGrad; WIDTH] {
        let w = camera_rows(cam);
        let geo = geometry(g, &w, cam, eps2d, near);
        let (gu, gv, gz) = (D4::load(&by4!(|i| grad[i].u)), D4::load(&by4!(|i| grad[i].v)), D4::load(&by4!(|i| grad[i].z)));
        let [ga_c, gb_c, gc_c] = by3!(|k| D4::load(&by4!(|i| grad[i].conic[k])));
        let [a, b, c] = geo.cov2d;
        let two = D4::splat(2.0);
        // Conic (A, B, C) = (c, -b, a) / det, det = a c - b^2.
        let d2 = geo.det * geo.det;
        let g_a = (-ga_c * c * c + gb_c * b * c - gc_c * b * b) / d2;
        let g_b = (two * ga_c * b * c - gb_c * (a * c + b * b) + two * gc_c * a * b) / d2;
        let g_c = (-ga_c * b * b + gb_c * a * b - gc_c * a * a) / d2;
        // a = p0.p0 + eps, b = p0.p1, c = p1.p1 + eps; p_i = M^T jw_i; jw_i = W^T j_i.
        let g_p0 = plus(&scaled(&geo.p0, two * g_a), &scaled(&geo.p1, g_b));
        let g_p1 = plus(&scaled(&geo.p0, g_b), &scaled(&geo.p1, two * g_c));
        // Column k of dL/dM is jw0 g_p0[k] + jw1 g_p1[k].
        let g_m: [V3; 3] = by3!(|k| plus(&scaled(&geo.jw0, g_p0[k]), &scaled(&geo.jw1, g_p1[k])));
        let g_j0 = rotate(&w, &columns_times(&geo.m, &g_p0));
        let g_j1 = rotate(&w, &columns_times(&geo.m, &g_p1));
        let p = geo.p;
        let one = D4::splat(1.0);
        let (iz, iz2, iz3) = (one / p[2], one / (p[2] * p[2]), one / (p[2] * p[2] * p[2]));
        let (fx, fy) = (D4::splat(cam.fx), D4::splat(cam.fy));
        let g_p = [
            gu * fx * iz + g_j0[2] * (-fx * iz2),
            gv * fy * iz + g_j1[2] * (-fy * iz2),
            gz - gu * fx * p[0] * iz2 - gv * fy * p[1] * iz2
                + g_j0[0] * (-fx * iz2)
                + g_j0[2] * (two * fx * p[0] * iz3)
                + g_j1[1] * (-fy * iz2)
                + g_j1[2] * (two * fy * p[1] * iz3),
        ];
        let g_mean = rotate_back(&w, &g_p);
        // M = R diag(s).
        let g_rot: [V3; 3] = by3!(|k| scaled(&g_m[k], geo.scale[k]));
        let g_scale: V3 = by3!(|k| dot(&g_m[k], &geo.rot[k]));
        // dL/dR_ij is g_rot[j][i] (column j, row i).
        let e = |i: usize, j: usize| g_rot[j][i];
        let [qw, qx, qy, qz] = geo.q_unit;
        let gw = two * (-qz * e(0, 1) + qy * e(0, 2) + qz * e(1, 0) - qx * e(1, 2) - qy * e(2, 0) + qx * e(2, 1));
        let gx = two
            * (qy * e(0, 1) + qz * e(0, 2) + qy * e(1, 0) - two * qx * e(1, 1) - qw * e(1, 2) + qz * e(2, 0) + qw * e(2, 1)
                - two * qx * e(2, 2));
        let gy = two
            * (-two * qy * e(0, 0) + qx * e(0, 1) + qw * e(0, 2) + qx * e(1, 0) + qz * e(1, 2) - qw * e(2, 0) + qz * e(2, 1)
                - two * qy * e(2, 2));
        let gz_ = two
            * (-two * qz * e(0, 0) - qw * e(0, 1) + qx * e(0, 2) + qw * e(1, 0) - two * qz * e(1, 1)
                + qy * e(1, 2)
                + qx * e(2, 0)
                + qy * e(2, 1));
        let g_unit = [gw, gx, gy, gz_];
        let along = qw * gw + qx * gx + qy * gy + qz * gz_;
        let g_quat: [D4; 4] = by4!(|k| (g_unit[k] - geo.q_unit[k] * along) / geo.q_norm);
        let (g_mean, g_quat, g_scale) = (by3!(|k| g_mean[k].lanes()), by4!(|k| g_quat[k].lanes()), by3!(|k| g_scale[k].lanes()));
        std::array::from_fn(|i| {
            if !geo.valid[i] {
                return GaussianGrad::default();
            }
            GaussianGrad { mean: g_mean.map(|x| x[i]), quat: g_quat.map(|x| x[i]), scale: g_scale.map(|x| x[i]) }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::project;
    use crate::project::tests::camera;
    use crate::synthetic::SplitMix;
    use glam::{DVec3, DVec4};

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() <= 1e-10 * (1.0 + a.abs().max(b.abs()))
    }

    /// Random Gaussians, every fourth of them one the projection must cull (behind the near
    /// plane, zero quaternion, opacity under 1/255, or a degenerate covariance with no eps2d).
    fn gaussians(rng: &mut SplitMix, k: usize) -> (Vec<(DVec3, DVec4, DVec3, f64)>, f64) {
        let eps2d = if k % 5 == 4 { 0.0 } else { 0.3 };
        let list = (0..WIDTH)
            .map(|i| {
                let mut mean = DVec3::new(rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(1.5, 3.0));
                let mut quat = DVec4::new(rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0));
                let mut scale = DVec3::new(rng.uniform(0.01, 0.2), rng.uniform(0.01, 0.2), rng.uniform(0.01, 0.2));
                let mut opacity = rng.uniform(0.01, 1.0);
                if (i + k).is_multiple_of(4) {
                    match k % 4 {
                        0 => mean.z = -1.0,
                        1 => quat = DVec4::ZERO,
                        2 => opacity = 0.5 / 255.0,
                        _ => scale = DVec3::ZERO,
                    }
                }
                (mean, quat, scale, opacity)
            })
            .collect();
        (list, eps2d)
    }

    fn four(list: &[(DVec3, DVec4, DVec3, f64)]) -> Four {
        Four {
            mean: std::array::from_fn(|k| std::array::from_fn(|i| list[i].0[k])),
            quat: std::array::from_fn(|k| std::array::from_fn(|i| list[i].1[k])),
            scale: std::array::from_fn(|k| std::array::from_fn(|i| list[i].2[k])),
        }
    }

    #[test]
    fn four_lanes_give_the_scalar_projection_and_gradients() {
        let cam = camera();
        let mut rng = SplitMix::new(11);
        let mut culled = 0;
        for k in 0..200 {
            let (list, eps2d) = gaussians(&mut rng, k);
            let g = four(&list);
            let opacity = std::array::from_fn(|i| list[i].3);
            let got = super::project(&g, opacity, &cam, eps2d, 0.01);
            let grads: [ProjectionGrad; WIDTH] = std::array::from_fn(|_| ProjectionGrad {
                u: rng.uniform(-1.0, 1.0),
                v: rng.uniform(-1.0, 1.0),
                conic: [rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0)],
                z: rng.uniform(-1.0, 1.0),
            });
            let got_back = super::project_backward(&g, &cam, eps2d, 0.01, &grads);
            for (i, &(mean, quat, scale, o)) in list.iter().enumerate() {
                let want = project::project(mean, quat, scale, o, &cam, eps2d, 0.01);
                match (want, got[i]) {
                    (None, None) => culled += 1,
                    (Some(w), Some(p)) => {
                        let (a, b) = ([w.u, w.v, w.z, w.sigma_max], [p.u, p.v, p.z, p.sigma_max]);
                        let all = a.iter().chain(&w.conic).chain(&w.radius).zip(b.iter().chain(&p.conic).chain(&p.radius));
                        for (x, y) in all {
                            assert!(close(*x, *y), "case {k} lane {i}: {x} vs {y}");
                        }
                    }
                    (w, p) => panic!("case {k} lane {i}: scalar {w:?}, four lanes {p:?}"),
                }
                let want = project::project_backward(mean, quat, scale, &cam, eps2d, 0.01, &grads[i]);
                let (a, b) = (&got_back[i], &want);
                let pairs = a.mean.iter().chain(&a.quat).chain(&a.scale).zip(b.mean.iter().chain(&b.quat).chain(&b.scale));
                for (x, y) in pairs {
                    assert!(close(*x, *y), "case {k} lane {i} gradient: {x} vs {y}");
                }
            }
        }
        assert!(culled >= 120, "the cases cull {culled} Gaussians");
    }
}
