//! 8-bit RGB images: loading, OpenCV-exact bilinear resizing, cropping, and the network layout.

use std::path::Path;

use crate::DataError;

/// An 8-bit RGB image, `[H, W, 3]` row-major (HWC), as the reference's numpy arrays.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RgbImage {
    pub width: usize,
    pub height: usize,
    /// `height · width · 3` bytes, `data[(y·width + x)·3 + c]`.
    pub data: Vec<u8>,
}

/// The most decoded bytes a PNG file byte can justify: deflate expands at most 1032:1, a PNG
/// of bit depth 1 holds 8 pixels a byte of its raw rows, and a decoded pixel is at most 8 bytes
/// (RGBA, 16 bits a channel): 1032 · 8 · 8. A header claiming more than this times the file
/// size describes an image the file cannot hold.
pub const MAX_PNG_BYTES_PER_FILE_BYTE: usize = 1032 * 8 * 8;

/// The same for JPEG: every 8×8 block of the full-resolution component costs at least one bit
/// (its DC code, whatever the scan order), and a pixel decodes to at most 4 bytes (CMYK):
/// 64 · 4 · 8. The decoder fills whatever a truncated file lacks, so without this bound a
/// 360-byte header claiming 4000×5000 pixels decodes to 60 MB of grey.
pub const MAX_JPEG_BYTES_PER_FILE_BYTE: usize = 64 * 4 * 8;

/// The bound of a format: [`MAX_JPEG_BYTES_PER_FILE_BYTE`] for JPEG, else
/// [`MAX_PNG_BYTES_PER_FILE_BYTE`] (the loosest: PNG's).
pub fn max_decoded_bytes_per_file_byte(format: Option<image::ImageFormat>) -> usize {
    match format {
        Some(image::ImageFormat::Jpeg) => MAX_JPEG_BYTES_PER_FILE_BYTE,
        _ => MAX_PNG_BYTES_PER_FILE_BYTE,
    }
}

/// The largest image side the loader decodes: far above any camera of the datasets (KITTI
/// 1242, nuScenes 1600) and 8K video (7680), so that only a corrupt header reaches it.
pub const MAX_IMAGE_SIDE: u32 = 16384;

/// Fixed-point weight scale of OpenCV's 8-bit bilinear resize (`INTER_RESIZE_COEF_BITS = 11`).
const RESIZE_COEF_BITS: u32 = 11;
const RESIZE_COEF_SCALE: f32 = (1 << RESIZE_COEF_BITS) as f32;

impl RgbImage {
    /// Wraps HWC bytes; errors when the length is not `width · height · 3`.
    pub fn new(width: usize, height: usize, data: Vec<u8>) -> Result<Self, DataError> {
        if data.len() != width * height * 3 {
            return Err(DataError::Config(format!(
                "{} bytes for a {width}×{height} RGB image",
                data.len()
            )));
        }
        Ok(Self { width, height, data })
    }

