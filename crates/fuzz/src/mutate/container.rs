//! Mutations of the weight containers: safetensors (an 8-byte header length, a JSON header of
//! dtypes, shapes and data offsets, the data) and PyTorch `.pth` (a ZIP of stored entries,
//! `data.pkl` a pickle whose integers are storage sizes, shapes, strides and offsets; or, in
//! the legacy format, the pickle stream itself). ZIP entries are edited in place with their
//! CRC fixed in the local and central headers, so that the reader gets to the pickle.

use crate::choices::Choices;
use crate::crc32::crc32;

/// One safetensors-aware mutation.
pub fn mutate_safetensors(c: &mut Choices, bytes: &mut Vec<u8>, donor: Option<&[u8]>) {
    let header_len = bytes
        .get(..8)
        .map(|b| u64::from_le_bytes(b.try_into().expect("8 bytes")) as usize)
        .filter(|&n| n <= bytes.len() - 8);
    let Some(n) = header_len else {
        super::bytes::mutate(c, bytes, donor);
        return;
    };
    let mut header = bytes[8..8 + n].to_vec();
    let mut body = bytes[8 + n..].to_vec();
    let mut field = None;
    match c.below(8) {
        0..=4 => super::json::mutate(c, &mut header),
        5 => {
            let lie = match c.below(4) {
                0 => 0,
                1 => u64::MAX,
                2 => (n as u64).wrapping_add(c.range(1, 64) as u64),
                _ => (n as u64).saturating_sub(c.range(1, 64) as u64),
            };
            field = Some(lie);
        }
        _ => super::bytes::mutate(c, &mut body, None),
    }
    let mut out = field.unwrap_or(header.len() as u64).to_le_bytes().to_vec();
    out.append(&mut header);
    out.append(&mut body);
    *bytes = out;
}

/// A stored (uncompressed) ZIP entry: where its data is and where its CRCs are.
#[derive(Debug, Clone)]
struct Entry {
    name: String,
    data: std::ops::Range<usize>,
    crc_at: [usize; 2],
}

fn u16_at(b: &[u8], at: usize) -> Option<usize> {
    Some(u16::from_le_bytes(b.get(at..at + 2)?.try_into().ok()?) as usize)
}

fn u32_at(b: &[u8], at: usize) -> Option<usize> {
    Some(u32::from_le_bytes(b.get(at..at + 4)?.try_into().ok()?) as usize)
}

/// The stored entries, through the central directory (the local sizes may be deferred).
fn stored_entries(b: &[u8]) -> Option<Vec<Entry>> {
    let eocd =
        (0..b.len().saturating_sub(21)).rev().find(|&i| b[i..].starts_with(b"PK\x05\x06"))?;
    let count = u16_at(b, eocd + 10)?;
    let mut at = u32_at(b, eocd + 16)?;
    let mut out = Vec::new();
    for _ in 0..count {
        if !b.get(at..)?.starts_with(b"PK\x01\x02") {
            return None;
        }
        let method = u16_at(b, at + 10)?;
        let size = u32_at(b, at + 20)?;
        let (name_len, extra_len, comment_len) =
            (u16_at(b, at + 28)?, u16_at(b, at + 30)?, u16_at(b, at + 32)?);
        let local = u32_at(b, at + 42)?;
        let name = String::from_utf8_lossy(b.get(at + 46..at + 46 + name_len)?).into_owned();
        let start = local + 30 + u16_at(b, local + 26)? + u16_at(b, local + 28)?;
        if method == 0 && start + size <= b.len() {
            out.push(Entry { name, data: start..start + size, crc_at: [at + 16, local + 14] });
        }
        at += 46 + name_len + extra_len + comment_len;
    }
    Some(out)
}

/// Overwrites the argument of a pickle opcode that carries an integer or a length (same
/// width, so the stream keeps its layout): `K` `M` `J` ints, `\x8a` LONG1, and the lengths of
/// `X` `B` (4 bytes), `\x8c` `C` (1 byte), `\x8d` `\x8e` (8 bytes).
fn mutate_pickle_int(c: &mut Choices, pickle: &mut [u8]) -> bool {
    let width = |op: u8| match op {
        b'K' | 0x8c | b'C' => Some(1),
        b'M' => Some(2),
        b'J' | b'X' | b'B' => Some(4),
        0x8d | 0x8e => Some(8),
        0x8a => Some(1), // the LONG1 length byte; its value bytes follow
        _ => None,
    };
    let sites: Vec<(usize, usize)> = (0..pickle.len())
        .filter_map(|i| width(pickle[i]).map(|w| (i + 1, w)))
        .filter(|&(at, w)| at + w <= pickle.len())
        .collect();
    if sites.is_empty() {
        return false;
    }
    let (at, w) = *c.pick(&sites);
    let value: u64 = match c.below(8) {
        0 => 0,
        1 => u64::MAX,
        2 => 1 << (8 * w as u32 - 1).min(63),
        3 => (1 << (8 * w as u32 - 1).min(63)) - 1,
        4 => 1,
        _ => {
            let old = pickle[at..at + w].iter().rev().fold(0u64, |v, &b| (v << 8) | b as u64);
            old.wrapping_add(c.range(1, 1000) as u64).wrapping_mul(c.range(1, 3) as u64)
        }
    };
    pickle[at..at + w].copy_from_slice(&value.to_le_bytes()[..w]);
    true
}

/// One `.pth`-aware mutation.
pub fn mutate_pth(c: &mut Choices, bytes: &mut Vec<u8>, donor: Option<&[u8]>) {
    if c.chance(1, 5) {
        super::bytes::mutate(c, bytes, donor);
        return;
    }
    if !bytes.starts_with(b"PK\x03\x04") {
        // legacy: the stream starts with pickles (magic number, protocol, sys info, the dict)
        if !mutate_pickle_int(c, bytes) {
            super::bytes::mutate(c, bytes, donor);
        }
        return;
    }
    let Some(entries) = stored_entries(bytes).filter(|e| !e.is_empty()) else {
        super::bytes::mutate(c, bytes, donor);
        return;
    };
    let pickles: Vec<&Entry> = entries.iter().filter(|e| e.name.ends_with(".pkl")).collect();
    let entry = if !pickles.is_empty() && c.chance(3, 4) {
        (*c.pick(&pickles)).clone()
    } else {
        c.pick(&entries).clone()
    };
    let mut data = bytes[entry.data.clone()].to_vec();
    let edited = entry.name.ends_with(".pkl") && c.chance(2, 3) && mutate_pickle_int(c, &mut data);
    if !edited && !data.is_empty() {
        // same-length edits only: the offsets of every later entry stay right
        let at = c.position(data.len());
        if c.chance(1, 2) {
            data[at] ^= 1 << c.below(8);
        } else {
            let value = super::bytes::interesting_value(c);
            super::bytes::overwrite(&mut data, at, &value);
        }
    }
    bytes[entry.data.clone()].copy_from_slice(&data);
    let crc = crc32(&data).to_le_bytes();
    for at in entry.crc_at {
        bytes[at..at + 4].copy_from_slice(&crc);
    }
}
