//! A reader for NumPy `.npy` files (format versions 1–3), in C or Fortran order.
//!
//! The reference preprocessing writes its velodyne clouds with `fortran_order: True` and its
//! images in C order (spec §1.1), so both orders are honoured; the result is always C order.

use std::path::Path;

use crate::DataError;

/// An n-dimensional array read from a `.npy` file, always in C (row-major) order.
#[derive(Debug, Clone, PartialEq)]
pub struct NpyArray<T> {
    /// The shape, outermost axis first (the file's `shape` tuple).
    pub shape: Vec<usize>,
    /// The elements in C order: the last axis varies fastest.
    pub data: Vec<T>,
}

/// An element type a `.npy` file can hold: its dtype kind and size, and its decoding.
pub trait NpyElement: Copy + Default {
    /// The dtype kind character: `f` float, `u` unsigned, `i` signed.
    const KIND: char;
    /// Bytes per element.
    const SIZE: usize;
    /// Decodes one element from `SIZE` little-endian bytes.
    fn from_le(bytes: &[u8]) -> Self;
}

macro_rules! npy_element {
    ($t:ty, $kind:expr) => {
        impl NpyElement for $t {
            const KIND: char = $kind;
            const SIZE: usize = std::mem::size_of::<$t>();
            fn from_le(bytes: &[u8]) -> Self {
                <$t>::from_le_bytes(bytes.try_into().expect("slice of SIZE bytes"))
            }
        }
    };
}
npy_element!(f32, 'f');
npy_element!(f64, 'f');
npy_element!(u8, 'u');
npy_element!(i32, 'i');
npy_element!(i64, 'i');

impl<T: NpyElement> NpyArray<T> {
    /// Reads a `.npy` file; the dtype must be exactly `T` (either byte order).
    pub fn read(path: impl AsRef<Path>) -> Result<Self, DataError> {
        let path = path.as_ref();
        let bytes = std::fs::read(path).map_err(|e| DataError::io(path, e))?;
        Self::parse(&bytes).map_err(|reason| DataError::npy(path, reason))
    }

    /// Parses the bytes of a `.npy` file; the error is a reason without the path.
    pub fn parse(bytes: &[u8]) -> Result<Self, String> {
        const MAGIC: &[u8] = b"\x93NUMPY";
        if bytes.len() < 10 || &bytes[..6] != MAGIC {
            return Err("not an npy file (bad magic)".into());
        }
        let major = bytes[6];
        let (header_len, header_start) = match major {
            1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
            2 | 3 => {
                if bytes.len() < 12 {
                    return Err("truncated header".into());
                }
                (u32::from_le_bytes(bytes[8..12].try_into().unwrap()) as usize, 12)
            }
            v => return Err(format!("unsupported npy format version {v}")),
        };
        let data_start = header_start + header_len;
        let header = bytes
            .get(header_start..data_start)
            .ok_or_else(|| "truncated header".to_string())
            .and_then(|h| std::str::from_utf8(h).map_err(|_| "header is not text".to_string()))?;
        let header = Header::parse(header)?;

        let (kind, size, little_endian) = header.dtype()?;
        if kind != T::KIND || size != T::SIZE {
            return Err(format!(
                "dtype {:?} where {}{} was expected",
                header.descr,
                T::KIND,
                T::SIZE
            ));
        }
        // checked: a corrupt shape such as (2^62 + 1, 4) wraps to a small product in release
        // builds, which a short body then matches (and the Fortran reorder indexes past it)
        let count = header
            .shape
            .iter()
            .try_fold(1usize, |n, &d| n.checked_mul(d))
            .and_then(|n| n.checked_mul(T::SIZE).map(|_| n))
            .ok_or_else(|| format!("shape {:?} holds more elements than memory", header.shape))?;
        let body = &bytes[data_start..];
        if body.len() != count * T::SIZE {
            return Err(format!(
                "{} data bytes for shape {:?} of {}-byte elements ({} expected; truncated?)",
                body.len(),
                header.shape,
                T::SIZE,
                count * T::SIZE
            ));
        }
        let mut scratch = vec![0u8; T::SIZE];
        let file_order: Vec<T> = body
            .chunks_exact(T::SIZE)
            .map(|chunk| {
                if little_endian {
                    T::from_le(chunk)
                } else {
                    scratch.copy_from_slice(chunk);
                    scratch.reverse();
                    T::from_le(&scratch)
                }
            })
            .collect();
        let data = if header.fortran_order && header.shape.len() > 1 {
            fortran_to_c(&file_order, &header.shape)
        } else {
            file_order
        };
        Ok(Self { shape: header.shape, data })
    }

    /// The shape as a fixed-rank array, or an error naming `path` when the rank differs.
    pub fn dims<const R: usize>(&self, path: &Path) -> Result<[usize; R], DataError> {
        self.shape.as_slice().try_into().map_err(|_| {
            DataError::npy(path, format!("rank {} where {R} was expected", self.shape.len()))
        })
    }
}

