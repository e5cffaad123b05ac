//! VTK XML UnstructuredGrid (`.vtu`) particle frames and ParaView `.pvd` collections,
//! following "VTK File Formats" (XML formats, UnstructuredGrid and Collection files) in
//! the VTK User's Guide / docs.vtk.org.
//!
//! We write one `VTK_VERTEX` cell (type 1) per particle, `Points` as Float32 x y z and
//! PointData arrays `velocity` (3 components), `density` and `viscosity` when present.
//! All arrays are stored as raw appended data (`<AppendedData encoding="raw">_...`),
//! little-endian, each block preceded by a UInt64 byte count (`header_type="UInt64"`):
//! compact and exact, and read by VTK/ParaView as is.
//!
//! The XML is written and read by hand rather than with vtkio: vtkio 0.7 exists only as a
//! release candidate and its XML reader unwraps on malformed input, while ours must return
//! errors. The reader handles what this module writes, plus `format="ascii"` arrays and
//! UInt32 headers; inline base64 and compressed files are reported as unsupported.

use std::io::Write;
use std::path::Path;

use super::cursor::show;
use super::{check_writable, finish_read, read_file, write_atomically};
use crate::{FormatError, ParticleSet};

// ---------------------------------------------------------------------------------------
// Writing

/// One appended data block.
struct Block<'a> {
    ty: &'static str,
    name: &'a str,
    comps: usize,
    bytes: Vec<u8>,
}

fn f32_bytes(it: impl Iterator<Item = f32>) -> Vec<u8> {
    it.flat_map(f32::to_le_bytes).collect()
}

/// The bytes of a `.vtu` file for `set`.
pub fn encode(set: &ParticleSet, out: &mut dyn Write) -> std::io::Result<()> {
    let n = set.len();
    let mut point_data = Vec::new();
    if let Some(v) = &set.velocities {
        point_data.push(Block {
            ty: "Float32",
            name: "velocity",
            comps: 3,
            bytes: f32_bytes(v.iter().flatten().copied()),
        });
    }
    if let Some(d) = &set.density {
        point_data.push(Block {
            ty: "Float32",
            name: "density",
            comps: 1,
            bytes: f32_bytes(d.iter().copied()),
        });
    }
    if let Some(m) = &set.viscosity {
        point_data.push(Block {
            ty: "Float32",
            name: "viscosity",
            comps: 1,
            bytes: f32_bytes(m.iter().copied()),
        });
    }
    let points = Block {
        ty: "Float32",
        name: "Points",
        comps: 3,
        bytes: f32_bytes(set.positions.iter().flatten().copied()),
    };
    let cells = [
        Block {
            ty: "Int64",
            name: "connectivity",
            comps: 1,
            bytes: (0..n as i64).flat_map(i64::to_le_bytes).collect(),
        },
        Block {
            ty: "Int64",
            name: "offsets",
            comps: 1,
            bytes: (1..=n as i64).flat_map(i64::to_le_bytes).collect(),
        },
        Block {
            ty: "UInt8",
            name: "types",
            comps: 1,
            bytes: vec![1u8; n],
        },
    ];

    let mut offset = 0usize;
    let mut xml = String::new();
    let mut array = |xml: &mut String, b: &Block, indent: &str| {
        xml.push_str(&format!(
            "{indent}<DataArray type=\"{}\" Name=\"{}\" NumberOfComponents=\"{}\" format=\"appended\" offset=\"{offset}\"/>\n",
            b.ty, b.name, b.comps
        ));
        offset += 8 + b.bytes.len();
    };
    xml.push_str("<?xml version=\"1.0\"?>\n");
    xml.push_str("<VTKFile type=\"UnstructuredGrid\" version=\"1.0\" byte_order=\"LittleEndian\" header_type=\"UInt64\">\n");
    xml.push_str("  <UnstructuredGrid>\n");
    xml.push_str(&format!(
        "    <Piece NumberOfPoints=\"{n}\" NumberOfCells=\"{n}\">\n"
    ));
    let mut pd_attrs = String::new();
    if set.density.is_some() {
        pd_attrs.push_str(" Scalars=\"density\"");
    }
    if set.velocities.is_some() {
        pd_attrs.push_str(" Vectors=\"velocity\"");
    }
    xml.push_str(&format!("      <PointData{pd_attrs}>\n"));
    for b in &point_data {
        array(&mut xml, b, "        ");
    }
    xml.push_str("      </PointData>\n      <CellData>\n      </CellData>\n      <Points>\n");
    array(&mut xml, &points, "        ");
    xml.push_str("      </Points>\n      <Cells>\n");
    for b in &cells {
        array(&mut xml, b, "        ");
    }
    xml.push_str("      </Cells>\n    </Piece>\n  </UnstructuredGrid>\n");
    xml.push_str("  <AppendedData encoding=\"raw\">\n   _");
    out.write_all(xml.as_bytes())?;
    for b in point_data.iter().chain([&points]).chain(&cells) {
        out.write_all(&(b.bytes.len() as u64).to_le_bytes())?;
        out.write_all(&b.bytes)?;
    }
    out.write_all(b"\n  </AppendedData>\n</VTKFile>\n")
}

