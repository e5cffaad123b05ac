//! Unit tests of the whole crate: mesh checks, OBJ loading, primitives, volume and surface
//! sampling.

use std::f32::consts::PI;
use std::path::Path;

use glam::{Affine3A, Quat, Vec3};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::surface::sample_surface_uniform;
use crate::*;

fn all_primitives() -> Vec<Primitive> {
    vec![
        Primitive::Box {
            size: [0.8, 0.5, 0.6],
        },
        Primitive::Sphere { radius: 0.4 },
        Primitive::Hemisphere { radius: 0.45 },
        Primitive::Torus {
            major_radius: 0.4,
            minor_radius: 0.15,
        },
        Primitive::SphericalWedge {
            radius: 0.45,
            angle_deg: 90.0,
        },
        Primitive::SphericalWedge {
            radius: 0.45,
            angle_deg: 250.0,
        },
        Primitive::SphericalWedge {
            radius: 0.4,
            angle_deg: 360.0,
        },
        Primitive::Cylinder {
            radius: 0.3,
            height: 0.7,
        },
    ]
}

fn unit_box() -> TriMesh {
    TriMesh::box_mesh(Vec3::new(-0.5, -0.25, 0.0), Vec3::new(0.5, 0.75, 2.0))
}

// ---------------------------------------------------------------- meshes

#[test]
fn box_mesh_is_closed_and_outward() {
    let m = unit_box();
    assert_eq!(m.triangles.len(), 12);
    m.check_closed("box").unwrap();
    assert!((m.signed_volume() - 2.0).abs() < 1e-9);
    assert!((m.area() - 2.0 * (1.0 + 2.0 + 2.0)).abs() < 1e-5);
    assert_eq!(
        m.aabb(),
        (Vec3::new(-0.5, -0.25, 0.0), Vec3::new(0.5, 0.75, 2.0))
    );
    let c = Vec3::new(0.0, 0.25, 1.0);
    for t in 0..12 {
        let [a, b, cc] = m.triangle(t);
        let n = m.face_normal(t);
        assert!((n.length() - 1.0).abs() < 1e-6);
        // Outward: the centroid minus the box centre points the same way as the normal.
        assert!(n.dot((a + b + cc) / 3.0 - c) > 0.0, "triangle {t}");
        // The normal is an axis direction.
        assert!((n.abs().max_element() - 1.0).abs() < 1e-6);
    }
}

#[test]
fn face_normal_is_right_handed() {
    let m = TriMesh::new(
        vec![Vec3::ZERO, Vec3::X * 2.0, Vec3::Y * 3.0],
        vec![[0, 1, 2]],
    );
    assert_eq!(m.face_normal(0), Vec3::Z);
    assert_eq!(m.flipped().face_normal(0), -Vec3::Z);
    let degenerate = TriMesh::new(vec![Vec3::ZERO, Vec3::X, Vec3::X * 2.0], vec![[0, 1, 2]]);
    assert_eq!(degenerate.face_normal(0), Vec3::ZERO);
}

#[test]
fn box_with_a_missing_face_is_open() {
    let mut m = unit_box();
    m.triangles.drain(0..2); // the −x face
    match m.check_closed("open box") {
        Err(GeometryError::NotClosed {
            what,
            open_edges,
            non_manifold_edges,
            misoriented_edges,
        }) => {
            assert_eq!(what, "open box");
            assert_eq!(open_edges, 4);
            assert_eq!(non_manifold_edges, 0);
            assert_eq!(misoriented_edges, 0);
        }
        other => panic!("expected NotClosed, got {other:?}"),
    }
    let msg = m.check_closed("open box").unwrap_err().to_string();
    assert!(
        msg.contains("open box") && msg.contains("4 open edge"),
        "{msg}"
    );
}

#[test]
fn inconsistent_winding_and_non_manifold_edges_are_reported() {
    let mut m = unit_box();
    m.triangles[3].swap(1, 2);
    match m.check_closed("box") {
        Err(GeometryError::NotClosed {
            open_edges: 0,
            misoriented_edges: 3,
            ..
        }) => {}
        other => panic!("{other:?}"),
    }
    // A fin: an extra triangle on an existing edge makes it used three times.
    let mut m = unit_box();
    m.vertices.push(Vec3::new(5.0, 5.0, 5.0));
    let [a, b, _] = m.triangles[0];
    m.triangles.push([a, b, 8]);
    match m.check_closed("finned box") {
        Err(GeometryError::NotClosed {
            non_manifold_edges: 1,
            open_edges: 2,
            ..
        }) => {}
        other => panic!("{other:?}"),
    }
}

#[test]
fn check_closed_rejects_empty_and_bad_indices() {
    assert!(matches!(
        TriMesh::default().check_closed("nothing"),
        Err(GeometryError::Empty { .. })
    ));
    let m = TriMesh::new(vec![Vec3::ZERO; 3], vec![[0, 1, 7]]);
    let e = m.check_closed("broken").unwrap_err();
    assert!(matches!(e, GeometryError::InvalidParameter { .. }));
    assert!(e.to_string().contains("broken"));
}

