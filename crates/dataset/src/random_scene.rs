//! Liquid3D-style random scenes, after DeepLagrangianFluids' `create_physics_scenes.py`:
//! 1–3 fluid bodies scaled U(0.5, 1.5) and randomly rotated, initial velocity x, z ~
//! U(−2, 2) and y ~ U(−0.5, 0.5) m/s, in a random box-like container, with one density and
//! viscosity per scene; widened so that the data cover rivulet's shipped scenes (the dam
//! break's 4 × 3 × 1.5 m tank and 16,399 particles, the paper's §4.4 obstacles).
//!
//! Choices of ours where Liquid3D gives no number: the container is a box 1.5–4 m wide,
//! 1.5–3 m high and 1.5–2.5 m deep (floor at most 6.25 m²); bodies are rivulet's six
//! primitives with base sizes around 0.35 m, plus, in a quarter of the scenes, a
//! dam-break-like block at rest in a corner; at most 16,400 particles at r = 0.025 (the
//! bodies' volumes over (2r)³); density U(500, 2000) kg/m³ and kinematic viscosity
//! log-uniform in [0.002, 0.05] m²/s. Bodies are placed inside the container with a margin
//! of 3r, in its upper half where they fit, rejecting placements that touch an earlier body.
//! Obstacles come last and keep 3r from every body's bounds, so no fluid starts inside one.

use std::path::{Path, PathBuf};

use glam::{Affine3A, Vec3};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rivulet_geometry::{Primitive, TriMesh};
use rivulet_scene::{ContainerSpec, FluidSpec, ObstacleSpec, Scene, ShapeSpec, TransformSpec};
use rivulet_sph::SolverSettings;

use crate::record::DatasetError;

/// The settings every random scene uses: the Liquid3D settings of DLF's `create_physics_scenes.py` (maxError
/// 0.01 %, maxErrorV 0.1 %, CFL at most 5 ms, implicit viscosity, surface tension 0.2 with
/// Akinci 2013's model).
pub fn liquid3d_settings() -> SolverSettings {
    SolverSettings {
        max_error_pct: 0.01,
        max_error_v_pct: 0.1,
        surface_tension: 0.2,
        ..Default::default()
    }
}

fn random_primitive(rng: &mut ChaCha8Rng, scale: f32) -> (ShapeSpec, Primitive) {
    let kind = rng.random_range(0..6u32);
    let mut s = ShapeSpec::default();
    let p = match kind {
        0 => {
            let size = [
                rng.random_range(0.42f32..0.84f32) * scale,
                rng.random_range(0.42f32..0.84f32) * scale,
                rng.random_range(0.42f32..0.84f32) * scale,
            ];
            s.shape = Some("box".into());
            s.size = Some(size);
            Primitive::Box { size }
        }
        1 => {
            let radius = rng.random_range(0.252f32..0.42f32) * scale;
            s.shape = Some("sphere".into());
            s.radius = Some(radius);
            Primitive::Sphere { radius }
        }
        2 => {
            let radius = rng.random_range(0.308f32..0.49f32) * scale;
            s.shape = Some("hemisphere".into());
            s.radius = Some(radius);
            Primitive::Hemisphere { radius }
        }
        3 => {
            let major = rng.random_range(0.308f32..0.448f32) * scale;
            let minor = rng.random_range(0.126f32..0.182f32) * scale;
            s.shape = Some("torus".into());
            s.major_radius = Some(major);
            s.minor_radius = Some(minor);
            Primitive::Torus {
                major_radius: major,
                minor_radius: minor,
            }
        }
        4 => {
            let radius = rng.random_range(0.35f32..0.532f32) * scale;
            let angle = rng.random_range(60.0..180.0f32);
            s.shape = Some("spherical_wedge".into());
            s.radius = Some(radius);
            s.angle_deg = Some(angle);
            Primitive::SphericalWedge {
                radius,
                angle_deg: angle,
            }
        }
        _ => {
            let radius = rng.random_range(0.21f32..0.35f32) * scale;
            let height = rng.random_range(0.42f32..0.84f32) * scale;
            s.shape = Some("cylinder".into());
            s.radius = Some(radius);
            s.height = Some(height);
            Primitive::Cylinder { radius, height }
        }
    };
    (s, p)
}