/// Writes `set` as a `.vtu` file, atomically.
pub fn write(path: &Path, set: &ParticleSet) -> Result<(), FormatError> {
    check_writable(path, set)?;
    write_atomically(path, |w| encode(set, w))
}

fn escape_attr(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&apos;"),
            c => out.push(c),
        }
    }
    out
}

/// Writes a ParaView collection (`.pvd`) listing `(time, file)` entries, the files given
/// relative to the `.pvd`'s folder, atomically.
pub fn write_pvd<'a>(
    path: &Path,
    entries: impl IntoIterator<Item = (f64, &'a str)>,
) -> Result<(), FormatError> {
    let mut xml = String::from(
        "<?xml version=\"1.0\"?>\n<VTKFile type=\"Collection\" version=\"0.1\" byte_order=\"LittleEndian\">\n  <Collection>\n",
    );
    for (time, file) in entries {
        if !time.is_finite() {
            return Err(FormatError::invalid(
                path,
                format!("timestep {time} of {file} is not finite"),
            ));
        }
        xml.push_str(&format!(
            "    <DataSet timestep=\"{time:?}\" group=\"\" part=\"0\" file=\"{}\"/>\n",
            escape_attr(file)
        ));
    }
    xml.push_str("  </Collection>\n</VTKFile>\n");
    write_atomically(path, |w| w.write_all(xml.as_bytes()))
}

// ---------------------------------------------------------------------------------------
// A minimal XML tag scanner: enough for VTK's files, never panics.

#[derive(Debug)]
enum Event<'a> {
    Start {
        name: &'a str,
        attrs: Vec<(&'a str, String)>,
        empty: bool,
    },
    End(&'a str),
    Text(&'a str),
}

struct Scanner<'a> {
    s: &'a str,
    pos: usize,
}

impl<'a> Scanner<'a> {
    fn next(&mut self) -> Result<Option<Event<'a>>, String> {
        let rest = loop {
            let rest = &self.s[self.pos..];
            if rest.is_empty() {
                return Ok(None);
            }
            if !rest.starts_with('<') {
                let end = rest.find('<').unwrap_or(rest.len());
                self.pos += end;
                return Ok(Some(Event::Text(&rest[..end])));
            }
            // Skip declarations, comments and doctypes (a loop, not recursion, so that
            // many of them cannot overflow the stack).
            let skipped = [("<?", "?>"), ("<!--", "-->"), ("<!", ">")]
                .into_iter()
                .find(|(open, _)| rest.starts_with(open));
            let Some((open, close)) = skipped else {
                break rest;
            };
            let end = rest.find(close).ok_or_else(|| {
                format!("truncated: unterminated '{open}' at offset {}", self.pos)
            })?;
            self.pos += end + close.len();
        };
        let end = find_tag_end(rest)
            .ok_or_else(|| format!("truncated: unterminated tag at offset {}", self.pos))?;
        let tag = &rest[1..end];
        self.pos += end + 1;
        if let Some(name) = tag.strip_prefix('/') {
            return Ok(Some(Event::End(name.trim())));
        }
        let (tag, empty) = match tag.strip_suffix('/') {
            Some(t) => (t, true),
            None => (tag, false),
        };
        let name_end = tag
            .find(|c: char| c.is_ascii_whitespace())
            .unwrap_or(tag.len());
        let name = &tag[..name_end];
        if name.is_empty() {
            return Err(format!("malformed XML tag '<{}>'", show(tag.as_bytes())));
        }
        Ok(Some(Event::Start {
            name,
            attrs: parse_attrs(&tag[name_end..])?,
            empty,
        }))
    }
}

