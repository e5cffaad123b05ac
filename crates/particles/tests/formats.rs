//! Round trips, foreign layouts (SPlisHSPlasH's BGEO and VTK exports, hand-written PLY)
//! and corrupt files for every particle format.

use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

use flate2::write::GzEncoder;
use flate2::Compression;
use rivulet_particles::formats::{bgeo, ply, vtk_legacy, vtu};
use rivulet_particles::{read_particles, FormatError, FrameFormat, FrameWriter, ParticleSet};

fn sample(n: usize, vel: bool, dens: bool, visc: bool) -> ParticleSet {
    let f = |i: usize, k: f32| (i as f32) * 0.37 + k - 1.5e-3 * (i * i) as f32;
    ParticleSet {
        positions: (0..n).map(|i| [f(i, 0.1), f(i, -2.0), f(i, 1e3)]).collect(),
        velocities: vel.then(|| {
            (0..n)
                .map(|i| [f(i, 3.0), -f(i, 0.5), 1e-7 * i as f32])
                .collect()
        }),
        density: dens.then(|| (0..n).map(|i| 1000.0 + f(i, 0.25)).collect()),
        viscosity: visc.then(|| (0..n).map(|i| 1e-6 * (1.0 + i as f32)).collect()),
    }
}

fn all_combinations(n: usize) -> Vec<ParticleSet> {
    let mut out = Vec::new();
    for mask in 0..8 {
        out.push(sample(n, mask & 1 != 0, mask & 2 != 0, mask & 4 != 0));
    }
    out
}

fn message(e: &FormatError) -> String {
    e.to_string()
}

/// Reads must fail, naming the file.
fn assert_read_fails(path: &Path, what: &str) -> String {
    match read_particles(path) {
        Ok(set) => panic!(
            "{what}: reading {} succeeded with {} particles",
            path.display(),
            set.len()
        ),
        Err(e) => {
            let m = message(&e);
            assert!(
                m.contains(&path.display().to_string()),
                "{what}: message lacks the path: {m}"
            );
            m
        }
    }
}

fn dir() -> tempfile::TempDir {
    tempfile::tempdir().unwrap()
}

// ---------------------------------------------------------------------------------------
// PLY

#[test]
fn ply_binary_round_trip_all_attribute_combinations() {
    let d = dir();
    for (k, set) in all_combinations(17).into_iter().enumerate() {
        let p = d.path().join(format!("s{k}.ply"));
        ply::write(&p, &set).unwrap();
        let back = read_particles(&p).unwrap();
        assert_eq!(back, set, "combination {k}");
        let bytes = fs::read(&p).unwrap();
        let text = String::from_utf8_lossy(&bytes[..bytes.len().min(400)]).to_string();
        assert!(text.starts_with("ply\nformat binary_little_endian 1.0\n"));
        assert_eq!(text.contains("property float vx"), set.velocities.is_some());
        assert_eq!(
            text.contains("property float density"),
            set.density.is_some()
        );
        assert_eq!(
            text.contains("property float viscosity"),
            set.viscosity.is_some()
        );
    }
}

#[test]
fn ply_empty_set_round_trips() {
    let d = dir();
    let p = d.path().join("empty.ply");
    let set = ParticleSet::default();
    ply::write(&p, &set).unwrap();
    assert_eq!(read_particles(&p).unwrap(), set);
}

#[test]
fn ply_ascii_hand_written_with_extras_and_faces() {
    let d = dir();
    let p = d.path().join("hand.ply");
    fs::write(
        &p,
        "ply\r\n\
format ascii 1.0\r\n\
comment made by hand\r\n\
obj_info nothing\r\n\
element vertex 3\r\n\
property uchar red\r\n\
property float x\r\n\
property float y\r\n\
property double z\r\n\
property list uchar int neighbours\r\n\
property float velocity_x\r\n\
property float velocity_y\r\n\
property float velocity_z\r\n\
property short flags\r\n\
property float32 density\r\n\
property float64 viscosity\r\n\
element face 2\r\n\
property list uchar uint vertex_indices\r\n\
end_header\r\n\
255 0.5 -1.25 3e2 2 1 2 0.1 0.2 0.3 -7 998.5 1e-6\r\n\
0 1 2 3 0 4 5 6 0 1000 2e-6\r\n\
7 -1 -2 -3 3 0 1 2 -4 -5 -6 12 1001.25 3e-6\r\n\
3 0 1 2\r\n\
3 2 1 0\r\n",
    )
    .unwrap();
    let set = read_particles(&p).unwrap();
    assert_eq!(
        set.positions,
        vec![[0.5, -1.25, 300.0], [1.0, 2.0, 3.0], [-1.0, -2.0, -3.0]]
    );
    assert_eq!(
        set.velocities.unwrap(),
        vec![[0.1, 0.2, 0.3], [4.0, 5.0, 6.0], [-4.0, -5.0, -6.0]]
    );
    assert_eq!(set.density.unwrap(), vec![998.5, 1000.0, 1001.25]);
    assert_eq!(set.viscosity.unwrap(), vec![1e-6, 2e-6, 3e-6]);
}