/// World-space bounds of a primitive placed by `t` (corners of its local box).
fn placed_bounds(p: &Primitive, t: &Affine3A) -> (Vec3, Vec3) {
    let (lo, hi) = p.local_aabb();
    let mut min = Vec3::splat(f32::INFINITY);
    let mut max = Vec3::splat(f32::NEG_INFINITY);
    for i in 0..8 {
        let c = Vec3::new(
            if i & 1 == 0 { lo.x } else { hi.x },
            if i & 2 == 0 { lo.y } else { hi.y },
            if i & 4 == 0 { lo.z } else { hi.z },
        );
        let w = t.transform_point3(c);
        min = min.min(w);
        max = max.max(w);
    }
    (min, max)
}

/// Most fluid particles a random scene holds: the dam break's 16,399 at r = 0.025.
pub const MAX_PARTICLES: usize = 16_400;

/// Most random obstacles per scene (the paper's §4.4 scene has three).
pub const MAX_OBSTACLES: usize = 3;

/// The largest container: the dam break's tank is 4 × 3 × 1.5 m; the floor's area stays
/// within today's 2.5 × 2.5 m so that the wall's boundary particles stay affordable.
const MAX_FLOOR_AREA: f32 = 6.25;

/// The kinematic viscosities (m²/s) of the random scenes, drawn log-uniformly: the range
/// a network trained on them has seen as its viscosity input.
pub const VISCOSITY_RANGE: (f64, f64) = (0.002, 0.05);

/// An OBJ obstacle the generator may place: its absolute path and its vertices in its own
/// frame (for the placed bounds).
#[derive(Clone, Debug, PartialEq)]
pub struct ObstacleMesh {
    pub path: PathBuf,
    pub vertices: Vec<Vec3>,
}

/// Everything besides (seed, index) that a random scene depends on.
#[derive(Clone, Debug, PartialEq)]
pub struct SceneOptions {
    /// Simulated seconds.
    pub seconds: f64,
    /// Random obstacles per scene: 0 to this many.
    pub max_obstacles: usize,
    /// Fluid particles per scene at most (estimated from the bodies' volumes).
    pub max_particles: usize,
    /// OBJ obstacles to pick from (about half of the obstacles when given).
    pub obstacle_meshes: Vec<ObstacleMesh>,
}

impl SceneOptions {
    /// The defaults for `seconds`: up to 3 obstacles, up to 16,400 particles, no OBJs.
    pub fn new(seconds: f64) -> SceneOptions {
        SceneOptions {
            seconds,
            max_obstacles: MAX_OBSTACLES,
            max_particles: MAX_PARTICLES,
            obstacle_meshes: Vec::new(),
        }
    }
}

/// Loads every `*.obj` in `dir` (sorted by name, so that scene i does not depend on the
/// order the file system lists them in).
pub fn load_obstacle_meshes(dir: &Path) -> Result<Vec<ObstacleMesh>, DatasetError> {
    let mut paths = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(|e| DatasetError::io(dir, e))? {
        let path = entry.map_err(|e| DatasetError::io(dir, e))?.path();
        if path
            .extension()
            .is_some_and(|e| e.eq_ignore_ascii_case("obj"))
        {
            paths.push(path);
        }
    }
    paths.sort();
    if paths.is_empty() {
        return Err(DatasetError::invalid(dir, "holds no .obj file"));
    }
    paths
        .into_iter()
        .map(|p| {
            // Absolute, so that the scene TOML kept in each record still finds the mesh
            // from another working directory.
            let path = std::fs::canonicalize(&p).map_err(|e| DatasetError::io(&p, e))?;
            let mesh = TriMesh::load_obj(&path)
                .map_err(|e| DatasetError::invalid(&path, e.to_string()))?;
            let (lo, hi) = mesh.aabb();
            if (hi - lo).max_element() <= 0.0 {
                return Err(DatasetError::invalid(&path, "the mesh is flat or a point"));
            }
            Ok(ObstacleMesh {
                path,
                vertices: mesh.vertices,
            })
        })
        .collect()
}

