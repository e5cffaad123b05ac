//! Liquid3D-style random scenes, after DeepLagrangianFluids' `create_physics_scenes.py`
//! as summarised in DESIGN.md §3: 1–3 fluid bodies scaled U(0.5, 1.5) and randomly
//! rotated, initial velocity x, z ~ U(−2, 2) and y ~ U(−0.5, 0.5) m/s, in a random
//! box-like container, with one density and viscosity per scene.
//!
//! Choices of ours where DESIGN.md gives no number: the container is a box with floor
//! 1.5–2.5 m on a side and 1.5–2.2 m high; bodies are rivulet's six primitives with base
//! sizes around 0.35 m (about 500–10,000 particles per scene at r = 0.025); density is
//! U(500, 2000) kg/m³ and kinematic viscosity log-uniform in [0.002, 0.05] m²/s. Bodies are
//! placed inside the container with a margin of 3r, in its upper half where they fit,
//! rejecting placements that touch an earlier body.

use glam::{Affine3A, Vec3};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rivulet_geometry::Primitive;
use rivulet_scene::{ContainerSpec, FluidSpec, Scene, ShapeSpec, TransformSpec};
use rivulet_sph::SolverSettings;

/// The settings every random scene uses: DESIGN.md §3's Liquid3D settings (maxError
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

/// The random scene number `index` of a dataset with seed `seed`.
pub fn random_scene(seed: u64, index: u64, seconds: f64) -> Scene {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ index.wrapping_mul(0x9E37_79B9_7F4A_7C15));
    let size = Vec3::new(
        rng.random_range(1.5..2.5f32),
        rng.random_range(1.5..2.2f32),
        rng.random_range(1.5..2.5f32),
    );
    let density = rng.random_range(500.0..2000.0f32);
    let viscosity = (rng.random_range(0.002f32.ln()..0.05f32.ln())).exp();
    let bodies = rng.random_range(1..=3usize);
    let settings = liquid3d_settings();
    let margin = 3.0 * settings.particle_radius;
    let mut placed: Vec<(Vec3, Vec3)> = Vec::new();
    let mut fluids = Vec::new();
    for _ in 0..bodies {
        let scale = rng.random_range(0.5..1.5f32);
        let (shape, prim) = random_primitive(&mut rng, scale);
        // Rejection sampling of a placement inside the upper part of the box.
        for _attempt in 0..50 {
            let rotation = [
                rng.random_range(0.0..360.0f32),
                rng.random_range(0.0..360.0f32),
                rng.random_range(0.0..360.0f32),
            ];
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
            let pick = |rng: &mut ChaCha8Rng, a: f32, b: f32| {
                if b > a {
                    rng.random_range(a..b)
                } else {
                    a
                }
            };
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
            let (lo, hi) = placed_bounds(&prim, &transform.rigid());
            let inside = lo.cmpge(Vec3::splat(margin)).all() && hi.cmple(size - margin).all();
            let apart = placed
                .iter()
                .all(|(a, b)| lo.cmpgt(*b + margin).any() || hi.cmplt(*a - margin).any());
            if inside && apart {
                placed.push((lo, hi));
                fluids.push(FluidSpec {
                    shape: shape.clone(),
                    transform,
                    velocity: [
                        rng.random_range(-2.0..2.0f32),
                        rng.random_range(-0.5..0.5f32),
                        rng.random_range(-2.0..2.0f32),
                    ],
                    density,
                    viscosity,
                });
                break;
            }
        }
    }
    if fluids.is_empty() {
        // Every placement failed (a large body in a small box): fall back to a centred sphere.
        fluids.push(FluidSpec {
            shape: ShapeSpec {
                shape: Some("sphere".into()),
                radius: Some(0.25),
                ..Default::default()
            },
            transform: TransformSpec {
                position: (size * Vec3::new(0.5, 0.6, 0.5)).into(),
                ..Default::default()
            },
            velocity: [0.0; 3],
            density,
            viscosity,
        });
    }
    Scene {
        name: format!("random_{index:04}"),
        duration: seconds,
        fps: 50.0,
        seed: seed.wrapping_add(index),
        solver: settings,
        container: ContainerSpec {
            shape: Some("box".into()),
            min: Some([0.0; 3]),
            max: Some(size.into()),
            mesh: None,
        },
        obstacles: Vec::new(),
        boundaries: Vec::new(),
        fluids,
        source: format!("random scene {index} of seed {seed}").into(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn random_scenes_are_deterministic_valid_and_varied() {
        let a = random_scene(7, 3, 1.0);
        let b = random_scene(7, 3, 1.0);
        assert_eq!(a, b);
        let mut shapes = std::collections::HashSet::new();
        for i in 0..30 {
            let s = random_scene(7, i, 1.0);
            s.validate().unwrap();
            assert!((1..=3).contains(&s.fluids.len()));
            for f in &s.fluids {
                shapes.insert(f.shape.shape.clone().unwrap());
                assert!(f.velocity[0].abs() <= 2.0 && f.velocity[1].abs() <= 0.5);
            }
            let built = s.build().unwrap();
            assert!(
                built.fluid.positions.len() > 50,
                "scene {i} has {} particles",
                built.fluid.positions.len()
            );
            assert_eq!(built.count_outside(&built.fluid.positions), 0);
        }
        assert!(shapes.len() >= 5, "{shapes:?}");
    }
}
