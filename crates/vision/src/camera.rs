//! The pinhole camera, read from TOML.
//!
//! ```toml
//! position = [1.0, 1.6, 4.6]   # camera centre, metres
//! look_at = [1.0, 0.8, 1.0]    # a point on the optical axis
//! up = [0.0, 1.0, 0.0]         # world direction that appears up in the image
//! fov_y_deg = 40.0             # vertical field of view, degrees
//! width = 640                  # pixels
//! height = 480
//! ```
//!
//! Pixel (i, j) covers [i, i+1) × [j, j+1); its centre is (i + 0.5, j + 0.5). Image rows go
//! down. "Depth" everywhere in this crate is planar: the camera-space z along the optical axis.

use std::path::Path;

use glam::Vec3;
use serde::{Deserialize, Serialize};

use crate::VisionError;

/// A pinhole camera: extrinsics (position, look-at, up) and intrinsics (vertical field of
/// view, image size; square pixels, principal point at the image centre).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Camera {
    pub position: [f32; 3],
    pub look_at: [f32; 3],
    pub up: [f32; 3],
    pub fov_y_deg: f32,
    pub width: u32,
    pub height: u32,
}

/// A camera's orthonormal frame and focal length, derived once.
#[derive(Clone, Copy, Debug)]
pub struct View {
    pub eye: Vec3,
    pub right: Vec3,
    /// Up in the image (orthogonal to `forward`).
    pub up: Vec3,
    pub forward: Vec3,
    /// Focal length in pixels.
    pub focal: f32,
    pub cx: f32,
    pub cy: f32,
    pub width: u32,
    pub height: u32,
}

/// The cameras that ship inside the binary (the repository's `cameras/`): `front`, the
/// frontal view of the falling shapes, and `cube_obstacles`, the demo's.
pub const BUILTIN_CAMERAS: &[(&str, &str)] = &[
    ("front", include_str!("../../../cameras/front.toml")),
    (
        "cube_obstacles",
        include_str!("../../../cameras/cube_obstacles.toml"),
    ),
];

impl Camera {
    /// The built-in camera `name`; its source reads `builtin:NAME` in messages.
    pub fn builtin(name: &str) -> Option<Result<Camera, VisionError>> {
        let (_, text) = BUILTIN_CAMERAS.iter().find(|(n, _)| *n == name)?;
        Some(Self::from_toml(text, Path::new(&format!("builtin:{name}"))))
    }

    /// A camera file, or a built-in camera's name where no such file exists.
    pub fn load_or_builtin(name: &str) -> Result<Camera, VisionError> {
        let path = Path::new(name);
        if !path.exists() {
            if let Some(camera) = Self::builtin(name) {
                return camera;
            }
        }
        Self::load(path)
    }

    /// Reads and validates a camera file; errors name the file and the missing or bad key.
    pub fn load(path: &Path) -> Result<Camera, VisionError> {
        let text = std::fs::read_to_string(path).map_err(|e| VisionError::io(path, e))?;
        Self::from_toml(&text, path)
    }

    /// Parses a camera; `source` names it in errors.
    pub fn from_toml(text: &str, source: &Path) -> Result<Camera, VisionError> {
        let cam: Camera = toml::from_str(text)
            .map_err(|e| VisionError::invalid(source, format!("camera: {}", e.message())))?;
        cam.validate()
            .map_err(|m| VisionError::invalid(source, format!("camera: {m}")))?;
        Ok(cam)
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("camera serialises")
    }

    pub fn validate(&self) -> Result<(), String> {
        let all = self
            .position
            .iter()
            .chain(&self.look_at)
            .chain(&self.up)
            .chain(std::iter::once(&self.fov_y_deg));
        if all.into_iter().any(|c| !c.is_finite()) {
            return Err("every number must be finite".into());
        }
        if !(self.fov_y_deg > 0.0 && self.fov_y_deg < 179.0) {
            return Err(format!(
                "fov_y_deg must lie in (0, 179), got {}",
                self.fov_y_deg
            ));
        }
        if self.width == 0 || self.height == 0 || self.width > 16384 || self.height > 16384 {
            return Err(format!(
                "width and height must lie in 1..=16384, got {}×{}",
                self.width, self.height
            ));
        }
        let f = Vec3::from(self.look_at) - Vec3::from(self.position);
        if f.length() < 1e-6 {
            return Err("look_at must differ from position".into());
        }
        if f.normalize().cross(Vec3::from(self.up)).length() < 1e-4 {
            return Err("up must not be parallel to the viewing direction".into());
        }
        Ok(())
    }

