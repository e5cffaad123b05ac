//! Particles → frames: a CPU rasteriser with a z-buffer.
//!
//! The static part (container and obstacle meshes from the scene, a checkered floor, the
//! sky) does not change between frames, so [`Backdrop`] renders it once; each frame then
//! splats its particles over a copy. Particles are spheres of radius r, shaded with a
//! Lambert term and a specular highlight; depth is exact per pixel for the sphere's front
//! cap. Outputs per frame: colour, planar depth of the nearest surface, and the fluid mask
//! (pixels where a particle is the nearest surface).

use glam::Vec3;
use image::{GrayImage, Luma, Rgb, RgbImage};
use rivulet_geometry::TriMesh;
use rivulet_scene::{Scene, SceneError};

use std::path::{Path, PathBuf};

use rayon::prelude::*;

use crate::camera::View;
use crate::images::{self, DepthMap};
use crate::VisionError;

/// What a render produces for one frame.
pub struct Frame {
    pub rgb: RgbImage,
    pub depth: DepthMap,
    pub mask: GrayImage,
}

/// The static scene, rendered once.
#[derive(Clone)]
pub struct Backdrop {
    view: View,
    rgb: Vec<Vec3>,
    depth: Vec<f32>,
}

/// A solid of the static scene and how to colour it.
pub struct Solid<'a> {
    pub mesh: &'a TriMesh,
    /// The container (walls and a checkered floor) or an obstacle.
    pub container: bool,
}

const LIGHT: Vec3 = Vec3::new(-0.35, 0.85, 0.4);
const WATER: Vec3 = Vec3::new(0.12, 0.38, 0.85);
const WALL: Vec3 = Vec3::new(0.86, 0.84, 0.80);
const OBSTACLE: Vec3 = Vec3::new(0.80, 0.50, 0.25);
/// Side of the floor's checker squares, metres.
const CHECKER: f32 = 0.25;

fn light() -> Vec3 {
    LIGHT.normalize()
}

fn checker(p: Vec3, a: Vec3, b: Vec3) -> Vec3 {
    let k = (p.x / CHECKER).floor() as i64 + (p.z / CHECKER).floor() as i64;
    if k.rem_euclid(2) == 0 {
        a
    } else {
        b
    }
}

fn to_rgb(c: Vec3) -> Rgb<u8> {
    let q = |x: f32| (x.clamp(0.0, 1.0) * 255.0).round() as u8;
    Rgb([q(c.x), q(c.y), q(c.z)])
}

impl Backdrop {
    /// Renders the static scene: `solids` (faces seen from behind are culled, so a container
    /// whose normals point inwards shows its far walls and floor), a ground plane at
    /// `floor_y` outside them, and a sky.
    pub fn new(view: View, solids: &[Solid], floor_y: f32) -> Backdrop {
        let (w, h) = (view.width as usize, view.height as usize);
        let mut rgb = vec![Vec3::ZERO; w * h];
        let mut depth = vec![f32::INFINITY; w * h];
        for s in solids {
            draw_mesh(&view, s, &mut rgb, &mut depth);
        }
        let l = light();
        for y in 0..h {
            for x in 0..w {
                let i = y * w + x;
                if depth[i].is_finite() {
                    continue;
                }
                let ray = view.ray(x as f32 + 0.5, y as f32 + 0.5);
                let t = if ray.y.abs() > 1e-9 {
                    (floor_y - view.eye.y) / ray.y
                } else {
                    -1.0
                };
                if t > 0.0 {
                    let p = view.eye + ray * t;
                    let c = checker(p, Vec3::new(0.55, 0.58, 0.52), Vec3::new(0.40, 0.43, 0.38));
                    // Fade the ground into the haze with distance.
                    let fog = (-t / 25.0).exp();
                    rgb[i] = c * (0.55 + 0.45 * l.y) * fog + Vec3::splat(0.8) * (1.0 - fog);
                    depth[i] = t;
                } else {
                    let s = (y as f32 / h as f32).clamp(0.0, 1.0);
                    rgb[i] = Vec3::new(0.62, 0.72, 0.85) * (1.0 - 0.3 * s) + Vec3::splat(0.3 * s);
                }
            }
        }
        Backdrop { view, rgb, depth }
    }