/// A primitive obstacle: boxes from plates (the §4.4 ramp) to posts and blocks, balls,
/// domes, rings, wedges and cylinders, all between 0.1 and 1.2 m.
fn random_obstacle_primitive(rng: &mut ChaCha8Rng) -> (ShapeSpec, Primitive) {
    let mut s = ShapeSpec::default();
    let p = match rng.random_range(0..6u32) {
        0 => {
            let size = [
                rng.random_range(0.1f32..1.0),
                rng.random_range(0.1f32..1.0),
                rng.random_range(0.1f32..1.0),
            ];
            s.size = Some(size);
            Primitive::Box { size }
        }
        1 => {
            let radius = rng.random_range(0.1f32..0.4);
            s.radius = Some(radius);
            Primitive::Sphere { radius }
        }
        2 => {
            let radius = rng.random_range(0.15f32..0.5);
            s.radius = Some(radius);
            Primitive::Hemisphere { radius }
        }
        3 => {
            let major = rng.random_range(0.2f32..0.45);
            let minor = rng.random_range(0.05f32..0.4 * major);
            s.major_radius = Some(major);
            s.minor_radius = Some(minor);
            Primitive::Torus {
                major_radius: major,
                minor_radius: minor,
            }
        }
        4 => {
            let radius = rng.random_range(0.2f32..0.5);
            let angle = rng.random_range(60.0f32..300.0);
            s.radius = Some(radius);
            s.angle_deg = Some(angle);
            Primitive::SphericalWedge {
                radius,
                angle_deg: angle,
            }
        }
        _ => {
            let radius = rng.random_range(0.05f32..0.35);
            let height = rng.random_range(0.2f32..1.2);
            s.radius = Some(radius);
            s.height = Some(height);
            Primitive::Cylinder { radius, height }
        }
    };
    s.shape = Some(p.name().into());
    (s, p)
}

fn random_rotation(rng: &mut ChaCha8Rng) -> [f32; 3] {
    [
        rng.random_range(0.0..360.0f32),
        rng.random_range(0.0..360.0f32),
        rng.random_range(0.0..360.0f32),
    ]
}

/// A uniform draw from [a, b), or `a` when the range is empty.
fn pick(rng: &mut ChaCha8Rng, a: f32, b: f32) -> f32 {
    if b > a {
        rng.random_range(a..b)
    } else {
        a
    }
}

/// Whether two boxes come closer than `gap`.
fn near(a: &(Vec3, Vec3), b: &(Vec3, Vec3), gap: f32) -> bool {
    !(a.0.cmpgt(b.1 + gap).any() || a.1.cmplt(b.0 - gap).any())
}

/// Bounds of `vertices` rotated by `rotation` (degrees, as [`TransformSpec`]) about the origin.
fn rotated_bounds(vertices: &[Vec3], rotation: [f32; 3]) -> (Vec3, Vec3) {
    let r = TransformSpec {
        position: [0.0; 3],
        rotation,
        scale: 1.0,
    }
    .rigid();
    vertices.iter().fold(
        (Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY)),
        |(lo, hi), v| {
            let w = r.transform_point3(*v);
            (lo.min(w), hi.max(w))
        },
    )
}

