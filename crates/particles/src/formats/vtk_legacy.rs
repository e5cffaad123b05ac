//! Legacy VTK (`.vtk`) particle files as SPlisHSPlasH exports them
//! (InteractiveComputerGraphics/SPlisHSPlasH, `Simulator/Exporter/ParticleExporter_VTK.cpp`),
//! following the legacy format of "The VTK User's Guide", "VTK File Formats".
//!
//! SPlisHSPlasH's layout (binary parts big-endian, each followed by a newline):
//! ```text
//! # vtk DataFile Version 4.1
//! SPlisHSPlasH particle data
//! BINARY
//! DATASET UNSTRUCTURED_GRID
//! POINTS n float            (3n floats; `double` when built with USE_DOUBLE)
//! CELLS n 2n                (n pairs of u32: 1, particle index)
//! CELL_TYPES n              (n i32, all 1 = VTK_VERTEX)
//! POINT_DATA n
//! SCALARS id unsigned_int 1
//! LOOKUP_TABLE id_table     (n u32)
//! FIELD FieldData k
//! velocity 3 n float        (k arrays: name components tuples type, then the data)
//! density 1 n float
//! ```
//! The reader also takes ASCII files, `double` data, ids stored as a FIELD array, and the
//! other legacy attribute sections (VECTORS, NORMALS, CELL_DATA, ...) of UNSTRUCTURED_GRID
//! and POLYDATA files, including VTK 5 `OFFSETS`/`CONNECTIVITY` cells and METADATA
//! blocks. Particles are sorted by `id` when present, since SPlisHSPlasH reorders them.

use std::io::Write;
use std::path::Path;

use super::cursor::{capped_capacity, show, Cursor};
use super::{check_writable, finish_read, read_file, write_atomically};
use crate::{FormatError, ParticleSet};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Ty {
    U8,
    I8,
    U16,
    I16,
    U32,
    I32,
    U64,
    I64,
    F32,
    F64,
}

impl Ty {
    fn parse(s: &str) -> Result<Self, String> {
        Ok(match s.to_ascii_lowercase().as_str() {
            "unsigned_char" => Ty::U8,
            "char" => Ty::I8,
            "unsigned_short" => Ty::U16,
            "short" => Ty::I16,
            "unsigned_int" => Ty::U32,
            "int" | "vtkidtype" => Ty::I32,
            "unsigned_long" | "vtktypeuint64" => Ty::U64,
            "long" | "vtktypeint64" => Ty::I64,
            "float" => Ty::F32,
            "double" => Ty::F64,
            other => {
                return Err(format!(
                    "unsupported VTK data type '{}'",
                    show(other.as_bytes())
                ))
            }
        })
    }

    fn size(self) -> usize {
        match self {
            Ty::U8 | Ty::I8 => 1,
            Ty::U16 | Ty::I16 => 2,
            Ty::U32 | Ty::I32 | Ty::F32 => 4,
            Ty::U64 | Ty::I64 | Ty::F64 => 8,
        }
    }
}

const SPLISHSPLASH_TITLE: &str = "SPlisHSPlasH particle data";

struct Reader<'a> {
    cur: Cursor<'a>,
    binary: bool,
}

