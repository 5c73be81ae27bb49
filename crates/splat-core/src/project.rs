//! EWA projection of one 3D Gaussian to the image plane (paper eq. 2-3) and its exact
//! backward pass. Runs in `f64` whatever the caller's dtype.
//!
//! Forward: `Sigma = R S S^T R^T` from the normalised quaternion and the scales,
//! `Sigma' = J W Sigma W^T J^T + eps2d I` with `J` the Jacobian of the perspective map at
//! the camera-space mean (not clamped to the frustum: this is the exact definition), and the
//! conic `Sigma'^-1`. The Gaussian can only reach pixels where `o exp(-sigma) >= 1/255`, i.e.
//! `sigma <= ln(255 o)`; its axis-aligned bounding box follows exactly from that.

// `!(x >= y)` is meant: it is also true when x is NaN, which must be rejected too.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use crate::camera::Camera;
use glam::{DMat3, DVec3, DVec4};

/// Smallest opacity that can reach a pixel (the 1/255 rule).
pub const ALPHA_MIN: f64 = 1.0 / 255.0;

/// A Gaussian on the image plane, as the blending loops need it.
#[derive(Clone, Copy, Debug)]
pub struct Projection {
    /// Mean in pixel coordinates.
    pub u: f64,
    pub v: f64,
    /// Conic `Sigma'^-1 = [[a, b], [b, c]]`: `sigma = 0.5 a dx^2 + b dx dy + 0.5 c dy^2`.
    pub conic: [f64; 3],
    /// Camera-space depth of the mean (sort key and expected-depth value).
    pub z: f64,
    /// Half-extents of the opacity-aware bounding box, in pixels.
    pub radius: [f64; 2],
    /// `ln(255 o)`: the largest `sigma` at which `o exp(-sigma)` can still reach 1/255.
    pub sigma_max: f64,
}

/// Gradient of the loss with respect to a [`Projection`]'s differentiable outputs.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ProjectionGrad {
    pub u: f64,
    pub v: f64,
    pub conic: [f64; 3],
    pub z: f64,
}

/// Gradient with respect to the 3D parameters.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct GaussianGrad {
    pub mean: [f64; 3],
    pub quat: [f64; 4],
    pub scale: [f64; 3],
}

/// Rotation matrix of a unit quaternion (w, x, y, z).
fn rotation(q: DVec4) -> DMat3 {
    let (w, x, y, z) = (q.x, q.y, q.z, q.w);
    DMat3::from_cols(
        DVec3::new(1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y + w * z), 2.0 * (x * z - w * y)),
        DVec3::new(2.0 * (x * y - w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z + w * x)),
        DVec3::new(2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y)),
    )
}

/// Gradient of a loss with respect to a unit quaternion (w, x, y, z), given its gradient
/// with respect to `rotation(q)`.
fn rotation_backward(q: DVec4, g: DMat3) -> DVec4 {
    let (w, x, y, z) = (q.x, q.y, q.z, q.w);
    // g.col(j)[i] is dL/dR_ij.
    let e = |i: usize, j: usize| g.col(j)[i];
    let gw = 2.0 * (-z * e(0, 1) + y * e(0, 2) + z * e(1, 0) - x * e(1, 2) - y * e(2, 0) + x * e(2, 1));
    let gx =
        2.0 * (y * e(0, 1) + z * e(0, 2) + y * e(1, 0) - 2.0 * x * e(1, 1) - w * e(1, 2) + z * e(2, 0) + w * e(2, 1) - 2.0 * x * e(2, 2));
    let gy =
        2.0 * (-2.0 * y * e(0, 0) + x * e(0, 1) + w * e(0, 2) + x * e(1, 0) + z * e(1, 2) - w * e(2, 0) + z * e(2, 1) - 2.0 * y * e(2, 2));
    let gz =
        2.0 * (-2.0 * z * e(0, 0) - w * e(0, 1) + x * e(0, 2) + w * e(1, 0) - 2.0 * z * e(1, 1) + y * e(1, 2) + x * e(2, 0) + y * e(2, 1));
    DVec4::new(gw, gx, gy, gz)
}