/// The index of the `>` closing a tag that starts at 0, skipping quoted values.
fn find_tag_end(s: &str) -> Option<usize> {
    let mut quote = None;
    for (i, c) in s.char_indices() {
        match (quote, c) {
            (None, '"' | '\'') => quote = Some(c),
            (Some(q), c) if c == q => quote = None,
            (None, '>') => return Some(i),
            _ => {}
        }
    }
    None
}

fn parse_attrs(mut s: &str) -> Result<Vec<(&str, String)>, String> {
    let mut out = Vec::new();
    loop {
        s = s.trim_start();
        if s.is_empty() {
            return Ok(out);
        }
        let eq = s
            .find('=')
            .ok_or_else(|| format!("malformed XML attribute '{}'", show(s.as_bytes())))?;
        let key = s[..eq].trim();
        let after = s[eq + 1..].trim_start();
        let q = after
            .chars()
            .next()
            .filter(|c| *c == '"' || *c == '\'')
            .ok_or_else(|| format!("unquoted XML attribute {key}"))?;
        let close = after[1..]
            .find(q)
            .ok_or_else(|| format!("unterminated XML attribute {key}"))?;
        out.push((key, unescape(&after[1..1 + close])));
        s = &after[close + 2..];
    }
}

fn unescape(s: &str) -> String {
    s.replace("&lt;", "<")
        .replace("&gt;", ">")
        .replace("&quot;", "\"")
        .replace("&apos;", "'")
        .replace("&amp;", "&")
}

fn attr<'b>(attrs: &'b [(&str, String)], key: &str) -> Option<&'b str> {
    attrs
        .iter()
        .find(|(k, _)| *k == key)
        .map(|(_, v)| v.as_str())
}

// ---------------------------------------------------------------------------------------
// Reading

#[derive(Clone, Copy, Debug)]
enum Ty {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    I64,
    U64,
    F32,
    F64,
}

impl Ty {
    fn parse(s: &str) -> Result<Self, String> {
        Ok(match s {
            "Int8" => Ty::I8,
            "UInt8" => Ty::U8,
            "Int16" => Ty::I16,
            "UInt16" => Ty::U16,
            "Int32" => Ty::I32,
            "UInt32" => Ty::U32,
            "Int64" => Ty::I64,
            "UInt64" => Ty::U64,
            "Float32" => Ty::F32,
            "Float64" => Ty::F64,
            other => {
                return Err(format!(
                    "unsupported DataArray type '{}'",
                    show(other.as_bytes())
                ))
            }
        })
    }

    fn size(self) -> usize {
        match self {
            Ty::I8 | Ty::U8 => 1,
            Ty::I16 | Ty::U16 => 2,
            Ty::I32 | Ty::U32 | Ty::F32 => 4,
            Ty::I64 | Ty::U64 | Ty::F64 => 8,
        }
    }