impl<'a> Reader<'a> {
    /// The next non-blank line as words; `None` at the end of the file.
    fn line(&mut self) -> Result<Option<Vec<&'a str>>, String> {
        loop {
            // Blank lines and the newline after binary blocks come first.
            while matches!(self.cur.peek(), Some(b'\n' | b'\r' | b' ' | b'\t')) {
                self.cur.skip(1, "whitespace")?;
            }
            let at = self.cur.pos();
            let Some(raw) = self.cur.line("a keyword line")? else {
                return Ok(None);
            };
            let text = std::str::from_utf8(raw).map_err(|_| {
                format!("expected a keyword line at offset {at}, found binary data")
            })?;
            let words: Vec<&str> = text.split_ascii_whitespace().collect();
            if !words.is_empty() {
                return Ok(Some(words));
            }
        }
    }

    fn values(&mut self, ty: Ty, count: usize, what: &str) -> Result<Vec<f64>, String> {
        if self.binary {
            self.cur.ensure(count, ty.size(), what)?;
            let bytes = self.cur.take(count * ty.size(), what)?;
            let out = bytes
                .chunks_exact(ty.size())
                .map(|c| {
                    let mut a = [0u8; 8];
                    a[..c.len()].copy_from_slice(c);
                    let [b0, b1, b2, b3, b4, b5, b6, b7] = a;
                    match ty {
                        Ty::U8 => b0 as f64,
                        Ty::I8 => b0 as i8 as f64,
                        Ty::U16 => u16::from_be_bytes([b0, b1]) as f64,
                        Ty::I16 => i16::from_be_bytes([b0, b1]) as f64,
                        Ty::U32 => u32::from_be_bytes([b0, b1, b2, b3]) as f64,
                        Ty::I32 => i32::from_be_bytes([b0, b1, b2, b3]) as f64,
                        Ty::F32 => f32::from_be_bytes([b0, b1, b2, b3]) as f64,
                        Ty::U64 => u64::from_be_bytes(a) as f64,
                        Ty::I64 => i64::from_be_bytes(a) as f64,
                        Ty::F64 => f64::from_be_bytes([b0, b1, b2, b3, b4, b5, b6, b7]),
                    }
                })
                .collect();
            return Ok(out);
        }
        let mut out = Vec::with_capacity(capped_capacity(count, self.cur.remaining(), 2));
        for k in 0..count {
            let tok = self
                .cur
                .token()
                .ok_or_else(|| format!("truncated: {what} has {k} of {count} values"))?;
            let v = std::str::from_utf8(tok)
                .ok()
                .and_then(|s| parse_ascii_number(s, ty))
                .ok_or_else(|| format!("bad number '{}' in {what}", show(tok)))?;
            out.push(v);
        }
        Ok(out)
    }

    /// Whether the next non-blank text starts with `word` (ASCII case ignored). Never
    /// fails, so it is safe to call where binary data may follow.
    fn next_is(&self, word: &str) -> bool {
        let rest = self.cur.rest();
        let start = rest
            .iter()
            .position(|b| !b.is_ascii_whitespace())
            .unwrap_or(rest.len());
        let rest = &rest[start..];
        rest.len() > word.len()
            && rest[..word.len()].eq_ignore_ascii_case(word.as_bytes())
            && rest[word.len()].is_ascii_whitespace()
    }

    /// Skips a METADATA block (VTK 5): lines up to the next blank line.
    fn skip_metadata(&mut self) -> Result<(), String> {
        loop {
            match self.cur.line("a METADATA line")? {
                None => return Ok(()),
                Some(l) if l.iter().all(|b| b.is_ascii_whitespace()) => return Ok(()),
                Some(_) => {}
            }
        }
    }
}

fn parse_ascii_number(s: &str, ty: Ty) -> Option<f64> {
    match ty {
        Ty::F32 | Ty::F64 => {
            let lower = s.to_ascii_lowercase();
            // VTK writes non-finite values as nan / inf; keep them so validation names them.
            match lower.as_str() {
                "nan" | "-nan" => Some(f64::NAN),
                "inf" | "infinity" => Some(f64::INFINITY),
                "-inf" | "-infinity" => Some(f64::NEG_INFINITY),
                _ => s.parse().ok(),
            }
        }
        _ => s.parse::<i64>().ok().map(|i| i as f64),
    }
}

fn parse_usize(s: &str, what: &str) -> Result<usize, String> {
    s.parse()
        .map_err(|_| format!("bad {what} '{}'", show(s.as_bytes())))
}

/// A named per-point array: components and values (tuple-major).
struct Array {
    name: String,
    comps: usize,
    values: Vec<f64>,
}

