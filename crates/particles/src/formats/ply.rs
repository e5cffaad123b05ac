//! PLY particle files (Greg Turk's PLY format as documented by Paul Bourke, "PLY - Polygon
//! File Format"): reads `ascii`, `binary_little_endian` and `binary_big_endian` files;
//! writes binary little-endian with float32 properties.
//!
//! Particles are the `vertex` element: `x y z`, optionally `vx vy vz` (or
//! `velocity_x velocity_y velocity_z`), `density` and `viscosity`, of any scalar type.
//! Other vertex properties (scalar or list) and other elements (faces, ...) are skipped.
//!
//! Hand-written: the PLY crate the field used (ply-rs) is unmaintained (no release since 2020).

use std::io::{self, Write};
use std::path::Path;

use super::cursor::{capped_capacity, show, Cursor};
use super::{check_writable, finish_read, read_file, write_atomically};
use crate::{FormatError, ParticleSet};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Scalar {
    fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "char" | "int8" => Scalar::I8,
            "uchar" | "uint8" => Scalar::U8,
            "short" | "int16" => Scalar::I16,
            "ushort" | "uint16" => Scalar::U16,
            "int" | "int32" => Scalar::I32,
            "uint" | "uint32" => Scalar::U32,
            "float" | "float32" => Scalar::F32,
            "double" | "float64" => Scalar::F64,
            _ => return None,
        })
    }

    fn size(self) -> usize {
        match self {
            Scalar::I8 | Scalar::U8 => 1,
            Scalar::I16 | Scalar::U16 => 2,
            Scalar::I32 | Scalar::U32 | Scalar::F32 => 4,
            Scalar::F64 => 8,
        }
    }

    fn is_integer(self) -> bool {
        !matches!(self, Scalar::F32 | Scalar::F64)
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Encoding {
    Ascii,
    LittleEndian,
    BigEndian,
}

#[derive(Debug)]
enum Kind {
    Scalar(Scalar),
    List { count: Scalar, item: Scalar },
}

#[derive(Debug)]
struct Property {
    name: String,
    kind: Kind,
}

#[derive(Debug)]
struct Element {
    name: String,
    count: usize,
    props: Vec<Property>,
}

impl Element {
    /// Bytes per row in binary files when every property is a scalar.
    fn fixed_row_size(&self) -> Option<usize> {
        self.props
            .iter()
            .map(|p| match p.kind {
                Kind::Scalar(s) => Some(s.size()),
                Kind::List { .. } => None,
            })
            .sum()
    }
}

struct Header {
    encoding: Encoding,
    elements: Vec<Element>,
}

fn parse_header(cur: &mut Cursor<'_>) -> Result<Header, String> {
    let first = cur.line("the PLY magic line")?.unwrap_or_default();
    if first != b"ply" {
        return Err(format!(
            "bad magic: a PLY file starts with the line 'ply', found '{}'",
            show(first)
        ));
    }
    let mut encoding = None;
    let mut elements: Vec<Element> = Vec::new();
    loop {
        let line_no_offset = cur.pos();
        let Some(raw) = cur.line("a PLY header line")? else {
            return Err("truncated: the PLY header has no end_header line".into());
        };
        let line = std::str::from_utf8(raw)
            .map_err(|_| format!("PLY header line at offset {line_no_offset} is not text"))?;
        let mut words = line.split_ascii_whitespace();
        let Some(keyword) = words.next() else {
            continue;
        };
        let rest: Vec<&str> = words.collect();
        match keyword {
            "comment" | "obj_info" => {}
            "format" => {
                encoding = Some(match rest.as_slice() {
                    ["ascii", _] => Encoding::Ascii,
                    ["binary_little_endian", _] => Encoding::LittleEndian,
                    ["binary_big_endian", _] => Encoding::BigEndian,
                    _ => return Err(format!("unsupported PLY format line '{line}'")),
                });
            }
            "element" => {
                let [name, count] = rest.as_slice() else {
                    return Err(format!("malformed PLY element line '{line}'"));
                };
                let count: usize = count
                    .parse()
                    .map_err(|_| format!("bad element count in PLY line '{line}'"))?;
                elements.push(Element {
                    name: name.to_string(),
                    count,
                    props: Vec::new(),
                });
            }
            "property" => {
                let Some(element) = elements.last_mut() else {
                    return Err(format!("PLY property before any element: '{line}'"));
                };
                let type_of = |s: &str| {
                    Scalar::parse(s).ok_or_else(|| format!("unknown PLY type '{s}' in '{line}'"))
                };
                let prop = match rest.as_slice() {
                    ["list", count, item, name] => {
                        let count = type_of(count)?;
                        if !count.is_integer() {
                            return Err(format!(
                                "PLY list count type must be an integer: '{line}'"
                            ));
                        }
                        Property {
                            name: name.to_string(),
                            kind: Kind::List {
                                count,
                                item: type_of(item)?,
                            },
                        }
                    }
                    [ty, name] => Property {
                        name: name.to_string(),
                        kind: Kind::Scalar(type_of(ty)?),
                    },
                    _ => return Err(format!("malformed PLY property line '{line}'")),
                };
                element.props.push(prop);
            }
            "end_header" => break,
            other => {
                return Err(format!(
                    "unknown PLY header keyword '{}'",
                    show(other.as_bytes())
                ))
            }
        }
    }
    let encoding = encoding.ok_or("missing field: the PLY header has no format line")?;
    Ok(Header { encoding, elements })
}

/// Names the value being read in an error message; called only on failure (one name per
/// value, formatted up front, cost more than reading a binary file).
type What<'a> = &'a dyn Fn() -> String;

/// Reads one scalar value.
fn read_value(cur: &mut Cursor<'_>, enc: Encoding, ty: Scalar, what: What) -> Result<f64, String> {
    if enc == Encoding::Ascii {
        let tok = cur
            .token()
            .ok_or_else(|| format!("truncated: missing value for {}", what()))?;
        let s = std::str::from_utf8(tok)
            .map_err(|_| format!("bad number '{}' for {}", show(tok), what()))?;
        let v: f64 = if ty.is_integer() {
            s.parse::<i64>()
                .map(|i| i as f64)
                .map_err(|_| format!("bad integer '{}' for {}", show(tok), what()))?
        } else {
            s.parse::<f64>()
                .map_err(|_| format!("bad number '{}' for {}", show(tok), what()))?
        };
        return Ok(v);
    }
    let bytes = cur.take_for(ty.size(), what)?;
    let le = enc == Encoding::LittleEndian;
    macro_rules! num {
        ($t:ty) => {{
            let mut a = [0u8; std::mem::size_of::<$t>()];
            a.copy_from_slice(bytes);
            (if le {
                <$t>::from_le_bytes(a)
            } else {
                <$t>::from_be_bytes(a)
            }) as f64
        }};
    }
    Ok(match ty {
        Scalar::I8 => num!(i8),
        Scalar::U8 => num!(u8),
        Scalar::I16 => num!(i16),
        Scalar::U16 => num!(u16),
        Scalar::I32 => num!(i32),
        Scalar::U32 => num!(u32),
        Scalar::F32 => num!(f32),
        Scalar::F64 => num!(f64),
    })
}

/// Reads a list's item count.
fn read_count(
    cur: &mut Cursor<'_>,
    enc: Encoding,
    ty: Scalar,
    what: What,
) -> Result<usize, String> {
    let v = read_value(cur, enc, ty, what)?;
    if v < 0.0 || v.fract() != 0.0 || v > u32::MAX as f64 {
        return Err(format!("bad list length {v} for {}", what()));
    }
    Ok(v as usize)
}

/// Skips one row of an element we do not use.
fn skip_row(cur: &mut Cursor<'_>, enc: Encoding, el: &Element, row: usize) -> Result<(), String> {
    for p in &el.props {
        let what = || format!("property {} of {} {row}", p.name, el.name);
        match p.kind {
            Kind::Scalar(ty) => {
                if enc == Encoding::Ascii {
                    read_value(cur, enc, ty, &what)?;
                } else {
                    cur.take_for(ty.size(), what)?;
                }
            }
            Kind::List { count, item } => {
                let n = read_count(cur, enc, count, &what)?;
                if enc == Encoding::Ascii {
                    for _ in 0..n {
                        read_value(cur, enc, item, &what)?;
                    }
                } else {
                    cur.ensure_for(n, item.size(), what)?;
                    cur.take_for(n * item.size(), what)?;
                }
            }
        }
    }
    Ok(())
}

/// Where a vertex property goes in the particle set.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Slot {
    X,
    Y,
    Z,
    Vx,
    Vy,
    Vz,
    Density,
    Viscosity,
}

