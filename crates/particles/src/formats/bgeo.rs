//! Houdini classic BGEO v5 particle files, following the layout partio reads and writes
//! (wdas/partio, `src/lib/io/BGEO.cpp`), raw or gzip-compressed.
//!
//! Layout (all big-endian):
//! - header: magic `Bgeo` (0x4267656f), version char `V`, then i32 version (5), nPoints,
//!   nPrims, nPointGroups, nPrimGroups, nPointAttrib, nVertexAttrib, nPrimAttrib, nAttrib;
//! - nPointAttrib attribute definitions: u16 name length + name, u16 size (components),
//!   i32 type (0 float, 1 int, 5 vector: followed by `size` 4-byte default values;
//!   4 index/string: followed by i32 count and that many u16-length strings);
//! - nPoints records of 4-byte words: position x y z w, then each attribute's components;
//! - primitive attribute definitions and primitives (particle systems, type 0x8000: i32
//!   count, then u16 or — from 65536 points — i32 point indices, then the primitive's
//!   attribute words), detail attribute definitions and one record of detail values;
//! - the trailing bytes 0x00 0xff.
//!
//! SPlisHSPlasH writes these through partio (`ParticleExporter_Partio.cpp`): gzipped,
//! attributes `id` (int) and `velocity` (vector), plus the scalar fields the user asked
//! for such as `density`, and it reorders particles every frame — so when an int `id`
//! attribute exists, particles are returned sorted by it. Velocity is taken from the
//! first of `v` (Houdini's and partio's name), `velocity` or `vel`.

use std::io::{Read, Write};
use std::path::Path;

use flate2::read::MultiGzDecoder;
use flate2::write::GzEncoder;
use flate2::Compression;

use super::cursor::Cursor;
use super::{check_writable, finish_read, read_file, write_atomically};
use crate::{FormatError, ParticleSet};

const MAGIC: [u8; 4] = *b"Bgeo";
const GZIP_MAGIC: [u8; 2] = [0x1f, 0x8b];
const PARTICLE_SYSTEM: i32 = 0x8000;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum AttrType {
    Float,
    Int,
    Vector,
    Index,
}

impl AttrType {
    fn name(self) -> &'static str {
        match self {
            AttrType::Float => "float",
            AttrType::Int => "int",
            AttrType::Vector => "vector",
            AttrType::Index => "index",
        }
    }
}

#[derive(Debug)]
struct AttrDef {
    name: String,
    size: usize,
    ty: AttrType,
}

fn houdini_string(cur: &mut Cursor<'_>, what: &str) -> Result<String, String> {
    let len = cur.u16_be(what)? as usize;
    let bytes = cur.take(len, what)?;
    Ok(String::from_utf8_lossy(bytes).into_owned())
}

fn count(v: i32, what: &str) -> Result<usize, String> {
    usize::try_from(v).map_err(|_| format!("negative {what} ({v}) in the BGEO header"))
}

fn attr_defs(cur: &mut Cursor<'_>, n: usize, kind: &str) -> Result<Vec<AttrDef>, String> {
    let mut defs = Vec::new();
    for i in 0..n {
        let name = houdini_string(cur, &format!("name of {kind} attribute {i}"))?;
        let what = format!("definition of {kind} attribute {name}");
        let size = cur.u16_be(&what)? as usize;
        let ty = match cur.i32_be(&what)? {
            0 => AttrType::Float,
            1 => AttrType::Int,
            5 => AttrType::Vector,
            4 => AttrType::Index,
            2 => return Err(format!("{kind} attribute {name} has type 'string' (2), which BGEO v5 readers do not support")),
            t => return Err(format!("{kind} attribute {name} has unknown type {t}")),
        };
        if ty == AttrType::Index {
            let n_strings = count(cur.i32_be(&what)?, "index string count")?;
            for k in 0..n_strings {
                houdini_string(cur, &format!("string {k} of {kind} attribute {name}"))?;
            }
        } else {
            cur.ensure(
                size,
                4,
                &format!("default values of {kind} attribute {name}"),
            )?;
            cur.skip(size * 4, &what)?;
        }
        defs.push(AttrDef { name, size, ty });
    }
    Ok(defs)
}

fn words(defs: &[AttrDef]) -> usize {
    defs.iter().map(|d| d.size).sum()
}

/// Gunzips when the data starts with the gzip magic.
fn decompress(data: Vec<u8>) -> Result<Vec<u8>, String> {
    if data.len() < 2 || data[..2] != GZIP_MAGIC {
        return Ok(data);
    }
    let mut out = Vec::new();
    MultiGzDecoder::new(&data[..])
        .read_to_end(&mut out)
        .map_err(|e| format!("corrupt or truncated gzip stream: {e}"))?;
    Ok(out)
}