/// Intermediates shared by the forward and backward passes.
///
/// With `M = R S` and the rows `j0, j1` of `J`, the screen covariance is `P P^T + eps2d I`
/// where the rows of `P = J W M` are `p0 = M^T W^T j0` and `p1 = M^T W^T j1`: the same
/// `J W Sigma W^T J^T` as eq. 3 in a third of the arithmetic.
struct Geometry {
    p: DVec3,
    q_unit: DVec4,
    q_norm: f64,
    rot: DMat3,
    m: DMat3,
    jw0: DVec3,
    jw1: DVec3,
    p0: DVec3,
    p1: DVec3,
    cov2d: [f64; 3],
    det: f64,
}

fn geometry(mean: DVec3, quat: DVec4, scale: DVec3, cam: &Camera, eps2d: f64, near: f64) -> Option<Geometry> {
    let p = cam.rotation * mean + cam.translation;
    // `!(a >= b)` also rejects NaN.
    if !(p.z >= near) {
        return None;
    }
    let q_norm = quat.length();
    if !(q_norm > 0.0) {
        return None;
    }
    let q_unit = quat / q_norm;
    let rot = rotation(q_unit);
    let m = DMat3::from_cols(rot.x_axis * scale.x, rot.y_axis * scale.y, rot.z_axis * scale.z);
    let (iz, iz2) = (1.0 / p.z, 1.0 / (p.z * p.z));
    let j0 = DVec3::new(cam.fx * iz, 0.0, -cam.fx * p.x * iz2);
    let j1 = DVec3::new(0.0, cam.fy * iz, -cam.fy * p.y * iz2);
    let wt = cam.rotation.transpose();
    let (jw0, jw1) = (wt * j0, wt * j1);
    let mt = m.transpose();
    let (p0, p1) = (mt * jw0, mt * jw1);
    let a = p0.dot(p0) + eps2d;
    let b = p0.dot(p1);
    let c = p1.dot(p1) + eps2d;
    let det = a * c - b * b;
    if !(det > 0.0) {
        return None;
    }
    Some(Geometry { p, q_unit, q_norm, rot, m, jw0, jw1, p0, p1, cov2d: [a, b, c], det })
}

/// Projects one Gaussian; `None` if it cannot reach any pixel (behind `near`, degenerate
/// covariance, zero quaternion, or opacity below 1/255).
pub fn project(mean: DVec3, quat: DVec4, scale: DVec3, opacity: f64, cam: &Camera, eps2d: f64, near: f64) -> Option<Projection> {
    if !(opacity >= ALPHA_MIN) {
        return None;
    }
    let g = geometry(mean, quat, scale, cam, eps2d, near)?;
    let [a, b, c] = g.cov2d;
    let sigma_max = (255.0 * opacity).ln();
    // Extent of {d : d^T Sigma'^-1 d <= 2 sigma_max} along x is sqrt(2 sigma_max Sigma'_xx);
    // widened a hair so that pixels on the boundary in the blending precision are kept.
    let widen = |var: f64| (2.0 * sigma_max * var).sqrt() * (1.0 + 1e-6) + 1e-3;
    let radius = [widen(a), widen(c)];
    if !(radius[0].is_finite() && radius[1].is_finite()) {
        return None;
    }
    Some(Projection {
        u: cam.fx * g.p.x / g.p.z + cam.cx,
        v: cam.fy * g.p.y / g.p.z + cam.cy,
        conic: [c / g.det, -b / g.det, a / g.det],
        z: g.p.z,
        radius,
        sigma_max,
    })
}