/// A binary PLY with extra vertex properties of every type, a list in the vertex element
/// and a face element before and after the vertices.
fn binary_ply_with_extras(big_endian: bool, set: &ParticleSet) -> Vec<u8> {
    let n = set.len();
    let mut out = Vec::new();
    let fmt = if big_endian {
        "binary_big_endian"
    } else {
        "binary_little_endian"
    };
    write!(
        out,
        "ply\nformat {fmt} 1.0\nelement edge 2\nproperty int a\nproperty list ushort short b\n\
element vertex {n}\nproperty char c\nproperty double x\nproperty uint8 u\nproperty float y\n\
property list uint double l\nproperty float z\nproperty int16 s\nproperty float vx\n\
property float vy\nproperty float vz\nproperty uint w\nproperty double density\n\
element face 1\nproperty list uchar int vertex_indices\nproperty float quality\nend_header\n"
    )
    .unwrap();
    macro_rules! put {
        ($v:expr) => {
            if big_endian {
                out.extend_from_slice(&$v.to_be_bytes())
            } else {
                out.extend_from_slice(&$v.to_le_bytes())
            }
        };
    }
    // edges: a, list of shorts
    for e in 0..2i32 {
        put!(e);
        put!(3u16);
        for k in 0..3i16 {
            put!(k - e as i16);
        }
    }
    let v = set.velocities.as_ref().unwrap();
    let dn = set.density.as_ref().unwrap();
    for i in 0..n {
        put!(-3i8);
        put!(set.positions[i][0] as f64);
        put!(200u8);
        put!(set.positions[i][1]);
        put!((i % 3) as u32);
        for k in 0..(i % 3) {
            put!(k as f64 * 1.5);
        }
        put!(set.positions[i][2]);
        put!(-2i16);
        put!(v[i][0]);
        put!(v[i][1]);
        put!(v[i][2]);
        put!(0xdead_beefu32);
        put!(dn[i] as f64);
    }
    out.push(3);
    for k in 0..3i32 {
        put!(k);
    }
    put!(0.5f32);
    out
}

#[test]
fn ply_binary_both_byte_orders_skip_extras_and_faces() {
    let d = dir();
    let set = sample(9, true, true, false);
    for be in [false, true] {
        let p = d.path().join(format!("extras_{be}.ply"));
        fs::write(&p, binary_ply_with_extras(be, &set)).unwrap();
        let back = read_particles(&p).unwrap();
        assert_eq!(back, set, "big endian: {be}");
    }
}

#[test]
fn ply_vertex_without_z_is_a_missing_field() {
    let d = dir();
    let p = d.path().join("noz.ply");
    fs::write(&p, "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nend_header\n1 2\n").unwrap();
    let m = assert_read_fails(&p, "no z");
    assert!(m.contains("missing field") && m.contains('z'), "{m}");
}

#[test]
fn ply_nan_is_reported_as_non_finite() {
    let d = dir();
    let p = d.path().join("nan.ply");
    fs::write(&p, "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 2 3\n4 nan 6\n").unwrap();
    let m = assert_read_fails(&p, "nan");
    assert!(m.contains("not finite") && m.contains("particle 1"), "{m}");
    // A double too large for f32 becomes infinite and is refused too.
    fs::write(&p, "ply\nformat ascii 1.0\nelement vertex 1\nproperty double x\nproperty float y\nproperty float z\nend_header\n1e300 2 3\n").unwrap();
    assert!(assert_read_fails(&p, "overflow").contains("not finite"));
}

// ---------------------------------------------------------------------------------------
// VTU and PVD

#[test]
fn vtu_round_trip_all_attribute_combinations() {
    let d = dir();
    for (k, set) in all_combinations(13)
        .into_iter()
        .chain([ParticleSet::default()])
        .enumerate()
    {
        let p = d.path().join(format!("s{k}.vtu"));
        vtu::write(&p, &set).unwrap();
        assert_eq!(read_particles(&p).unwrap(), set, "combination {k}");
        let bytes = fs::read(&p).unwrap();
        let head = String::from_utf8_lossy(&bytes[..bytes.len().min(2000)]).to_string();
        assert!(head.contains("<VTKFile type=\"UnstructuredGrid\""));
        assert!(head.contains(&format!(
            "NumberOfPoints=\"{}\" NumberOfCells=\"{}\"",
            set.len(),
            set.len()
        )));
        assert_eq!(
            head.contains("Name=\"velocity\" NumberOfComponents=\"3\""),
            set.velocities.is_some()
        );
        assert_eq!(head.contains("Name=\"density\""), set.density.is_some());
        assert_eq!(head.contains("Name=\"viscosity\""), set.viscosity.is_some());
    }
}

