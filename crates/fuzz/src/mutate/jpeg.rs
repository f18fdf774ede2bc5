//! Mutations of JPEG files by marker segment: the frame header (size, components, sampling
//! factors, precision), Huffman and quantisation tables, the scan header, restart intervals,
//! segments dropped or repeated, entropy data cut short.

use crate::choices::Choices;

/// One marker segment; `tail` is the entropy-coded data after a scan header.
#[derive(Debug, Clone)]
struct Segment {
    marker: u8,
    data: Vec<u8>,
    tail: Vec<u8>,
}

fn standalone(marker: u8) -> bool {
    matches!(marker, 0x01 | 0xD0..=0xD9)
}

fn segments(bytes: &[u8]) -> Option<Vec<Segment>> {
    let mut i = 2;
    if bytes.get(..2)? != [0xFF, 0xD8] {
        return None;
    }
    let mut out = Vec::new();
    while i + 1 < bytes.len() {
        if bytes[i] != 0xFF {
            return None;
        }
        let marker = bytes[i + 1];
        i += 2;
        if marker == 0xFF {
            i -= 1; // fill byte
            continue;
        }
        if standalone(marker) {
            out.push(Segment { marker, data: Vec::new(), tail: Vec::new() });
            if marker == 0xD9 {
                break;
            }
            continue;
        }
        let len = u16::from_be_bytes([*bytes.get(i)?, *bytes.get(i + 1)?]) as usize;
        let data = bytes.get(i + 2..i + len.max(2))?.to_vec();
        i += len.max(2);
        let mut tail = Vec::new();
        if marker == 0xDA {
            let start = i;
            while i + 1 < bytes.len()
                && !(bytes[i] == 0xFF
                    && bytes[i + 1] != 0
                    && !(0xD0..=0xD7).contains(&bytes[i + 1]))
            {
                i += 1;
            }
            tail = bytes[start..i.min(bytes.len())].to_vec();
        }
        out.push(Segment { marker, data, tail });
    }
    Some(out)
}

fn write(list: &[Segment]) -> Vec<u8> {
    let mut out = vec![0xFF, 0xD8];
    for s in list {
        out.extend_from_slice(&[0xFF, s.marker]);
        if !standalone(s.marker) {
            out.extend_from_slice(
                &((s.data.len() + 2).min(u16::MAX as usize) as u16).to_be_bytes(),
            );
            out.extend_from_slice(&s.data);
        }
        out.extend_from_slice(&s.tail);
    }
    out
}

fn edit_frame_header(c: &mut Choices, d: &mut [u8]) {
    if d.len() < 6 {
        return;
    }
    match c.below(5) {
        0 | 1 => {
            let at = if c.chance(1, 2) { 1 } else { 3 };
            let old = u16::from_be_bytes([d[at], d[at + 1]]);
            let new = match c.below(6) {
                0 => 0,
                1 => 1,
                2 => u16::MAX,
                3 => 8192,
                4 => old.saturating_mul(c.range(2, 40) as u16),
                _ => old.wrapping_add(c.range(1, 16) as u16),
            };
            d[at..at + 2].copy_from_slice(&new.to_be_bytes());
        }
        2 => d[0] = *c.pick(&[0u8, 8, 12, 16, 255]),
        3 => d[5] = *c.pick(&[0u8, 1, 2, 4, 255]),
        _ => {
            // a component's sampling factors or quantisation table
            let comps = (d.len() - 6) / 3;
            if comps > 0 {
                let at = 6 + 3 * c.below(comps) + 1 + c.below(2);
                d[at] = *c.pick(&[0x00u8, 0x11, 0x12, 0x21, 0x22, 0x44, 0x41, 0xFF, 3, 4]);
            }
        }
    }
}

/// One segment-aware mutation; a file that is not a JPEG gets a format-blind one.
pub fn mutate(c: &mut Choices, bytes: &mut Vec<u8>, donor: Option<&[u8]>) {
    let Some(mut list) = segments(bytes).filter(|l| !l.is_empty()) else {
        super::bytes::mutate(c, bytes, donor);
        return;
    };
    match c.below(8) {
        0..=2 => {
            if let Some(frame) = list.iter_mut().find(|s| matches!(s.marker, 0xC0..=0xC2)) {
                edit_frame_header(c, &mut frame.data);
            }
        }
        3 => {
            // a table or scan header byte
            let tables: Vec<usize> = (0..list.len())
                .filter(|&i| matches!(list[i].marker, 0xC4 | 0xDB | 0xDA | 0xDD))
                .collect();
            if !tables.is_empty() {
                let i = *c.pick(&tables);
                super::bytes::mutate(c, &mut list[i].data, None);
            }
        }
        4 => {
            let i = c.below(list.len());
            if c.chance(1, 2) {
                list.remove(i);
            } else {
                let s = list[i].clone();
                list.insert(i, s);
            }
        }
        5 => {
            // a restart interval of 0 or 1, or a stray restart marker in the entropy data
            if c.chance(1, 2) {
                let interval = *c.pick(&[0u16, 1, 2, u16::MAX]);
                list.insert(
                    1,
                    Segment { marker: 0xDD, data: interval.to_be_bytes().to_vec(), tail: vec![] },
                );
            } else if let Some(scan) = list.iter_mut().find(|s| s.marker == 0xDA) {
                let at = c.below(scan.tail.len() + 1);
                let rst = 0xD0 + c.below(8) as u8;
                scan.tail.splice(at..at, [0xFF, rst]);
            }
        }
        6 => {
            // entropy data cut short or corrupted
            if let Some(scan) = list.iter_mut().find(|s| s.marker == 0xDA) {
                if c.chance(1, 2) {
                    let keep = c.below(scan.tail.len() + 1);
                    scan.tail.truncate(keep);
                } else {
                    super::bytes::mutate(c, &mut scan.tail, None);
                }
            }
        }
        _ => {
            let i = c.below(list.len());
            super::bytes::mutate(c, &mut list[i].data, None);
        }
    }
    *bytes = write(&list);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn segments_round_trip() {
        let image =
            image::RgbImage::from_fn(16, 8, |x, y| image::Rgb([x as u8 * 9, y as u8 * 20, 7]));
        let mut jpeg = Vec::new();
        image::DynamicImage::ImageRgb8(image)
            .write_to(&mut std::io::Cursor::new(&mut jpeg), image::ImageFormat::Jpeg)
            .unwrap();
        let list = segments(&jpeg).unwrap();
        assert!(list.iter().any(|s| s.marker == 0xC0) && list.iter().any(|s| s.marker == 0xDA));
        assert_eq!(write(&list), jpeg);
    }
}
