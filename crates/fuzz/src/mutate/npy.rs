//! Mutations of `.npy` files that know the layout: magic, version, header length, the header
//! dictionary (`descr`, `fortran_order`, `shape`) and the body.

use crate::choices::Choices;

/// An npy file taken apart (any file: a broken one gives version 1 and an empty header).
#[derive(Debug, Clone)]
struct Parts {
    major: u8,
    header: String,
    body: Vec<u8>,
}

fn split(bytes: &[u8]) -> Option<Parts> {
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return None;
    }
    let major = bytes[6];
    let (len, start) = match major {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        _ if bytes.len() >= 12 => {
            (u32::from_le_bytes(bytes[8..12].try_into().expect("4 bytes")) as usize, 12)
        }
        _ => return None,
    };
    let header = std::str::from_utf8(bytes.get(start..start + len)?).ok()?.to_string();
    Some(Parts { major, header, body: bytes[start + len..].to_vec() })
}

/// Lays the parts out again, the header length right for `major` (1: u16, else u32).
fn join(parts: &Parts) -> Vec<u8> {
    let mut out = b"\x93NUMPY".to_vec();
    out.push(parts.major);
    out.push(0);
    if parts.major == 1 {
        out.extend_from_slice(&(parts.header.len().min(u16::MAX as usize) as u16).to_le_bytes());
    } else {
        out.extend_from_slice(&(parts.header.len() as u32).to_le_bytes());
    }
    out.extend_from_slice(parts.header.as_bytes());
    out.extend_from_slice(&parts.body);
    out
}

const DTYPES: &[&str] = &[
    "<f4",
    ">f4",
    "|f4",
    "=f4",
    "<f8",
    ">f8",
    "|u1",
    "<u1",
    ">u1",
    "<i4",
    "<i8",
    ">i8",
    "<f2",
    "|b1",
    "<U10",
    "|O",
    "<c8",
    "",
    "<",
    "f4",
    "<f",
    "<f4 ",
    "<f44",
    "<f0",
    "<f18446744073709551616",
    "<i-8",
];

const FORTRAN: &[&str] = &["True", "False", "true", "1", "None", "'True'", "Tru", ""];

/// A shape entry likely to break size arithmetic.
fn dimension(c: &mut Choices, original: &[String]) -> String {
    match c.below(18) {
        0 => "0".into(),
        1 => "1".into(),
        2 => "3".into(),
        3 => "7".into(),
        4 => (1u64 << 31).to_string(),
        5 => (1u64 << 32).to_string(),
        6 => ((1u64 << 32) + 1).to_string(),
        7 => ((1u64 << 62) + 1).to_string(),
        8 => (1u64 << 63).to_string(),
        9 => u64::MAX.to_string(),
        10 => "18446744073709551616".into(),
        11 => "-1".into(),
        12 => "1.5".into(),
        13 => " 3 ".into(),
        14 => ((1u64 << 61) + 1).to_string(),
        _ if !original.is_empty() => {
            let d: u64 = c.pick(original).trim().parse().unwrap_or(1);
            d.wrapping_mul(c.range(1, 4) as u64).wrapping_add(c.range(0, 2) as u64).to_string()
        }
        _ => c.range(0, 100).to_string(),
    }
}

/// The text between the parentheses of `'shape': (…)`, as a byte range of the header.
fn shape_span(header: &str) -> Option<(usize, usize)> {
    let key = header.find("'shape'")?;
    let open = key + header[key..].find('(')?;
    let close = open + header[open..].find(')')?;
    Some((open + 1, close))
}

/// Replaces the quoted or bare value after `'key':` (up to the next `,` or `}`).
fn set_value(header: &mut String, key: &str, value: &str) {
    let pattern = format!("'{key}'");
    let Some(at) = header.find(&pattern) else { return };
    let Some(colon) = header[at..].find(':').map(|i| at + i + 1) else { return };
    let rest = &header[colon..];
    let end = colon
        + if key == "shape" {
            rest.find(')').map(|i| i + 1).unwrap_or(rest.len())
        } else {
            rest.find([',', '}']).unwrap_or(rest.len())
        };
    header.replace_range(colon..end, &format!(" {value}"));
}