#[test]
fn vtu_cells_are_vertices() {
    // Decode the cell arrays by hand: connectivity i, offsets i+1, types 1 (VTK_VERTEX).
    let d = dir();
    let p = d.path().join("cells.vtu");
    let set = sample(4, false, false, false);
    vtu::write(&p, &set).unwrap();
    let bytes = fs::read(&p).unwrap();
    let tag = b"<AppendedData encoding=\"raw\">";
    let at = bytes.windows(tag.len()).position(|w| w == tag).unwrap();
    let us = at + bytes[at..].iter().position(|&b| b == b'_').unwrap();
    let data = &bytes[us + 1..];
    let text = String::from_utf8_lossy(&bytes[..us]).to_string();
    let offset_of = |name: &str| -> usize {
        let at = text.find(&format!("Name=\"{name}\"")).unwrap();
        let rest = &text[at..];
        let o = rest.find("offset=\"").unwrap() + 8;
        rest[o..].split('"').next().unwrap().parse().unwrap()
    };
    let block = |name: &str| -> &[u8] {
        let o = offset_of(name);
        let len = u64::from_le_bytes(data[o..o + 8].try_into().unwrap()) as usize;
        &data[o + 8..o + 8 + len]
    };
    let ints = |b: &[u8]| -> Vec<i64> {
        b.chunks_exact(8)
            .map(|c| i64::from_le_bytes(c.try_into().unwrap()))
            .collect()
    };
    assert_eq!(ints(block("connectivity")), vec![0, 1, 2, 3]);
    assert_eq!(ints(block("offsets")), vec![1, 2, 3, 4]);
    assert_eq!(block("types"), &[1, 1, 1, 1]);
}

#[test]
fn frame_writer_vtu_keeps_a_valid_pvd_after_every_frame() {
    let d = dir();
    let out = d.path().join("nested/run");
    let mut w = FrameWriter::new(&out, FrameFormat::Vtu, "fluid").unwrap();
    let pvd = out.join("fluid.pvd");
    let times = [0.0, 0.025, 0.05];
    for (i, t) in times.iter().enumerate() {
        let set = sample(5 + i, true, true, true);
        let p = w.write_frame(i, *t, &set).unwrap();
        assert_eq!(p, out.join(format!("fluid_{i:05}.vtu")));
        assert_eq!(read_particles(&p).unwrap(), set);
        let entries = vtu::read_pvd(&pvd).unwrap();
        assert_eq!(entries.len(), i + 1, "after frame {i}");
        for (k, (tt, file)) in entries.iter().enumerate() {
            assert_eq!(*tt, times[k]);
            assert_eq!(file, &format!("fluid_{k:05}.vtu"));
            assert!(out.join(file).exists());
        }
    }
    assert_eq!(w.paths().len(), 3);
    // Rewriting a frame replaces its entry rather than adding one.
    w.write_frame(1, 0.03, &sample(2, false, false, false))
        .unwrap();
    let entries = vtu::read_pvd(&pvd).unwrap();
    assert_eq!(entries.len(), 3);
    assert_eq!(entries[1].0, 0.03);
    assert_eq!(w.paths().len(), 3);
    let text = fs::read_to_string(&pvd).unwrap();
    assert!(text.contains("<VTKFile type=\"Collection\""), "{text}");
    assert!(text.contains("timestep=\"0.03\""), "{text}");
    assert!(text.contains("timestep=\"0.05\""), "{text}");
    // No temporary files are left behind.
    let leftovers: Vec<_> = fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().to_string())
        .filter(|n| n.ends_with(".tmp"))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
}

#[test]
fn frame_writer_ply_and_bgeo_name_frames() {
    let d = dir();
    for format in [FrameFormat::Ply, FrameFormat::Bgeo] {
        let mut w = FrameWriter::new(d.path(), format, "p").unwrap();
        let set = sample(3, true, false, true);
        let p = w.write_frame(42, 1.5, &set).unwrap();
        assert_eq!(p, d.path().join(format!("p_00042.{}", format.extension())));
        assert_eq!(read_particles(&p).unwrap(), set);
        assert_eq!(w.paths(), std::slice::from_ref(&p));
        assert!(!d.path().join("p.pvd").exists());
    }
}

#[test]
fn frame_writer_rejects_bad_prefix_and_time() {
    let d = dir();
    assert!(FrameWriter::new(d.path(), FrameFormat::Ply, "a/b").is_err());
    assert!(FrameWriter::new(d.path(), FrameFormat::Ply, "").is_err());
    let mut w = FrameWriter::new(d.path(), FrameFormat::Vtu, "x").unwrap();
    let e = w
        .write_frame(0, f64::NAN, &sample(1, false, false, false))
        .unwrap_err();
    assert!(message(&e).contains("x_00000.vtu"), "{e}");
}

// ---------------------------------------------------------------------------------------
// BGEO

#[test]
fn bgeo_round_trip_raw_and_gzip() {
    let d = dir();
    for (k, set) in all_combinations(11)
        .into_iter()
        .chain([ParticleSet::default()])
        .enumerate()
    {
        for gzip in [false, true] {
            let name = if gzip {
                format!("s{k}.bgeo.gz")
            } else {
                format!("s{k}.bgeo")
            };
            let p = d.path().join(name);
            bgeo::write(&p, &set, gzip).unwrap();
            let bytes = fs::read(&p).unwrap();
            if gzip {
                assert_eq!(&bytes[..2], &[0x1f, 0x8b]);
            } else {
                assert_eq!(&bytes[..5], b"BgeoV");
                assert_eq!(&bytes[bytes.len() - 2..], &[0x00, 0xff]);
            }
            assert_eq!(
                read_particles(&p).unwrap(),
                set,
                "combination {k}, gzip {gzip}"
            );
        }
    }
}