/// Reorders Fortran-order (first axis fastest) elements into C order (last axis fastest).
fn fortran_to_c<T: Copy + Default>(src: &[T], shape: &[usize]) -> Vec<T> {
    let rank = shape.len();
    // Fortran strides: axis 0 is contiguous.
    let mut f_strides = vec![1usize; rank];
    for axis in 1..rank {
        f_strides[axis] = f_strides[axis - 1] * shape[axis - 1];
    }
    let mut out = vec![T::default(); src.len()];
    let mut index = vec![0usize; rank];
    for slot in out.iter_mut() {
        let offset: usize = index.iter().zip(&f_strides).map(|(i, s)| i * s).sum();
        *slot = src[offset];
        // Advance the C-order multi-index (last axis fastest).
        for axis in (0..rank).rev() {
            index[axis] += 1;
            if index[axis] < shape[axis] {
                break;
            }
            index[axis] = 0;
        }
    }
    out
}

/// The header dictionary: `{'descr': '<f4', 'fortran_order': False, 'shape': (3, 4), }`.
#[derive(Debug)]
struct Header {
    descr: String,
    fortran_order: bool,
    shape: Vec<usize>,
}

impl Header {
    fn parse(text: &str) -> Result<Self, String> {
        let descr = quoted_value(text, "descr")?;
        let fortran_order = match raw_value(text, "fortran_order")?.trim() {
            v if v.starts_with("True") => true,
            v if v.starts_with("False") => false,
            v => return Err(format!("fortran_order is {v:?}")),
        };
        // the value must open with the tuple: searching `(` and `)` anywhere sliced
        // `'shape':  8)(3, 8)` from the `(` to the earlier `)` and panicked
        let inner = raw_value(text, "shape")?
            .trim_start()
            .strip_prefix('(')
            .and_then(|rest| rest.find(')').map(|close| &rest[..close]))
            .ok_or("shape is not a tuple")?;
        let shape = inner
            .split(',')
            .map(str::trim)
            .filter(|s| !s.is_empty())
            .map(|s| s.parse::<usize>().map_err(|_| format!("bad shape entry {s:?}")))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self { descr, fortran_order, shape })
    }

    /// `(kind, size, little_endian)` of the dtype descriptor.
    fn dtype(&self) -> Result<(char, usize, bool), String> {
        let mut chars = self.descr.chars();
        let order = chars.next().ok_or("empty dtype")?;
        let kind = chars.next().ok_or("dtype without kind")?;
        let size: usize = chars.as_str().parse().map_err(|_| format!("dtype {:?}", self.descr))?;
        let little_endian = match order {
            '<' | '|' | '=' => true,
            '>' => size == 1,
            _ => return Err(format!("dtype {:?} has no byte order", self.descr)),
        };
        Ok((kind, size, little_endian))
    }
}

/// The text after `'key':` up to the end of the dictionary.
fn raw_value<'a>(text: &'a str, key: &str) -> Result<&'a str, String> {
    let pattern = format!("'{key}'");
    let at = text.find(&pattern).ok_or_else(|| format!("header has no '{key}'"))?;
    let rest = &text[at + pattern.len()..];
    let colon = rest.find(':').ok_or_else(|| format!("header '{key}' has no value"))?;
    Ok(&rest[colon + 1..])
}

fn quoted_value(text: &str, key: &str) -> Result<String, String> {
    let rest = raw_value(text, key)?;
    let open = rest.find('\'').ok_or_else(|| format!("'{key}' is not a string"))?;
    let close = rest[open + 1..].find('\'').ok_or_else(|| format!("'{key}' is not a string"))?;
    Ok(rest[open + 1..open + 1 + close].to_string())
}