fn parse(data: &[u8]) -> Result<(ParticleSet, Option<Vec<f64>>), String> {
    let mut r = Reader {
        cur: Cursor::new(data),
        binary: false,
    };
    let first = r.cur.line("the VTK header line")?.unwrap_or_default();
    if !first.starts_with(b"# vtk DataFile Version") {
        return Err(format!(
            "bad magic: expected '# vtk DataFile Version', found '{}'",
            show(first)
        ));
    }
    let title = r
        .cur
        .line("the VTK title line")?
        .ok_or("truncated: no title line")?;
    // SPlisHSPlasH exports (and ours) always end with ids and a FIELD block, so for them
    // a file that stops at a section boundary is known to be truncated.
    let splishsplash = title == SPLISHSPLASH_TITLE.as_bytes();
    let mut seen_field = false;
    let mut seen_cell_types = false;
    let enc = r.line()?.ok_or("truncated: no ASCII/BINARY line")?;
    r.binary = match enc.as_slice() {
        [e] if e.eq_ignore_ascii_case("binary") => true,
        [e] if e.eq_ignore_ascii_case("ascii") => false,
        _ => {
            return Err(format!(
                "expected ASCII or BINARY, found '{}'",
                enc.join(" ")
            ))
        }
    };
    let ds = r.line()?.ok_or("truncated: no DATASET line")?;
    match ds.as_slice() {
        [d, t]
            if d.eq_ignore_ascii_case("dataset")
                && (t.eq_ignore_ascii_case("unstructured_grid")
                    || t.eq_ignore_ascii_case("polydata")) => {}
        _ => {
            return Err(format!(
                "unsupported dataset '{}' (expected DATASET UNSTRUCTURED_GRID or POLYDATA)",
                ds.join(" ")
            ))
        }
    }

    let mut points: Option<Vec<f64>> = None;
    let mut point_arrays: Vec<Array> = Vec::new();
    // Which attribute section we are in: Some(true) point data, Some(false) cell data.
    let mut section: Option<(bool, usize)> = None;
    while let Some(words) = r.line()? {
        let key = words[0].to_ascii_uppercase();
        let line = words.join(" ");
        match key.as_str() {
            "POINTS" => {
                let [_, n, ty] = words.as_slice() else {
                    return Err(format!("malformed line '{line}'"));
                };
                let n = parse_usize(n, "point count")?;
                let ty = Ty::parse(ty)?;
                let what = format!("POINTS ({n} points)");
                if r.binary {
                    r.cur.ensure(n, 3 * ty.size(), &what)?;
                }
                points = Some(r.values(ty, n.saturating_mul(3), &what)?);
            }
            "CELLS" | "VERTICES" | "LINES" | "POLYGONS" | "TRIANGLE_STRIPS" => {
                let [_, a, b] = words.as_slice() else {
                    return Err(format!("malformed line '{line}'"));
                };
                let n_a = parse_usize(a, "cell count")?;
                let n_b = parse_usize(b, "cell size")?;
                // VTK 5 writes OFFSETS and CONNECTIVITY arrays instead of one int list.
                if r.next_is("offsets") {
                    for (part, count) in [("OFFSETS", n_a), ("CONNECTIVITY", n_b)] {
                        let w = r
                            .line()?
                            .ok_or_else(|| format!("truncated: no {part} line"))?;
                        if !w[0].eq_ignore_ascii_case(part) || w.len() != 2 {
                            return Err(format!("expected '{part} type', found '{}'", w.join(" ")));
                        }
                        r.values(Ty::parse(w[1])?, count, &format!("{key} {part}"))?;
                    }
                } else {
                    r.values(Ty::I32, n_b, &format!("{key} ({n_a} cells)"))?;
                }
            }
            "CELL_TYPES" => {
                let [_, n] = words.as_slice() else {
                    return Err(format!("malformed line '{line}'"));
                };
                let n = parse_usize(n, "cell type count")?;
                r.values(Ty::I32, n, "CELL_TYPES")?;
                seen_cell_types = true;
            }
            "POINT_DATA" | "CELL_DATA" => {
                let [_, n] = words.as_slice() else {
                    return Err(format!("malformed line '{line}'"));
                };
                section = Some((key == "POINT_DATA", parse_usize(n, "data count")?));
            }
            "METADATA" => r.skip_metadata()?,
            "SCALARS"
            | "VECTORS"
            | "NORMALS"
            | "TENSORS"
            | "TEXTURE_COORDINATES"
            | "COLOR_SCALARS"
            | "LOOKUP_TABLE"
            | "FIELD" => {
                // FIELD data may also belong to the whole dataset (VTK writes TIME there).
                let (is_point, n) = match section {
                    Some(s) => s,
                    None if key == "FIELD" => (false, 0),
                    None => return Err(format!("'{line}' outside POINT_DATA or CELL_DATA")),
                };
                seen_field |= key == "FIELD";
                let arrays = read_attribute(&mut r, &words, n)?;
                if is_point {
                    point_arrays.extend(arrays);
                }
            }
            _ => return Err(format!("unknown VTK section '{}'", show(line.as_bytes()))),
        }
    }

    let points = points.ok_or("missing field: no POINTS section")?;
    if splishsplash {
        let has_id = point_arrays.iter().any(|a| a.name == "id");
        if !(seen_cell_types && has_id && seen_field) {
            return Err(
                "truncated: a SPlisHSPlasH particle file must have CELL_TYPES, an id array and FIELD data"
                    .into(),
            );
        }
    }
    let n = points.len() / 3;
    let positions: Vec<[f32; 3]> = points
        .chunks_exact(3)
        .map(|p| [p[0] as f32, p[1] as f32, p[2] as f32])
        .collect();
    let get = |names: &[&str], comps: usize| -> Result<Option<&Array>, String> {
        for name in names {
            if let Some(a) = point_arrays.iter().find(|a| a.name == *name) {
                if a.comps != comps {
                    return Err(format!(
                        "point array {} has {} components, expected {comps}",
                        a.name, a.comps
                    ));
                }
                if a.values.len() != n * comps {
                    return Err(format!(
                        "count mismatch: point array {} has {} tuples for {n} points",
                        a.name,
                        a.values.len() / comps.max(1)
                    ));
                }
                return Ok(Some(a));
            }
        }
        Ok(None)
    };
    let scalars = |a: &Array| a.values.iter().map(|&v| v as f32).collect::<Vec<_>>();
    let set = ParticleSet {
        positions,
        velocities: get(&["velocity", "v", "vel"], 3)?.map(|a| {
            a.values
                .chunks_exact(3)
                .map(|v| [v[0] as f32, v[1] as f32, v[2] as f32])
                .collect()
        }),
        density: get(&["density"], 1)?.map(scalars),
        viscosity: get(&["viscosity"], 1)?.map(scalars),
    };
    let ids = get(&["id"], 1)?.map(|a| a.values.clone());
    Ok((set, ids))
}