#[test]
fn bgeo_layout_matches_partio() {
    // Header fields and attribute records as partio's writeBGEO lays them out.
    let d = dir();
    let p = d.path().join("one.bgeo");
    let set = ParticleSet {
        positions: vec![[1.0, 2.0, 3.0]],
        velocities: Some(vec![[4.0, 5.0, 6.0]]),
        density: Some(vec![7.0]),
        viscosity: None,
    };
    bgeo::write(&p, &set, false).unwrap();
    let b = fs::read(&p).unwrap();
    let i32_at = |o: usize| i32::from_be_bytes(b[o..o + 4].try_into().unwrap());
    assert_eq!(u32::from_be_bytes(b[0..4].try_into().unwrap()), 0x4267656f);
    assert_eq!(b[4], b'V');
    // version, nPoints, nPrims, nPointGroups, nPrimGroups, nPointAttrib, nVertexAttrib,
    // nPrimAttrib, nAttrib
    let header: Vec<i32> = (0..9).map(|k| i32_at(5 + 4 * k)).collect();
    assert_eq!(header, vec![5, 1, 0, 0, 0, 3, 0, 0, 0]);
    let mut o = 41;
    let mut attrs = Vec::new();
    for _ in 0..3 {
        let len = u16::from_be_bytes([b[o], b[o + 1]]) as usize;
        let name = String::from_utf8(b[o + 2..o + 2 + len].to_vec()).unwrap();
        o += 2 + len;
        let size = u16::from_be_bytes([b[o], b[o + 1]]);
        let ty = i32_at(o + 2);
        o += 6 + 4 * size as usize; // defaults
        attrs.push((name, size, ty));
    }
    assert_eq!(
        attrs,
        vec![
            ("v".into(), 3, 5),
            ("density".into(), 1, 0),
            ("id".into(), 1, 1)
        ]
    );
    let f = |o: usize| f32::from_be_bytes(b[o..o + 4].try_into().unwrap());
    let rec: Vec<f32> = (0..8).map(|k| f(o + 4 * k)).collect();
    assert_eq!(rec, vec![1.0, 2.0, 3.0, 1.0, 4.0, 5.0, 6.0, 7.0]);
    assert_eq!(i32_at(o + 32), 0);
    assert_eq!(b.len(), o + 36 + 2);
}

fn put_str(out: &mut Vec<u8>, s: &str) {
    out.extend_from_slice(&(s.len() as u16).to_be_bytes());
    out.extend_from_slice(s.as_bytes());
}

fn put_attr(out: &mut Vec<u8>, name: &str, size: u16, ty: i32) {
    put_str(out, name);
    out.extend_from_slice(&size.to_be_bytes());
    out.extend_from_slice(&ty.to_be_bytes());
    for _ in 0..size {
        out.extend_from_slice(&0i32.to_be_bytes());
    }
}

/// A permutation of 0..n that is far from sorted.
fn shuffled_ids(n: usize) -> Vec<u32> {
    let mut ids: Vec<u32> = (0..n as u32).collect();
    let mut s = 0x2545_f491u64;
    for i in (1..n).rev() {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        ids.swap(i, (s % (i as u64 + 1)) as usize);
    }
    ids
}

/// What SPlisHSPlasH's ParticleExporter_Partio writes: position, id (int), then the
/// requested fields (here velocity as a vector and density as a float), gzipped by partio.
fn splishsplash_bgeo(truth: &ParticleSet, ids: &[u32]) -> Vec<u8> {
    let n = ids.len();
    let mut b = Vec::new();
    b.extend_from_slice(b"Bgeo");
    b.push(b'V');
    for v in [5, n as i32, 0, 0, 0, 3, 0, 0, 0] {
        b.extend_from_slice(&i32::to_be_bytes(v));
    }
    put_attr(&mut b, "id", 1, 1);
    put_attr(&mut b, "velocity", 3, 5);
    put_attr(&mut b, "density", 1, 0);
    for &id in ids {
        let i = id as usize;
        for c in truth.positions[i] {
            b.extend_from_slice(&c.to_be_bytes());
        }
        b.extend_from_slice(&1.0f32.to_be_bytes());
        b.extend_from_slice(&(id as i32).to_be_bytes());
        for c in truth.velocities.as_ref().unwrap()[i] {
            b.extend_from_slice(&c.to_be_bytes());
        }
        b.extend_from_slice(&truth.density.as_ref().unwrap()[i].to_be_bytes());
    }
    b.extend_from_slice(&[0x00, 0xff]);
    let mut gz = GzEncoder::new(Vec::new(), Compression::default());
    gz.write_all(&b).unwrap();
    gz.finish().unwrap()
}

#[test]
fn bgeo_splishsplash_export_is_sorted_by_id() {
    let d = dir();
    let truth = sample(50, true, true, false);
    let ids = shuffled_ids(50);
    assert_ne!(ids[0], 0);
    let p = d.path().join("ParticleData_Fluid_12.bgeo");
    fs::write(&p, splishsplash_bgeo(&truth, &ids)).unwrap();
    let back = read_particles(&p).unwrap();
    assert_eq!(back, truth);
    // Without sorting the first particle would be ids[0]'s.
    assert_eq!(back.positions[0], truth.positions[0]);
}