const SLOTS: usize = 8;

fn slot_of(name: &str) -> Option<Slot> {
    Some(match name {
        "x" => Slot::X,
        "y" => Slot::Y,
        "z" => Slot::Z,
        "vx" | "velocity_x" => Slot::Vx,
        "vy" | "velocity_y" => Slot::Vy,
        "vz" | "velocity_z" => Slot::Vz,
        "density" => Slot::Density,
        "viscosity" => Slot::Viscosity,
        _ => return None,
    })
}

fn parse(data: &[u8]) -> Result<ParticleSet, String> {
    let mut cur = Cursor::new(data);
    let header = parse_header(&mut cur)?;
    let enc = header.encoding;
    let mut vertex_seen = false;
    let mut set = ParticleSet::default();
    for el in &header.elements {
        if el.name != "vertex" {
            if el.props.is_empty() {
                // Rows without properties hold no bytes: nothing to skip, however many the
                // header claims (looping over 4·10¹⁰ empty rows was a fuzzer-found hang).
                continue;
            }
            // Skip quickly when rows have a fixed size.
            match (enc, el.fixed_row_size()) {
                (Encoding::Ascii, _) | (_, None) => {
                    for row in 0..el.count {
                        skip_row(&mut cur, enc, el, row)?;
                    }
                }
                (_, Some(size)) => {
                    let what = format!("element {} ({} rows)", el.name, el.count);
                    cur.ensure(el.count, size, &what)?;
                    cur.skip(el.count * size, &what)?;
                }
            }
            continue;
        }
        if vertex_seen {
            return Err("the PLY file has two vertex elements".into());
        }
        vertex_seen = true;
        set = read_vertices(&mut cur, enc, el)?;
    }
    if !vertex_seen {
        return Err("missing field: the PLY file has no vertex element".into());
    }
    Ok(set)
}