/// Chains the gradient of a projected Gaussian back to its mean, quaternion (unnormalised,
/// through the normalisation) and scales. Call only for Gaussians that [`project`] accepted.
pub fn project_backward(
    mean: DVec3,
    quat: DVec4,
    scale: DVec3,
    cam: &Camera,
    eps2d: f64,
    near: f64,
    grad: &ProjectionGrad,
) -> GaussianGrad {
    let Some(g) = geometry(mean, quat, scale, cam, eps2d, near) else {
        return GaussianGrad::default();
    };
    let [a, b, c] = g.cov2d;
    let [ga_c, gb_c, gc_c] = grad.conic;
    // Conic (A, B, C) = (c, -b, a) / det, det = a c - b^2.
    let d2 = g.det * g.det;
    let g_a = (-ga_c * c * c + gb_c * b * c - gc_c * b * b) / d2;
    let g_b = (2.0 * ga_c * b * c - gb_c * (a * c + b * b) + 2.0 * gc_c * a * b) / d2;
    let g_c = (-ga_c * b * b + gb_c * a * b - gc_c * a * a) / d2;

    // a = p0.p0 + eps, b = p0.p1, c = p1.p1 + eps; p_i = M^T jw_i; jw_i = W^T j_i.
    let g_p0 = g.p0 * (2.0 * g_a) + g.p1 * g_b;
    let g_p1 = g.p0 * g_b + g.p1 * (2.0 * g_c);
    let outer = |x: DVec3, y: DVec3| DMat3::from_cols(x * y.x, x * y.y, x * y.z);
    let g_m = outer(g.jw0, g_p0) + outer(g.jw1, g_p1);
    let g_j0 = cam.rotation * (g.m * g_p0);
    let g_j1 = cam.rotation * (g.m * g_p1);

    let p = g.p;
    let (iz, iz2, iz3) = (1.0 / p.z, 1.0 / (p.z * p.z), 1.0 / (p.z * p.z * p.z));
    let (fx, fy) = (cam.fx, cam.fy);
    let g_p = DVec3::new(
        grad.u * fx * iz + g_j0.z * (-fx * iz2),
        grad.v * fy * iz + g_j1.z * (-fy * iz2),
        grad.z - grad.u * fx * p.x * iz2 - grad.v * fy * p.y * iz2
            + g_j0.x * (-fx * iz2)
            + g_j0.z * (2.0 * fx * p.x * iz3)
            + g_j1.y * (-fy * iz2)
            + g_j1.z * (2.0 * fy * p.y * iz3),
    );
    let g_mean = cam.rotation.transpose() * g_p;

    // M = R diag(s).
    let g_rot = DMat3::from_cols(g_m.x_axis * scale.x, g_m.y_axis * scale.y, g_m.z_axis * scale.z);
    let g_scale = DVec3::new(g_m.x_axis.dot(g.rot.x_axis), g_m.y_axis.dot(g.rot.y_axis), g_m.z_axis.dot(g.rot.z_axis));
    let g_unit = rotation_backward(g.q_unit, g_rot);
    let g_quat = (g_unit - g.q_unit * g.q_unit.dot(g_unit)) / g.q_norm;
    GaussianGrad { mean: g_mean.to_array(), quat: g_quat.to_array(), scale: g_scale.to_array() }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::synthetic::SplitMix;

    /// A rotated, translated camera, so that W is not the identity.
    pub(crate) fn camera() -> Camera {
        let (c, s) = (0.3f64.cos(), 0.3f64.sin());
        let viewmat = [c, 0.0, s, 0.1, 0.0, 1.0, 0.0, -0.2, -s, 0.0, c, 0.5, 0.0, 0.0, 0.0, 1.0];
        Camera::from_row_major(&viewmat, &[120.0, 0.0, 40.0, 0.0, 100.0, 30.0, 0.0, 0.0, 1.0])
    }

    fn outputs(p: &Projection) -> [f64; 6] {
        [p.u, p.v, p.conic[0], p.conic[1], p.conic[2], p.z]
    }

    #[test]
    fn rotation_of_unit_quaternion_is_orthonormal() {
        let q = DVec4::new(0.3, -0.5, 0.2, 0.7).normalize();
        let r = rotation(q);
        assert!((r * r.transpose()).abs_diff_eq(DMat3::IDENTITY, 1e-12));
        assert!((r.determinant() - 1.0).abs() < 1e-12);
        // 90 degrees about z maps x to y.
        let h = std::f64::consts::FRAC_1_SQRT_2;
        let rz = rotation(DVec4::new(h, 0.0, 0.0, h));
        assert!((rz * DVec3::X - DVec3::Y).length() < 1e-12);
    }

    #[test]
    fn isotropic_gaussian_projects_to_scaled_circle() {
        let cam = Camera::looking_forward(100.0, 100.0, 50.0, 40.0);
        let p = project(DVec3::new(0.2, -0.1, 2.0), DVec4::new(1.0, 0.0, 0.0, 0.0), DVec3::splat(0.05), 0.5, &cam, 0.3, 0.01).unwrap();
        assert!((p.u - 60.0).abs() < 1e-12 && (p.v - 35.0).abs() < 1e-12);
        // On the optical axis J J^T = (f/z)^2 I; off axis J has a z term: compare with the
        // closed form J diag(s^2) J^T.
        let (x, y, z, f, s2): (f64, f64, f64, f64, f64) = (0.2, -0.1, 2.0, 100.0, 0.0025);
        let a = s2 * ((f / z).powi(2) + (f * x / (z * z)).powi(2)) + 0.3;
        let c = s2 * ((f / z).powi(2) + (f * y / (z * z)).powi(2)) + 0.3;
        let b = s2 * (f * x / (z * z)) * (f * y / (z * z));
        let det = a * c - b * b;
        assert!((p.conic[0] - c / det).abs() < 1e-12);
        assert!((p.conic[1] + b / det).abs() < 1e-12);
        assert!((p.conic[2] - a / det).abs() < 1e-12);
        assert!((p.sigma_max - (127.5f64).ln()).abs() < 1e-12);
    }

    #[test]
    fn rejects_what_cannot_contribute() {
        let cam = Camera::looking_forward(100.0, 100.0, 50.0, 50.0);
        let q = DVec4::new(1.0, 0.0, 0.0, 0.0);
        let s = DVec3::splat(0.1);
        assert!(project(DVec3::new(0.0, 0.0, -1.0), q, s, 0.5, &cam, 0.3, 0.01).is_none());
        assert!(project(DVec3::new(0.0, 0.0, 0.005), q, s, 0.5, &cam, 0.3, 0.01).is_none());
        assert!(project(DVec3::new(0.0, 0.0, 2.0), q, s, 0.5 / 255.0, &cam, 0.3, 0.01).is_none());
        assert!(project(DVec3::new(0.0, 0.0, 2.0), DVec4::ZERO, s, 0.5, &cam, 0.3, 0.01).is_none());
        assert!(project(DVec3::new(0.0, 0.0, 2.0), q, s, 0.0, &cam, 0.3, 0.01).is_none());
        // Degenerate 3D covariance stays invertible on screen thanks to eps2d.
        assert!(project(DVec3::new(0.0, 0.0, 2.0), q, DVec3::ZERO, 0.5, &cam, 0.3, 0.01).is_some());
        assert!(project(DVec3::new(0.0, 0.0, 2.0), q, DVec3::ZERO, 0.5, &cam, 0.0, 0.01).is_none());
    }

    #[test]
    fn backward_matches_central_differences() {
        let cam = camera();
        let mut rng = SplitMix::new(3);
        for _ in 0..20 {
            let mean = DVec3::new(rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(1.5, 3.0));
            let quat = DVec4::new(rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0)) * 1.7;
            let scale = DVec3::new(rng.uniform(0.01, 0.2), rng.uniform(0.01, 0.2), rng.uniform(0.01, 0.2));
            let weights: [f64; 6] = std::array::from_fn(|_| rng.uniform(-1.0, 1.0));
            let loss = |m: DVec3, q: DVec4, s: DVec3| -> f64 {
                let p = project(m, q, s, 0.8, &cam, 0.3, 0.01).unwrap();
                outputs(&p).iter().zip(&weights).map(|(a, b)| a * b).sum()
            };
            let grad = ProjectionGrad { u: weights[0], v: weights[1], conic: [weights[2], weights[3], weights[4]], z: weights[5] };
            let g = project_backward(mean, quat, scale, &cam, 0.3, 0.01, &grad);
            let h = 1e-6;
            let check = |analytic: f64, plus: f64, minus: f64| {
                let numeric = (plus - minus) / (2.0 * h);
                assert!((analytic - numeric).abs() <= 1e-6 * (1.0 + numeric.abs()), "analytic {analytic} vs numeric {numeric}");
            };
            for k in 0..3 {
                let e = DVec3::AXES[k] * h;
                check(g.mean[k], loss(mean + e, quat, scale), loss(mean - e, quat, scale));
                check(g.scale[k], loss(mean, quat, scale + e), loss(mean, quat, scale - e));
            }
            for k in 0..4 {
                let mut e = DVec4::ZERO;
                e[k] = h;
                check(g.quat[k], loss(mean, quat + e, scale), loss(mean, quat - e, scale));
            }
        }
    }
}