/// The particles in file order, and their ids when the file has an `id` attribute.
fn parse(data: &[u8]) -> Result<(ParticleSet, Option<Vec<f64>>), String> {
    let mut cur = Cursor::new(data);
    let magic: [u8; 4] = cur.array("the BGEO magic")?;
    if magic != MAGIC {
        if magic == [0x7f, b'N', b'S', b'J'] {
            return Err("this is Houdini's new (JSON) BGEO format; only classic BGEO v5 is supported (save as .bhclassic)".into());
        }
        return Err(format!("bad magic: expected 'Bgeo', found {magic:02x?}"));
    }
    let version_char = cur.u8("the BGEO version char")?;
    if version_char != b'V' {
        return Err(format!(
            "bad BGEO version char 0x{version_char:02x}, expected 'V'"
        ));
    }
    let what = "the BGEO header";
    let version = cur.i32_be(what)?;
    if version != 5 {
        return Err(format!("unsupported BGEO version {version}, expected 5"));
    }
    let n_points = count(cur.i32_be(what)?, "point count")?;
    let n_prims = count(cur.i32_be(what)?, "primitive count")?;
    let n_point_groups = count(cur.i32_be(what)?, "point group count")?;
    let n_prim_groups = count(cur.i32_be(what)?, "primitive group count")?;
    let n_point_attrib = count(cur.i32_be(what)?, "point attribute count")?;
    let _n_vertex_attrib = count(cur.i32_be(what)?, "vertex attribute count")?;
    let n_prim_attrib = count(cur.i32_be(what)?, "primitive attribute count")?;
    let n_attrib = count(cur.i32_be(what)?, "detail attribute count")?;

    let defs = attr_defs(&mut cur, n_point_attrib, "point")?;
    let record_words = 4 + words(&defs);
    // Word offset of each attribute in a point record.
    let mut offsets = Vec::with_capacity(defs.len());
    let mut off = 4;
    for d in &defs {
        offsets.push(off);
        off += d.size;
    }
    let find = |names: &[&str], ty_ok: &[AttrType], size: usize| -> Result<Option<usize>, String> {
        for name in names {
            if let Some(i) = defs.iter().position(|d| d.name == *name) {
                let d = &defs[i];
                if !ty_ok.contains(&d.ty) || d.size != size {
                    return Err(format!(
                        "point attribute {} is {} with {} components, expected {} with {size}",
                        d.name,
                        d.ty.name(),
                        d.size,
                        ty_ok
                            .iter()
                            .map(|t| t.name())
                            .collect::<Vec<_>>()
                            .join(" or ")
                    ));
                }
                return Ok(Some(offsets[i]));
            }
        }
        Ok(None)
    };
    let floats = [AttrType::Float, AttrType::Vector];
    let vel = find(&["v", "velocity", "vel"], &floats, 3)?;
    let density = find(&["density"], &floats, 1)?;
    let viscosity = find(&["viscosity"], &floats, 1)?;
    let id = find(&["id"], &[AttrType::Int], 1)?;

    cur.ensure(
        n_points,
        record_words * 4,
        &format!("{n_points} point records"),
    )?;
    let records = cur.take(n_points * record_words * 4, "point records")?;
    let word = |rec: &[u8], w: usize| -> [u8; 4] {
        let mut a = [0u8; 4];
        a.copy_from_slice(&rec[w * 4..w * 4 + 4]);
        a
    };
    let fword = |rec: &[u8], w: usize| f32::from_be_bytes(word(rec, w));
    let mut set = ParticleSet {
        positions: Vec::with_capacity(n_points),
        velocities: vel.map(|_| Vec::with_capacity(n_points)),
        density: density.map(|_| Vec::with_capacity(n_points)),
        viscosity: viscosity.map(|_| Vec::with_capacity(n_points)),
    };
    let mut ids = id.map(|_| Vec::with_capacity(n_points));
    for rec in records.chunks_exact(record_words * 4) {
        set.positions
            .push([fword(rec, 0), fword(rec, 1), fword(rec, 2)]);
        if let (Some(o), Some(v)) = (vel, set.velocities.as_mut()) {
            v.push([fword(rec, o), fword(rec, o + 1), fword(rec, o + 2)]);
        }
        if let (Some(o), Some(v)) = (density, set.density.as_mut()) {
            v.push(fword(rec, o));
        }
        if let (Some(o), Some(v)) = (viscosity, set.viscosity.as_mut()) {
            v.push(fword(rec, o));
        }
        if let (Some(o), Some(v)) = (id, ids.as_mut()) {
            v.push(i32::from_be_bytes(word(rec, o)) as f64);
        }
    }

    parse_tail(
        &mut cur,
        n_points,
        n_prims,
        n_prim_attrib,
        n_attrib,
        n_point_groups + n_prim_groups,
    )?;
    Ok((set, ids))
}