    /// Decodes a PNG or JPEG file into RGB (grey or RGBA are converted).
    ///
    /// The header is checked before the decoder allocates the image: at most
    /// [`MAX_IMAGE_SIDE`] pixels a side, and no more decoded bytes than the file can hold
    /// ([`max_decoded_bytes_per_file_byte`] a file byte). A few hundred bytes claiming
    /// 9000×15000 pixels would otherwise have the decoder allocate 400 MB before it finds
    /// the data missing.
    pub fn load(path: impl AsRef<Path>) -> Result<Self, DataError> {
        let path = path.as_ref();
        if !path.is_file() {
            return Err(DataError::MissingFile { path: path.to_path_buf(), what: "image".into() });
        }
        let image_error = |source| DataError::Image { path: path.to_path_buf(), source };
        let file_bytes = std::fs::metadata(path).map_err(|e| DataError::io(path, e))?.len();
        // the format from the extension, as `image::open` does
        let mut reader = image::ImageReader::open(path).map_err(|e| DataError::io(path, e))?;
        let mut limits = image::Limits::default();
        limits.max_image_width = Some(MAX_IMAGE_SIDE);
        limits.max_image_height = Some(MAX_IMAGE_SIDE);
        reader.limits(limits);
        let ratio = max_decoded_bytes_per_file_byte(reader.format());
        let decoder = reader.into_decoder().map_err(image_error)?;
        let (width, height) = image::ImageDecoder::dimensions(&decoder);
        let claimed = image::ImageDecoder::total_bytes(&decoder);
        let justified = file_bytes.saturating_mul(ratio as u64);
        if claimed > justified {
            return Err(DataError::ImageTooLarge {
                path: path.to_path_buf(),
                reason: format!(
                    "the header claims {width}×{height} pixels ({claimed} decoded bytes), more \
                     than a {file_bytes}-byte file can hold (truncated or corrupt?)"
                ),
            });
        }
        let decoded = image::DynamicImage::from_decoder(decoder).map_err(image_error)?.into_rgb8();
        let (width, height) = (decoded.width() as usize, decoded.height() as usize);
        Ok(Self { width, height, data: decoded.into_raw() })
    }

    /// The pixel at column `x`, row `y`.
    pub fn pixel(&self, x: usize, y: usize) -> [u8; 3] {
        let i = (y * self.width + x) * 3;
        [self.data[i], self.data[i + 1], self.data[i + 2]]
    }

    /// Bilinear resize to `width × height`, equal to OpenCV's `cv2.resize(.., INTER_LINEAR)` on
    /// 8-bit images (spec §1.4 step 5).
    ///
    /// OpenCV maps destination pixel `d` to source `(d + 0.5)·scale − 0.5`, clamps at the
    /// borders, and works in fixed point: 11-bit weights rounded from float32, an exact integer
    /// horizontal pass, and the vertical pass of its vector kernel (`VResizeLinearVec_32s8u`),
    /// which drops 4 + 16 low bits before a final `(s + 2) >> 2`. For an exact 2× reduction
    /// (KITTI 04–12: 1226×370 → 613×185) OpenCV switches to its 2×2 box filter
    /// `(a + b + c + d + 2) >> 2`, which this formula equals bit for bit.
    ///
    /// Checked bit-exact against `cv2.resize` of OpenCV 4.12 (down- and up-scaling, 3 channels,
    /// `tests/opencv_resize.rs`), and of the reference's OpenCV 4.7 in the 2× case (parity test).
    pub fn resize_linear(&self, width: usize, height: usize) -> RgbImage {
        const CN: usize = 3;
        if width == self.width && height == self.height {
            return self.clone();
        }
        if self.width == 0 || self.height == 0 {
            // Nothing to sample from: a black image of the requested size.
            return RgbImage { width, height, data: vec![0; width * height * CN] };
        }
        let scale_x = 1.0 / (width as f64 / self.width as f64);
        let scale_y = 1.0 / (height as f64 / self.height as f64);

        // Horizontal taps: source column and the two weights, per destination column.
        let taps_x: Vec<(usize, i32, i32)> = (0..width)
            .map(|dx| {
                let (sx, fx) = source_coordinate(dx, scale_x);
                let (sx, fx) = if sx < 0 {
                    (0, 0.0)
                } else if sx as usize >= self.width - 1 {
                    (self.width - 1, 0.0)
                } else {
                    (sx as usize, fx)
                };
                (sx, fixed_weight(1.0 - fx), fixed_weight(fx))
            })
            .collect();

        let horizontal = |row: usize, out: &mut Vec<i32>| {
            out.clear();
            let src = &self.data[row * self.width * CN..(row + 1) * self.width * CN];
            for &(sx, a0, a1) in &taps_x {
                for c in 0..CN {
                    let s0 = src[sx * CN + c] as i32;
                    // At the right border a1 = 0 and OpenCV reads no second pixel.
                    let s1 = if a1 != 0 { src[(sx + 1) * CN + c] as i32 } else { 0 };
                    out.push(s0 * a0 + s1 * a1);
                }
            }
        };

        let mut data = vec![0u8; width * height * CN];
        let (mut row0, mut row1) = (Vec::new(), Vec::new());
        for (dy, dst) in data.chunks_exact_mut(width * CN).enumerate() {
            let (sy, fy) = source_coordinate(dy, scale_y);
            let clip = |y: i64| y.clamp(0, self.height as i64 - 1) as usize;
            horizontal(clip(sy), &mut row0);
            horizontal(clip(sy + 1), &mut row1);
            vertical_row(&row0, &row1, fixed_weight(1.0 - fy), fixed_weight(fy), dst);
        }
        RgbImage { width, height, data }
    }

