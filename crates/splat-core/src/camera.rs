//! Pinhole camera in the OpenCV convention (x right, y down, z forward).

use glam::{DMat3, DVec3};

/// A world->camera rigid transform and pinhole intrinsics in pixels.
/// Pixel (u, v) covers [u, u+1) x [v, v+1); its centre is (u + 0.5, v + 0.5).
#[derive(Clone, Copy, Debug)]
pub struct Camera {
    /// Rotation part of the world->camera `viewmat`.
    pub rotation: DMat3,
    /// Translation part of the world->camera `viewmat`.
    pub translation: DVec3,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl Camera {
    /// From a row-major 4x4 world->camera matrix and a row-major 3x3 intrinsic matrix
    /// `[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`.
    pub fn from_row_major(viewmat: &[f64; 16], k: &[f64; 9]) -> Self {
        let rows = |r: usize| DVec3::new(viewmat[4 * r], viewmat[4 * r + 1], viewmat[4 * r + 2]);
        Camera {
            rotation: DMat3::from_cols(rows(0), rows(1), rows(2)).transpose(),
            translation: DVec3::new(viewmat[3], viewmat[7], viewmat[11]),
            fx: k[0],
            fy: k[4],
            cx: k[2],
            cy: k[5],
        }
    }

    /// Identity pose looking down +z, for tests and examples.
    pub fn looking_forward(fx: f64, fy: f64, cx: f64, cy: f64) -> Self {
        Camera { rotation: DMat3::IDENTITY, translation: DVec3::ZERO, fx, fy, cx, cy }
    }
}