    pub fn view(&self) -> &View {
        &self.view
    }

    /// The static scene of `scene` (its container and obstacles, the floor at the
    /// container's bottom) seen through `view`.
    pub fn of_scene(view: View, scene: &Scene) -> Result<Backdrop, SceneError> {
        let (meshes, bounds) = scene.meshes()?;
        let solids: Vec<Solid> = meshes
            .iter()
            .map(|(what, m)| Solid {
                mesh: m,
                container: what == "[container]",
            })
            .collect();
        Ok(Backdrop::new(view, &solids, bounds.0.y))
    }

    /// Splats `particles` as spheres of radius `radius` into `depth` (a copy of the
    /// backdrop's), calling `hit(i, du, dv, nz)` wherever a sphere is the nearest surface
    /// so far at pixel i: (du, dv) is the pixel's offset from the sphere's centre in radii
    /// and nz the sphere's normal towards the camera.
    fn splat(
        &self,
        particles: impl Iterator<Item = Vec3>,
        radius: f32,
        depth: &mut [f32],
        mut hit: impl FnMut(usize, f32, f32, f32),
    ) {
        let view = &self.view;
        let (w, h) = (view.width as usize, view.height as usize);
        for p in particles {
            let Some((u, v, z)) = view.project(p) else {
                continue;
            };
            if z <= radius {
                continue;
            }
            let rp = view.focal * radius / z;
            let x0 = ((u - rp).floor().max(0.0)) as usize;
            let y0 = ((v - rp).floor().max(0.0)) as usize;
            let x1 = ((u + rp).ceil().min(w as f32 - 1.0)).max(-1.0);
            let y1 = ((v + rp).ceil().min(h as f32 - 1.0)).max(-1.0);
            if x1 < 0.0 || y1 < 0.0 {
                continue;
            }
            for y in y0..=y1 as usize {
                for x in x0..=x1 as usize {
                    let du = (x as f32 + 0.5 - u) / rp;
                    let dv = (y as f32 + 0.5 - v) / rp;
                    let d2 = du * du + dv * dv;
                    if d2 > 1.0 {
                        continue;
                    }
                    let nz = (1.0 - d2).sqrt();
                    let zs = z - radius * nz;
                    let i = y * w + x;
                    if zs >= depth[i] {
                        continue;
                    }
                    depth[i] = zs;
                    hit(i, du, dv, nz);
                }
            }
        }
    }

    /// The fluid mask alone of [`Backdrop::render`] (row-major, true = fluid), without
    /// shading: what an analysis-by-synthesis fit compares with observed masks.
    pub fn mask(&self, particles: &[Vec3], radius: f32) -> Vec<bool> {
        let mut depth = self.depth.clone();
        let mut fluid = vec![false; depth.len()];
        self.splat(
            particles.iter().copied(),
            radius,
            &mut depth,
            |i, _, _, _| fluid[i] = true,
        );
        fluid
    }

    /// Renders one frame: the backdrop with `particles` as spheres of radius `radius`.
    pub fn render(&self, particles: &[[f32; 3]], radius: f32) -> Frame {
        let view = &self.view;
        let w = view.width as usize;
        let mut rgb = self.rgb.clone();
        let mut depth = self.depth.clone();
        let mut fluid = vec![false; depth.len()];
        let l = light();
        let points = particles.iter().map(|p| Vec3::from(*p));
        self.splat(points, radius, &mut depth, |i, du, dv, nz| {
            fluid[i] = true;
            let n = view.right * du - view.up * dv - view.forward * nz;
            rgb[i] = shade_water(n, -view.forward, l);
        });
        let depth_map = DepthMap {
            width: view.width,
            height: view.height,
            z: depth
                .iter()
                .map(|&d| if d.is_finite() { d } else { 0.0 })
                .collect(),
        };
        Frame {
            rgb: RgbImage::from_fn(view.width, view.height, |x, y| {
                to_rgb(rgb[y as usize * w + x as usize])
            }),
            depth: depth_map,
            mask: GrayImage::from_fn(view.width, view.height, |x, y| {
                Luma([if fluid[y as usize * w + x as usize] {
                    255
                } else {
                    0
                }])
            }),
        }
    }
}