    /// The `width × height` window whose top-left pixel is `(dx, dy)`, or `None` when it does
    /// not fit.
    pub fn crop(&self, dx: usize, dy: usize, width: usize, height: usize) -> Option<RgbImage> {
        if dx + width > self.width || dy + height > self.height {
            return None;
        }
        let mut data = Vec::with_capacity(width * height * 3);
        for y in dy..dy + height {
            let start = (y * self.width + dx) * 3;
            data.extend_from_slice(&self.data[start..start + width * 3]);
        }
        Some(RgbImage { width, height, data })
    }

    /// The network input: `[3, H, W]` (CHW) float32 in [0, 1], `value / 255` exactly as the
    /// reference's `img.astype(np.float32) / 255.`.
    pub fn to_chw_f32(&self) -> Vec<f32> {
        let plane = self.width * self.height;
        let mut out = vec![0f32; 3 * plane];
        for (i, px) in self.data.chunks_exact(3).enumerate() {
            for c in 0..3 {
                out[c * plane + i] = px[c] as f32 / 255.0;
            }
        }
        out
    }
}

/// OpenCV's `fx = (float)((d + 0.5)·scale − 0.5)`, `sx = floor(fx)`, `fx −= sx`.
fn source_coordinate(d: usize, scale: f64) -> (i64, f32) {
    let f = ((d as f64 + 0.5) * scale - 0.5) as f32;
    let s = f.floor();
    (s as i64, f - s)
}

/// `saturate_cast<short>(w · 2048)` (round half to even, as `cvRound`).
fn fixed_weight(w: f32) -> i32 {
    (w * RESIZE_COEF_SCALE).round_ties_even() as i32
}