/// Reads one attribute section entry (everything but FIELD yields at most one array).
fn read_attribute(r: &mut Reader<'_>, words: &[&str], n: usize) -> Result<Vec<Array>, String> {
    let key = words[0].to_ascii_uppercase();
    let line = words.join(" ");
    let malformed = || format!("malformed line '{line}'");
    let one = |name: &str, comps: usize, values: Vec<f64>| {
        vec![Array {
            name: name.to_string(),
            comps,
            values,
        }]
    };
    let tuples = |comps: usize| {
        n.checked_mul(comps)
            .ok_or_else(|| format!("count too large in '{line}'"))
    };
    match key.as_str() {
        "SCALARS" => {
            let (name, ty, comps) = match words {
                [_, name, ty] => (name, ty, 1),
                [_, name, ty, c] => (name, ty, parse_usize(c, "component count")?),
                _ => return Err(malformed()),
            };
            let ty = Ty::parse(ty)?;
            if !(1..=4).contains(&comps) {
                return Err(format!(
                    "SCALARS {name} has {comps} components (1 to 4 allowed)"
                ));
            }
            // A LOOKUP_TABLE line normally follows; it names the table only.
            if r.next_is("lookup_table") {
                let w = r.line()?.unwrap_or_default();
                if w.len() != 2 {
                    return Err(format!("malformed line '{}'", w.join(" ")));
                }
            }
            let values = r.values(ty, tuples(comps)?, &format!("SCALARS {name}"))?;
            Ok(one(name, comps, values))
        }
        "VECTORS" | "NORMALS" | "TENSORS" => {
            let [_, name, ty] = words else {
                return Err(malformed());
            };
            let comps = if key == "TENSORS" { 9 } else { 3 };
            let values = r.values(Ty::parse(ty)?, tuples(comps)?, &format!("{key} {name}"))?;
            Ok(one(name, comps, values))
        }
        "TEXTURE_COORDINATES" => {
            let [_, name, dim, ty] = words else {
                return Err(malformed());
            };
            let dim = parse_usize(dim, "dimension")?;
            let values = r.values(Ty::parse(ty)?, tuples(dim)?, &format!("{key} {name}"))?;
            Ok(one(name, dim, values))
        }
        "COLOR_SCALARS" => {
            let [_, name, comps] = words else {
                return Err(malformed());
            };
            let comps = parse_usize(comps, "component count")?;
            let ty = if r.binary { Ty::U8 } else { Ty::F32 };
            let values = r.values(ty, tuples(comps)?, &format!("{key} {name}"))?;
            Ok(one(name, comps, values))
        }
        "LOOKUP_TABLE" => {
            let [_, _name, size] = words else {
                return Err(malformed());
            };
            let size = parse_usize(size, "table size")?;
            let ty = if r.binary { Ty::U8 } else { Ty::F32 };
            r.values(
                ty,
                size.checked_mul(4).ok_or_else(malformed)?,
                "LOOKUP_TABLE",
            )?;
            Ok(Vec::new())
        }
        "FIELD" => {
            let [_, _name, k] = words else {
                return Err(malformed());
            };
            let k = parse_usize(k, "array count")?;
            let mut out = Vec::new();
            let mut read = 0;
            while read < k {
                let w = r.line()?.ok_or_else(|| {
                    format!("truncated: FIELD declares {k} arrays but the file ends after {read}")
                })?;
                if w[0].eq_ignore_ascii_case("metadata") {
                    r.skip_metadata()?;
                    continue;
                }
                read += 1;
                if w.len() == 1 && w[0] == "NULL_ARRAY" {
                    continue;
                }
                let [name, comps, count, ty] = w.as_slice() else {
                    return Err(format!("malformed FIELD array line '{}'", w.join(" ")));
                };
                let comps = parse_usize(comps, "component count")?;
                let count = parse_usize(count, "tuple count")?;
                let total = comps
                    .checked_mul(count)
                    .ok_or_else(|| format!("count too large in FIELD array {name}"))?;
                let values = r.values(Ty::parse(ty)?, total, &format!("FIELD array {name}"))?;
                out.push(Array {
                    name: name.to_string(),
                    comps,
                    values,
                });
            }
            Ok(out)
        }
        _ => Err(malformed()),
    }
}