/// The random scene number `index` of a dataset with seed `seed`: a pure function of
/// (seed, index, options), so that shards and resumed runs agree on every scene.
///
/// The container is a box from today's 1.5 m up to the dam break's 4 × 3 m; a quarter of
/// the scenes start with a dam-break-like block of fluid resting in a corner; the other
/// bodies are Liquid3D's (random primitive, scale U(0.5, 1.5), random rotation, thrown at
/// x, z ~ U(−2, 2), y ~ U(−0.5, 0.5) m/s, in the upper half). Then 0 to `max_obstacles`
/// static obstacles: rivulet's primitives or the given OBJs, randomly sized and rotated,
/// resting on the floor or floating, never within 3r of a fluid body or each other.
pub fn random_scene(seed: u64, index: u64, opts: &SceneOptions) -> Scene {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ index.wrapping_mul(0x9E37_79B9_7F4A_7C15));
    let width = rng.random_range(1.5..4.0f32);
    let size = Vec3::new(
        width,
        rng.random_range(1.5..3.0f32),
        rng.random_range(1.5..(MAX_FLOOR_AREA / width).clamp(1.5001, 2.5)),
    );
    let density = rng.random_range(500.0..2000.0f32);
    let (lo, hi) = (VISCOSITY_RANGE.0 as f32, VISCOSITY_RANGE.1 as f32);
    let viscosity = (rng.random_range(lo.ln()..hi.ln())).exp();
    let bodies = rng.random_range(1..=3usize);
    let settings = liquid3d_settings();
    let margin = 3.0 * settings.particle_radius;
    let cell = (2.0 * settings.particle_radius).powi(3);
    let budget = opts.max_particles as f32;
    let mut particles = 0.0f32;
    let mut placed: Vec<(Vec3, Vec3)> = Vec::new();
    let mut fluids = Vec::new();
    let fluid = |shape: ShapeSpec, transform: TransformSpec, velocity: [f32; 3]| FluidSpec {
        shape,
        transform,
        velocity,
        density,
        viscosity,
    };
    let mut thrown = bodies;
    if rng.random_bool(0.25) {
        // The dam break's column is 0.39 × 0.38 × 0.77 of its tank, at rest in a corner.
        let mut block = Vec3::new(
            size.x * rng.random_range(0.25..0.45f32),
            size.y * rng.random_range(0.25..0.45f32),
            (size.z - 2.0 * margin) * rng.random_range(0.5..1.0f32),
        );
        let n = block.x * block.y * block.z / cell;
        if n > budget {
            block *= (budget / n).cbrt();
        }
        let half = 0.5 * block + Vec3::splat(margin);
        let centre = Vec3::new(
            if rng.random_bool(0.5) {
                half.x
            } else {
                size.x - half.x
            },
            half.y,
            if rng.random_bool(0.5) {
                half.z
            } else {
                size.z - half.z
            },
        );
        particles += block.x * block.y * block.z / cell;
        placed.push((centre - 0.5 * block, centre + 0.5 * block));
        fluids.push(fluid(
            ShapeSpec {
                shape: Some("box".into()),
                size: Some(block.into()),
                ..Default::default()
            },
            TransformSpec {
                position: centre.into(),
                ..Default::default()
            },
            [0.0; 3],
        ));
        thrown -= 1;
    }
    for _ in 0..thrown {
        // Rejection sampling of a body and its placement inside the upper part of the box.
        for _attempt in 0..50 {
            let scale = rng.random_range(0.5..1.5f32);
            let (shape, prim) = random_primitive(&mut rng, scale);
            let n = prim.volume() / cell;
            if particles + n > budget {
                continue;
            }
            let rotation = random_rotation(&mut rng);
            // Centre the rotated body's bounds so that they fit the box with a margin,
            // preferring the upper part (the body falls); skip if it cannot fit.
            let (lo0, hi0) = placed_bounds(
                &prim,
                &TransformSpec {
                    position: [0.0; 3],
                    rotation,
                    scale: 1.0,
                }
                .rigid(),
            );
            let lo_c = Vec3::splat(margin) - lo0;
            let hi_c = size - Vec3::splat(margin) - hi0;
            if lo_c.cmpgt(hi_c).any() {
                continue;
            }
            let y_lo = lo_c.y.max(hi_c.y - 0.5 * (hi_c.y - lo_c.y).max(0.0));
            let position = [
                pick(&mut rng, lo_c.x, hi_c.x),
                pick(&mut rng, y_lo, hi_c.y),
                pick(&mut rng, lo_c.z, hi_c.z),
            ];
            let transform = TransformSpec {
                position,
                rotation,
                scale: 1.0,
            };
            let bounds = placed_bounds(&prim, &transform.rigid());
            let inside =
                bounds.0.cmpge(Vec3::splat(margin)).all() && bounds.1.cmple(size - margin).all();
            if inside && !placed.iter().any(|b| near(&bounds, b, margin)) {
                particles += n;
                placed.push(bounds);
                let velocity = [
                    rng.random_range(-2.0..2.0f32),
                    rng.random_range(-0.5..0.5f32),
                    rng.random_range(-2.0..2.0f32),
                ];
                fluids.push(fluid(shape, transform, velocity));
                break;
            }
        }
    }
    if fluids.is_empty() {
        // Every placement failed (a large body in a small box): fall back to a centred sphere.
        let centre = size * Vec3::new(0.5, 0.6, 0.5);
        placed.push((centre - 0.25, centre + 0.25));
        fluids.push(fluid(
            ShapeSpec {
                shape: Some("sphere".into()),
                radius: Some(0.25),
                ..Default::default()
            },
            TransformSpec {
                position: centre.into(),
                ..Default::default()
            },
            [0.0; 3],
        ));
    }
    let obstacles = random_obstacles(&mut rng, opts, size, margin, &placed);
    Scene {
        name: format!("random_{index:04}"),
        duration: Some(opts.seconds),
        fps: 50.0,
        seed: seed.wrapping_add(index),
        solver: settings,
        container: ContainerSpec {
            shape: Some("box".into()),
            min: Some([0.0; 3]),
            max: Some(size.into()),
            mesh: None,
        },
        obstacles,
        boundaries: Vec::new(),
        fluids,
        source: format!("random scene {index} of seed {seed}").into(),
        particle_limit: None,
    }
}

