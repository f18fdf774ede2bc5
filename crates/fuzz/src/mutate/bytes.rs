//! Format-blind mutations: bit flips, interesting values, arithmetic, truncation, extension,
//! chunk deletion / duplication / swap, and splicing with a second input.

use crate::choices::Choices;

/// Chunks moved by one mutation are at most this long: long enough to drop or repeat a header
/// field, a record or a row, short enough that an input does not balloon.
const MAX_CHUNK: usize = 4096;

/// A value a size, count, offset or coordinate field is likely to mishandle, as bytes
/// (little-endian; the caller may reverse them).
pub fn interesting_value(c: &mut Choices) -> Vec<u8> {
    match c.below(27) {
        0 => vec![0x00],
        1 => vec![0xff],
        2 => vec![0x7f],
        3 => vec![0x80],
        4 => vec![0x01],
        5 => 0xffffu16.to_le_bytes().to_vec(),
        6 => 0x8000u16.to_le_bytes().to_vec(),
        7 => i32::MAX.to_le_bytes().to_vec(),
        8 => i32::MIN.to_le_bytes().to_vec(),
        9 => u32::MAX.to_le_bytes().to_vec(),
        10 => 0u32.to_le_bytes().to_vec(),
        11 => (-1i32).to_le_bytes().to_vec(),
        12 => u64::MAX.to_le_bytes().to_vec(),
        13 => i64::MIN.to_le_bytes().to_vec(),
        14 => ((1u64 << 62) + 1).to_le_bytes().to_vec(),
        15 => (1u64 << 32).to_le_bytes().to_vec(),
        16 => f32::NAN.to_le_bytes().to_vec(),
        17 => f32::INFINITY.to_le_bytes().to_vec(),
        18 => f32::NEG_INFINITY.to_le_bytes().to_vec(),
        19 => f32::MAX.to_le_bytes().to_vec(),
        20 => 1e30f32.to_le_bytes().to_vec(),
        21 => (-0.0f32).to_le_bytes().to_vec(),
        22 => f32::from_bits(1).to_le_bytes().to_vec(),
        23 => f64::NAN.to_le_bytes().to_vec(),
        24 => f64::INFINITY.to_le_bytes().to_vec(),
        25 => f64::MAX.to_le_bytes().to_vec(),
        _ => 1e300f64.to_le_bytes().to_vec(),
    }
}

/// Overwrites `data[at..]` with `value` (clipped at the end).
pub fn overwrite(data: &mut [u8], at: usize, value: &[u8]) {
    for (i, &b) in value.iter().enumerate() {
        if let Some(slot) = data.get_mut(at + i) {
            *slot = b;
        }
    }
}

/// One format-blind mutation of `data`; `donor` is a second input for splicing.
pub fn mutate(c: &mut Choices, data: &mut Vec<u8>, donor: Option<&[u8]>) {
    let len = data.len();
    match c.below(12) {
        // bit flip
        0 if len > 0 => {
            let at = c.position(len);
            data[at] ^= 1 << c.below(8);
        }
        // a random byte
        1 if len > 0 => {
            let at = c.position(len);
            data[at] = c.byte();
        }
        // an interesting value, either byte order, at a position aligned to its size one time
        // in two (records are aligned in the binary formats)
        2 | 3 if len > 0 => {
            let mut value = interesting_value(c);
            if c.chance(1, 4) {
                value.reverse();
            }
            let mut at = c.position(len);
            if c.chance(1, 2) {
                at -= at % value.len();
            }
            overwrite(data, at, &value);
        }
        // arithmetic on a little-endian u32 (counts and offsets off by a little)
        4 if len >= 4 => {
            let at = c.below(len - 3);
            let v = u32::from_le_bytes(data[at..at + 4].try_into().expect("4 bytes"));
            let delta = c.range(1, 64) as u32;
            let v = if c.chance(1, 2) { v.wrapping_add(delta) } else { v.wrapping_sub(delta) };
            data[at..at + 4].copy_from_slice(&v.to_le_bytes());
        }
        // truncation
        5 => {
            let keep =
                if c.chance(1, 2) { c.below(len + 1) } else { len - c.below(len.min(64) + 1) };
            data.truncate(keep);
        }
        // extension: random bytes, zeros, or a repeat of the tail
        6 => {
            let n = c.range(1, 256);
            match c.below(3) {
                0 => data.extend(c.bytes(n)),
                1 => data.extend(std::iter::repeat_n(0u8, n)),
                _ => {
                    let tail = data[len.saturating_sub(n)..].to_vec();
                    data.extend(tail);
                }
            }
        }
        // chunk deletion
        7 if len > 0 => {
            let at = c.position(len);
            let n = c.range(1, (len - at).min(MAX_CHUNK));
            data.drain(at..at + n);
        }
        // chunk duplication
        8 if len > 0 => {
            let at = c.position(len);
            let n = c.range(1, (len - at).min(MAX_CHUNK));
            let chunk = data[at..at + n].to_vec();
            let to = c.below(len + 1);
            data.splice(to..to, chunk);
        }
        // swap of two equal-length chunks
        9 if len >= 2 => {
            let n = c.range(1, (len / 2).min(MAX_CHUNK));
            let a = c.below(len - n + 1);
            let b = c.below(len - n + 1);
            let first = data[a..a + n].to_vec();
            let second = data[b..b + n].to_vec();
            data[b..b + n].copy_from_slice(&first);
            data[a..a + n].copy_from_slice(&second);
        }
        // splice: our head, the donor's tail
        10 | 11 if donor.is_some_and(|d| !d.is_empty()) => {
            let donor = donor.expect("checked");
            let cut = c.below(len + 1);
            let from = c.below(donor.len());
            data.truncate(cut);
            data.extend_from_slice(&donor[from..]);
        }
        _ if len > 0 => {
            let at = c.position(len);
            data[at] = data[at].wrapping_add(c.range(1, 16) as u8);
        }
        _ => {
            let n = c.range(1, 64);
            data.extend(c.bytes(n));
        }
    }
}