/// A cube written the way exporters do: each face with its own four vertices (24 in all),
/// as quads, with a second object in the same file.
fn write_split_cube_obj(dir: &Path, noise: f32) -> std::path::PathBuf {
    let mut s = String::from("# cube with per-face vertices\no cube\n");
    let faces: [(Vec3, Vec3, Vec3); 6] = [
        (Vec3::X, Vec3::Y, Vec3::Z),
        (-Vec3::X, Vec3::Z, Vec3::Y),
        (Vec3::Y, Vec3::Z, Vec3::X),
        (-Vec3::Y, Vec3::X, Vec3::Z),
        (Vec3::Z, Vec3::X, Vec3::Y),
        (-Vec3::Z, Vec3::Y, Vec3::X),
    ];
    let mut v = 0;
    for (n, u, w) in faces {
        // Corners counter-clockwise seen from outside: n·(u×w) = +1.
        for (a, b) in [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)] {
            let p = n + u * a + w * b;
            // Exporter noise on the duplicated corners.
            let p = p + Vec3::splat(noise * (v % 3) as f32);
            s += &format!("v {} {} {}\nvn {} {} {}\n", p.x, p.y, p.z, n.x, n.y, n.z);
        }
        s += &format!(
            "f {}//{} {}//{} {}//{} {}//{}\n",
            v + 1,
            v + 1,
            v + 2,
            v + 2,
            v + 3,
            v + 3,
            v + 4,
            v + 4
        );
        v += 4;
    }
    let path = dir.join(format!("split cube {noise}.obj"));
    std::fs::write(&path, s).unwrap();
    path
}

