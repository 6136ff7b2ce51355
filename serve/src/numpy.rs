//! openpi's numpy extension to msgpack (`openpi_client.msgpack_numpy`), on `rmpv` values.
//!
//! ```text
//! ndarray  {b"__ndarray__": true, b"data": bin (C order, raw bytes), b"dtype": str (numpy's
//!          dtype.str: "<f4", "<f8", "|u1", ...), b"shape": [int, ...]}
//! scalar   {b"__npgeneric__": true, b"data": the value as a plain msgpack scalar, b"dtype": str}
//! ```
//!
//! The four field names are msgpack *bin* keys (Python `bytes`); every other map key of the
//! protocol is a *str*. Readers here accept either, since other msgpack writers differ.

use rmpv::Value;

/// A decoded numpy array: dtype string, shape and C-order bytes (length checked).
#[derive(Clone, Debug, PartialEq)]
pub struct NdArray {
    pub dtype: String,
    pub shape: Vec<usize>,
    pub data: Vec<u8>,
}

/// Bytes per element of the dtypes this crate reads and writes (numpy's `dtype.str`); `|b1`
/// is bool.
fn itemsize(dtype: &str) -> Option<usize> {
    Some(match dtype {
        "|u1" | "|i1" | "|b1" => 1,
        "<f2" | "<u2" | "<i2" => 2,
        "<f4" | "<u4" | "<i4" => 4,
        "<f8" | "<u8" | "<i8" => 8,
        _ => return None,
    })
}

/// The value under `key` in a msgpack map, whether the key is a str or a bin.
pub fn get<'a>(map: &'a Value, key: &str) -> Option<&'a Value> {
    map.as_map()?.iter().find_map(|(k, v)| match k {
        Value::String(s) if s.as_str() == Some(key) => Some(v),
        Value::Binary(b) if b == key.as_bytes() => Some(v),
        _ => None,
    })
}

/// A map with str keys (the protocol's own maps: observations, replies, metadata).
pub fn str_map(entries: Vec<(&str, Value)>) -> Value {
    Value::Map(
        entries
            .into_iter()
            .map(|(k, v)| (Value::from(k), v))
            .collect(),
    )
}

impl NdArray {
    pub fn from_f64(shape: &[usize], values: &[f64]) -> NdArray {
        assert_eq!(shape.iter().product::<usize>(), values.len());
        NdArray {
            dtype: "<f8".into(),
            shape: shape.to_vec(),
            data: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        }
    }

    pub fn from_f32(shape: &[usize], values: &[f32]) -> NdArray {
        assert_eq!(shape.iter().product::<usize>(), values.len());
        NdArray {
            dtype: "<f4".into(),
            shape: shape.to_vec(),
            data: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        }
    }

    pub fn from_u8(shape: &[usize], values: &[u8]) -> NdArray {
        assert_eq!(shape.iter().product::<usize>(), values.len());
        NdArray {
            dtype: "|u1".into(),
            shape: shape.to_vec(),
            data: values.to_vec(),
        }
    }