#[test]
fn bgeo_skips_index_attributes_primitives_and_details() {
    let n = 3usize;
    let mut b = Vec::new();
    b.extend_from_slice(b"BgeoV");
    // one particle-system primitive with one primitive attribute, one detail attribute
    for v in [5, n as i32, 1, 0, 0, 4, 0, 1, 1] {
        b.extend_from_slice(&i32::to_be_bytes(v));
    }
    put_attr(&mut b, "Cd", 3, 0);
    // index (string) attribute with a table of two strings
    put_str(&mut b, "name");
    b.extend_from_slice(&1u16.to_be_bytes());
    b.extend_from_slice(&4i32.to_be_bytes());
    b.extend_from_slice(&2i32.to_be_bytes());
    put_str(&mut b, "water");
    put_str(&mut b, "foam");
    put_attr(&mut b, "vel", 3, 5);
    put_attr(&mut b, "viscosity", 1, 0);
    for i in 0..n {
        for c in [i as f32, 2.0 * i as f32, -(i as f32), 1.0] {
            b.extend_from_slice(&c.to_be_bytes());
        }
        for c in [0.1f32, 0.2, 0.3] {
            b.extend_from_slice(&c.to_be_bytes());
        }
        b.extend_from_slice(&((i % 2) as i32).to_be_bytes());
        for c in [10.0 + i as f32, 20.0, 30.0] {
            b.extend_from_slice(&c.to_be_bytes());
        }
        b.extend_from_slice(&(0.001f32 * i as f32).to_be_bytes());
    }
    put_attr(&mut b, "primattr", 2, 1);
    b.extend_from_slice(&0x8000i32.to_be_bytes());
    b.extend_from_slice(&(n as i32).to_be_bytes());
    for i in 0..n as u16 {
        b.extend_from_slice(&i.to_be_bytes());
    }
    b.extend_from_slice(&[0; 8]);
    put_attr(&mut b, "timestep", 1, 0);
    b.extend_from_slice(&0.5f32.to_be_bytes());
    b.extend_from_slice(&[0x00, 0xff]);
    let d = dir();
    let p = d.path().join("houdini.bgeo");
    fs::write(&p, &b).unwrap();
    let set = read_particles(&p).unwrap();
    assert_eq!(
        set.positions,
        vec![[0.0, 0.0, -0.0], [1.0, 2.0, -1.0], [2.0, 4.0, -2.0]]
    );
    assert_eq!(
        set.velocities.unwrap(),
        vec![[10.0, 20.0, 30.0], [11.0, 20.0, 30.0], [12.0, 20.0, 30.0]]
    );
    assert_eq!(set.density, None);
    assert_eq!(set.viscosity.unwrap(), vec![0.0, 0.001, 0.002]);
    // Every truncation of it is noticed, including inside primitives and details.
    for cut in [b.len() - 1, b.len() - 3, b.len() - 9, b.len() - 20] {
        let q = d.path().join(format!("cut{cut}.bgeo"));
        fs::write(&q, &b[..cut]).unwrap();
        assert!(assert_read_fails(&q, "cut houdini").contains("truncated"));
    }
}

#[test]
fn bgeo_velocity_of_wrong_shape_is_an_error() {
    let mut b = Vec::new();
    b.extend_from_slice(b"BgeoV");
    for v in [5, 1, 0, 0, 0, 1, 0, 0, 0] {
        b.extend_from_slice(&i32::to_be_bytes(v));
    }
    put_attr(&mut b, "v", 1, 0);
    b.extend_from_slice(&[0; 20]);
    b.extend_from_slice(&[0x00, 0xff]);
    let d = dir();
    let p = d.path().join("badv.bgeo");
    fs::write(&p, &b).unwrap();
    let m = assert_read_fails(&p, "v of size 1");
    assert!(m.contains("attribute v"), "{m}");
}

// ---------------------------------------------------------------------------------------
// Legacy VTK