    /// The camera's frame and focal length.
    pub fn view(&self) -> View {
        let eye = Vec3::from(self.position);
        let forward = (Vec3::from(self.look_at) - eye).normalize();
        let right = forward.cross(Vec3::from(self.up)).normalize();
        let up = right.cross(forward);
        let focal = 0.5 * self.height as f32 / (0.5 * self.fov_y_deg.to_radians()).tan();
        View {
            eye,
            right,
            up,
            forward,
            focal,
            cx: 0.5 * self.width as f32,
            cy: 0.5 * self.height as f32,
            width: self.width,
            height: self.height,
        }
    }
}

impl View {
    /// World point → camera space (x right, y up, z forward).
    pub fn to_camera(&self, p: Vec3) -> Vec3 {
        let d = p - self.eye;
        Vec3::new(d.dot(self.right), d.dot(self.up), d.dot(self.forward))
    }

    /// World point → (column, row, planar depth); `None` behind the camera.
    pub fn project(&self, p: Vec3) -> Option<(f32, f32, f32)> {
        let c = self.to_camera(p);
        (c.z > 1e-6).then(|| {
            (
                self.cx + self.focal * c.x / c.z,
                self.cy - self.focal * c.y / c.z,
                c.z,
            )
        })
    }

    /// The world point at pixel coordinates (u, v) (continuous) and planar depth z.
    pub fn unproject(&self, u: f32, v: f32, z: f32) -> Vec3 {
        self.eye
            + self.forward * z
            + self.right * ((u - self.cx) * z / self.focal)
            + self.up * ((self.cy - v) * z / self.focal)
    }

    /// The unnormalised ray direction through pixel coordinates (u, v), scaled so that a step
    /// of t along it advances planar depth by t.
    pub fn ray(&self, u: f32, v: f32) -> Vec3 {
        self.forward
            + self.right * ((u - self.cx) / self.focal)
            + self.up * ((self.cy - v) / self.focal)
    }

    /// Planar depth of a world point.
    pub fn depth_of(&self, p: Vec3) -> f32 {
        (p - self.eye).dot(self.forward)
    }

    /// Whether any of the box [`min`, `max`] may be in the image: false only when all its
    /// corners lie behind the camera or beyond one side of the view frustum (the standard
    /// plane test, which never misses a visible box).
    pub fn sees_box(&self, min: Vec3, max: Vec3) -> bool {
        let corners: Vec<Vec3> = (0..8)
            .map(|i| {
                let pick = |bit: usize, a: f32, b: f32| if i & bit == 0 { a } else { b };
                self.to_camera(Vec3::new(
                    pick(1, min.x, max.x),
                    pick(2, min.y, max.y),
                    pick(4, min.z, max.z),
                ))
            })
            .collect();
        let (w, h, f) = (self.width as f32, self.height as f32, self.focal);
        // In front, and within the image's columns and rows: u = cx + f·x/z ∈ [0, w],
        // v = cy − f·y/z ∈ [0, h], each a half-space through the eye.
        let planes: [&dyn Fn(Vec3) -> f32; 5] = [
            &|c| c.z,
            &|c| f * c.x + self.cx * c.z,
            &|c| (w - self.cx) * c.z - f * c.x,
            &|c| self.cy * c.z - f * c.y,
            &|c| f * c.y + (h - self.cy) * c.z,
        ];
        planes
            .iter()
            .all(|inside| corners.iter().any(|c| inside(*c) > 0.0))
    }
}