/// Particles are drawn as spheres of this many particle radii, so that a liquid at
/// spacing 2r shows no gaps between particles.
pub const SPLAT_SCALE: f32 = 1.5;

/// What [`render_frames`] films.
pub struct RenderJob<'a> {
    /// Particle files (PLY, VTU, VTK, BGEO), one per frame, in order.
    pub frames: &'a [PathBuf],
    pub backdrop: &'a Backdrop,
    /// Particles are drawn as spheres of this radius (metres).
    pub splat_radius: f32,
    pub out: &'a Path,
    /// Also write 16-bit depth PNGs into `out/depth/`.
    pub depth: bool,
    /// Also write fluid masks into `out/masks/`.
    pub masks: bool,
}

/// Films `job.frames`: `out/background/background.png` (the clean plate), then
/// `out/frame_NNNNN.png` per frame (and depth and masks when asked), every file written
/// atomically, frames in parallel. `tick` is called after each frame.
pub fn render_frames(job: &RenderJob, tick: &(dyn Fn() + Sync)) -> Result<(), VisionError> {
    for (on, sub) in [
        (true, "background"),
        (job.depth, "depth"),
        (job.masks, "masks"),
    ] {
        if on {
            let d = job.out.join(sub);
            std::fs::create_dir_all(&d).map_err(|e| VisionError::io(&d, e))?;
        }
    }
    let clean = job.backdrop.render(&[], job.splat_radius);
    images::write_rgb(&job.out.join("background/background.png"), &clean.rgb)?;
    job.frames
        .par_iter()
        .enumerate()
        .try_for_each(|(k, path)| -> Result<(), VisionError> {
            let set = rivulet_particles::read_particles(path)?;
            let f = job.backdrop.render(&set.positions, job.splat_radius);
            images::write_rgb(&job.out.join(format!("frame_{k:05}.png")), &f.rgb)?;
            if job.depth {
                images::write_depth(&job.out.join(format!("depth/depth_{k:05}.png")), &f.depth)?;
            }
            if job.masks {
                images::write_gray(&job.out.join(format!("masks/mask_{k:05}.png")), &f.mask)?;
            }
            tick();
            Ok(())
        })
}

fn shade_water(n: Vec3, to_eye: Vec3, l: Vec3) -> Vec3 {
    let diffuse = n.dot(l).max(0.0);
    let half = (l + to_eye).normalize();
    let spec = n.dot(half).max(0.0).powi(40);
    WATER * (0.35 + 0.65 * diffuse) + Vec3::splat(0.6 * spec)
}