/// SPlisHSPlasH's ParticleExporter_VTK layout, built independently of our writer.
fn splishsplash_vtk(truth: &ParticleSet, ids: &[u32], cell_ids: bool) -> Vec<u8> {
    let n = ids.len();
    let mut b = Vec::new();
    b.extend_from_slice(b"# vtk DataFile Version 4.1\nSPlisHSPlasH particle data\nBINARY\nDATASET UNSTRUCTURED_GRID\n");
    b.extend_from_slice(format!("POINTS {n} float\n").as_bytes());
    for &id in ids {
        for c in truth.positions[id as usize] {
            b.extend_from_slice(&c.to_be_bytes());
        }
    }
    b.extend_from_slice(format!("\nCELLS {n} {}\n", 2 * n).as_bytes());
    for (k, &id) in ids.iter().enumerate() {
        b.extend_from_slice(&1u32.to_be_bytes());
        b.extend_from_slice(&(if cell_ids { id } else { k as u32 }).to_be_bytes());
    }
    b.extend_from_slice(format!("\nCELL_TYPES {n}\n").as_bytes());
    for _ in 0..n {
        b.extend_from_slice(&1i32.to_be_bytes());
    }
    b.extend_from_slice(
        format!("\nPOINT_DATA {n}\nSCALARS id unsigned_int 1\nLOOKUP_TABLE id_table\n").as_bytes(),
    );
    for &id in ids {
        b.extend_from_slice(&id.to_be_bytes());
    }
    let fields = truth.velocities.is_some() as usize
        + truth.density.is_some() as usize
        + truth.viscosity.is_some() as usize;
    b.extend_from_slice(format!("\nFIELD FieldData {fields}\n").as_bytes());
    if let Some(v) = &truth.velocities {
        b.extend_from_slice(format!("velocity 3 {n} float\n").as_bytes());
        for &id in ids {
            for c in v[id as usize] {
                b.extend_from_slice(&c.to_be_bytes());
            }
        }
        b.push(b'\n');
    }
    for (name, vals) in [("density", &truth.density), ("viscosity", &truth.viscosity)] {
        if let Some(vals) = vals {
            b.extend_from_slice(format!("{name} 1 {n} float\n").as_bytes());
            for &id in ids {
                b.extend_from_slice(&vals[id as usize].to_be_bytes());
            }
            b.push(b'\n');
        }
    }
    b
}

#[test]
fn vtk_splishsplash_export_is_sorted_by_id() {
    let d = dir();
    let truth = sample(40, true, true, false);
    let ids = shuffled_ids(40);
    for cell_ids in [false, true] {
        let p = d
            .path()
            .join(format!("ParticleData_Fluid_3_{cell_ids}.vtk"));
        fs::write(&p, splishsplash_vtk(&truth, &ids, cell_ids)).unwrap();
        assert_eq!(read_particles(&p).unwrap(), truth);
    }
}

#[test]
fn vtk_writer_produces_splishsplash_layout_exactly() {
    let d = dir();
    for (k, set) in all_combinations(6).into_iter().enumerate() {
        let p = d.path().join(format!("w{k}.vtk"));
        vtk_legacy::write(&p, &set).unwrap();
        let ids: Vec<u32> = (0..set.len() as u32).collect();
        assert_eq!(
            fs::read(&p).unwrap(),
            splishsplash_vtk(&set, &ids, false),
            "combination {k}"
        );
        assert_eq!(read_particles(&p).unwrap(), set);
    }
}

#[test]
fn vtk_ascii_and_double_files() {
    let d = dir();
    let p = d.path().join("ascii.vtk");
    fs::write(
        &p,
        "# vtk DataFile Version 3.0\n\
some title\n\
ASCII\n\
DATASET UNSTRUCTURED_GRID\n\
FIELD FieldData 1\nTIME 1 1 double\n0.25\n\
POINTS 3 double\n\
0 0 0 1 0.5 0\n\
2 1 -1e-3\n\
CELLS 3 6\n1 0 1 1 1 2\n\
CELL_TYPES 3\n1 1 1\n\
CELL_DATA 3\nSCALARS cellthing int\nLOOKUP_TABLE default\n5 6 7\n\
POINT_DATA 3\n\
SCALARS density float 1\nLOOKUP_TABLE default\n1000 1001 1002\n\
VECTORS velocity double\n1 2 3 4 5 6 7 8 9\n\
FIELD FieldData 2\nid 1 3 int\n2 0 1\nviscosity 1 3 float\n0.1 0.2 0.3\n",
    )
    .unwrap();
    let set = read_particles(&p).unwrap();
    // Sorted by id: file order was ids 2, 0, 1.
    assert_eq!(
        set.positions,
        vec![[1.0, 0.5, 0.0], [2.0, 1.0, -1e-3], [0.0, 0.0, 0.0]]
    );
    assert_eq!(set.density.unwrap(), vec![1001.0, 1002.0, 1000.0]);
    assert_eq!(
        set.velocities.unwrap(),
        vec![[4.0, 5.0, 6.0], [7.0, 8.0, 9.0], [1.0, 2.0, 3.0]]
    );
    assert_eq!(set.viscosity.unwrap(), vec![0.2, 0.3, 0.1]);
}

#[test]
fn vtk_binary_double_and_vtk5_cells() {
    let d = dir();
    let p = d.path().join("v5.vtk");
    let mut b = Vec::new();
    b.extend_from_slice(b"# vtk DataFile Version 5.1\nvtk output\nBINARY\nDATASET UNSTRUCTURED_GRID\nPOINTS 2 double\n");
    for c in [1.0f64, 2.0, 3.0, 4.0, 5.0, 6.0] {
        b.extend_from_slice(&c.to_be_bytes());
    }
    b.extend_from_slice(b"\nMETADATA\nINFORMATION 0\n\nCELLS 3 2\nOFFSETS vtktypeint64\n");
    for o in [0i64, 1, 2] {
        b.extend_from_slice(&o.to_be_bytes());
    }
    b.extend_from_slice(b"\nCONNECTIVITY vtktypeint64\n");
    for o in [0i64, 1] {
        b.extend_from_slice(&o.to_be_bytes());
    }
    b.extend_from_slice(b"\nCELL_TYPES 2\n");
    b.extend_from_slice(&[0, 0, 0, 1, 0, 0, 0, 1]);
    b.extend_from_slice(b"\nPOINT_DATA 2\nFIELD FieldData 1\ndensity 1 2 double\n");
    for c in [10.0f64, 20.0] {
        b.extend_from_slice(&c.to_be_bytes());
    }
    b.push(b'\n');
    fs::write(&p, &b).unwrap();
    let set = read_particles(&p).unwrap();
    assert_eq!(set.positions, vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]);
    assert_eq!(set.density.unwrap(), vec![10.0, 20.0]);
}

