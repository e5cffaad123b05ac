//! numpy values as the Python package msgpack-numpy (0.4.x, `msgpack_numpy.encode`) writes
//! them into msgpack, which DeepLagrangianFluids' `create_physics_records.py` uses through
//! `msgpack_numpy.patch()`:
//!
//! - an `ndarray` is a map `{nd: True, type: dtype.str, kind: b'', shape: [...], data: bytes}`,
//!   its bytes in C order (`tobytes()` for other layouts) and in the byte order `type` names;
//!   record dtypes have `kind: b'V'` and a field list as `type`, object arrays `kind: b'O'`
//!   and pickled `data`;
//! - a numpy scalar (`np.int64(3)`, `np.float32(1)`) is `{nd: False, type: dtype.str, data}`.
//!
//! The keys are msgpack bin (`b'nd'`) with `use_bin_type=True`, or str from older writers.
//! Read here: floats `f4`, `f8` and integers `i1`–`i8`, `u1`–`u8`, `b1`, in either byte
//! order. Refused with the dtype named: record and object arrays (the latter would need
//! unpickling), float16, complex, strings, dates.
//!
//! Hand-written over the `rmpv` values the frame dicts are decoded into: the `msgpack-numpy`
//! crate (0.1.5) reads through serde instead, and maps big-endian and unknown dtypes to an
//! `Unsupported` variant that no longer names the dtype.

use rmpv::Value;

/// A numpy dtype as `dtype.str` spells it: byte order, kind, item size (`<f4`, `>i8`, `|u1`).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Dtype {
    pub text: String,
    pub kind: char,
    pub size: usize,
    pub big_endian: bool,
}

impl Dtype {
    /// Parses `dtype.str`; refuses what [`NumpyValue`] cannot convert.
    pub fn parse(text: &str) -> Result<Dtype, String> {
        let mut chars = text.chars();
        let order = chars.next().ok_or("an empty dtype")?;
        let big_endian = match order {
            '<' | '|' => false,
            '>' => true,
            // `dtype.str` always names the order; '=' (native) only comes from hand-written
            // strings and could mean either.
            _ => return Err(format!("dtype `{text}` names no byte order (< > |)")),
        };
        let kind = chars
            .next()
            .ok_or_else(|| format!("dtype `{text}` has no kind"))?;
        let size: usize = chars
            .as_str()
            .parse()
            .map_err(|_| format!("dtype `{text}` has no item size"))?;
        let supported = match kind {
            'f' => matches!(size, 4 | 8),
            'i' | 'u' => matches!(size, 1 | 2 | 4 | 8),
            'b' => size == 1,
            _ => false,
        };
        if !supported {
            let what = match (kind, size) {
                ('f', 2) => "float16",
                ('f', _) => "a float of this size",
                ('c', _) => "complex",
                ('U' | 'S', _) => "a string",
                ('M' | 'm', _) => "a date or time",
                _ => "an unsupported kind",
            };
            return Err(format!(
                "dtype `{text}` ({what}) is not read; f4, f8 and integer dtypes are"
            ));
        }
        Ok(Dtype {
            text: text.to_string(),
            kind,
            size,
            big_endian,
        })
    }

    fn is_integer(&self) -> bool {
        matches!(self.kind, 'i' | 'u' | 'b')
    }
}

/// A decoded msgpack-numpy value: an array (`shape` is `Some`) or a scalar (`None`).
#[derive(Clone, Debug)]
pub struct NumpyValue<'a> {
    pub dtype: Dtype,
    pub shape: Option<Vec<usize>>,
    data: &'a [u8],
}

fn key_text(v: &Value) -> Option<&str> {
    match v {
        Value::String(s) => s.as_str(),
        Value::Binary(b) => std::str::from_utf8(b).ok(),
        _ => None,
    }
}

/// The value under `key` of a msgpack map whose keys are str or bin.
pub fn map_get<'a>(map: &'a [(Value, Value)], key: &str) -> Option<&'a Value> {
    map.iter()
        .find(|(k, _)| key_text(k) == Some(key))
        .map(|(_, v)| v)
}