/// Rasterises a mesh's front-facing triangles into the buffers; per-pixel depth comes from
/// intersecting the pixel's ray with the triangle's plane. Triangles reaching behind the
/// camera are skipped.
fn draw_mesh(view: &View, solid: &Solid, rgb: &mut [Vec3], depth: &mut [f32]) {
    let (w, h) = (view.width as usize, view.height as usize);
    let l = light();
    for t in 0..solid.mesh.triangles.len() {
        let tri = solid.mesh.triangle(t);
        let n = solid.mesh.face_normal(t);
        if n.dot(view.eye - tri[0]) <= 0.0 {
            continue;
        }
        let Some(pr) = tri
            .iter()
            .map(|p| view.project(*p))
            .collect::<Option<Vec<_>>>()
        else {
            continue;
        };
        let (xs, ys) = (pr.iter().map(|p| p.0), pr.iter().map(|p| p.1));
        let x0 = xs.clone().fold(f32::INFINITY, f32::min).floor().max(0.0) as usize;
        let x1 = xs.fold(f32::NEG_INFINITY, f32::max).ceil().min(w as f32) as usize;
        let y0 = ys.clone().fold(f32::INFINITY, f32::min).floor().max(0.0) as usize;
        let y1 = ys.fold(f32::NEG_INFINITY, f32::max).ceil().min(h as f32) as usize;
        let edge = |a: (f32, f32, f32), b: (f32, f32, f32), x: f32, y: f32| {
            (b.0 - a.0) * (y - a.1) - (b.1 - a.1) * (x - a.0)
        };
        let area = edge(pr[0], pr[1], pr[2].0, pr[2].1);
        if area.abs() < 1e-12 {
            continue;
        }
        for y in y0..y1 {
            for x in x0..x1 {
                let (px, py) = (x as f32 + 0.5, y as f32 + 0.5);
                let e0 = edge(pr[1], pr[2], px, py) / area;
                let e1 = edge(pr[2], pr[0], px, py) / area;
                let e2 = edge(pr[0], pr[1], px, py) / area;
                if e0 < 0.0 || e1 < 0.0 || e2 < 0.0 {
                    continue;
                }
                let ray = view.ray(px, py);
                let denom = ray.dot(n);
                if denom.abs() < 1e-9 {
                    continue;
                }
                let tz = (tri[0] - view.eye).dot(n) / denom;
                let i = y * w + x;
                if tz <= 0.0 || tz >= depth[i] {
                    continue;
                }
                depth[i] = tz;
                let p = view.eye + ray * tz;
                let base = if !solid.container {
                    OBSTACLE
                } else if n.y > 0.9 {
                    checker(p, Vec3::new(0.92, 0.92, 0.90), Vec3::new(0.62, 0.62, 0.64))
                } else {
                    WALL
                };
                rgb[i] = base * (0.6 + 0.4 * n.dot(l).abs());
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Camera;

    fn camera() -> Camera {
        crate::camera::test_camera(80, 60)
    }

    #[test]
    fn sphere_depth_and_mask() {
        let view = camera().view();
        let bd = Backdrop::new(view, &[], -10.0);
        let f = bd.render(&[[0.0, 0.0, 0.0]], 0.25);
        // The centre pixel sees the sphere's front at z = 3 − 0.25.
        let d = f.depth.at(40, 30);
        assert!((d - 2.75).abs() < 0.01, "{d}");
        assert_eq!(f.mask.get_pixel(40, 30).0[0], 255);
        assert_eq!(f.mask.get_pixel(2, 2).0[0], 0);
        // Its silhouette radius is focal·r/z.
        let rp = view.focal * 0.25 / 3.0;
        let area = f.mask.pixels().filter(|p| p.0[0] > 0).count() as f32;
        let expect = std::f32::consts::PI * rp * rp;
        assert!((area / expect - 1.0).abs() < 0.1, "{area} vs {expect}");
    }

    #[test]
    fn container_walls_occlude_by_depth() {
        let view = camera().view();
        let boxm = TriMesh::box_mesh(Vec3::splat(-1.0), Vec3::splat(1.0)).flipped();
        let bd = Backdrop::new(
            view,
            &[Solid {
                mesh: &boxm,
                container: true,
            }],
            -1.0,
        );
        // The centre pixel sees the back wall at z = 3 + 1 (the front wall is culled).
        let f = bd.render(&[], 0.025);
        assert!(
            (f.depth.at(40, 30) - 4.0).abs() < 1e-3,
            "{}",
            f.depth.at(40, 30)
        );
    }

    #[test]
    fn mask_alone_matches_the_rendered_mask() {
        let view = camera().view();
        let boxm = TriMesh::box_mesh(Vec3::new(-0.3, -0.3, -0.3), Vec3::new(0.0, 0.3, 0.3));
        let bd = Backdrop::new(
            view,
            &[Solid {
                mesh: &boxm,
                container: false,
            }],
            -1.0,
        );
        // Particles in front of, inside and behind the obstacle, and off screen.
        let particles: Vec<[f32; 3]> = (0..40)
            .map(|i| {
                let t = i as f32 / 40.0;
                [-0.6 + 1.2 * t, 0.2 * (7.0 * t).sin(), -0.8 + 1.6 * t]
            })
            .chain([[50.0, 0.0, 0.0]])
            .collect();
        let f = bd.render(&particles, 0.08);
        let points: Vec<Vec3> = particles.iter().map(|p| Vec3::from(*p)).collect();
        let m = bd.mask(&points, 0.08);
        let from_render: Vec<bool> = f.mask.pixels().map(|p| p.0[0] > 0).collect();
        assert_eq!(m, from_render);
        // Some of them are hidden by the obstacle, some seen.
        assert!(m.iter().any(|&b| b) && !m.iter().all(|&b| b));
    }
}

/// What `rivulet render` films: a simulation folder's frames from one camera.
pub struct SimulationRender<'a> {
    /// A folder of particle frames (`fluid_NNNNN.ply/.vtu/.bgeo`, as `rivulet simulate`
    /// writes them).
    pub simdir: &'a Path,
    pub camera: crate::Camera,
    /// The scene whose container and obstacles are drawn.
    pub scene: Option<&'a Scene>,
    pub out: &'a Path,
    /// Particle radius (default: the scene's, else 0.025 m).
    pub radius: Option<f32>,
    /// Particles are drawn as spheres of this many radii ([`SPLAT_SCALE`]).
    pub splat_scale: f32,
    pub depth: bool,
    pub masks: bool,
    /// Also encode the frames to this MP4 at this frame rate, when ffmpeg is installed.
    pub video: Option<(&'a Path, f64)>,
    /// Replace an earlier rivulet output in `out` and an existing video file.
    pub force: bool,
}

/// `summary.json` of a render.
#[derive(serde::Serialize)]
pub struct RenderSummary {
    pub frames: usize,
    pub camera: crate::Camera,
    pub splat_radius: f32,
    pub wall_s: f64,
    pub ms_per_frame: f64,
    /// The MP4 written; `None` also when one was asked for but ffmpeg is not installed.
    pub video: Option<String>,
}

/// Renders `job.simdir`'s frames into `job.out` ([`render_frames`]), encodes the video
/// when asked and ffmpeg is there, and writes `summary.json`. The inputs are checked before
/// `out` is taken (one job per folder; an earlier output or video only with `force`).
/// `started` gets the number of frames, `tick` is called once per frame rendered.
pub fn render_simulation(
    job: &SimulationRender,
    started: impl FnOnce(usize),
    tick: &(dyn Fn() + Sync),
) -> Result<RenderSummary, crate::sequence::SequenceError> {
    let t0 = std::time::Instant::now();
    let frames = rivulet_particles::frame_files(job.simdir)?;
    if frames.is_empty() {
        return Err(VisionError::invalid(job.simdir, "no fluid_*.ply/.vtu/.bgeo frames").into());
    }
    if let Some((video, _)) = job.video {
        rivulet_particles::output::refuse_existing_file(video, job.force)?;
    }
    let _lock = rivulet_particles::output::prepare_output_dir(job.out, job.force, false)?;
    started(frames.len());
    let radius = job
        .radius
        .or(job.scene.map(|s| s.solver.particle_radius))
        .unwrap_or(0.025);
    let splat_radius = radius * job.splat_scale;
    let view = job.camera.view();
    let backdrop = match job.scene {
        Some(s) => Backdrop::of_scene(view, s)?,
        None => Backdrop::new(view, &[], 0.0),
    };
    render_frames(
        &RenderJob {
            frames: &frames,
            backdrop: &backdrop,
            splat_radius,
            out: job.out,
            depth: job.depth,
            masks: job.masks,
        },
        tick,
    )?;
    let mut video = None;
    if let Some((path, fps)) = job.video {
        if crate::sequence::ffmpeg_available() {
            crate::sequence::encode_video(job.out, fps, path)?;
            video = Some(path.display().to_string());
        }
    }
    let wall_s = t0.elapsed().as_secs_f64();
    let summary = RenderSummary {
        frames: frames.len(),
        camera: job.camera.clone(),
        splat_radius,
        wall_s,
        ms_per_frame: wall_s * 1e3 / frames.len() as f64,
        video,
    };
    rivulet_particles::write_json(&job.out.join("summary.json"), &summary)?;
    Ok(summary)
}