#[test]
fn vtk_count_mismatch_is_an_error() {
    let d = dir();
    let p = d.path().join("mismatch.vtk");
    fs::write(
        &p,
        "# vtk DataFile Version 3.0\nt\nASCII\nDATASET POLYDATA\nPOINTS 2 float\n0 0 0 1 1 1\n\
POINT_DATA 2\nFIELD f 1\ndensity 1 3 float\n1 2 3\n",
    )
    .unwrap();
    let m = assert_read_fails(&p, "mismatch");
    assert!(m.contains("count mismatch"), "{m}");
}

// ---------------------------------------------------------------------------------------
// Writers refuse bad sets

#[test]
fn writers_refuse_inconsistent_or_non_finite_sets() {
    let d = dir();
    let mut short = sample(4, true, true, true);
    short.density.as_mut().unwrap().pop();
    let mut nan = sample(4, true, false, false);
    nan.velocities.as_mut().unwrap()[2][1] = f32::NAN;
    for (k, set) in [short, nan].iter().enumerate() {
        let paths: Vec<(PathBuf, Result<(), FormatError>)> = vec![
            (d.path().join(format!("{k}.ply")), Ok(())),
            (d.path().join(format!("{k}.vtu")), Ok(())),
            (d.path().join(format!("{k}.bgeo")), Ok(())),
            (d.path().join(format!("{k}.vtk")), Ok(())),
        ];
        for (p, _) in paths {
            let r = match p.extension().unwrap().to_str().unwrap() {
                "ply" => ply::write(&p, set),
                "vtu" => vtu::write(&p, set),
                "bgeo" => bgeo::write(&p, set, true),
                _ => vtk_legacy::write(&p, set),
            };
            let e = r.expect_err("writing a bad set must fail");
            assert!(message(&e).contains(&p.display().to_string()), "{e}");
            assert!(!p.exists(), "{} was created", p.display());
        }
    }
}

// ---------------------------------------------------------------------------------------
// Truncated and corrupt files

/// Writes `bytes[..cut]` for many cuts and checks every read fails naming the file.
fn check_truncations(d: &Path, name: &str, bytes: &[u8], exclude_tail: usize) {
    let len = bytes.len();
    let mut cuts: Vec<usize> = (0..10).map(|k| len * k / 10).collect();
    cuts.extend([
        1,
        4,
        5,
        8,
        20,
        45,
        len / 2 + 1,
        len - exclude_tail - 1,
        len - exclude_tail - 2,
    ]);
    cuts.retain(|&c| c < len - exclude_tail);
    cuts.sort();
    cuts.dedup();
    for cut in cuts {
        let p = d.join(format!("cut{cut}_{name}"));
        fs::write(&p, &bytes[..cut]).unwrap();
        assert_read_fails(&p, &format!("{name} cut at {cut} of {len}"));
    }
    // Every single cut, for small files: never a panic, never success.
    if len < 4000 {
        for cut in 0..len - exclude_tail {
            let p = d.join(format!("every_{name}"));
            fs::write(&p, &bytes[..cut]).unwrap();
            assert!(
                read_particles(&p).is_err(),
                "{name} cut at {cut} of {len} was accepted"
            );
        }
    }
}

fn flip(d: &Path, name: &str, bytes: &[u8], at: usize) -> String {
    let mut b = bytes.to_vec();
    b[at] ^= 0x20;
    let p = d.join(format!("flipped_{name}"));
    fs::write(&p, &b).unwrap();
    assert_read_fails(&p, &format!("{name} with byte {at} flipped"))
}

#[test]
fn truncated_and_corrupt_ply() {
    let d = dir();
    let set = sample(30, true, true, true);
    let p = d.path().join("good.ply");
    ply::write(&p, &set).unwrap();
    let bytes = fs::read(&p).unwrap();
    check_truncations(d.path(), "a.ply", &bytes, 0);
    assert!(flip(d.path(), "a.ply", &bytes, 0).contains("bad magic"));
    // A header whose format line is garbled.
    let mut b = bytes.clone();
    b[12] = b'X';
    let q = d.path().join("fmt.ply");
    fs::write(&q, &b).unwrap();
    assert_read_fails(&q, "bad format line");
    // ASCII cut at line ends: every cut loses data.
    let text = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n1 2 3\n4 5 6\n7 8 9\n3 0 1 2\n";
    for (cut, _) in text.match_indices('\n') {
        if cut + 1 == text.len() {
            continue;
        }
        let q = d.path().join("ascii_cut.ply");
        fs::write(&q, &text[..cut + 1]).unwrap();
        assert_read_fails(&q, &format!("ascii cut after byte {cut}"));
    }
    let q = d.path().join("ascii_full.ply");
    fs::write(&q, text).unwrap();
    assert_eq!(read_particles(&q).unwrap().len(), 3);
}