/// The vertical pass of OpenCV's `VResizeLinearVec_32s8u`: `v_pack(S >> 4)` (saturating to
/// int16), `v_mul_hi` by the weight, the two summed, `v_rshr_pack_u<2>`. OpenCV's scalar
/// `FixedPtCast<int, uchar, 22>` (one rounding of the exact sum) can differ by one level, but
/// measured output matches the vector formula on every element, row tails included.
fn vertical_row(s0: &[i32], s1: &[i32], b0: i32, b1: i32, dst: &mut [u8]) {
    let mul_hi = |s: i32, b: i32| -> i32 {
        let packed = (s >> 4).clamp(i16::MIN as i32, i16::MAX as i32); // v_pack saturates
        (packed * b) >> 16
    };
    for (x, out) in dst.iter_mut().enumerate() {
        let sum = mul_hi(s0[x], b0) + mul_hi(s1[x], b1);
        *out = ((sum + 2) >> 2).clamp(0, 255) as u8;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn image_from_fn(
        width: usize,
        height: usize,
        f: impl Fn(usize, usize, usize) -> u8,
    ) -> RgbImage {
        let mut data = Vec::with_capacity(width * height * 3);
        for y in 0..height {
            for x in 0..width {
                for c in 0..3 {
                    data.push(f(x, y, c));
                }
            }
        }
        RgbImage::new(width, height, data).unwrap()
    }

    /// A PNG of `width × height` whose IHDR then claims `claim` (CRC fixed, so that the decoder
    /// believes it).
    fn png_claiming(width: u32, height: u32, claim: (u32, u32)) -> Vec<u8> {
        fn crc32(bytes: &[u8]) -> u32 {
            let mut c = 0xFFFF_FFFFu32;
            for &b in bytes {
                c ^= b as u32;
                for _ in 0..8 {
                    c = if c & 1 != 0 { 0xEDB8_8320 ^ (c >> 1) } else { c >> 1 };
                }
            }
            !c
        }
        let image =
            image::RgbImage::from_fn(width, height, |x, y| image::Rgb([x as u8, y as u8, 7]));
        let mut png = Vec::new();
        image::DynamicImage::ImageRgb8(image)
            .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
            .unwrap();
        // signature (8), IHDR length (4), "IHDR" (4), width, height, …; CRC over type + data
        assert_eq!(&png[12..16], b"IHDR");
        png[16..20].copy_from_slice(&claim.0.to_be_bytes());
        png[20..24].copy_from_slice(&claim.1.to_be_bytes());
        let crc = crc32(&png[12..29]);
        png[29..33].copy_from_slice(&crc.to_be_bytes());
        png
    }

    /// Fuzz finding (`cfi2p-fuzz --target png --replay 0xe0c2012208e3a190`): a 513-byte PNG
    /// (a 24×12 crop of KITTI seq 04 image_2/000000.png) whose IHDR claims 393240×360 made the
    /// decoder allocate 405 MiB before finding the data missing.
    #[test]
    fn a_header_claiming_more_than_the_file_holds_is_rejected_before_decoding() {
        let dir = std::env::temp_dir().join(format!("cfi2p-rgb-claims-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("claims.png");
        // the side limit stops the first (MAX_IMAGE_SIDE), the ratio bound the second
        for (claim, expect) in [((393_240, 360), "exceeds limit"), ((4000, 3000), "4000×3000")] {
            std::fs::write(&path, png_claiming(24, 12, claim)).unwrap();
            let message = RgbImage::load(&path).unwrap_err().to_string();
            assert!(message.contains("claims.png") && message.contains(expect), "{message}");
        }
        // 36 MB from ~100 bytes: rejected as too large for the file, before decoding
        std::fs::write(&path, png_claiming(24, 12, (4000, 3000))).unwrap();
        assert!(matches!(RgbImage::load(&path), Err(DataError::ImageTooLarge { .. })));
        // an honest file of the same size decodes
        std::fs::write(&path, png_claiming(24, 12, (24, 12))).unwrap();
        assert_eq!(RgbImage::load(&path).unwrap().width, 24);
        std::fs::remove_dir_all(&dir).ok();
    }

    /// Fuzz finding (`cfi2p-fuzz --target jpeg`, case seed `0xa1a122079c2f6c81`): a 360-byte
    /// JPEG whose frame header claims thousands of pixels a side decoded (filled in by the
    /// decoder) to 64 MiB in 300 ms.
    #[test]
    fn a_jpeg_claiming_more_than_it_can_code_is_rejected() {
        let dir = std::env::temp_dir().join(format!("cfi2p-rgb-jpeg-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("claims.jpg");
        let encode = |image: image::RgbImage| {
            let mut jpeg = Vec::new();
            image::DynamicImage::ImageRgb8(image)
                .write_to(&mut std::io::Cursor::new(&mut jpeg), image::ImageFormat::Jpeg)
                .unwrap();
            jpeg
        };
        let mut jpeg = encode(image::RgbImage::from_fn(16, 8, |x, y| {
            image::Rgb([x as u8 * 9, y as u8 * 20, 7])
        }));
        // the baseline frame header (FFC0): length, precision, then height and width
        let sof = jpeg.windows(2).position(|w| w == [0xFF, 0xC0]).unwrap();
        jpeg[sof + 5..sof + 7].copy_from_slice(&3000u16.to_be_bytes());
        jpeg[sof + 7..sof + 9].copy_from_slice(&4000u16.to_be_bytes());
        std::fs::write(&path, &jpeg).unwrap();
        let message = RgbImage::load(&path).unwrap_err().to_string();
        assert!(message.contains("claims.jpg") && message.contains("4000×3000"), "{message}");
        // the most compressible real frame, flat grey at nuScenes' size, is well within it
        let flat = encode(image::RgbImage::from_pixel(1600, 900, image::Rgb([128, 128, 128])));
        let ratio = (1600 * 900 * 3) as f64 / flat.len() as f64;
        assert!(ratio * 2.0 < MAX_JPEG_BYTES_PER_FILE_BYTE as f64, "ratio {ratio:.0}");
        std::fs::write(&path, &flat).unwrap();
        assert_eq!(RgbImage::load(&path).unwrap().width, 1600);
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn exact_halving_is_the_rounded_2x2_mean() {
        let img = image_from_fn(26, 10, |x, y, c| ((x * 37 + y * 91 + c * 53) % 256) as u8);
        let half = img.resize_linear(13, 5);
        for y in 0..5 {
            for x in 0..13 {
                for c in 0..3 {
                    let sum: u32 = [(0, 0), (1, 0), (0, 1), (1, 1)]
                        .iter()
                        .map(|&(ox, oy)| img.pixel(2 * x + ox, 2 * y + oy)[c] as u32)
                        .sum();
                    assert_eq!(half.pixel(x, y)[c] as u32, (sum + 2) >> 2, "({x}, {y}, {c})");
                }
            }
        }
    }

    #[test]
    fn constant_images_stay_constant_and_ramps_stay_monotone() {
        let empty = RgbImage::new(0, 0, Vec::new()).unwrap();
        assert_eq!(empty.resize_linear(3, 2).data, vec![0; 18]);
        let flat = image_from_fn(41, 17, |_, _, c| [7u8, 128, 255][c]);
        let resized = flat.resize_linear(20, 8);
        assert!(resized.data.chunks_exact(3).all(|p| p == [7, 128, 255]));
        let enlarged = flat.resize_linear(83, 35);
        assert!(enlarged.data.chunks_exact(3).all(|p| p == [7, 128, 255]));

        let ramp = image_from_fn(1241, 4, |x, _, _| (x / 5) as u8);
        let resized = ramp.resize_linear(620, 2);
        for y in 0..2 {
            for x in 1..620 {
                assert!(resized.pixel(x, y)[0] >= resized.pixel(x - 1, y)[0]);
            }
            // The source x of destination x is ≈ 2.0016·(x + 0.5) − 0.5 (OpenCV's mapping).
            let src = 2.0016129 * 300.5 - 0.5;
            let expected = src / 5.0;
            assert!((resized.pixel(300, y)[0] as f64 - expected).abs() <= 1.0);
        }
    }

    #[test]
    fn borders_clamp_like_opencv() {
        // Enlarging: the first destination column maps left of pixel 0 and is clamped to it.
        let img = image_from_fn(4, 2, |x, _, _| (x * 60) as u8);
        let big = img.resize_linear(8, 4);
        assert_eq!(big.pixel(0, 0)[0], 0);
        assert_eq!(big.pixel(7, 3)[0], 180);
        // (1 + 0.5)·0.5 − 0.5 = 0.25 → 0.75·0 + 0.25·60 = 15.
        assert_eq!(big.pixel(1, 0)[0], 15);
    }

    #[test]
    fn crop_and_chw_layout() {
        let img = image_from_fn(6, 5, |x, y, c| (x + 10 * y + 100 * c) as u8);
        let crop = img.crop(2, 1, 3, 2).unwrap();
        assert_eq!(crop.pixel(0, 0), img.pixel(2, 1));
        assert_eq!(crop.pixel(2, 1), img.pixel(4, 2));
        assert!(img.crop(4, 0, 3, 2).is_none());
        let chw = crop.to_chw_f32();
        assert_eq!(chw.len(), 3 * 6);
        assert_eq!(chw[6 + 3 + 2], img.pixel(4, 2)[1] as f32 / 255.0); // c = 1, y = 1, x = 2
    }
}