/// A camera at (0, 0, 3) looking at the origin, for tests.
#[cfg(test)]
pub(crate) fn test_camera(width: u32, height: u32) -> Camera {
    Camera {
        position: [0.0, 0.0, 3.0],
        look_at: [0.0, 0.0, 0.0],
        up: [0.0, 1.0, 0.0],
        fov_y_deg: 40.0,
        width,
        height,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn builtin_cameras_parse_and_files_win_over_names() {
        for (name, _) in BUILTIN_CAMERAS {
            Camera::load_or_builtin(name).unwrap();
        }
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("front");
        std::fs::write(
            &path,
            "position = [0.0, 0.0, 5.0]\nlook_at = [0.0, 0.0, 0.0]\nup = [0.0, 1.0, 0.0]\nfov_y_deg = 40.0\nwidth = 64\nheight = 48\n",
        )
        .unwrap();
        let from_file = Camera::load_or_builtin(path.to_str().unwrap()).unwrap();
        assert_eq!(from_file.width, 64);
        let e = Camera::load_or_builtin("no_such_camera.toml").unwrap_err();
        assert!(e.to_string().starts_with("no_such_camera.toml: "), "{e}");
    }

    #[test]
    fn sees_box_matches_projected_points() {
        let view = test_camera(80, 60).view();
        // The camera at z = 3 looks at the origin down −z.
        assert!(view.sees_box(Vec3::splat(-0.5), Vec3::splat(0.5)));
        // Behind the camera, far to one side, far above: not seen.
        assert!(!view.sees_box(Vec3::new(-1.0, -1.0, 4.0), Vec3::new(1.0, 1.0, 5.0)));
        assert!(!view.sees_box(Vec3::new(50.0, -1.0, -1.0), Vec3::new(51.0, 1.0, 1.0)));
        assert!(!view.sees_box(Vec3::new(-1.0, 40.0, -1.0), Vec3::new(1.0, 41.0, 1.0)));
        // A room around the camera is seen; so is a box reaching into one edge.
        assert!(view.sees_box(Vec3::splat(-10.0), Vec3::splat(10.0)));
        assert!(view.sees_box(Vec3::new(1.0, -0.1, -0.1), Vec3::new(30.0, 0.1, 0.1)));
        // Against brute force: a box is seen when a point sampled in it projects inside.
        let inside = |p: Vec3| {
            view.project(p)
                .is_some_and(|(u, v, _)| (0.0..80.0).contains(&u) && (0.0..60.0).contains(&v))
        };
        for i in 0..200 {
            let t = i as f32;
            let c = Vec3::new(
                (t * 0.37).sin() * 6.0,
                (t * 0.71).cos() * 5.0,
                (t * 0.13).sin() * 8.0,
            );
            let half = Vec3::splat(0.2 + (t * 0.05).cos().abs());
            let (lo, hi) = (c - half, c + half);
            let mut sampled = false;
            for a in 0..6 {
                for b in 0..6 {
                    for d in 0..6 {
                        let q = lo + (hi - lo) * Vec3::new(a as f32, b as f32, d as f32) / 5.0;
                        sampled |= inside(q);
                    }
                }
            }
            // The plane test never misses a box that a sample shows.
            assert!(!sampled || view.sees_box(lo, hi), "box {lo} {hi}");
        }
    }

    const TEXT: &str = "position = [1.0, 1.6, 4.6]\nlook_at = [1.0, 0.8, 1.0]\nup = [0.0, 1.0, 0.0]\nfov_y_deg = 40.0\nwidth = 64\nheight = 48\n";

    #[test]
    fn round_trip() {
        let cam = Camera::from_toml(TEXT, Path::new("c.toml")).unwrap();
        let again = Camera::from_toml(&cam.to_toml(), Path::new("c.toml")).unwrap();
        assert_eq!(cam, again);
        assert_eq!(cam.width, 64);
    }

    #[test]
    fn missing_field_names_file_and_key() {
        let text = TEXT.replace("fov_y_deg = 40.0\n", "");
        let e = Camera::from_toml(&text, Path::new("cams/front.toml"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("cams/front.toml") && e.contains("fov_y_deg"),
            "{e}"
        );
        let text = TEXT.replace("width", "widht");
        let e = Camera::from_toml(&text, Path::new("c.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("widht"), "{e}");
    }

    #[test]
    fn project_unproject_inverse() {
        let view = Camera::from_toml(TEXT, Path::new("c.toml")).unwrap().view();
        let p = Vec3::new(0.7, 1.1, 0.9);
        let (u, v, z) = view.project(p).unwrap();
        assert!((view.unproject(u, v, z) - p).length() < 1e-5);
        // The look-at point is at the image centre.
        let (u, v, _) = view.project(Vec3::new(1.0, 0.8, 1.0)).unwrap();
        assert!((u - 32.0).abs() < 1e-3 && (v - 24.0).abs() < 1e-3);
        assert!(view.project(Vec3::new(1.0, 1.6, 6.0)).is_none());
    }
}