fn read_vertices(cur: &mut Cursor<'_>, enc: Encoding, el: &Element) -> Result<ParticleSet, String> {
    // Map properties to slots; the first property of a name wins.
    let mut slots: Vec<Option<Slot>> = Vec::with_capacity(el.props.len());
    let mut present = [false; SLOTS];
    for p in &el.props {
        let slot = slot_of(&p.name).filter(|s| !present[*s as usize]);
        if let Some(s) = slot {
            if let Kind::List { .. } = p.kind {
                return Err(format!(
                    "vertex property {} is a list, expected a scalar",
                    p.name
                ));
            }
            present[s as usize] = true;
        }
        slots.push(slot);
    }
    for (s, name) in [(Slot::X, "x"), (Slot::Y, "y"), (Slot::Z, "z")] {
        if !present[s as usize] {
            return Err(format!("missing field: vertex property {name}"));
        }
    }
    let vel = [Slot::Vx, Slot::Vy, Slot::Vz].map(|s| present[s as usize]);
    if vel.iter().any(|&b| b) && !vel.iter().all(|&b| b) {
        return Err("missing field: the vertex element has some but not all of vx vy vz".into());
    }
    let has_vel = vel[0];
    let has_density = present[Slot::Density as usize];
    let has_viscosity = present[Slot::Viscosity as usize];

    let n = el.count;
    let min_row = match enc {
        Encoding::Ascii => 2 * el.props.len(),
        _ => el
            .props
            .iter()
            .map(|p| match p.kind {
                Kind::Scalar(s) => s.size(),
                Kind::List { count, .. } => count.size(),
            })
            .sum(),
    };
    if enc != Encoding::Ascii {
        cur.ensure(n, min_row, &format!("{n} vertices"))?;
    }
    let cap = capped_capacity(n, cur.remaining(), min_row);
    let mut positions = Vec::with_capacity(cap);
    let mut velocities = Vec::with_capacity(if has_vel { cap } else { 0 });
    let mut density = Vec::with_capacity(if has_density { cap } else { 0 });
    let mut viscosity = Vec::with_capacity(if has_viscosity { cap } else { 0 });
    let mut row = [0f64; SLOTS];
    for i in 0..n {
        for (p, slot) in el.props.iter().zip(&slots) {
            match (&p.kind, slot) {
                (Kind::Scalar(ty), Some(s)) => {
                    row[*s as usize] = read_value(cur, enc, *ty, &|| {
                        format!("property {} of vertex {i}", p.name)
                    })?;
                }
                (Kind::Scalar(ty), None) => {
                    if enc == Encoding::Ascii {
                        read_value(cur, enc, *ty, &|| {
                            format!("property {} of vertex {i}", p.name)
                        })?;
                    } else {
                        cur.take_for(ty.size(), || format!("property {} of vertex {i}", p.name))?;
                    }
                }
                (Kind::List { count, item }, _) => {
                    let what = || format!("list property {} of vertex {i}", p.name);
                    let len = read_count(cur, enc, *count, &what)?;
                    if enc == Encoding::Ascii {
                        for _ in 0..len {
                            read_value(cur, enc, *item, &what)?;
                        }
                    } else {
                        cur.ensure_for(len, item.size(), what)?;
                        cur.take_for(len * item.size(), what)?;
                    }
                }
            }
        }
        let f = |s: Slot| row[s as usize] as f32;
        positions.push([f(Slot::X), f(Slot::Y), f(Slot::Z)]);
        if has_vel {
            velocities.push([f(Slot::Vx), f(Slot::Vy), f(Slot::Vz)]);
        }
        if has_density {
            density.push(f(Slot::Density));
        }
        if has_viscosity {
            viscosity.push(f(Slot::Viscosity));
        }
    }
    Ok(ParticleSet {
        positions,
        velocities: has_vel.then_some(velocities),
        density: has_density.then_some(density),
        viscosity: has_viscosity.then_some(viscosity),
    })
}