/// Reads a legacy VTK particle file; particles are sorted by `id` when present.
pub fn read(path: &Path) -> Result<ParticleSet, FormatError> {
    decode(&read_file(path)?, path)
}

/// Reads legacy VTK bytes already in memory; `path` only names them in errors.
pub fn decode(data: &[u8], path: &Path) -> Result<ParticleSet, FormatError> {
    let (set, ids) = parse(data).map_err(|m| FormatError::invalid(path, m))?;
    finish_read(path, set, ids)
}

/// The bytes of SPlisHSPlasH's binary legacy layout for `set` (float data, ids 0..n).
pub fn encode(set: &ParticleSet, out: &mut dyn Write) -> std::io::Result<()> {
    let n = set.len();
    let be = |vals: &mut dyn Iterator<Item = f32>| -> Vec<u8> {
        vals.flat_map(|v| v.to_be_bytes()).collect()
    };
    out.write_all(
        format!(
            "# vtk DataFile Version 4.1\n{SPLISHSPLASH_TITLE}\nBINARY\nDATASET UNSTRUCTURED_GRID\n"
        )
        .as_bytes(),
    )?;
    writeln!(out, "POINTS {n} float")?;
    out.write_all(&be(&mut set.positions.iter().flatten().copied()))?;
    write!(out, "\nCELLS {n} {}\n", 2 * n)?;
    let cells: Vec<u8> = (0..n as u32)
        .flat_map(|i| [1u32.to_be_bytes(), i.to_be_bytes()])
        .flatten()
        .collect();
    out.write_all(&cells)?;
    write!(out, "\nCELL_TYPES {n}\n")?;
    let types: Vec<u8> = (0..n).flat_map(|_| 1i32.to_be_bytes()).collect();
    out.write_all(&types)?;
    write!(
        out,
        "\nPOINT_DATA {n}\nSCALARS id unsigned_int 1\nLOOKUP_TABLE id_table\n"
    )?;
    let ids: Vec<u8> = (0..n as u32).flat_map(|i| i.to_be_bytes()).collect();
    out.write_all(&ids)?;
    let k = set.velocities.is_some() as usize
        + set.density.is_some() as usize
        + set.viscosity.is_some() as usize;
    write!(out, "\nFIELD FieldData {k}\n")?;
    if let Some(v) = &set.velocities {
        writeln!(out, "velocity 3 {n} float")?;
        out.write_all(&be(&mut v.iter().flatten().copied()))?;
        out.write_all(b"\n")?;
    }
    for (name, vals) in [("density", &set.density), ("viscosity", &set.viscosity)] {
        if let Some(vals) = vals {
            writeln!(out, "{name} 1 {n} float")?;
            out.write_all(&be(&mut vals.iter().copied()))?;
            out.write_all(b"\n")?;
        }
    }
    Ok(())
}

/// Writes `set` in SPlisHSPlasH's legacy binary VTK layout, atomically.
pub fn write(path: &Path, set: &ParticleSet) -> Result<(), FormatError> {
    check_writable(path, set)?;
    if u32::try_from(set.len()).is_err() {
        return Err(FormatError::invalid(
            path,
            "too many particles for 32-bit VTK ids",
        ));
    }
    write_atomically(path, |w| encode(set, w))
}