    fn decode(self, c: &[u8], le: bool) -> f64 {
        let mut a = [0u8; 8];
        a[..c.len()].copy_from_slice(c);
        if !le {
            a[..c.len()].reverse();
        }
        let [b0, b1, b2, b3, ..] = a;
        match self {
            Ty::I8 => b0 as i8 as f64,
            Ty::U8 => b0 as f64,
            Ty::I16 => i16::from_le_bytes([b0, b1]) as f64,
            Ty::U16 => u16::from_le_bytes([b0, b1]) as f64,
            Ty::I32 => i32::from_le_bytes([b0, b1, b2, b3]) as f64,
            Ty::U32 => u32::from_le_bytes([b0, b1, b2, b3]) as f64,
            Ty::F32 => f32::from_le_bytes([b0, b1, b2, b3]) as f64,
            Ty::I64 => i64::from_le_bytes(a) as f64,
            Ty::U64 => u64::from_le_bytes(a) as f64,
            Ty::F64 => f64::from_le_bytes(a),
        }
    }
}

/// A DataArray found in the XML, with where its values are.
struct ArrayRef {
    parent: String,
    name: String,
    ty: Ty,
    comps: usize,
    source: Source,
}

enum Source {
    Ascii(String),
    Appended(usize),
}

struct Layout {
    le: bool,
    header64: bool,
    /// The VTKFile's compressor, which applies to binary (not ascii) arrays.
    compressor: Option<String>,
}

fn decode_array(
    a: &ArrayRef,
    appended: Option<&[u8]>,
    layout: &Layout,
) -> Result<Vec<f64>, String> {
    match &a.source {
        Source::Ascii(text) => {
            let mut out = Vec::new();
            for tok in text.split_ascii_whitespace() {
                let v = match a.ty {
                    Ty::F32 | Ty::F64 => match tok.to_ascii_lowercase().as_str() {
                        "nan" | "-nan" => f64::NAN,
                        "inf" | "infinity" => f64::INFINITY,
                        "-inf" | "-infinity" => f64::NEG_INFINITY,
                        _ => tok.parse().ok().ok_or_else(|| {
                            format!(
                                "bad number '{}' in DataArray {}",
                                show(tok.as_bytes()),
                                a.name
                            )
                        })?,
                    },
                    _ => tok.parse::<i64>().map(|i| i as f64).map_err(|_| {
                        format!(
                            "bad integer '{}' in DataArray {}",
                            show(tok.as_bytes()),
                            a.name
                        )
                    })?,
                };
                out.push(v);
            }
            Ok(out)
        }
        Source::Appended(offset) => {
            if let Some(c) = &layout.compressor {
                return Err(format!(
                    "DataArray {} is compressed ({c}); only uncompressed appended data is supported",
                    a.name
                ));
            }
            let data = appended.ok_or_else(|| {
                format!(
                    "missing field: DataArray {} is appended but there is no AppendedData",
                    a.name
                )
            })?;
            let hsize = if layout.header64 { 8 } else { 4 };
            let truncated = || {
                format!(
                    "truncated: appended data of DataArray {} (offset {offset})",
                    a.name
                )
            };
            let head = offset
                .checked_add(hsize)
                .and_then(|end| data.get(*offset..end))
                .ok_or_else(truncated)?;
            let nbytes = Ty::U64.decode(head, layout.le) as u64;
            let nbytes = usize::try_from(nbytes).map_err(|_| truncated())?;
            let start = offset + hsize;
            let body = start
                .checked_add(nbytes)
                .and_then(|end| data.get(start..end))
                .ok_or_else(truncated)?;
            if nbytes % a.ty.size() != 0 {
                return Err(format!(
                    "DataArray {} has {nbytes} bytes, not a whole number of values",
                    a.name
                ));
            }
            Ok(body
                .chunks_exact(a.ty.size())
                .map(|c| a.ty.decode(c, layout.le))
                .collect())
        }
    }
}

fn find(hay: &[u8], needle: &[u8]) -> Option<usize> {
    hay.windows(needle.len()).position(|w| w == needle)
}