/// One npy-aware mutation; a file that is not npy gets a format-blind one.
pub fn mutate(c: &mut Choices, bytes: &mut Vec<u8>, donor: Option<&[u8]>) {
    let Some(mut parts) = split(bytes) else {
        super::bytes::mutate(c, bytes, donor);
        return;
    };
    let element = if parts.header.contains("f8") || parts.header.contains("i8") {
        8
    } else if parts.header.contains("u1") {
        1
    } else {
        4
    };
    let mut relength = true;
    match c.below(10) {
        0..=2 => {
            let original: Vec<String> = shape_span(&parts.header)
                .map(|(s, e)| parts.header[s..e].split(',').map(str::to_string).collect())
                .unwrap_or_default();
            let original: Vec<String> =
                original.into_iter().filter(|d| !d.trim().is_empty()).collect();
            let shape = match c.below(4) {
                // one entry changed
                0 | 1 if !original.is_empty() => {
                    let mut dims = original.clone();
                    let i = c.below(dims.len());
                    dims[i] = dimension(c, &original);
                    dims
                }
                // entries swapped (C ↔ Fortran-looking)
                2 if original.len() > 1 => original.iter().rev().cloned().collect(),
                // a new rank
                _ => (0..c.below(5)).map(|_| dimension(c, &original)).collect(),
            };
            let text = match shape.len() {
                1 if c.chance(3, 4) => format!("({},)", shape[0]),
                _ => format!("({})", shape.join(", ")),
            };
            set_value(&mut parts.header, "shape", &text);
        }
        3 | 4 => {
            let dtype = format!("'{}'", c.pick(DTYPES));
            set_value(&mut parts.header, "descr", &dtype);
        }
        5 => {
            let value = c.pick(FORTRAN).to_string();
            set_value(&mut parts.header, "fortran_order", &value);
        }
        6 => {
            // the header length field disagrees with the header, or the version changes
            match c.below(3) {
                0 => parts.major = *c.pick(&[0u8, 2, 3, 4, 255]),
                _ => relength = false,
            }
        }
        7 => {
            // a key removed, or the header text mutated as text
            let keys = ["'descr'", "'fortran_order'", "'shape'"];
            let key = *c.pick(&keys);
            if c.chance(1, 2) {
                parts.header = parts.header.replace(key, "'other'");
            } else {
                let mut text = parts.header.clone().into_bytes();
                super::text::mutate(c, &mut text);
                parts.header = String::from_utf8_lossy(&text).into_owned();
            }
        }
        // the body: whole elements dropped or added, or a value overwritten
        8 => {
            let n = element * c.range(1, 64);
            if c.chance(1, 2) {
                let keep = parts.body.len().saturating_sub(n);
                parts.body.truncate(keep);
            } else {
                parts.body.extend(c.bytes(n));
            }
        }
        _ => super::bytes::mutate(c, &mut parts.body, None),
    }
    let mut out = join(&parts);
    if !relength {
        // keep the header, lie about its length
        let at = 8;
        let delta = c.range(1, 70);
        let field = u16::from_le_bytes([out[at], out[at + 1]]);
        let lie = if c.chance(1, 2) {
            field.wrapping_add(delta as u16)
        } else {
            field.wrapping_sub(delta as u16)
        };
        out[at..at + 2].copy_from_slice(&lie.to_le_bytes());
    }
    *bytes = out;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn values_are_replaced_in_place() {
        let mut h = "{'descr': '<f4', 'fortran_order': True, 'shape': (7, 64), }".to_string();
        set_value(&mut h, "shape", "(1, 2, 3)");
        set_value(&mut h, "fortran_order", "False");
        set_value(&mut h, "descr", "'|u1'");
        assert_eq!(h, "{'descr': '|u1', 'fortran_order': False, 'shape': (1, 2, 3), }");
        assert_eq!(&h[shape_span(&h).unwrap().0..shape_span(&h).unwrap().1], "1, 2, 3");
        let parts = Parts { major: 1, header: h.clone(), body: vec![1, 2] };
        let again = split(&join(&parts)).unwrap();
        assert_eq!((again.header, again.body), (h, vec![1, 2]));
    }
}