#[test]
fn truncated_and_corrupt_bgeo() {
    let d = dir();
    let set = sample(20, true, true, true);
    let p = d.path().join("good.bgeo");
    bgeo::write(&p, &set, false).unwrap();
    let raw = fs::read(&p).unwrap();
    check_truncations(d.path(), "a.bgeo", &raw, 0);
    assert!(flip(d.path(), "a.bgeo", &raw, 0).contains("bad magic"));
    assert!(flip(d.path(), "b.bgeo", &raw, 4).contains("version"));
    let gz = d.path().join("good.bgeo.gz");
    bgeo::write(&gz, &set, true).unwrap();
    let zipped = fs::read(&gz).unwrap();
    check_truncations(d.path(), "a.bgeo.gz", &zipped, 0);
    // Flipping the gzip magic makes it neither gzip nor BGEO.
    assert!(flip(d.path(), "c.bgeo.gz", &zipped, 0).contains("bad magic"));
    // Corrupting the compressed stream's checksum is noticed.
    let mut b = zipped.clone();
    let n = b.len();
    b[n - 6] ^= 0xff;
    let q = d.path().join("crc.bgeo.gz");
    fs::write(&q, &b).unwrap();
    assert!(assert_read_fails(&q, "bad crc").contains("gzip"));
    // Negative counts.
    let mut b = raw.clone();
    b[9..13].copy_from_slice(&(-5i32).to_be_bytes());
    let q = d.path().join("neg.bgeo");
    fs::write(&q, &b).unwrap();
    assert!(assert_read_fails(&q, "negative count").contains("negative"));
    // A huge point count asks for no memory.
    b[9..13].copy_from_slice(&i32::MAX.to_be_bytes());
    fs::write(&q, &b).unwrap();
    assert!(assert_read_fails(&q, "huge count").contains("truncated"));
}

#[test]
fn truncated_and_corrupt_vtu() {
    let d = dir();
    let set = sample(25, true, true, true);
    let p = d.path().join("good.vtu");
    vtu::write(&p, &set).unwrap();
    let bytes = fs::read(&p).unwrap();
    // The final newline carries nothing.
    check_truncations(d.path(), "a.vtu", &bytes, 1);
    let at = bytes.windows(7).position(|w| w == b"VTKFile").unwrap();
    flip(d.path(), "a.vtu", &bytes, at);
    // Break the first appended offset.
    let text = String::from_utf8_lossy(&bytes).to_string();
    let broken = text.replacen("offset=\"0\"", "offset=\"999999\"", 1);
    let q = d.path().join("offset.vtu");
    fs::write(&q, broken.as_bytes()).unwrap();
    assert!(assert_read_fails(&q, "bad offset").contains("truncated"));
}

#[test]
fn truncated_and_corrupt_vtk() {
    let d = dir();
    let set = sample(25, true, true, true);
    let p = d.path().join("good.vtk");
    vtk_legacy::write(&p, &set).unwrap();
    let bytes = fs::read(&p).unwrap();
    check_truncations(d.path(), "a.vtk", &bytes, 1);
    assert!(flip(d.path(), "a.vtk", &bytes, 2).contains("bad magic"));
    // A FIELD that promises more arrays than there are.
    let mut b = bytes.clone();
    let at = b
        .windows(17)
        .position(|w| w == b"FIELD FieldData 3")
        .unwrap();
    b[at + 16] = b'4';
    let q = d.path().join("fields.vtk");
    fs::write(&q, &b).unwrap();
    assert!(assert_read_fails(&q, "missing array").contains("truncated"));
}

#[test]
fn garbage_never_panics() {
    let d = dir();
    let mut s = 0x9e37_79b9_7f4a_7c15u64;
    let mut next = || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        s
    };
    let seeds: Vec<Vec<u8>> = {
        let set = sample(6, true, true, true);
        let mut v = Vec::new();
        for (name, f) in [("s.ply", 0), ("s.vtu", 1), ("s.bgeo", 2), ("s.vtk", 3)] {
            let p = d.path().join(name);
            match f {
                0 => ply::write(&p, &set).unwrap(),
                1 => vtu::write(&p, &set).unwrap(),
                2 => bgeo::write(&p, &set, false).unwrap(),
                _ => vtk_legacy::write(&p, &set).unwrap(),
            }
            v.push(fs::read(&p).unwrap());
        }
        v
    };
    for (k, ext) in ["ply", "vtu", "bgeo", "vtk"].iter().enumerate() {
        for round in 0..300 {
            let mut b = seeds[k].clone();
            let flips = 1 + (next() % 4) as usize;
            for _ in 0..flips {
                let at = (next() as usize) % b.len();
                b[at] = next() as u8;
            }
            let p = d.path().join(format!("garbage.{ext}"));
            fs::write(&p, &b).unwrap();
            // Either a valid set or an error naming the file; never a panic.
            if let Err(e) = read_particles(&p) {
                assert!(message(&e).contains("garbage"), "round {round}: {e}");
            }
        }
    }
}
