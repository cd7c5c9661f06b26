//! Cameras and primary rays.
//!
//! World space is (x, y, z) with x the last numpy axis; a volume's voxel (i_x, i_y, i_z) sits at
//! `world = origin + i * spacing` ([`WorldFromVoxel`]). Rays are generated in world space with
//! unit directions, so the ray parameter `t` is an arc length in world units; the sampling grid
//! `t_k = k * step` is anchored at the ray origin (the eye, or the eye plane for orthographic
//! cameras) and therefore identical in every rendering mode.

use crate::RenderError;

pub type Vec3 = [f64; 3];

pub(crate) fn sub(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
pub(crate) fn add(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
pub(crate) fn scale(a: Vec3, s: f64) -> Vec3 {
    [a[0] * s, a[1] * s, a[2] * s]
}
pub(crate) fn dot(a: Vec3, b: Vec3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
pub(crate) fn cross(a: Vec3, b: Vec3) -> Vec3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}
pub(crate) fn norm(a: Vec3) -> f64 {
    dot(a, a).sqrt()
}
fn normalize(a: Vec3) -> Option<Vec3> {
    let n = norm(a);
    (n > 0.0 && n.is_finite()).then(|| scale(a, 1.0 / n))
}

/// Voxel index space → world space: `world = origin + voxel * spacing`, per axis (x, y, z).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WorldFromVoxel {
    pub spacing: Vec3,
    pub origin: Vec3,
}

impl WorldFromVoxel {
    pub fn new(spacing: Vec3, origin: Vec3) -> Result<Self, RenderError> {
        if spacing.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
            return Err(RenderError::InvalidArgument(format!(
                "voxel spacing must be finite and > 0, got {spacing:?}"
            )));
        }
        if origin.iter().any(|o| !o.is_finite()) {
            return Err(RenderError::InvalidArgument(format!(
                "origin must be finite, got {origin:?}"
            )));
        }
        Ok(Self { spacing, origin })
    }
    pub fn identity() -> Self {
        Self {
            spacing: [1.0; 3],
            origin: [0.0; 3],
        }
    }
    pub fn point(&self, voxel: Vec3) -> Vec3 {
        [
            self.origin[0] + voxel[0] * self.spacing[0],
            self.origin[1] + voxel[1] * self.spacing[1],
            self.origin[2] + voxel[2] * self.spacing[2],
        ]
    }
    /// The inverse map applied to a point.
    pub fn voxel_from_world_point(&self, world: Vec3) -> Vec3 {
        [
            (world[0] - self.origin[0]) / self.spacing[0],
            (world[1] - self.origin[1]) / self.spacing[1],
            (world[2] - self.origin[2]) / self.spacing[2],
        ]
    }
    /// The inverse map applied to a direction (not renormalised: `t` stays a world arc length).
    pub fn voxel_from_world_dir(&self, dir: Vec3) -> Vec3 {
        [
            dir[0] / self.spacing[0],
            dir[1] / self.spacing[1],
            dir[2] / self.spacing[2],
        ]
    }
    pub fn min_spacing(&self) -> f64 {
        self.spacing[0].min(self.spacing[1]).min(self.spacing[2])
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Projection {
    /// Vertical field of view in degrees, in (0, 180).
    Perspective { fov_y_deg: f64 },
    /// Height of the view in world units.
    Orthographic { height: f64 },
}

/// A look-at camera in world space.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    pub eye: Vec3,
    pub target: Vec3,
    pub up: Vec3,
    pub projection: Projection,
}

/// Orthonormal camera frame plus the image-plane scale, ready to make rays for one image size.
#[derive(Debug, Clone, Copy)]
pub struct RayGen {
    pub eye: Vec3,
    pub forward: Vec3,
    pub right: Vec3,
    pub up: Vec3,
    /// Half the image-plane extent at unit distance (perspective) or in world units (ortho).
    pub half_width: f64,
    pub half_height: f64,
    pub width: usize,
    pub height: usize,
    pub orthographic: bool,
}

impl Camera {
    pub fn ray_gen(&self, width: usize, height: usize) -> Result<RayGen, RenderError> {
        if width == 0 || height == 0 {
            return Err(RenderError::InvalidArgument(format!(
                "image size {width}x{height} is empty"
            )));
        }
        if self
            .eye
            .iter()
            .chain(&self.target)
            .chain(&self.up)
            .any(|v| !v.is_finite())
        {
            return Err(RenderError::InvalidArgument(
                "camera eye, target and up must be finite".into(),
            ));
        }
        let forward = normalize(sub(self.target, self.eye))
            .ok_or_else(|| RenderError::InvalidArgument("camera eye and target coincide".into()))?;
        let up0 = normalize(self.up)
            .ok_or_else(|| RenderError::InvalidArgument("camera up vector is zero".into()))?;
        let right = normalize(cross(forward, up0)).ok_or_else(|| {
            RenderError::InvalidArgument(
                "camera up vector is parallel to the viewing direction; pick another up".into(),
            )
        })?;
        let up = cross(right, forward);
        let aspect = width as f64 / height as f64;
        let (half_height, orthographic) = match self.projection {
            Projection::Perspective { fov_y_deg } => {
                if !(fov_y_deg > 0.0 && fov_y_deg < 180.0) {
                    return Err(RenderError::InvalidArgument(format!(
                        "field of view must be in (0, 180) degrees, got {fov_y_deg}"
                    )));
                }
                ((fov_y_deg.to_radians() * 0.5).tan(), false)
            }
            Projection::Orthographic { height } => {
                if !(height > 0.0 && height.is_finite()) {
                    return Err(RenderError::InvalidArgument(format!(
                        "orthographic view height must be > 0, got {height}"
                    )));
                }
                (height * 0.5, true)
            }
        };
        Ok(RayGen {
            eye: self.eye,
            forward,
            right,
            up,
            half_width: half_height * aspect,
            half_height,
            width,
            height,
            orthographic,
        })
    }
}

impl Camera {
    /// A camera on a sphere around the centre of a `dims` (x, y, z) volume, looking at it
    /// (degrees; the model of Python's `Camera.orbit`): azimuth about +z from the −y side,
    /// elevation toward +z; at zoom 1 the bounding sphere fills a 30° view, or an orthographic
    /// view of its diameter.
    pub fn orbit(
        dims: [usize; 3],
        spacing: Vec3,
        azimuth_deg: f64,
        elevation_deg: f64,
        zoom: f64,
        orthographic: bool,
    ) -> Self {
        let c = [0, 1, 2].map(|a| (dims[a].max(1) - 1) as f64 * spacing[a] / 2.0);
        let r = norm(c).max(1e-9);
        let (az, el) = (azimuth_deg.to_radians(), elevation_deg.to_radians());
        let e = [az.sin() * el.cos(), -az.cos() * el.cos(), el.sin()];
        let up = [-az.sin() * el.sin(), az.cos() * el.sin(), el.cos()];
        let (dist, projection) = if orthographic {
            (
                3.0 * r,
                Projection::Orthographic {
                    height: 2.0 * r / zoom,
                },
            )
        } else {
            (
                r / 15f64.to_radians().sin() / zoom,
                Projection::Perspective { fov_y_deg: 30.0 },
            )
        };
        Camera {
            eye: add(c, scale(e, dist)),
            target: c,
            up,
            projection,
        }
    }
}

impl RayGen {
    /// The world ray through continuous image coordinates (`px` from the left, `py` from the top;
    /// pixel centres are at `i + 0.5`). Returns (origin, unit direction).
    pub fn ray_in_world(&self, px: f64, py: f64) -> (Vec3, Vec3) {
        let u = (2.0 * px / self.width as f64 - 1.0) * self.half_width;
        let v = (1.0 - 2.0 * py / self.height as f64) * self.half_height;
        if self.orthographic {
            let origin = add(self.eye, add(scale(self.right, u), scale(self.up, v)));
            (origin, self.forward)
        } else {
            let d = add(self.forward, add(scale(self.right, u), scale(self.up, v)));
            let n = norm(d);
            (self.eye, scale(d, 1.0 / n))
        }
    }

    /// The image coordinates `(px, py)` of the ray through world point `p`, the inverse of
    /// [`Self::ray_in_world`]; `None` for a perspective point not in front of the eye.
    pub fn image_point(&self, p: Vec3) -> Option<(f64, f64)> {
        let rel = sub(p, self.eye);
        let (x, y) = (dot(rel, self.right), dot(rel, self.up));
        let (u, v) = if self.orthographic {
            (x, y)
        } else {
            let z = dot(rel, self.forward);
            // Also refuses a NaN depth.
            if z.is_nan() || z <= 0.0 {
                return None;
            }
            (x / z, y / z)
        };
        Some((
            (u / self.half_width + 1.0) * 0.5 * self.width as f64,
            (1.0 - v / self.half_height) * 0.5 * self.height as f64,
        ))
    }

    /// Image-plane size of one pixel: at unit distance (perspective, an angle bound) or in
    /// world units (orthographic).
    pub fn pixel_size(&self) -> f64 {
        2.0 * self.half_height / self.height as f64
    }

    /// An upper bound on the world distance, at equal `t` no larger than `t_max`, between two rays
    /// whose image coordinates differ by `pixels` (Euclidean). Perspective: unit directions of
    /// image-plane points at distance ≥ 1 differ by at most their image-plane distance (radial
    /// projection onto the unit sphere is 1-Lipschitz outside the unit ball).
    pub fn ray_separation(&self, pixels: f64, t_max: f64) -> f64 {
        if self.orthographic {
            pixels * self.pixel_size()
        } else {
            pixels * self.pixel_size() * t_max
        }
    }
}

/// Views the kernels and frames are tested on beside random orbits: straight down the z axis
/// (orthographic and perspective, up along y), from inside the volume, and side-on along x, for
/// a volume of about 24³ voxels.
#[cfg(test)]
pub(crate) fn special_cameras() -> [Camera; 4] {
    let down = |projection| Camera {
        eye: [11.5, 11.5, 80.0],
        target: [11.5, 11.5, 0.0],
        up: [0.0, 1.0, 0.0],
        projection,
    };
    [
        down(Projection::Orthographic { height: 30.0 }),
        down(Projection::Perspective { fov_y_deg: 40.0 }),
        Camera {
            eye: [7.0, 9.0, 12.0],
            target: [20.0, 12.0, 11.0],
            up: [0.0, 0.0, 1.0],
            projection: Projection::Perspective { fov_y_deg: 90.0 },
        },
        Camera {
            eye: [-40.0, 3.0, 5.0],
            target: [0.0, 3.0, 5.0],
            up: [0.0, 0.0, 1.0],
            projection: Projection::Orthographic { height: 60.0 },
        },
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `image_point` inverts `ray_in_world` for points along the ray, and refuses perspective
    /// points behind the eye.
    #[test]
    fn image_point_inverts_ray_in_world() {
        for camera in special_cameras() {
            let g = camera.ray_gen(48, 32).unwrap();
            for (px, py) in [
                (0.0, 0.0),
                (47.5, 3.25),
                (24.0, 16.0),
                (48.0, 32.0),
                (-5.0, 40.0),
            ] {
                let (o, d) = g.ray_in_world(px, py);
                for t in [0.5, 3.0, 40.0] {
                    let (qx, qy) = g.image_point(add(o, scale(d, t))).unwrap();
                    assert!(
                        (qx - px).abs() < 1e-9 && (qy - py).abs() < 1e-9,
                        "{qx} {qy}"
                    );
                }
                if !g.orthographic {
                    assert!(g.image_point(add(o, scale(d, -1.0))).is_none());
                }
            }
        }
    }

    fn cam(projection: Projection) -> Camera {
        Camera {
            eye: [0.0, -10.0, 0.0],
            target: [0.0; 3],
            up: [0.0, 0.0, 1.0],
            projection,
        }
    }

    #[test]
    fn centre_ray_looks_at_target() {
        let g = cam(Projection::Perspective { fov_y_deg: 30.0 })
            .ray_gen(64, 32)
            .unwrap();
        let (o, d) = g.ray_in_world(32.0, 16.0);
        assert_eq!(o, [0.0, -10.0, 0.0]);
        assert!((d[1] - 1.0).abs() < 1e-12 && d[0].abs() < 1e-12);
        // Top edge of the image is tan(15°) above the axis; right is +x when looking along +y.
        let (_, d) = g.ray_in_world(32.0, 0.0);
        assert!((d[2] / d[1] - 15f64.to_radians().tan()).abs() < 1e-12);
        let (_, d) = g.ray_in_world(64.0, 16.0);
        assert!((d[0] / d[1] - 2.0 * 15f64.to_radians().tan()).abs() < 1e-12);
    }

    #[test]
    fn orthographic_rays_are_parallel() {
        let g = cam(Projection::Orthographic { height: 4.0 })
            .ray_gen(10, 10)
            .unwrap();
        let (o1, d1) = g.ray_in_world(0.0, 0.0);
        let (o2, d2) = g.ray_in_world(10.0, 10.0);
        assert_eq!(d1, d2);
        assert!((o2[0] - o1[0] - 4.0).abs() < 1e-12 && (o1[2] - o2[2] - 4.0).abs() < 1e-12);
    }

    #[test]
    fn separation_bounds_hold() {
        let g = cam(Projection::Perspective { fov_y_deg: 60.0 })
            .ray_gen(100, 100)
            .unwrap();
        for &(a, b) in &[
            ((0.0, 0.0), (3.0, 4.0)),
            ((50.0, 50.0), (57.0, 50.0)),
            ((99.0, 1.0), (92.0, 8.0)),
        ] {
            let (_, d1) = g.ray_in_world(a.0, a.1);
            let (_, d2) = g.ray_in_world(b.0, b.1);
            let px = ((a.0 - b.0) * (a.0 - b.0) + (a.1 - b.1) * (a.1 - b.1)).sqrt();
            let t = 20.0;
            assert!(norm(sub(scale(d1, t), scale(d2, t))) <= g.ray_separation(px, t) + 1e-12);
        }
    }

    #[test]
    fn degenerate_cameras_are_errors() {
        let mut c = cam(Projection::Perspective { fov_y_deg: 30.0 });
        c.up = [0.0, 1.0, 0.0];
        assert!(c
            .ray_gen(8, 8)
            .unwrap_err()
            .to_string()
            .contains("parallel"));
        c.up = [0.0, 0.0, 1.0];
        c.target = c.eye;
        assert!(c.ray_gen(8, 8).is_err());
        assert!(cam(Projection::Perspective { fov_y_deg: 180.0 })
            .ray_gen(8, 8)
            .is_err());
        assert!(WorldFromVoxel::new([1.0, 0.0, 1.0], [0.0; 3]).is_err());
    }
}