/// 0 to `max_obstacles` obstacles inside the box `[0, size]`, away from the fluid bodies'
/// bounds `fluid` and from each other.
fn random_obstacles(
    rng: &mut ChaCha8Rng,
    opts: &SceneOptions,
    size: Vec3,
    margin: f32,
    fluid: &[(Vec3, Vec3)],
) -> Vec<ObstacleSpec> {
    let count = rng.random_range(0..=opts.max_obstacles);
    let mut taken: Vec<(Vec3, Vec3)> = fluid.to_vec();
    let mut obstacles = Vec::new();
    for _ in 0..count {
        for _attempt in 0..30 {
            let rotation = random_rotation(rng);
            let use_mesh = !opts.obstacle_meshes.is_empty() && rng.random_bool(0.5);
            let (shape, scale, vertices) = if use_mesh {
                let m = &opts.obstacle_meshes[rng.random_range(0..opts.obstacle_meshes.len())];
                let (lo, hi) = m
                    .vertices
                    .iter()
                    .fold((Vec3::INFINITY, Vec3::NEG_INFINITY), |(lo, hi), v| {
                        (lo.min(*v), hi.max(*v))
                    });
                // Longest side 0.3–1.0 m, like the primitives.
                let scale = rng.random_range(0.3..1.0f32) / (hi - lo).max_element();
                let shape = ShapeSpec {
                    mesh: Some(m.path.clone()),
                    ..Default::default()
                };
                let v: Vec<Vec3> = m.vertices.iter().map(|v| *v * scale).collect();
                (shape, scale, v)
            } else {
                let (shape, p) = random_obstacle_primitive(rng);
                // Tessellated vertices lie on the true surface, so these bounds are tight
                // (an obstacle "resting" on the floor touches it), and 256 segments bound
                // every coarser tessellation the scene builder makes to within 1e-4 of a
                // radius.
                (shape, 1.0, p.to_mesh(256).vertices)
            };
            let (lo0, hi0) = rotated_bounds(&vertices, rotation);
            let (lo_c, hi_c) = (-lo0, size - hi0);
            if lo_c.cmpgt(hi_c).any() {
                continue;
            }
            // Half rest on the floor; the others float in the lower three quarters.
            let y = if rng.random_bool(0.5) {
                lo_c.y
            } else {
                pick(rng, lo_c.y + 0.15 * size.y, 0.75 * size.y - hi0.y)
            };
            let position = Vec3::new(pick(rng, lo_c.x, hi_c.x), y, pick(rng, lo_c.z, hi_c.z));
            let bounds = (lo0 + position, hi0 + position);
            if bounds.1.y > size.y || taken.iter().any(|b| near(&bounds, b, margin)) {
                continue;
            }
            taken.push(bounds);
            obstacles.push(ObstacleSpec {
                shape,
                transform: TransformSpec {
                    position: position.into(),
                    rotation,
                    scale,
                },
            });
            break;
        }
    }
    obstacles
}