fn parse(data: &[u8]) -> Result<ParticleSet, String> {
    // Split off raw appended data: everything after the '_' following <AppendedData ...>.
    let (xml_bytes, appended) = match find(data, b"<AppendedData") {
        Some(at) => {
            let tag_end = data[at..]
                .iter()
                .position(|&b| b == b'>')
                .map(|i| at + i)
                .ok_or("truncated: unterminated AppendedData tag")?;
            let tag = std::str::from_utf8(&data[at + 1..tag_end])
                .map_err(|_| "AppendedData tag is not text")?;
            let encoding = parse_attrs(tag.trim_start_matches("AppendedData"))?
                .into_iter()
                .find(|(k, _)| *k == "encoding")
                .map(|(_, v)| v);
            if encoding.as_deref() != Some("raw") {
                return Err(format!(
                    "unsupported AppendedData encoding {:?} (only raw is supported)",
                    encoding.unwrap_or_default()
                ));
            }
            let underscore = data[tag_end + 1..]
                .iter()
                .position(|&b| !b.is_ascii_whitespace())
                .map(|i| tag_end + 1 + i)
                .filter(|&i| data[i] == b'_')
                .ok_or("missing field: AppendedData does not start with '_'")?;
            let end = data
                .iter()
                .rposition(|b| !b.is_ascii_whitespace())
                .map_or(0, |i| i + 1);
            if !data[..end].ends_with(b"</VTKFile>") {
                return Err("truncated: the file does not end with </VTKFile>".into());
            }
            (&data[..at], Some(&data[underscore + 1..]))
        }
        None => (data, None),
    };
    let xml = std::str::from_utf8(xml_bytes).map_err(|_| "the XML part is not UTF-8 text")?;

    let mut sc = Scanner { s: xml, pos: 0 };
    let mut stack: Vec<&str> = Vec::new();
    let mut layout = Layout {
        le: true,
        header64: false,
        compressor: None,
    };
    let mut saw_file = false;
    let mut n_points: Option<usize> = None;
    let mut arrays: Vec<ArrayRef> = Vec::new();
    // The DataArray whose ascii text we are collecting.
    let mut open_array: Option<ArrayRef> = None;
    while let Some(ev) = sc.next()? {
        match ev {
            Event::Start { name, attrs, empty } => {
                match name {
                    "VTKFile" => {
                        saw_file = true;
                        if attr(&attrs, "type") != Some("UnstructuredGrid") {
                            return Err(format!(
                                "VTKFile type is {:?}, expected UnstructuredGrid",
                                attr(&attrs, "type").unwrap_or("missing")
                            ));
                        }
                        layout.compressor = attr(&attrs, "compressor")
                            .filter(|c| !c.is_empty())
                            .map(str::to_string);
                        layout.le = match attr(&attrs, "byte_order") {
                            None | Some("LittleEndian") => true,
                            Some("BigEndian") => false,
                            Some(o) => return Err(format!("unknown byte_order {o:?}")),
                        };
                        layout.header64 = match attr(&attrs, "header_type") {
                            None | Some("UInt32") => false,
                            Some("UInt64") => true,
                            Some(h) => return Err(format!("unknown header_type {h:?}")),
                        };
                    }
                    "Piece" => {
                        if n_points.is_some() {
                            return Err("files with more than one Piece are not supported".into());
                        }
                        let n = attr(&attrs, "NumberOfPoints")
                            .ok_or("missing field: Piece NumberOfPoints")?;
                        n_points = Some(
                            n.trim()
                                .parse()
                                .map_err(|_| format!("bad NumberOfPoints {n:?}"))?,
                        );
                    }
                    "DataArray" => {
                        let parent = stack.last().copied().unwrap_or_default().to_string();
                        let arr_name = attr(&attrs, "Name").unwrap_or_default().to_string();
                        let ty = Ty::parse(attr(&attrs, "type").unwrap_or("missing"))?;
                        let comps = match attr(&attrs, "NumberOfComponents") {
                            None => 1,
                            Some(c) => c
                                .trim()
                                .parse()
                                .map_err(|_| format!("bad NumberOfComponents {c:?}"))?,
                        };
                        let source = match attr(&attrs, "format") {
                            Some("appended") => {
                                let off = attr(&attrs, "offset").ok_or_else(|| {
                                    format!("missing field: offset of DataArray {arr_name}")
                                })?;
                                Source::Appended(
                                    off.trim()
                                        .parse()
                                        .map_err(|_| format!("bad offset {off:?}"))?,
                                )
                            }
                            Some("ascii") => Source::Ascii(String::new()),
                            f => {
                                return Err(format!(
                                    "DataArray {arr_name} has format {:?}; only appended raw and ascii are supported",
                                    f.unwrap_or("missing")
                                ))
                            }
                        };
                        let a = ArrayRef {
                            parent,
                            name: arr_name,
                            ty,
                            comps,
                            source,
                        };
                        if empty {
                            arrays.push(a);
                        } else {
                            open_array = Some(a);
                        }
                    }
                    _ => {}
                }
                if !empty {
                    stack.push(name);
                }
            }
            Event::End(name) => {
                if stack.pop() != Some(name) {
                    return Err(format!("mismatched XML end tag </{name}>"));
                }
                if name == "DataArray" {
                    if let Some(a) = open_array.take() {
                        arrays.push(a);
                    }
                }
            }
            // Only the DataArray's own text: VTK nests InformationKey elements in it.
            Event::Text(t) if stack.last() == Some(&"DataArray") => {
                if let Some(ArrayRef {
                    source: Source::Ascii(buf),
                    ..
                }) = open_array.as_mut()
                {
                    buf.push_str(t);
                    buf.push(' ');
                }
            }
            Event::Text(_) => {}
        }
    }
    if !saw_file {
        return Err("bad magic: no VTKFile element".into());
    }
    // With appended data, the XML part ends inside VTKFile; otherwise it must be closed.
    if appended.is_none() && !stack.is_empty() {
        return Err(format!("truncated: XML ends inside <{}>", stack.join("><")));
    }
    let n = n_points.ok_or("missing field: no Piece element")?;
    let get = |parent: &str, names: &[&str], comps: usize| -> Result<Option<Vec<f64>>, String> {
        let found = arrays
            .iter()
            .find(|a| a.parent == parent && (names.is_empty() || names.contains(&a.name.as_str())));
        let Some(a) = found else {
            return Ok(None);
        };
        if a.comps != comps {
            return Err(format!(
                "DataArray {} has {} components, expected {comps}",
                a.name, a.comps
            ));
        }
        let v = decode_array(a, appended, &layout)?;
        if v.len() != n * comps {
            return Err(format!(
                "count mismatch: DataArray {} has {} values for {n} points × {comps}",
                a.name,
                v.len()
            ));
        }
        Ok(Some(v))
    };
    let to3 = |v: Vec<f64>| -> Vec<[f32; 3]> {
        v.chunks_exact(3)
            .map(|c| [c[0] as f32, c[1] as f32, c[2] as f32])
            .collect()
    };
    let to1 = |v: Vec<f64>| -> Vec<f32> { v.into_iter().map(|x| x as f32).collect() };
    let positions = get("Points", &[], 3)?.ok_or("missing field: no Points DataArray")?;
    Ok(ParticleSet {
        positions: to3(positions),
        velocities: get("PointData", &["velocity", "v", "vel"], 3)?.map(to3),
        density: get("PointData", &["density"], 1)?.map(to1),
        viscosity: get("PointData", &["viscosity"], 1)?.map(to1),
    })
}