    /// The array as openpi packs it.
    pub fn to_value(&self) -> Value {
        Value::Map(vec![
            (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
            (
                Value::Binary(b"data".to_vec()),
                Value::Binary(self.data.clone()),
            ),
            (
                Value::Binary(b"dtype".to_vec()),
                Value::from(self.dtype.as_str()),
            ),
            (
                Value::Binary(b"shape".to_vec()),
                Value::Array(self.shape.iter().map(|&d| Value::from(d as u64)).collect()),
            ),
        ])
    }

    /// `Ok(None)` when `v` is not an encoded ndarray; an error when it claims to be one and is
    /// malformed (unknown dtype, bytes that do not fill the shape).
    pub fn from_value(v: &Value) -> Result<Option<NdArray>, String> {
        if !matches!(get(v, "__ndarray__"), Some(Value::Boolean(true))) {
            return Ok(None);
        }
        let data = match get(v, "data") {
            Some(Value::Binary(b)) => b.clone(),
            _ => return Err("the array has no binary `data`".into()),
        };
        let dtype = match get(v, "dtype") {
            Some(Value::String(s)) => s.as_str().unwrap_or_default().to_string(),
            Some(Value::Binary(b)) => String::from_utf8_lossy(b).into_owned(),
            _ => return Err("the array has no `dtype` string".into()),
        };
        let shape = match get(v, "shape") {
            Some(Value::Array(dims)) => dims
                .iter()
                .map(|d| {
                    d.as_u64()
                        .and_then(|d| usize::try_from(d).ok())
                        .ok_or_else(|| format!("shape entry {d} is not a size"))
                })
                .collect::<Result<Vec<usize>, String>>()?,
            _ => return Err("the array has no `shape` list".into()),
        };
        let size = itemsize(&dtype).ok_or_else(|| format!("dtype `{dtype}` is not supported"))?;
        let n = shape
            .iter()
            .try_fold(1usize, |a, &d| a.checked_mul(d))
            .and_then(|n| n.checked_mul(size))
            .ok_or_else(|| format!("shape {shape:?} overflows"))?;
        if n != data.len() {
            return Err(format!(
                "{} bytes of data do not fill shape {shape:?} of {dtype}",
                data.len()
            ));
        }
        Ok(Some(NdArray { dtype, shape, data }))
    }

    /// The elements as f64, from any float, integer or bool dtype.
    pub fn to_f64(&self) -> Vec<f64> {
        let d = &self.data;
        match self.dtype.as_str() {
            "<f8" => d
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
                .collect(),
            "<f4" => d
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().unwrap()) as f64)
                .collect(),
            "<f2" => d
                .chunks_exact(2)
                .map(|c| f16_to_f64(u16::from_le_bytes([c[0], c[1]])))
                .collect(),
            "<i8" => d
                .chunks_exact(8)
                .map(|c| i64::from_le_bytes(c.try_into().unwrap()) as f64)
                .collect(),
            "<u8" => d
                .chunks_exact(8)
                .map(|c| u64::from_le_bytes(c.try_into().unwrap()) as f64)
                .collect(),
            "<i4" => d
                .chunks_exact(4)
                .map(|c| i32::from_le_bytes(c.try_into().unwrap()) as f64)
                .collect(),
            "<u4" => d
                .chunks_exact(4)
                .map(|c| u32::from_le_bytes(c.try_into().unwrap()) as f64)
                .collect(),
            "<i2" => d
                .chunks_exact(2)
                .map(|c| i16::from_le_bytes([c[0], c[1]]) as f64)
                .collect(),
            "<u2" => d
                .chunks_exact(2)
                .map(|c| u16::from_le_bytes([c[0], c[1]]) as f64)
                .collect(),
            "|i1" => d.iter().map(|&b| b as i8 as f64).collect(),
            _ => d.iter().map(|&b| b as f64).collect(), // |u1, |b1
        }
    }

    pub fn is_float(&self) -> bool {
        matches!(self.dtype.as_str(), "<f2" | "<f4" | "<f8")
    }
}

/// IEEE half to f64 (numpy `<f2`).
fn f16_to_f64(h: u16) -> f64 {
    let sign = if h & 0x8000 != 0 { -1.0 } else { 1.0 };
    let exp = ((h >> 10) & 0x1f) as i32;
    let frac = (h & 0x3ff) as f64;
    sign * match exp {
        0 => frac * 2f64.powi(-24),
        31 if frac == 0.0 => f64::INFINITY,
        31 => f64::NAN,
        e => (1.0 + frac / 1024.0) * 2f64.powi(e - 15),
    }
}

/// Serialises a value (msgpack).
pub fn pack(v: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    rmpv::encode::write_value(&mut out, v).expect("writing to a Vec cannot fail");
    out
}

/// Parses one msgpack value that must span all of `bytes`.
pub fn unpack(bytes: &[u8]) -> Result<Value, String> {
    let mut rd = bytes;
    let v = rmpv::decode::read_value(&mut rd).map_err(|e| format!("not msgpack: {e}"))?;
    if !rd.is_empty() {
        return Err(format!("{} bytes after the msgpack value", rd.len()));
    }
    Ok(v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn arrays_round_trip_and_bad_ones_are_named() {
        let a = NdArray::from_f64(&[2, 3], &[1.0, -2.5, 3.0, 0.0, 1e-9, 7.0]);
        let v = unpack(&pack(&a.to_value())).unwrap();
        let b = NdArray::from_value(&v).unwrap().unwrap();
        assert_eq!(a, b);
        assert_eq!(b.to_f64()[1], -2.5);
        // field names are bin keys, as numpy's packer writes them
        assert!(v
            .as_map()
            .unwrap()
            .iter()
            .all(|(k, _)| matches!(k, Value::Binary(_))));
        assert_eq!(NdArray::from_value(&Value::from(3)).unwrap(), None);
        let mut short = a.clone();
        short.data.pop();
        let e = NdArray::from_value(&short.to_value()).unwrap_err();
        assert!(e.contains("47 bytes") && e.contains("[2, 3]"), "{e}");
        let mut odd = a;
        odd.dtype = "<c16".into();
        let e = NdArray::from_value(&odd.to_value()).unwrap_err();
        assert!(e.contains("<c16"), "{e}");
        assert!(unpack(&[0x92, 0x01]).is_err()); // an array of two holding one
        assert!(unpack(&[0x01, 0x02]).is_err()); // trailing bytes
    }

    #[test]
    fn halves_decode() {
        // 1.0, -2.0, 65504 (max), 2^-24 (smallest subnormal)
        let h = NdArray {
            dtype: "<f2".into(),
            shape: vec![4],
            data: [0x3c00u16, 0xc000, 0x7bff, 0x0001]
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .collect(),
        };
        assert_eq!(h.to_f64(), vec![1.0, -2.0, 65504.0, 2f64.powi(-24)]);
    }
}