/// Text from a msgpack str or bin.
pub fn text(v: &Value) -> Option<&str> {
    key_text(v)
}

fn bytes(v: &Value) -> Option<&[u8]> {
    match v {
        Value::Binary(b) => Some(b),
        // `use_bin_type=False` writes bytes as (possibly invalid UTF-8) str.
        Value::String(s) => Some(s.as_bytes()),
        _ => None,
    }
}

impl<'a> NumpyValue<'a> {
    /// Decodes `v`; `Ok(None)` when it is no msgpack-numpy map (a plain msgpack value).
    pub fn decode(v: &'a Value, what: &str) -> Result<Option<NumpyValue<'a>>, String> {
        let Some(map) = v.as_map() else {
            return Ok(None);
        };
        let Some(nd) = map_get(map, "nd") else {
            return Ok(None);
        };
        let is_array = nd
            .as_bool()
            .ok_or_else(|| format!("`{what}`: `nd` is not a boolean"))?;
        let kind = map_get(map, "kind").and_then(bytes).unwrap_or_default();
        let ty = map_get(map, "type").ok_or_else(|| format!("`{what}` has no `type`"))?;
        match kind {
            b"V" => {
                return Err(format!(
                    "`{what}` is a record array (dtype {ty}); expected a plain numeric array"
                ))
            }
            b"O" => {
                return Err(format!(
                    "`{what}` is an object array, which msgpack-numpy pickles; not read"
                ))
            }
            _ => {}
        }
        let ty = text(ty).ok_or_else(|| format!("`{what}` has dtype {ty}, not a dtype string"))?;
        let dtype = Dtype::parse(ty).map_err(|e| format!("`{what}`: {e}"))?;
        let data = map_get(map, "data")
            .and_then(bytes)
            .ok_or_else(|| format!("`{what}` has no `data` bytes"))?;
        let shape = if is_array {
            let dims = map_get(map, "shape")
                .and_then(|s| s.as_array())
                .ok_or_else(|| format!("`{what}` has no `shape`"))?;
            let shape: Vec<usize> = dims
                .iter()
                .map(|d| d.as_u64().and_then(|x| usize::try_from(x).ok()))
                .collect::<Option<_>>()
                .ok_or_else(|| format!("`{what}` has a bad shape {dims:?}"))?;
            Some(shape)
        } else {
            None
        };
        let count = shape.as_ref().map_or(Some(1), |s| {
            s.iter().try_fold(1usize, |acc, &d| acc.checked_mul(d))
        });
        if count.and_then(|c| c.checked_mul(dtype.size)) != Some(data.len()) {
            return Err(format!(
                "`{what}`: {} bytes of data for {} of dtype {}",
                data.len(),
                shape
                    .as_ref()
                    .map_or("a scalar".to_string(), |s| format!("shape {s:?}")),
                dtype.text
            ));
        }
        Ok(Some(NumpyValue { dtype, shape, data }))
    }

    /// Number of elements.
    pub fn len(&self) -> usize {
        self.data.len() / self.dtype.size
    }

    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    fn word(&self, chunk: &[u8]) -> [u8; 8] {
        // Widen to 8 little-endian bytes; sign extension is the caller's.
        let mut w = [0u8; 8];
        if self.dtype.big_endian {
            for (dst, src) in w.iter_mut().zip(chunk.iter().rev()) {
                *dst = *src;
            }
        } else {
            w[..chunk.len()].copy_from_slice(chunk);
        }
        w
    }

    /// The elements as f32 (f8 rounded); integer dtypes are refused.
    pub fn to_f32(&self, what: &str) -> Result<Vec<f32>, String> {
        if self.dtype.kind != 'f' {
            return Err(format!(
                "`{what}` has dtype {}; expected floats (<f4 or <f8)",
                self.dtype.text
            ));
        }
        let d = self.data;
        // One loop per byte order and width: a per-element branch took 0.42 s of CPU against
        // 0.29 s to load a simulation of 200 frames of 10k particles.
        let values = match (self.dtype.size, self.dtype.big_endian) {
            (4, false) => d
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
            (4, true) => d
                .chunks_exact(4)
                .map(|c| f32::from_be_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
            (8, false) => d
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(std::array::from_fn(|k| c[k])) as f32)
                .collect(),
            (8, true) => d
                .chunks_exact(8)
                .map(|c| f64::from_be_bytes(std::array::from_fn(|k| c[k])) as f32)
                .collect(),
            _ => {
                return Err(format!(
                    "`{what}` has dtype {}; expected <f4 or <f8",
                    self.dtype.text
                ))
            }
        };
        Ok(values)
    }

    /// A single integer (a numpy scalar or a one-element array); float dtypes are refused.
    pub fn to_i64(&self, what: &str) -> Result<i64, String> {
        if !self.dtype.is_integer() {
            return Err(format!(
                "`{what}` has dtype {}; expected an integer",
                self.dtype.text
            ));
        }
        if self.len() != 1 {
            return Err(format!(
                "`{what}` holds {} values; expected one",
                self.len()
            ));
        }
        let size = self.dtype.size;
        let w = self.word(self.data);
        let raw = u64::from_le_bytes(w);
        if self.dtype.kind == 'i' {
            // Sign-extend from the item's width.
            let shift = 64 - 8 * size as u32;
            Ok(((raw << shift) as i64) >> shift)
        } else {
            i64::try_from(raw).map_err(|_| format!("`{what}` = {raw} does not fit an i64"))
        }
    }
}

/// An integer from a plain msgpack int or a msgpack-numpy integer scalar or 0-d array.
pub fn integer(v: &Value, what: &str) -> Result<i64, String> {
    if let Some(x) = v.as_i64() {
        return Ok(x);
    }
    match NumpyValue::decode(v, what)? {
        Some(n) => n.to_i64(what),
        None => Err(format!("`{what}` is {v}, not an integer")),
    }
}

/// msgpack-numpy's encoding of a C-order little-endian f32 array.
pub fn encode_f32(data: &[f32], shape: &[usize]) -> Value {
    let bytes: Vec<u8> = data.iter().flat_map(|x| x.to_le_bytes()).collect();
    Value::Map(vec![
        (Value::Binary(b"nd".to_vec()), Value::Boolean(true)),
        (Value::Binary(b"type".to_vec()), Value::from("<f4")),
        (Value::Binary(b"kind".to_vec()), Value::Binary(Vec::new())),
        (
            Value::Binary(b"shape".to_vec()),
            Value::Array(shape.iter().map(|&d| Value::from(d as u64)).collect()),
        ),
        (Value::Binary(b"data".to_vec()), Value::Binary(bytes)),
    ])
}

/// msgpack-numpy's encoding of `np.int64(x)`.
pub fn encode_i64_scalar(x: i64) -> Value {
    Value::Map(vec![
        (Value::Binary(b"nd".to_vec()), Value::Boolean(false)),
        (Value::Binary(b"type".to_vec()), Value::from("<i8")),
        (
            Value::Binary(b"data".to_vec()),
            Value::Binary(x.to_le_bytes().to_vec()),
        ),
    ])
}

#[cfg(test)]
mod tests {
    use super::*;