/// An npy v1 file (for tests and fuzz seeds): the bytes the way NumPy lays it out (header padded to a multiple of 64).
pub fn npy_bytes(descr: &str, fortran: bool, shape: &[usize], body: &[u8]) -> Vec<u8> {
    let shape_text = match shape {
        [n] => format!("({n},)"),
        _ => {
            format!("({})", shape.iter().map(|d| d.to_string()).collect::<Vec<_>>().join(", "))
        }
    };
    let order = if fortran { "True" } else { "False" };
    let mut header =
        format!("{{'descr': '{descr}', 'fortran_order': {order}, 'shape': {shape_text}, }}");
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    out.extend_from_slice(body);
    out
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    fn f32_body(values: &[f32]) -> Vec<u8> {
        values.iter().flat_map(|v| v.to_le_bytes()).collect()
    }

    #[test]
    fn c_order_is_read_as_is() {
        let values: Vec<f32> = (0..6).map(|v| v as f32).collect();
        let bytes = npy_bytes("<f4", false, &[2, 3], &f32_body(&values));
        let array = NpyArray::<f32>::parse(&bytes).unwrap();
        assert_eq!(array.shape, vec![2, 3]);
        assert_eq!(array.data, values);
    }

    #[test]
    fn fortran_order_is_transposed_into_c_order() {
        // A (2, 3) array [[0, 1, 2], [3, 4, 5]] in Fortran order is stored column by column.
        let stored = [0.0f32, 3.0, 1.0, 4.0, 2.0, 5.0];
        let bytes = npy_bytes("<f4", true, &[2, 3], &f32_body(&stored));
        let array = NpyArray::<f32>::parse(&bytes).unwrap();
        assert_eq!(array.data, vec![0.0, 1.0, 2.0, 3.0, 4.0, 5.0]);

        // Rank 3, shape (2, 3, 4): element (i, j, k) is stored at i + 2j + 6k.
        let shape = [2usize, 3, 4];
        let mut stored = vec![0.0f32; 24];
        for i in 0..2 {
            for j in 0..3 {
                for k in 0..4 {
                    stored[i + 2 * j + 6 * k] = (100 * i + 10 * j + k) as f32;
                }
            }
        }
        let array =
            NpyArray::<f32>::parse(&npy_bytes("<f4", true, &shape, &f32_body(&stored))).unwrap();
        for i in 0..2 {
            for j in 0..3 {
                for k in 0..4 {
                    assert_eq!(array.data[i * 12 + j * 4 + k], (100 * i + 10 * j + k) as f32);
                }
            }
        }
    }

    #[test]
    fn u8_and_big_endian_and_version_2() {
        let bytes = npy_bytes("|u1", false, &[4], &[1, 2, 3, 250]);
        assert_eq!(NpyArray::<u8>::parse(&bytes).unwrap().data, vec![1, 2, 3, 250]);

        let body: Vec<u8> = [1.5f64, -2.0].iter().flat_map(|v| v.to_be_bytes()).collect();
        let array = NpyArray::<f64>::parse(&npy_bytes(">f8", false, &[2], &body)).unwrap();
        assert_eq!(array.data, vec![1.5, -2.0]);

        // Version 2 has a 4-byte header length.
        let v1 = npy_bytes("<f4", false, &[1], &f32_body(&[7.0]));
        let header_len = u16::from_le_bytes([v1[8], v1[9]]) as u32;
        let mut v2 = b"\x93NUMPY\x02\x00".to_vec();
        v2.extend_from_slice(&header_len.to_le_bytes());
        v2.extend_from_slice(&v1[10..]);
        assert_eq!(NpyArray::<f32>::parse(&v2).unwrap().data, vec![7.0]);
    }

    /// A shape whose element count overflows `usize` (2^62 + 1 rows of 4 floats: 4 elements,
    /// 16 bytes, after wrapping) is an error, not a 16-byte body accepted for it (the Fortran
    /// reorder then read past the data and panicked; `register::read_cloud` reserved 2^62
    /// points).
    #[test]
    fn a_shape_that_overflows_is_an_error() {
        for fortran in [false, true] {
            let bytes = npy_bytes("<f4", fortran, &[(1 << 62) + 1, 4], &[0u8; 16]);
            let message = NpyArray::<f32>::parse(&bytes).unwrap_err();
            assert!(message.contains("more elements than memory"), "{message}");
        }
        let bytes = npy_bytes("<f8", false, &[1 << 61, 1], &[]);
        assert!(NpyArray::<f64>::parse(&bytes).is_err(), "count · 8 bytes overflows too");
    }

    /// Fuzz finding (`cfi2p-fuzz --target npy --replay 0xb5bdae06932ad8ec`): a header whose
    /// shape reads `8)(3, 8)` sliced from the `(` to the earlier `)` and panicked.
    #[test]
    fn a_parenthesis_before_the_shape_tuple_is_an_error() {
        let header = "{'descr': '<f4', 'fortran_order': False, 'shape':  8)(3, 8), }\n";
        let mut bad = b"\x93NUMPY\x01\x00".to_vec();
        bad.extend_from_slice(&(header.len() as u16).to_le_bytes());
        bad.extend_from_slice(header.as_bytes());
        bad.extend_from_slice(&f32_body(&[0.0; 24]));
        let message = NpyArray::<f32>::parse(&bad).unwrap_err();
        assert!(message.contains("shape is not a tuple"), "{message}");
        let spaced = "{'descr': '<f4', 'fortran_order': False, 'shape':   ( 3 , 8 ), }";
        assert_eq!(Header::parse(spaced).unwrap().shape, vec![3, 8]);
    }

    #[test]
    fn bad_files_are_errors() {
        let good = npy_bytes("<f4", false, &[2, 3], &f32_body(&[0.0; 6]));
        let truncated = &good[..good.len() - 3];
        assert!(NpyArray::<f32>::parse(truncated).unwrap_err().contains("truncated"));
        assert!(NpyArray::<f64>::parse(&good).unwrap_err().contains("dtype"));
        assert!(NpyArray::<f32>::parse(b"PK\x03\x04 not npy").unwrap_err().contains("magic"));

        let dir = std::env::temp_dir().join(format!("cfi2p-npy-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("short.npy");
        std::fs::write(&path, truncated).unwrap();
        let message = NpyArray::<f32>::read(&path).unwrap_err().to_string();
        assert!(message.contains("short.npy") && message.contains("truncated"), "{message}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