/// Walks what follows the points, so that a truncated file is noticed. Files with groups
/// or primitives other than particle systems are accepted without checking the rest,
/// as partio does.
fn parse_tail(
    cur: &mut Cursor<'_>,
    n_points: usize,
    n_prims: usize,
    n_prim_attrib: usize,
    n_attrib: usize,
    n_groups: usize,
) -> Result<(), String> {
    let prim_defs = attr_defs(cur, n_prim_attrib, "primitive")?;
    let prim_words = words(&prim_defs);
    let index_size = if n_points >= 1 << 16 { 4 } else { 2 };
    for p in 0..n_prims {
        let what = format!("primitive {p}");
        let ty = cur.i32_be(&what)?;
        if ty != PARTICLE_SYSTEM {
            return Ok(());
        }
        let n = count(cur.i32_be(&what)?, "primitive vertex count")?;
        cur.ensure(n, index_size, &what)?;
        cur.skip(n * index_size, &what)?;
        cur.ensure(prim_words, 4, &what)?;
        cur.skip(prim_words * 4, &what)?;
    }
    if n_groups > 0 {
        return Ok(());
    }
    let detail_defs = attr_defs(cur, n_attrib, "detail")?;
    let detail_words = words(&detail_defs);
    cur.ensure(detail_words, 4, "detail attribute values")?;
    cur.skip(detail_words * 4, "detail attribute values")?;
    cur.skip(2, "the BGEO end marker (0x00 0xff)")?;
    Ok(())
}

/// Reads a BGEO v5 file, raw or gzipped (detected by content, whatever the extension).
/// Particles are sorted by the `id` attribute when there is one.
pub fn read(path: &Path) -> Result<ParticleSet, FormatError> {
    decode(read_file(path)?, path)
}

/// Reads BGEO bytes (raw or gzipped) already in memory; `path` only names them in errors.
pub fn decode(data: Vec<u8>, path: &Path) -> Result<ParticleSet, FormatError> {
    let data = decompress(data).map_err(|m| FormatError::invalid(path, m))?;
    let (set, ids) = parse(&data).map_err(|m| FormatError::invalid(path, m))?;
    finish_read(path, set, ids)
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

/// The uncompressed BGEO bytes for `set`: point attributes `v` (vector 3) when there are
/// velocities, `density` and `viscosity` (float) when present, and `id` (int, 0..n).
pub fn encode(set: &ParticleSet, out: &mut dyn Write) -> std::io::Result<()> {
    let n = i32::try_from(set.len()).map_err(|_| {
        std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            "too many particles for BGEO",
        )
    })?;
    let mut head = Vec::new();
    head.extend_from_slice(&MAGIC);
    head.push(b'V');
    let n_attrib = 1
        + set.velocities.is_some() as i32
        + set.density.is_some() as i32
        + set.viscosity.is_some() as i32;
    // version, nPoints, nPrims, nPointGroups, nPrimGroups, nPointAttrib, nVertexAttrib,
    // nPrimAttrib, nAttrib
    for v in [5, n, 0, 0, 0, n_attrib, 0, 0, 0] {
        head.extend_from_slice(&i32::to_be_bytes(v));
    }
    if set.velocities.is_some() {
        put_attr(&mut head, "v", 3, 5);
    }
    if set.density.is_some() {
        put_attr(&mut head, "density", 1, 0);
    }
    if set.viscosity.is_some() {
        put_attr(&mut head, "viscosity", 1, 0);
    }
    put_attr(&mut head, "id", 1, 1);
    out.write_all(&head)?;
    let mut rec = Vec::with_capacity(4 * (4 + n_attrib as usize + 2));
    for i in 0..set.len() {
        rec.clear();
        let mut put = |v: f32| rec.extend_from_slice(&v.to_be_bytes());
        set.positions[i].iter().for_each(|&c| put(c));
        put(1.0);
        set.point_attributes(i, &mut put);
        rec.extend_from_slice(&(i as i32).to_be_bytes());
        out.write_all(&rec)?;
    }
    out.write_all(&[0x00, 0xff])
}

/// Writes `set` as BGEO v5, gzipped when `gzip` is true, atomically.
pub fn write(path: &Path, set: &ParticleSet, gzip: bool) -> Result<(), FormatError> {
    check_writable(path, set)?;
    if i32::try_from(set.len()).is_err() {
        return Err(FormatError::invalid(
            path,
            format!("{} particles do not fit BGEO's 32-bit count", set.len()),
        ));
    }
    write_atomically(path, |w| {
        if gzip {
            let mut gz = GzEncoder::new(w, Compression::default());
            encode(set, &mut gz)?;
            gz.finish()?;
            Ok(())
        } else {
            encode(set, w)
        }
    })
}