/// Reads a `.vtu` file as written by [`write()`] (or ascii `.vtu` files of one Piece).
pub fn read(path: &Path) -> Result<ParticleSet, FormatError> {
    decode(&read_file(path)?, path)
}

/// Reads `.vtu` bytes already in memory; `path` only names them in errors.
pub fn decode(data: &[u8], path: &Path) -> Result<ParticleSet, FormatError> {
    let set = parse(data).map_err(|m| FormatError::invalid(path, m))?;
    finish_read(path, set, None)
}

/// Reads the `(timestep, file)` entries of a `.pvd` collection, in file order.
pub fn read_pvd(path: &Path) -> Result<Vec<(f64, String)>, FormatError> {
    let data = read_file(path)?;
    let inner = || -> Result<Vec<(f64, String)>, String> {
        let xml = std::str::from_utf8(&data).map_err(|_| "not UTF-8 text")?;
        let mut sc = Scanner { s: xml, pos: 0 };
        let mut out = Vec::new();
        let mut saw_collection = false;
        let mut depth = 0i64;
        while let Some(ev) = sc.next()? {
            match ev {
                Event::Start { name, attrs, empty } => {
                    if name == "Collection" {
                        saw_collection = true;
                    }
                    if name == "DataSet" {
                        let t = attr(&attrs, "timestep").unwrap_or("0");
                        let t: f64 = t
                            .trim()
                            .parse()
                            .map_err(|_| format!("bad timestep {t:?}"))?;
                        let file = attr(&attrs, "file").ok_or("missing field: DataSet file")?;
                        out.push((t, file.to_string()));
                    }
                    if !empty {
                        depth += 1;
                    }
                }
                Event::End(_) => depth -= 1,
                Event::Text(_) => {}
            }
        }
        if !saw_collection {
            return Err("missing field: no Collection element".into());
        }
        if depth != 0 {
            return Err("truncated: unclosed XML elements".into());
        }
        Ok(out)
    };
    inner().map_err(|m| FormatError::invalid(path, m))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scanner_handles_quotes_comments_and_entities() {
        let xml = "<?xml version=\"1.0\"?><!-- a > b --><A k='x>y' j=\"&amp;&lt;\"/>text</B>";
        let mut sc = Scanner { s: xml, pos: 0 };
        match sc.next().unwrap().unwrap() {
            Event::Start { name, attrs, empty } => {
                assert_eq!(name, "A");
                assert!(empty);
                assert_eq!(attr(&attrs, "k"), Some("x>y"));
                assert_eq!(attr(&attrs, "j"), Some("&<"));
            }
            e => panic!("{e:?}"),
        }
        assert!(matches!(sc.next().unwrap(), Some(Event::Text("text"))));
        assert!(matches!(sc.next().unwrap(), Some(Event::End("B"))));
        assert!(sc.next().unwrap().is_none());
        let mut sc = Scanner {
            s: "<A k=\"x",
            pos: 0,
        };
        assert!(sc.next().is_err());
    }

    #[test]
    fn ascii_vtu_is_read() {
        let xml = r#"<?xml version="1.0"?>
<VTKFile type="UnstructuredGrid" version="0.1" byte_order="LittleEndian">
  <UnstructuredGrid><Piece NumberOfPoints="2" NumberOfCells="0">
    <PointData><DataArray type="Float64" Name="density" format="ascii">1000 1001.5</DataArray></PointData>
    <Points><DataArray type="Float32" NumberOfComponents="3" format="ascii">
      0 1 2
      3 4 5
    </DataArray></Points>
  </Piece></UnstructuredGrid>
</VTKFile>"#;
        let set = parse(xml.as_bytes()).unwrap();
        assert_eq!(set.positions, vec![[0.0, 1.0, 2.0], [3.0, 4.0, 5.0]]);
        assert_eq!(set.density, Some(vec![1000.0, 1001.5]));
        assert_eq!(set.velocities, None);
    }

    #[test]
    fn pvd_escapes_names() {
        assert_eq!(escape_attr("a&b\"<"), "a&amp;b&quot;&lt;");
        assert_eq!(unescape(&escape_attr("a&lt;b&\"'")), "a&lt;b&\"'");
    }
}