#[cfg(test)]
mod tests {
    use super::*;
    use rivulet_geometry::sample_primitive_volume;

    /// Checks one scene without simulating it: the fluid lattice (as the builder samples it)
    /// stays out of every obstacle's bounds, and the obstacles stay in the container.
    /// Returns how many obstacles rest on the floor.
    fn check_layout(s: &Scene, i: u64) -> usize {
        s.validate().unwrap();
        let max = Vec3::from(s.container.max.unwrap());
        let (meshes, _) = s.meshes().unwrap();
        let mut resting = 0;
        let boxes: Vec<(Vec3, Vec3)> = meshes[1..]
            .iter()
            .map(|(what, mesh)| {
                let (lo, hi) = mesh.aabb();
                assert!(
                    lo.cmpge(Vec3::splat(-1e-4)).all() && hi.cmple(max + 1e-4).all(),
                    "scene {i} {what}: {lo} {hi} in {max}"
                );
                resting += usize::from(lo.y.abs() < 2e-3);
                (lo, hi)
            })
            .collect();
        for (k, f) in s.fluids.iter().enumerate() {
            let p = s.primitive("fluid", &f.shape).unwrap();
            for x in sample_primitive_volume(&p, &f.transform.rigid(), 0.05) {
                assert!(
                    x.cmpgt(Vec3::ZERO).all() && x.cmplt(max).all(),
                    "scene {i} fluid[{k}]"
                );
                for (lo, hi) in &boxes {
                    assert!(
                        x.cmplt(*lo).any() || x.cmpgt(*hi).any(),
                        "scene {i}: fluid[{k}] at {x} inside an obstacle's bounds"
                    );
                }
            }
        }
        resting
    }