#[test]
fn obj_with_duplicated_vertices_is_closed_after_welding() {
    let dir = tempfile::tempdir().unwrap();
    // Noise 5e-7 is below the welding tolerance (1e-6 of the 3.46 diagonal).
    let path = write_split_cube_obj(dir.path(), 5e-7);
    let m = TriMesh::load_obj(&path).unwrap();
    assert_eq!(m.vertices.len(), 24);
    assert_eq!(m.triangles.len(), 12);
    m.check_closed(&path.display().to_string()).unwrap();
    assert!((m.signed_volume() - 8.0).abs() < 1e-4);
    // Each corner has three copies, which welding merges into one.
    let weld = m.weld_map(1e-6 * 12f32.sqrt());
    let distinct: std::collections::HashSet<u32> = weld.iter().copied().collect();
    assert_eq!(distinct.len(), 8);
    // Noise above the tolerance is a real crack: all 18 distinct edges are open twice over.
    let cracked = TriMesh::load_obj(&write_split_cube_obj(dir.path(), 1e-3)).unwrap();
    match cracked.check_closed("cracked cube") {
        Err(GeometryError::NotClosed { open_edges, .. }) => {
            assert!(open_edges >= 12, "{open_edges}")
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn load_obj_merges_objects() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("two.obj");
    std::fs::write(
        &path,
        "mtllib missing.mtl\no a\nv 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\n\
         usemtl nothing\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n\
         o b\nv 5 0 0\nv 6 0 0\nv 5 1 0\nf -3 -2 -1\n",
    )
    .unwrap();
    let m = TriMesh::load_obj(&path).unwrap();
    assert_eq!(m.triangles.len(), 5);
    assert_eq!(m.vertices.len(), 7);
    m.check_indices("two.obj").unwrap();
    assert_eq!(
        m.triangle(4),
        [
            Vec3::new(5.0, 0.0, 0.0),
            Vec3::new(6.0, 0.0, 0.0),
            Vec3::new(5.0, 1.0, 0.0)
        ]
    );
    // The first object alone is a closed outward tetrahedron.
    let tet = TriMesh::new(m.vertices[..4].to_vec(), m.triangles[..4].to_vec());
    tet.check_closed("tet").unwrap();
    assert!((tet.signed_volume() - 1.0 / 6.0).abs() < 1e-7);
}

#[test]
fn load_obj_errors_name_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let check = |name: &str, contents: Option<&[u8]>, needle: &str| {
        let path = dir.path().join(name);
        if let Some(c) = contents {
            std::fs::write(&path, c).unwrap();
        }
        let e = TriMesh::load_obj(&path).unwrap_err();
        assert!(matches!(e, GeometryError::Obj { .. }), "{e:?}");
        let msg = e.to_string();
        assert!(msg.contains(&path.display().to_string()), "{msg}");
        assert!(msg.contains(needle), "{name}: {msg}");
    };
    check("missing.obj", None, "cannot read");
    check(
        "garbage.obj",
        Some(b"v 1 2 banana\nf 1 2 3\n"),
        "cannot parse",
    );
    check(
        "binary.obj",
        Some(&[0xff, 0xfe, 0x00, 0x12, 0x80, 0x81]),
        "cannot parse",
    );
    check(
        "out_of_range.obj",
        Some(b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n"),
        "cannot parse",
    );
    check(
        "zero_index.obj",
        Some(b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n"),
        "cannot parse",
    );
    check("points_only.obj", Some(b"v 0 0 0\nv 1 0 0\n"), "no faces");
    check("empty.obj", Some(b""), "no faces");
    check(
        "nan.obj",
        Some(b"v nan 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"),
        "non-finite",
    );
    check(
        "bad_mtl_line.obj",
        Some(b"usemtl\nv 0 0 0\n"),
        "cannot parse",
    );
}

#[test]
fn mirror_transform_keeps_orientation() {
    let m = Primitive::Hemisphere { radius: 0.5 }.to_mesh(32);
    let v0 = m.signed_volume();
    assert!(v0 > 0.0);
    let mirror = Affine3A::from_scale(Vec3::new(-1.0, 1.0, 1.0));
    let t = m.transformed(&mirror);
    assert!((t.signed_volume() - v0).abs() < 1e-6 * v0);
    t.check_closed("mirrored hemisphere").unwrap();
    // Mapping the vertices alone would turn the mesh inside out.
    let naive = TriMesh::new(
        m.vertices
            .iter()
            .map(|&v| mirror.transform_point3(v))
            .collect(),
        m.triangles.clone(),
    );
    assert!(naive.signed_volume() < 0.0);
    // A general transform scales the volume by |det|.
    let a = Affine3A::from_scale_rotation_translation(
        Vec3::new(2.0, -0.5, 1.5),
        Quat::from_euler(glam::EulerRot::XYZ, 0.3, 1.1, -0.7),
        Vec3::new(3.0, -1.0, 2.0),
    );
    let ta = m.transformed(&a);
    let det = a.matrix3.determinant().abs() as f64;
    assert!((ta.signed_volume() - det * v0).abs() < 1e-4 * det * v0);
    assert!(m.flipped().signed_volume() < 0.0);
}

#[test]
fn icosphere_is_closed_and_outward() {
    for s in 0..4 {
        let m = TriMesh::icosphere(2.0, s);
        assert_eq!(m.triangles.len(), 20 * 4usize.pow(s));
        m.check_closed("icosphere").unwrap();
        assert!(m.signed_volume() > 0.0);
        for v in &m.vertices {
            assert!((v.length() - 2.0).abs() < 1e-5);
        }
    }
    let v = TriMesh::icosphere(1.0, 5).signed_volume();
    assert!((v - 4.0 / 3.0 * std::f64::consts::PI).abs() < 0.01, "{v}");
}

/// Distance from `p` to the surface of a sphere or torus (analytic).
fn surface_distance(p: &Primitive, q: Vec3) -> f32 {
    match *p {
        Primitive::Sphere { radius } => (q.length() - radius).abs(),
        Primitive::Torus {
            major_radius,
            minor_radius,
        } => {
            let rho = (q.x * q.x + q.z * q.z).sqrt() - major_radius;
            ((rho * rho + q.y * q.y).sqrt() - minor_radius).abs()
        }
        _ => unreachable!(),
    }
}

#[test]
fn mesh_contains_matches_primitive() {
    let cases = [
        (Primitive::Sphere { radius: 0.5 }, 48usize),
        (
            Primitive::Torus {
                major_radius: 0.5,
                minor_radius: 0.2,
            },
            48,
        ),
    ];
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    for (p, seg) in cases {
        let mesh = p.to_mesh(seg);
        mesh.check_closed(p.name()).unwrap();
        // Chord sagitta of the coarsest circle in the tessellation, with some room.
        let r_big = match p {
            Primitive::Sphere { radius } => radius,
            Primitive::Torus {
                major_radius,
                minor_radius,
            } => major_radius + minor_radius,
            _ => unreachable!(),
        };
        let shell = 2.0 * r_big * (1.0 - (PI / seg as f32).cos()) + 1e-5;
        let (lo, hi) = p.local_aabb();
        let (lo, hi) = (lo * 1.2, hi * 1.2);
        let (mut inside, mut mismatches) = (0, 0);
        for _ in 0..3000 {
            let q = Vec3::new(
                rng.random_range(lo.x..hi.x),
                rng.random_range(lo.y..hi.y),
                rng.random_range(lo.z..hi.z),
            );
            let want = p.contains_local(q);
            inside += want as usize;
            if mesh.contains(q) != want {
                mismatches += 1;
                assert!(
                    surface_distance(&p, q) < shell,
                    "{}: mismatch at {q}, {} from the surface (shell {shell})",
                    p.name(),
                    surface_distance(&p, q)
                );
            }
        }
        assert!(inside > 300, "{} inside points", inside);
        assert!(mismatches < 60, "{mismatches}");
    }
}

#[test]
fn contains_handles_points_on_edge_and_vertex_rays() {
    // Points level with edges and vertices of an axis-aligned box (rays through edges are
    // what break naive ray casting).
    let m = TriMesh::box_mesh(Vec3::ZERO, Vec3::ONE);
    for &(p, want) in &[
        (Vec3::splat(0.5), true),
        (Vec3::new(0.5, 0.5, 0.25), true),
        (Vec3::new(0.25, 0.25, 0.25), true),
        (Vec3::new(1.5, 0.5, 0.5), false),
        (Vec3::new(-0.5, 0.0, 0.0), false),
        (Vec3::new(0.5, 1.5, 1.0), false),
    ] {
        assert_eq!(m.contains(p), want, "{p}");
        assert_eq!(m.flipped().contains(p), want, "flipped {p}");
    }
}

// ---------------------------------------------------------------- primitives

#[test]
fn primitive_meshes_are_closed_centred_and_match_volume() {
    for p in all_primitives() {
        p.validate().unwrap();
        let m = p.to_mesh(96);
        m.check_closed(p.name()).unwrap();
        let v = m.signed_volume() as f32;
        let want = p.volume();
        // Inscribed tessellation: slightly smaller, within 1 %.
        assert!(
            v > 0.0 && (v - want).abs() < 0.01 * want,
            "{p:?}: mesh {v} vs {want}"
        );
        let (lo, hi) = m.aabb();
        let (plo, phi) = p.local_aabb();
        assert!(
            (plo + phi).abs().max_element() < 1e-6,
            "{p:?} aabb not centred"
        );
        assert!(
            (lo - plo).abs().max_element() < 0.01 && (hi - phi).abs().max_element() < 0.01,
            "{p:?}: mesh aabb {lo} {hi} vs {plo} {phi}"
        );
        // Every vertex is on the boundary of the solid: it or a point 1e-4 away is inside.
        for &q in &m.vertices {
            let probe = |i: i32| {
                Vec3::new(
                    (i % 3 - 1) as f32,
                    (i / 3 % 3 - 1) as f32,
                    (i / 9 - 1) as f32,
                )
            };
            assert!(
                (0..27).any(|i| p.contains_local(q + probe(i) * 1e-4)),
                "{p:?}: vertex {q} not on the solid"
            );
        }
    }
}

#[test]
fn primitive_frames_follow_the_convention() {
    let h = Primitive::Hemisphere { radius: 1.0 };
    assert_eq!(
        h.local_aabb(),
        (Vec3::new(-1.0, -0.5, -1.0), Vec3::new(1.0, 0.5, 1.0))
    );
    assert!(h.contains_local(Vec3::new(0.0, -0.49, 0.0)));
    assert!(h.contains_local(Vec3::new(0.9, -0.49, 0.0)));
    assert!(!h.contains_local(Vec3::new(0.0, -0.51, 0.0)));
    assert!(h.contains_local(Vec3::new(0.0, 0.49, 0.0)));
    assert!(!h.contains_local(Vec3::new(0.5, 0.45, 0.0)));

    // Quarter wedge: azimuth [0, 90°) from +x towards +z, bounding box [0,R]×[−R,R]×[0,R].
    let w = Primitive::SphericalWedge {
        radius: 1.0,
        angle_deg: 90.0,
    };
    assert_eq!(
        w.local_aabb(),
        (Vec3::new(-0.5, -1.0, -0.5), Vec3::new(0.5, 1.0, 0.5))
    );
    let natural = |q: Vec3| q - Vec3::new(0.5, 0.0, 0.5);
    assert!(w.contains_local(natural(Vec3::new(0.5, 0.0, 0.5))));
    assert!(w.contains_local(natural(Vec3::new(0.1, 0.9, 0.1))));
    assert!(!w.contains_local(natural(Vec3::new(-0.1, 0.0, 0.5))));
    assert!(!w.contains_local(natural(Vec3::new(0.5, 0.0, -0.1))));
    assert!(!w.contains_local(natural(Vec3::new(0.8, 0.0, 0.8))));

    // 250° wedge spans x over [−R, R] and z over [−R·sin 70°, R].
    let w = Primitive::SphericalWedge {
        radius: 1.0,
        angle_deg: 250.0,
    };
    let (lo, hi) = w.local_aabb();
    let zext = 1.0 + (70f32).to_radians().sin();
    assert!(
        (hi.x - 1.0).abs() < 1e-6 && (2.0 * hi.z - zext).abs() < 1e-6,
        "{lo} {hi}"
    );

    let t = Primitive::Torus {
        major_radius: 1.0,
        minor_radius: 0.25,
    };
    assert!(!t.contains_local(Vec3::ZERO));
    assert!(t.contains_local(Vec3::new(1.0, 0.0, 0.0)));
    assert!(t.contains_local(Vec3::new(0.0, 0.2, -1.0)));
    assert!(!t.contains_local(Vec3::new(1.0, 0.3, 0.0)));
    let c = Primitive::Cylinder {
        radius: 0.5,
        height: 2.0,
    };
    assert!(c.contains_local(Vec3::new(0.0, 0.99, 0.49)));
    assert!(!c.contains_local(Vec3::new(0.0, 1.01, 0.0)));
}

#[test]
fn validate_rejects_bad_parameters() {
    let bad = [
        Primitive::Box {
            size: [1.0, 0.0, 1.0],
        },
        Primitive::Box {
            size: [1.0, f32::NAN, 1.0],
        },
        Primitive::Sphere { radius: -1.0 },
        Primitive::Hemisphere {
            radius: f32::INFINITY,
        },
        Primitive::Torus {
            major_radius: 0.2,
            minor_radius: 0.2,
        },
        Primitive::Torus {
            major_radius: 0.2,
            minor_radius: 0.0,
        },
        Primitive::SphericalWedge {
            radius: 1.0,
            angle_deg: 0.0,
        },
        Primitive::SphericalWedge {
            radius: 1.0,
            angle_deg: 361.0,
        },
        Primitive::SphericalWedge {
            radius: 1.0,
            angle_deg: f32::NAN,
        },
        Primitive::Cylinder {
            radius: 1.0,
            height: -2.0,
        },
    ];
    for p in bad {
        let e = p.validate().unwrap_err();
        assert!(matches!(e, GeometryError::InvalidParameter { .. }));
        assert!(e.to_string().contains(p.name()), "{e}");
        assert!(sample_primitive_volume(&p, &Affine3A::IDENTITY, 0.05).is_empty());
    }
}

#[test]
fn primitive_deserialises_from_tagged_records() {
    let ps: Vec<Primitive> = serde_json::from_str(
        r#"[{"shape":"box","size":[1,2,3]},
            {"shape":"sphere","radius":0.5},
            {"shape":"hemisphere","radius":0.5},
            {"shape":"torus","major_radius":0.5,"minor_radius":0.1},
            {"shape":"spherical_wedge","radius":0.5,"angle_deg":120},
            {"shape":"cylinder","radius":0.5,"height":1}]"#,
    )
    .unwrap();
    assert_eq!(
        ps[0],
        Primitive::Box {
            size: [1.0, 2.0, 3.0]
        }
    );
    assert_eq!(
        ps[4],
        Primitive::SphericalWedge {
            radius: 0.5,
            angle_deg: 120.0
        }
    );
    assert_eq!(ps[5].name(), "cylinder");
    assert!(serde_json::from_str::<Primitive>(r#"{"shape":"cone","radius":1}"#).is_err());
}

// ---------------------------------------------------------------- volume sampling

#[test]
fn box_volume_sampling_gives_the_lattice_count() {
    let p = Primitive::Box {
        size: [1.6, 1.2, 1.2],
    };
    let to_world = Affine3A::from_translation(Vec3::new(1.0, 0.6, 0.75));
    let pts = sample_primitive_volume(&p, &to_world, 0.05);
    assert_eq!(pts.len(), 32 * 24 * 24);
    let min = pts.iter().fold(Vec3::INFINITY, |a, &b| a.min(b));
    let max = pts.iter().fold(Vec3::NEG_INFINITY, |a, &b| a.max(b));
    assert!(
        (min - Vec3::new(0.225, 0.025, 0.175)).abs().max_element() < 1e-5,
        "{min}"
    );
    assert!(
        (max - Vec3::new(1.775, 1.175, 1.325)).abs().max_element() < 1e-5,
        "{max}"
    );
    // Non-multiple sizes: floor(L / spacing) points per axis, from the minimum corner.
    let p = Primitive::Box {
        size: [0.27, 0.1, 0.149],
    };
    let pts = sample_primitive_volume(&p, &Affine3A::IDENTITY, 0.05);
    assert_eq!(pts.len(), 5 * 2 * 2);
    let min = pts.iter().fold(Vec3::INFINITY, |a, &b| a.min(b));
    assert!(
        (min - Vec3::new(-0.11, -0.025, -0.0495))
            .abs()
            .max_element()
            < 1e-6,
        "{min}"
    );
}

#[test]
fn volume_lattice_rotates_with_the_body() {
    let p = Primitive::Box {
        size: [0.5, 0.3, 0.2],
    };
    let rot = Quat::from_rotation_y(0.4) * Quat::from_rotation_x(0.3);
    let to_world = Affine3A::from_rotation_translation(rot, Vec3::new(1.0, 2.0, 3.0));
    let pts = sample_primitive_volume(&p, &to_world, 0.05);
    assert_eq!(pts.len(), 10 * 6 * 4);
    let inv = to_world.inverse();
    for &q in &pts {
        let l = inv.transform_point3(q) + Vec3::new(0.25, 0.15, 0.1);
        let cell = l / 0.05 - Vec3::splat(0.5);
        assert!((cell - cell.round()).abs().max_element() < 1e-3, "{l}");
    }
}

#[test]
fn sample_counts_match_analytic_volumes() {
    let spacing = 0.02;
    for p in all_primitives() {
        let n = sample_primitive_volume(&p, &Affine3A::IDENTITY, spacing).len();
        let got = n as f32 * spacing.powi(3);
        let want = p.volume();
        let tol = if matches!(p, Primitive::Box { .. }) {
            1e-4
        } else {
            0.025
        };
        eprintln!(
            "{p:?} at {spacing}: relative error {:+.4}",
            got / want - 1.0
        );
        assert!((got - want).abs() < tol * want, "{p:?}: {got} vs {want}");
        for q in sample_primitive_volume(&p, &Affine3A::IDENTITY, spacing) {
            assert!(p.contains_local(q));
        }
    }
    // Coarse resolution (fluid spacing, bodies 6–18 cells across): within 6 % (measured ≤ 3.6 %).
    for p in all_primitives() {
        let n = sample_primitive_volume(&p, &Affine3A::IDENTITY, 0.05).len();
        let got = n as f32 * 0.05f32.powi(3);
        eprintln!(
            "{p:?} at 0.05: relative error {:+.4}",
            got / p.volume() - 1.0
        );
        assert!(
            (got - p.volume()).abs() < 0.06 * p.volume(),
            "{p:?}: {got} vs {}",
            p.volume()
        );
    }
}

#[test]
fn mesh_volume_sampling_matches_primitive_sampling() {
    let r = 0.5;
    let sphere = Primitive::Sphere { radius: r };
    let prim = sample_primitive_volume(&sphere, &Affine3A::IDENTITY, 0.05);
    let mesh = TriMesh::icosphere(r, 4);
    let pts = sample_mesh_volume(&mesh, 0.05).unwrap();
    let rel = (pts.len() as f32 - prim.len() as f32).abs() / prim.len() as f32;
    assert!(rel < 0.03, "mesh {} vs primitive {}", pts.len(), prim.len());
    for &q in pts.iter().step_by(7) {
        assert!(mesh.contains(q), "{q}");
    }
    // Same lattice, and the mesh only misses points in the tessellation shell.
    let set: std::collections::HashSet<[u32; 3]> =
        pts.iter().map(|v| v.to_array().map(f32::to_bits)).collect();
    for &q in &prim {
        if !set.contains(&q.to_array().map(f32::to_bits)) {
            assert!(q.length() > 0.97 * r, "{q} missing");
        }
    }

    // Translated and rotated torus mesh against its primitive.
    let torus = Primitive::Torus {
        major_radius: 0.5,
        minor_radius: 0.2,
    };
    let to_world =
        Affine3A::from_rotation_translation(Quat::from_rotation_x(0.7), Vec3::new(0.3, 1.0, -2.0));
    let mesh = torus.to_mesh(96).transformed(&to_world);
    let n = sample_mesh_volume(&mesh, 0.02).unwrap().len() as f32;
    let want = torus.volume() / 0.02f32.powi(3);
    assert!((n - want).abs() < 0.03 * want, "{n} vs {want}");
}

#[test]
fn mesh_volume_sampling_is_watertight_on_axis_aligned_meshes() {
    // Lattice rows run exactly through the diagonals of the square faces and through the
    // welded split-cube seams; a leaky predicate loses or gains whole rows.
    let m = TriMesh::box_mesh(Vec3::ZERO, Vec3::new(1.6, 1.2, 1.2));
    assert_eq!(sample_mesh_volume(&m, 0.05).unwrap().len(), 32 * 24 * 24);
    assert_eq!(
        sample_mesh_volume(&m.flipped(), 0.05).unwrap().len(),
        32 * 24 * 24
    );
    let cube = TriMesh::box_mesh(Vec3::splat(-1.0), Vec3::splat(1.0));
    assert_eq!(sample_mesh_volume(&cube, 0.1).unwrap().len(), 20 * 20 * 20);
    // A coarse polyhedron: every lattice point agrees with the winding-number test.
    let mesh = TriMesh::icosphere(1.0, 0);
    let pts = sample_mesh_volume(&mesh, 0.125).unwrap();
    let (lo, hi) = mesh.aabb();
    let mut inside = 0;
    let n = ((hi - lo) / 0.125).floor();
    let origin = lo + Vec3::splat(0.0625);
    for i in 0..n.x as i32 {
        for j in 0..n.y as i32 {
            for k in 0..n.z as i32 {
                inside += mesh.contains(origin + Vec3::new(i as f32, j as f32, k as f32) * 0.125)
                    as usize;
            }
        }
    }
    assert_eq!(pts.len(), inside);
    let dir = tempfile::tempdir().unwrap();
    let split = TriMesh::load_obj(&write_split_cube_obj(dir.path(), 5e-7)).unwrap();
    assert_eq!(sample_mesh_volume(&split, 0.25).unwrap().len(), 8 * 8 * 8);
}

/// The cube [−1, 1]³ with each face split into `k`×`k` quads (diagonals alternating), each
/// face with its own vertices (welded by `check_closed`).
fn subdivided_cube(k: usize) -> TriMesh {
    let coord = |i: usize| -1.0 + 2.0 * i as f32 / k as f32;
    let mut m = TriMesh::default();
    let frames: [(usize, f32); 6] = [
        (0, 1.0),
        (0, -1.0),
        (1, 1.0),
        (1, -1.0),
        (2, 1.0),
        (2, -1.0),
    ];
    for (axis, side) in frames {
        let (u, w) = ((axis + 1) % 3, (axis + 2) % 3);
        let base = m.vertices.len() as u32;
        for a in 0..=k {
            for b in 0..=k {
                let mut v = [0.0f32; 3];
                v[axis] = side;
                v[u] = coord(a);
                v[w] = coord(b);
                m.vertices.push(Vec3::from(v));
            }
        }
        let id = |a: usize, b: usize| base + (a * (k + 1) + b) as u32;
        for a in 0..k {
            for b in 0..k {
                let (p00, p10, p11, p01) = (id(a, b), id(a + 1, b), id(a + 1, b + 1), id(a, b + 1));
                // Counter-clockwise seen from outside for side = +1 (u × w = axis).
                let mut tris = if (a + b) % 2 == 0 {
                    [[p00, p10, p11], [p00, p11, p01]]
                } else {
                    [[p00, p10, p01], [p10, p11, p01]]
                };
                if side < 0.0 {
                    for t in &mut tris {
                        t.swap(1, 2);
                    }
                }
                m.triangles.extend(tris);
            }
        }
    }
    m
}

#[test]
fn mesh_volume_sampling_is_watertight_through_vertices() {
    // Face vertices every 0.125 and lattice rows at −0.875 + 0.25·j: every row through the
    // ±x faces passes exactly through a vertex (valence 4 or 8) of the tessellation.
    let m = subdivided_cube(16);
    m.check_closed("subdivided cube").unwrap();
    assert!((m.signed_volume() - 8.0).abs() < 1e-5);
    assert_eq!(sample_mesh_volume(&m, 0.25).unwrap().len(), 8 * 8 * 8);
    assert_eq!(sample_mesh_volume(&m, 0.125).unwrap().len(), 16 * 16 * 16);
    assert_eq!(
        sample_mesh_volume(&m.flipped(), 0.25).unwrap().len(),
        8 * 8 * 8
    );
    // Rotated a quarter turn the rows run through vertices and edges of the other faces.
    let r = m.transformed(&Affine3A::from_rotation_z(std::f32::consts::FRAC_PI_2));
    assert_eq!(sample_mesh_volume(&r, 0.25).unwrap().len(), 8 * 8 * 8);
}

#[test]
fn mesh_volume_sampling_errors() {
    let mut open = unit_box();
    open.triangles.pop();
    assert!(matches!(
        sample_mesh_volume(&open, 0.05),
        Err(GeometryError::NotClosed { .. })
    ));
    let tiny = TriMesh::box_mesh(Vec3::ZERO, Vec3::splat(0.01));
    assert!(matches!(
        sample_mesh_volume(&tiny, 0.05),
        Err(GeometryError::Empty { .. })
    ));
    assert!(matches!(
        sample_mesh_volume(&unit_box(), 0.0),
        Err(GeometryError::InvalidParameter { .. })
    ));
    assert!(matches!(
        sample_mesh_volume(&unit_box(), f32::NAN),
        Err(GeometryError::InvalidParameter { .. })
    ));
    assert!(matches!(
        sample_mesh_volume(&unit_box(), 1e-7),
        Err(GeometryError::InvalidParameter { .. })
    ));
}

#[test]
fn mesh_volume_sampling_scales_to_a_million_candidates() {
    // ~82k triangles, 100³ lattice candidates.
    let mesh = TriMesh::icosphere(1.0, 6);
    let pts = sample_mesh_volume(&mesh, 0.02).unwrap();
    let want = 4.0 / 3.0 * PI / 0.02f32.powi(3);
    assert!(
        (pts.len() as f32 - want).abs() < 0.01 * want,
        "{} vs {want}",
        pts.len()
    );
}

// ---------------------------------------------------------------- surface sampling

/// Distance from `p` to triangle `t` (Ericson, Real-Time Collision Detection 5.1.5).
fn point_triangle_distance(p: Vec3, [a, b, c]: [Vec3; 3]) -> f32 {
    let (ab, ac, ap) = (b - a, c - a, p - a);
    let (d1, d2) = (ab.dot(ap), ac.dot(ap));
    if d1 <= 0.0 && d2 <= 0.0 {
        return p.distance(a);
    }
    let bp = p - b;
    let (d3, d4) = (ab.dot(bp), ac.dot(bp));
    if d3 >= 0.0 && d4 <= d3 {
        return p.distance(b);
    }
    let vc = d1 * d4 - d3 * d2;
    if vc <= 0.0 && d1 >= 0.0 && d3 <= 0.0 {
        return p.distance(a + ab * (d1 / (d1 - d3)));
    }
    let cp = p - c;
    let (d5, d6) = (ab.dot(cp), ac.dot(cp));
    if d6 >= 0.0 && d5 <= d6 {
        return p.distance(c);
    }
    let vb = d5 * d2 - d1 * d6;
    if vb <= 0.0 && d2 >= 0.0 && d6 <= 0.0 {
        return p.distance(a + ac * (d2 / (d2 - d6)));
    }
    let va = d3 * d6 - d5 * d4;
    if va <= 0.0 && (d4 - d3) >= 0.0 && (d5 - d6) >= 0.0 {
        return p.distance(b + (c - b) * ((d4 - d3) / ((d4 - d3) + (d5 - d6))));
    }
    let denom = 1.0 / (va + vb + vc);
    p.distance(a + ab * (vb * denom) + ac * (vc * denom))
}

/// Smallest distance between any two points, with a grid.
fn min_pair_distance(pts: &[Vec3], cell: f32) -> f32 {
    let mut grid: std::collections::HashMap<(i32, i32, i32), Vec<usize>> = Default::default();
    let key = |p: Vec3| {
        let q = (p / cell).floor();
        (q.x as i32, q.y as i32, q.z as i32)
    };
    for (i, &p) in pts.iter().enumerate() {
        grid.entry(key(p)).or_default().push(i);
    }
    let mut best = f32::INFINITY;
    for (i, &p) in pts.iter().enumerate() {
        let (x, y, z) = key(p);
        for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    for &j in grid.get(&(x + dx, y + dy, z + dz)).into_iter().flatten() {
                        if j != i {
                            best = best.min(p.distance(pts[j]));
                        }
                    }
                }
            }
        }
    }
    best
}

#[test]
fn surface_sample_count_formula() {
    let r = 0.025;
    let tank = TriMesh::box_mesh(Vec3::ZERO, Vec3::new(4.0, 3.0, 1.5));
    let area = tank.area() as f64;
    assert!((area - 45.0).abs() < 1e-4);
    let want = (1.9 * 45.0 / (std::f64::consts::PI * 0.025 * 0.025)).round() as usize;
    assert_eq!(surface_sample_count(area, r), want);
    assert_eq!(want, 43545);
    assert_eq!(surface_sample_count(1e-9, r), 1);
    assert_eq!(surface_sample_count(0.0, r), 0);
    assert_eq!(surface_sample_count(1.0, 0.0), 0);
    assert_eq!(surface_sample_count(1.0, f32::NAN), 0);
    let m = unit_box();
    let s = sample_surface(&m, 0.05, 1);
    assert_eq!(
        s.positions.len(),
        surface_sample_count(m.area() as f64, 0.05)
    );
    assert_eq!(s.normals.len(), s.positions.len());
    assert!(sample_surface(&m, -1.0, 1).positions.is_empty());
    assert!(sample_surface(&TriMesh::default(), 0.05, 1)
        .positions
        .is_empty());
}

#[test]
fn surface_samples_lie_on_the_mesh_with_face_normals() {
    for mesh in [
        unit_box(),
        TriMesh::icosphere(0.6, 2),
        Primitive::Torus {
            major_radius: 0.5,
            minor_radius: 0.2,
        }
        .to_mesh(24),
    ] {
        let s = sample_surface(&mesh, 0.03, 42);
        assert!(s.positions.len() > 1000);
        for (&p, &n) in s.positions.iter().zip(&s.normals) {
            assert!((n.length() - 1.0).abs() < 1e-5);
            // Some triangle carries this point and has exactly this normal.
            let on = (0..mesh.triangles.len()).any(|t| {
                mesh.face_normal(t) == n && point_triangle_distance(p, mesh.triangle(t)) < 1e-4
            });
            assert!(
                on,
                "sample {p} with normal {n} is on no triangle with that normal"
            );
        }
    }
}

#[test]
fn surface_samples_are_blue_noise() {
    let r = 0.025;
    let meshes = [
        TriMesh::box_mesh(Vec3::ZERO, Vec3::new(1.0, 0.8, 0.6)),
        TriMesh::icosphere(0.4, 4),
        Primitive::Torus {
            major_radius: 0.4,
            minor_radius: 0.15,
        }
        .to_mesh(64),
    ];
    for (m, mesh) in meshes.iter().enumerate() {
        for seed in 0..3 {
            let s = sample_surface(mesh, r, seed);
            let n = s.positions.len();
            let uniform = sample_surface_uniform(mesh, n, seed);
            // Hexagonal-packing spacing of n points on the area: d_hex ≈ 1.38 r.
            let d_hex = (2.0 * mesh.area() / (3f32.sqrt() * n as f32)).sqrt();
            let blue_min = min_pair_distance(&s.positions, d_hex);
            let uni_min = min_pair_distance(&uniform.positions, d_hex);
            let (b, u) = (
                mean_nn_distance(&s.positions),
                mean_nn_distance(&uniform.positions),
            );
            eprintln!(
                "mesh {m} seed {seed}: n {n}, d_hex {d_hex:.4}; min distance blue {:.3} d_hex, \
                 uniform {:.3} d_hex; mean NN blue {:.3} d_hex, uniform {:.3} d_hex",
                blue_min / d_hex,
                uni_min / d_hex,
                b / d_hex,
                u / d_hex
            );
            // Weighted sample elimination keeps every pair apart by a good fraction of d_hex
            // (measured 0.65 on these meshes); plain uniform sampling of the same count has near-coincident
            // pairs.
            assert!(
                blue_min > 0.55 * d_hex,
                "blue-noise min distance {blue_min}, d_hex {d_hex}"
            );
            assert!(uni_min < 0.1 * d_hex, "uniform min distance {uni_min}");
            // And the mean nearest-neighbour distance (≈ 0.75 vs ≈ 0.5 d_hex).
            assert!(b > 0.65 * d_hex && b > 1.3 * u, "{b} {u}");
        }
    }
}

/// Mean nearest-neighbour distance over every 4th point (brute force).
fn mean_nn_distance(pts: &[Vec3]) -> f32 {
    let queries: Vec<usize> = (0..pts.len()).step_by(4).collect();
    queries
        .iter()
        .map(|&i| {
            pts.iter()
                .enumerate()
                .filter(|&(j, _)| j != i)
                .map(|(_, &q)| pts[i].distance(q))
                .fold(f32::INFINITY, f32::min)
        })
        .sum::<f32>()
        / queries.len() as f32
}

#[test]
fn surface_sampling_is_deterministic() {
    let mesh = TriMesh::icosphere(0.5, 3);
    let a = sample_surface(&mesh, 0.02, 9);
    let b = sample_surface(&mesh, 0.02, 9);
    let c = sample_surface(&mesh, 0.02, 10);
    assert_eq!(a, b);
    assert_eq!(a.positions.len(), c.positions.len());
    assert_ne!(a.positions, c.positions);
}

#[test]
fn tank_surface_sampling() {
    // The dam-break tank: 4 × 3 × 1.5 m at r = 0.025 (timed in the sampling bench).
    let tank = TriMesh::box_mesh(Vec3::ZERO, Vec3::new(4.0, 3.0, 1.5)).flipped();
    let s = sample_surface(&tank, 0.025, 0);
    assert_eq!(s.positions.len(), 43545);
    // Normals of the flipped tank point into it.
    let c = Vec3::new(2.0, 1.5, 0.75);
    for (&p, &n) in s.positions.iter().zip(&s.normals) {
        assert!(n.dot(c - p) > 0.0);
    }
}

mod properties {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(48))]

        /// Any invertible affine map keeps a primitive mesh closed and outward, scaling its
        /// volume by |det|.
        #[test]
        fn transforms_keep_meshes_closed_and_outward(
            which in 0usize..8,
            scale in prop::array::uniform3(prop_oneof![-2.0f32..-0.3, 0.3f32..2.0]),
            angles in prop::array::uniform3(-3.2f32..3.2),
            shift in prop::array::uniform3(-5.0f32..5.0),
        ) {
            let p = all_primitives()[which];
            let m = p.to_mesh(24);
            let t = Affine3A::from_scale_rotation_translation(
                Vec3::from(scale),
                Quat::from_euler(glam::EulerRot::YXZ, angles[0], angles[1], angles[2]),
                Vec3::from(shift),
            );
            let tm = m.transformed(&t);
            prop_assert!(tm.check_closed("transformed").is_ok());
            let det = t.matrix3.determinant().abs() as f64;
            let (v0, v1) = (m.signed_volume(), tm.signed_volume());
            prop_assert!(v1 > 0.0);
            prop_assert!((v1 - det * v0).abs() < 1e-3 * det * v0, "{} vs {}", v1, det * v0);
        }

        /// Box mesh containment agrees with the box inequalities away from the faces.
        #[test]
        fn box_contains_matches_bounds(
            lo in prop::array::uniform3(-2.0f32..0.0),
            size in prop::array::uniform3(0.1f32..2.0),
            q in prop::array::uniform3(-3.0f32..3.0),
        ) {
            let (lo, hi) = (Vec3::from(lo), Vec3::from(lo) + Vec3::from(size));
            let q = Vec3::from(q);
            let m = TriMesh::box_mesh(lo, hi);
            let margin = (q - lo).abs().min((q - hi).abs()).min_element();
            prop_assume!(margin > 1e-4);
            let want = q.cmpge(lo).all() && q.cmple(hi).all();
            prop_assert_eq!(m.contains(q), want);
        }
    }
}
