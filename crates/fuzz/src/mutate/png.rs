//! Mutations of PNG files by chunk: `IHDR` fields (size, bit depth, colour type, interlace),
//! bytes inside a chunk, chunks dropped, repeated or reordered, a length field that lies, with
//! the CRC fixed so that the decoder reads past it (it rejects a bad CRC first).

use crate::choices::Choices;
use crate::crc32::crc32;

const SIGNATURE: &[u8] = b"\x89PNG\r\n\x1a\n";

/// One chunk: type and data (length and CRC are recomputed on writing).
#[derive(Debug, Clone)]
struct Chunk {
    kind: [u8; 4],
    data: Vec<u8>,
}

fn chunks(bytes: &[u8]) -> Option<Vec<Chunk>> {
    let mut rest = bytes.strip_prefix(SIGNATURE)?;
    let mut out = Vec::new();
    while rest.len() >= 12 {
        let len = u32::from_be_bytes(rest[..4].try_into().expect("4 bytes")) as usize;
        if rest.len() < 12 + len {
            return None;
        }
        let kind = rest[4..8].try_into().expect("4 bytes");
        out.push(Chunk { kind, data: rest[8..8 + len].to_vec() });
        rest = &rest[12 + len..];
    }
    Some(out)
}

fn write(chunks: &[Chunk]) -> Vec<u8> {
    let mut out = SIGNATURE.to_vec();
    for chunk in chunks {
        out.extend_from_slice(&(chunk.data.len() as u32).to_be_bytes());
        let start = out.len();
        out.extend_from_slice(&chunk.kind);
        out.extend_from_slice(&chunk.data);
        let crc = crc32(&out[start..]);
        out.extend_from_slice(&crc.to_be_bytes());
    }
    out
}

/// A width or height field: zero, one, the largest values, or a few times the original.
fn dimension(c: &mut Choices, original: u32) -> u32 {
    match c.below(9) {
        0 => 0,
        1 => 1,
        2 => u32::MAX,
        3 => i32::MAX as u32,
        4 => 65535,
        5 => 100_000,
        6 => 1 << 24,
        7 => original.saturating_mul(c.range(2, 64) as u32),
        _ => original.saturating_add(c.range(1, 8) as u32),
    }
}

/// One chunk-aware mutation; a file that is not a whole PNG gets a format-blind one.
pub fn mutate(c: &mut Choices, bytes: &mut Vec<u8>, donor: Option<&[u8]>) {
    let Some(mut list) = chunks(bytes).filter(|l| !l.is_empty()) else {
        super::bytes::mutate(c, bytes, donor);
        return;
    };
    match c.below(8) {
        0..=2 => {
            if let Some(ihdr) =
                list.iter_mut().find(|ch| &ch.kind == b"IHDR" && ch.data.len() == 13)
            {
                let d = &mut ihdr.data;
                match c.below(5) {
                    0 | 1 => {
                        let at = if c.chance(1, 2) { 0 } else { 4 };
                        let old = u32::from_be_bytes(d[at..at + 4].try_into().expect("4 bytes"));
                        d[at..at + 4].copy_from_slice(&dimension(c, old).to_be_bytes());
                    }
                    2 => d[8] = *c.pick(&[0u8, 1, 2, 3, 4, 5, 8, 16, 32]),
                    3 => d[9] = *c.pick(&[0u8, 1, 2, 3, 4, 5, 6, 7]),
                    _ => d[12] = *c.pick(&[0u8, 1, 2]),
                }
            }
        }
        3 | 4 => {
            let i = c.below(list.len());
            super::bytes::mutate(c, &mut list[i].data, None);
        }
        5 => {
            let i = c.below(list.len());
            match c.below(3) {
                0 => {
                    list.remove(i);
                }
                1 => {
                    let chunk = list[i].clone();
                    list.insert(i, chunk);
                }
                _ => {
                    let j = c.below(list.len());
                    list.swap(i, j);
                }
            }
        }
        6 => {
            // a chunk the decoder must check against the header (palette, transparency, gamma)
            const KINDS: [[u8; 4]; 6] =
                [*b"PLTE", *b"tRNS", *b"gAMA", *b"sBIT", *b"IDAT", *b"acTL"];
            let kind = c.pick(&KINDS);
            let n = c.range(0, 64);
            let data = c.bytes(n);
            let at = c.range(1, list.len());
            list.insert(at, Chunk { kind: *kind, data });
        }
        _ => {
            // the length field lies (written by hand: `write` would fix it)
            let mut out = write(&list);
            let mut at = SIGNATURE.len();
            let target = c.below(list.len());
            for chunk in &list[..target] {
                at += 12 + chunk.data.len();
            }
            let lie = u32::from_be_bytes(out[at..at + 4].try_into().expect("4 bytes"))
                .wrapping_add(c.range(1, 1 << 20) as u32);
            out[at..at + 4].copy_from_slice(&lie.to_be_bytes());
            *bytes = out;
            return;
        }
    }
    *bytes = write(&list);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chunks_round_trip_with_their_crc() {
        let image = image::RgbImage::from_pixel(3, 2, image::Rgb([10, 20, 30]));
        let mut png = Vec::new();
        image::DynamicImage::ImageRgb8(image)
            .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
            .unwrap();
        let list = chunks(&png).unwrap();
        assert_eq!(&list[0].kind, b"IHDR");
        assert_eq!(write(&list), png);
    }
}