    #[test]
    fn random_scenes_are_deterministic_valid_and_varied() {
        let opts = SceneOptions::new(1.0);
        let a = random_scene(7, 3, &opts);
        let b = random_scene(7, 3, &opts);
        assert_eq!(a, b);
        let mut shapes = std::collections::HashSet::new();
        let (mut blocks, mut obstacles, mut resting, mut big) = (0, 0, 0, 0);
        for i in 0..100 {
            let s = random_scene(7, i, &opts);
            assert!((1..=3).contains(&s.fluids.len()));
            assert!(s.obstacles.len() <= MAX_OBSTACLES);
            let mut volume = 0.0;
            for f in &s.fluids {
                shapes.insert(f.shape.shape.clone().unwrap());
                assert!(f.velocity[0].abs() <= 2.0 && f.velocity[1].abs() <= 0.5);
                blocks += usize::from(f.velocity == [0.0; 3] && f.shape.size.is_some());
                volume += s.primitive("fluid", &f.shape).unwrap().volume();
            }
            assert!(
                volume / 0.05f32.powi(3) <= MAX_PARTICLES as f32 * 1.001,
                "scene {i}"
            );
            let max = Vec3::from(s.container.max.unwrap());
            assert!(max.cmpge(Vec3::splat(1.5)).all() && max.cmple(Vec3::new(4.0, 3.0, 2.5)).all());
            assert!(max.x * max.z <= MAX_FLOOR_AREA + 1e-3);
            big += usize::from(max.x > 3.0 && max.y > 2.25);
            resting += check_layout(&s, i);
            obstacles += s.obstacles.len();
        }
        assert!(shapes.len() >= 5, "{shapes:?}");
        assert!(
            blocks >= 10 && obstacles >= 100 && resting >= 20 && big >= 10,
            "{blocks} {obstacles} {resting} {big}"
        );
        // A few built, as the simulation gets them: nothing dropped inside an obstacle.
        for i in 0..3 {
            let built = random_scene(7, i, &opts).build().unwrap();
            let n = built.fluid.positions.len();
            assert!(
                n > 50 && n <= MAX_PARTICLES * 21 / 20,
                "scene {i}: {n} particles"
            );
            assert_eq!(built.count_outside(&built.fluid.positions), 0);
            assert_eq!(built.dropped_in_obstacles, 0, "scene {i}");
        }
    }

    #[test]
    fn obj_obstacles_come_from_the_folder_scaled_and_clear_of_the_fluid() {
        let dir = tempfile::tempdir().unwrap();
        // A cube with its origin at a corner, 10 units on a side.
        let mut obj = String::new();
        for i in 0..8 {
            let c = |b: usize| if i & b == 0 { 0.0 } else { 10.0 };
            obj += &format!("v {} {} {}\n", c(1), c(2), c(4));
        }
        for f in [
            [1, 3, 4, 2],
            [5, 6, 8, 7],
            [1, 2, 6, 5],
            [3, 7, 8, 4],
            [1, 5, 7, 3],
            [2, 4, 8, 6],
        ] {
            obj += &format!("f {} {} {} {}\n", f[0], f[1], f[2], f[3]);
        }
        std::fs::write(dir.path().join("cube.obj"), obj).unwrap();
        std::fs::write(dir.path().join("notes.txt"), "not a mesh").unwrap();
        let mut opts = SceneOptions::new(1.0);
        opts.obstacle_meshes = load_obstacle_meshes(dir.path()).unwrap();
        assert_eq!(opts.obstacle_meshes.len(), 1);
        let mut meshes = 0;
        let mut built = 0;
        for i in 0..40 {
            let s = random_scene(3, i, &opts);
            let here = s
                .obstacles
                .iter()
                .filter(|o| o.shape.mesh.is_some())
                .count();
            for o in s.obstacles.iter().filter(|o| o.shape.mesh.is_some()) {
                assert!(o.shape.mesh.as_ref().unwrap().is_absolute());
                // Longest side 0.3–1 m.
                assert!(
                    (0.03..=0.1).contains(&o.transform.scale),
                    "{}",
                    o.transform.scale
                );
            }
            check_layout(&s, i);
            if here > 0 && built < 2 {
                built += 1;
                let b = s.build().unwrap();
                assert_eq!(b.dropped_in_obstacles, 0, "scene {i}");
            }
            meshes += here;
        }
        assert!(meshes >= 10, "{meshes}");
        let e = load_obstacle_meshes(&dir.path().join("missing")).unwrap_err();
        assert!(e.to_string().contains("missing"), "{e}");
        let empty = tempfile::tempdir().unwrap();
        let e = load_obstacle_meshes(empty.path()).unwrap_err();
        assert!(e.to_string().contains("no .obj"), "{e}");
    }
}