/// Reads a PLY file (ASCII or binary, either byte order).
pub fn read(path: &Path) -> Result<ParticleSet, FormatError> {
    decode(&read_file(path)?, path)
}

/// Reads PLY bytes already in memory; `path` only names them in errors.
pub fn decode(data: &[u8], path: &Path) -> Result<ParticleSet, FormatError> {
    let set = parse(data).map_err(|m| FormatError::invalid(path, m))?;
    finish_read(path, set, None)
}

/// The bytes of a binary little-endian PLY file for `set` (float32 properties; velocity,
/// density and viscosity only when present).
pub fn encode(set: &ParticleSet, out: &mut dyn Write) -> io::Result<()> {
    let mut header =
        String::from("ply\nformat binary_little_endian 1.0\ncomment rivulet particles\n");
    header.push_str(&format!("element vertex {}\n", set.len()));
    let mut names = vec!["x", "y", "z"];
    if set.velocities.is_some() {
        names.extend(["vx", "vy", "vz"]);
    }
    if set.density.is_some() {
        names.push("density");
    }
    if set.viscosity.is_some() {
        names.push("viscosity");
    }
    for name in &names {
        header.push_str(&format!("property float {name}\n"));
    }
    header.push_str("end_header\n");
    out.write_all(header.as_bytes())?;
    let mut row: Vec<u8> = Vec::with_capacity(names.len() * 4);
    for i in 0..set.len() {
        row.clear();
        let mut put = |v: f32| row.extend_from_slice(&v.to_le_bytes());
        set.positions[i].iter().for_each(|&c| put(c));
        set.point_attributes(i, &mut put);
        out.write_all(&row)?;
    }
    Ok(())
}

/// Writes `set` as binary little-endian PLY, atomically.
pub fn write(path: &Path, set: &ParticleSet) -> Result<(), FormatError> {
    check_writable(path, set)?;
    write_atomically(path, |w| encode(set, w))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_types_and_lists() {
        let data = b"ply\r\nformat ascii 1.0\r\nelement vertex 1\r\nproperty float32 x\r\nproperty float64 y\r\nproperty int z\r\nproperty list uchar int idx\r\nend_header\r\n1.5 2.5 3 2 7 8\r\n";
        let set = parse(data).unwrap();
        assert_eq!(set.positions, vec![[1.5, 2.5, 3.0]]);
    }

    #[test]
    fn float_list_count_is_rejected() {
        let data =
            b"ply\nformat ascii 1.0\nelement vertex 0\nproperty list float int idx\nend_header\n";
        assert!(parse(data).unwrap_err().contains("integer"));
    }

    #[test]
    fn partial_velocity_is_rejected() {
        let data = b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nproperty float vx\nend_header\n1 2 3 4\n";
        assert!(parse(data).unwrap_err().contains("vx vy vz"));
    }

    #[test]
    fn huge_count_does_not_allocate() {
        let data = b"ply\nformat binary_little_endian 1.0\nelement vertex 4000000000000\nproperty float x\nproperty float y\nproperty float z\nend_header\n";
        assert!(parse(data).unwrap_err().contains("truncated"));
        let data = b"ply\nformat ascii 1.0\nelement vertex 4000000000000\nproperty float x\nproperty float y\nproperty float z\nend_header\n1 2 3\n";
        assert!(parse(data).unwrap_err().contains("truncated"));
    }
}