    fn array(ty: &str, shape: &[u64], data: Vec<u8>) -> Value {
        Value::Map(vec![
            (Value::Binary(b"nd".to_vec()), Value::Boolean(true)),
            (Value::Binary(b"type".to_vec()), Value::from(ty)),
            (Value::Binary(b"kind".to_vec()), Value::Binary(Vec::new())),
            (
                Value::Binary(b"shape".to_vec()),
                Value::Array(shape.iter().map(|&d| Value::from(d)).collect()),
            ),
            (Value::Binary(b"data".to_vec()), Value::Binary(data)),
        ])
    }

    fn scalar(ty: &str, data: Vec<u8>) -> Value {
        Value::Map(vec![
            (Value::from("nd"), Value::Boolean(false)),
            (Value::from("type"), Value::from(ty)),
            (Value::from("data"), Value::Binary(data)),
        ])
    }

    #[test]
    fn floats_in_both_byte_orders_match_std() {
        let xs = [1.5f32, -2.25, 1e-30, f32::MAX];
        let le: Vec<u8> = xs.iter().flat_map(|x| x.to_le_bytes()).collect();
        let be: Vec<u8> = xs.iter().flat_map(|x| x.to_be_bytes()).collect();
        let be8: Vec<u8> = xs.iter().flat_map(|&x| (x as f64).to_be_bytes()).collect();
        for (ty, data) in [("<f4", le), (">f4", be), (">f8", be8)] {
            let v = array(ty, &[2, 2], data);
            let n = NumpyValue::decode(&v, "x").unwrap().unwrap();
            assert_eq!(n.shape, Some(vec![2, 2]));
            assert_eq!(n.to_f32("x").unwrap(), xs, "{ty}");
        }
    }

    #[test]
    fn integer_scalars_of_every_width_and_order() {
        let cases: Vec<(&str, Vec<u8>, i64)> = vec![
            ("<i8", (-7i64).to_le_bytes().to_vec(), -7),
            (">i8", (-7i64).to_be_bytes().to_vec(), -7),
            ("<i4", (-123456i32).to_le_bytes().to_vec(), -123456),
            (">i2", (-2i16).to_be_bytes().to_vec(), -2),
            ("|i1", vec![0xff], -1),
            ("|u1", vec![0xff], 255),
            ("<u2", 65535u16.to_le_bytes().to_vec(), 65535),
            (
                ">u4",
                4_000_000_000u32.to_be_bytes().to_vec(),
                4_000_000_000,
            ),
            ("|b1", vec![1], 1),
        ];
        for (ty, data, want) in cases {
            assert_eq!(integer(&scalar(ty, data), "id").unwrap(), want, "{ty}");
        }
        assert_eq!(integer(&Value::from(42), "id").unwrap(), 42);
        let zero_d = array("<i8", &[], 9i64.to_le_bytes().to_vec());
        assert_eq!(integer(&zero_d, "id").unwrap(), 9);
        let big = scalar("<u8", u64::MAX.to_le_bytes().to_vec());
        assert!(integer(&big, "id").unwrap_err().contains("does not fit"));
    }

    #[test]
    fn refusals_name_the_field_and_dtype() {
        let e = |v: Value| match NumpyValue::decode(&v, "pos") {
            Err(e) => e,
            Ok(Some(n)) => n.to_f32("pos").unwrap_err(),
            Ok(None) => panic!("not recognised"),
        };
        assert!(e(array("<f2", &[1], vec![0, 0])).contains("float16"));
        assert!(e(array("<i4", &[1], vec![0; 4])).contains("expected floats"));
        assert!(e(array("=f4", &[1], vec![0; 4])).contains("byte order"));
        assert!(e(array("<c8", &[1], vec![0; 8])).contains("complex"));
        assert!(e(array("<f4", &[2, 3], vec![0; 20])).contains("20 bytes"));
        let mut record = array("<f4", &[1], vec![0; 4]);
        if let Value::Map(m) = &mut record {
            m[2].1 = Value::Binary(b"V".to_vec());
        }
        assert!(e(record).contains("record array"));
        let mut object = array("|O", &[1], vec![0x80]);
        if let Value::Map(m) = &mut object {
            m[2].1 = Value::Binary(b"O".to_vec());
        }
        assert!(e(object).contains("pickles"));
        assert!(integer(&scalar("<f8", vec![0; 8]), "frame_id")
            .unwrap_err()
            .contains("expected an integer"));
        assert!(integer(&Value::from("x"), "frame_id")
            .unwrap_err()
            .contains("not an integer"));
        assert!(NumpyValue::decode(&Value::from(1.0), "x")
            .unwrap()
            .is_none());
    }

    #[test]
    fn the_encoders_read_back() {
        let v = encode_f32(&[1.0, 2.0, 3.0], &[1, 3]);
        let n = NumpyValue::decode(&v, "x").unwrap().unwrap();
        assert_eq!(n.to_f32("x").unwrap(), [1.0, 2.0, 3.0]);
        assert_eq!(integer(&encode_i64_scalar(-5), "id").unwrap(), -5);
    }
}
