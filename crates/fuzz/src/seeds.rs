//! Seed inputs: the `shared/` samples cut down to a few KiB (a case then takes milliseconds,
//! and a mutation hits a header or a link rather than the middle of 2 MB of floats), and the
//! writers of the small built-in seeds every target has even without `shared/`.
//!
//! The cuts keep the real bytes where they matter: the npy header text as NumPy wrote it with
//! a smaller shape, the first records of a scan, a crop of a real image re-encoded, and the
//! nuScenes tables and PnP problem set reduced to a consistent handful of rows.

use std::collections::HashSet;
use std::io::Cursor;
use std::path::{Path, PathBuf};

use serde_json::Value;

/// Elements an npy seed keeps at most (a few KiB of data).
const NPY_SEED_ELEMENTS: usize = 512;
/// Bytes of one tensor a safetensors seed keeps at most.
const MAX_SEED_TENSOR_BYTES: usize = 16 << 10;
/// Records of a scan seed (4 KiB of a velodyne `.bin`).
pub const SCAN_SEED_RECORDS: usize = 256;

/// The shared folder: `$CFI2P_SHARED`, else `shared/` beside the checkout (as
/// `cfi2p_testkit::shared_dir`, which the CI test uses for its CI rule).
pub fn shared_dir() -> Option<PathBuf> {
    let dir = match std::env::var_os("CFI2P_SHARED") {
        Some(dir) => PathBuf::from(dir),
        None => workspace_root().join("..").join("shared"),
    };
    std::fs::canonicalize(&dir).ok().filter(|d| d.is_dir())
}

/// The workspace root (two folders above this crate).
pub fn workspace_root() -> PathBuf {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join("..");
    std::fs::canonicalize(&root).unwrap_or(root)
}

/// The bytes of a file, `None` when it is absent or unreadable.
pub fn read(path: &Path) -> Option<Vec<u8>> {
    std::fs::read(path).ok()
}

/// The files of a folder with an extension, sorted, at most `limit`.
pub fn files_with(dir: &Path, suffix: &str, limit: usize) -> Vec<PathBuf> {
    let Ok(entries) = std::fs::read_dir(dir) else { return Vec::new() };
    let mut out: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.to_string_lossy().ends_with(suffix))
        .collect();
    out.sort();
    out.truncate(limit);
    out
}

/// An npy v1 file as NumPy lays it out.
pub fn npy_file(descr: &str, fortran: bool, shape: &[usize], body: &[u8]) -> Vec<u8> {
    cfi2p_data::npy::npy_bytes(descr, fortran, shape, body)
}

/// A real npy file cut to a leading block of at most [`NPY_SEED_ELEMENTS`] elements, in the
/// file's own order and dtype (`None` if it is not an npy file this can read).
pub fn reduce_npy(bytes: &[u8]) -> Option<Vec<u8>> {
    let header_len = u16::from_le_bytes([*bytes.get(8)?, *bytes.get(9)?]) as usize;
    let header = std::str::from_utf8(bytes.get(10..10 + header_len)?).ok()?;
    let descr = header.split("'descr':").nth(1)?.split('\'').nth(1)?.to_string();
    let fortran = header.split("'fortran_order':").nth(1)?.trim_start().starts_with("True");
    let shape_text = header.split("'shape':").nth(1)?;
    let shape: Vec<usize> = shape_text[shape_text.find('(')? + 1..shape_text.find(')')?]
        .split(',')
        .filter(|s| !s.trim().is_empty())
        .map(|s| s.trim().parse().ok())
        .collect::<Option<_>>()?;
    let size: usize = descr.get(2..)?.parse().ok()?;
    let body = &bytes[10 + header_len..];
    let mut small = shape.clone();
    while small.iter().product::<usize>() > NPY_SEED_ELEMENTS {
        let largest = (0..small.len()).max_by_key(|&i| small[i])?;
        small[largest] = small[largest].div_ceil(2);
    }
    // strides of the file order: C has the last axis fastest, Fortran the first
    let axes: Vec<usize> =
        if fortran { (0..shape.len()).collect() } else { (0..shape.len()).rev().collect() };
    let mut stride = vec![0usize; shape.len()];
    let mut s = 1;
    for &a in &axes {
        stride[a] = s;
        s *= shape[a];
    }
    let mut out = Vec::new();
    let mut index = vec![0usize; small.len()];
    for _ in 0..small.iter().product::<usize>() {
        let offset: usize = index.iter().zip(&stride).map(|(i, s)| i * s).sum();
        out.extend_from_slice(body.get(offset * size..(offset + 1) * size)?);
        for &a in &axes {
            index[a] += 1;
            if index[a] < small[a] {
                break;
            }
            index[a] = 0;
        }
    }
    Some(npy_file(&descr, fortran, &small, &out))
}

/// `records` records of `record` bytes spread over a scan (every k-th, so the cut keeps the
/// scan's extent rather than one laser's first degrees).
pub fn reduce_scan(bytes: &[u8], record: usize, records: usize) -> Vec<u8> {
    let total = bytes.len() / record;
    let step = (total / records.max(1)).max(1);
    bytes.chunks_exact(record).step_by(step).take(records).flatten().copied().collect()
}

/// A crop of `width × height` from the centre of a real image, re-encoded as `format` in the
/// given colour type (the loader converts every type to RGB).
pub fn reduce_image(
    bytes: &[u8],
    width: u32,
    height: u32,
    format: image::ImageFormat,
    color: image::ColorType,
) -> Option<Vec<u8>> {
    let full = image::load_from_memory(bytes).ok()?;
    let (x, y) = (full.width().saturating_sub(width) / 2, full.height().saturating_sub(height) / 2);
    let crop = full.crop_imm(x, y, width, height);
    encode(&crop, format, color)
}

/// An image encoded as `format` in colour type `color`.
pub fn encode(
    image: &image::DynamicImage,
    format: image::ImageFormat,
    color: image::ColorType,
) -> Option<Vec<u8>> {
    let converted = match color {
        image::ColorType::L8 => image::DynamicImage::ImageLuma8(image.to_luma8()),
        image::ColorType::La8 => image::DynamicImage::ImageLumaA8(image.to_luma_alpha8()),
        image::ColorType::Rgba8 => image::DynamicImage::ImageRgba8(image.to_rgba8()),
        image::ColorType::Rgb16 => image::DynamicImage::ImageRgb16(image.to_rgb16()),
        _ => image::DynamicImage::ImageRgb8(image.to_rgb8()),
    };
    let mut out = Vec::new();
    converted.write_to(&mut Cursor::new(&mut out), format).ok()?;
    Some(out)
}

/// A small synthetic picture (gradients, so that the encoders have something to code).
pub fn synthetic_image(width: u32, height: u32) -> image::DynamicImage {
    image::DynamicImage::ImageRgb8(image::RgbImage::from_fn(width, height, |x, y| {
        image::Rgb([(x * 255 / width.max(1)) as u8, (y * 255 / height.max(1)) as u8, 96])
    }))
}

/// The nuScenes tables read by `NuScenesDevkit::open`.
pub const NUSCENES_TABLES: [&str; 6] =
    ["scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor"];

/// The devkit tables cut to the first `samples` keyframes of the first scene: the rows they
/// reference and nothing else, the chain links out of the cut set to `""` (the end of a chain),
/// so the result opens. Returns `(table name, rows)` in [`NUSCENES_TABLES`] order.
pub fn reduce_nuscenes(dir: &Path, samples: usize) -> Option<Vec<(String, Value)>> {
    let table = |name: &str| -> Option<Vec<Value>> {
        serde_json::from_slice(&read(&dir.join(format!("{name}.json")))?).ok()
    };
    let token = |row: &Value, field: &str| row[field].as_str().unwrap_or_default().to_string();
    let mut scenes = table("scene")?;
    scenes.truncate(1);
    let all_samples = table("sample")?;
    let mut kept = Vec::new();
    let mut next = token(&scenes[0], "first_sample_token");
    while kept.len() < samples && !next.is_empty() {
        let row = all_samples.iter().find(|r| token(r, "token") == next)?.clone();
        next = token(&row, "next");
        kept.push(row);
    }
    let sample_tokens: HashSet<String> = kept.iter().map(|r| token(r, "token")).collect();
    let cut = |rows: &mut Vec<Value>, keep: &HashSet<String>| {
        for row in rows.iter_mut() {
            for field in ["prev", "next"] {
                if !keep.contains(&token(row, field)) {
                    row[field] = Value::String(String::new());
                }
            }
        }
    };
    cut(&mut kept, &sample_tokens);
    scenes[0]["nbr_samples"] = kept.len().into();
    scenes[0]["last_sample_token"] = kept.last().map(|r| token(r, "token"))?.into();
    let mut data: Vec<Value> = table("sample_data")?
        .into_iter()
        .filter(|r| sample_tokens.contains(&token(r, "sample_token")))
        .collect();
    let data_tokens: HashSet<String> = data.iter().map(|r| token(r, "token")).collect();
    cut(&mut data, &data_tokens);
    let poses: HashSet<String> = data.iter().map(|r| token(r, "ego_pose_token")).collect();
    let calibs: HashSet<String> =
        data.iter().map(|r| token(r, "calibrated_sensor_token")).collect();
    let ego: Vec<Value> =
        table("ego_pose")?.into_iter().filter(|r| poses.contains(&token(r, "token"))).collect();
    let calibrated: Vec<Value> = table("calibrated_sensor")?
        .into_iter()
        .filter(|r| calibs.contains(&token(r, "token")))
        .collect();
    let sensors_used: HashSet<String> =
        calibrated.iter().map(|r| token(r, "sensor_token")).collect();
    let sensors: Vec<Value> = table("sensor")?
        .into_iter()
        .filter(|r| sensors_used.contains(&token(r, "token")))
        .collect();
    Some(
        NUSCENES_TABLES
            .iter()
            .zip([scenes, kept, data, ego, calibrated, sensors])
            .map(|(name, rows)| (name.to_string(), Value::Array(rows)))
            .collect(),
    )
}

/// The PnP problem set cut to its first `count` problems: the manifest with those problems
/// (their offsets rewritten) and `problems.bin` holding only their data.
pub fn reduce_pnp(dir: &Path, count: usize) -> Option<(Vec<u8>, Vec<u8>)> {
    let mut manifest: Value = serde_json::from_slice(&read(&dir.join("problems.json"))?).ok()?;
    let bin = read(&dir.join("problems.bin"))?;
    let problems = manifest["problems"].as_array_mut()?;
    // the smallest problems first: n = 300 is 6.3 KB of data
    problems.sort_by_key(|p| p["n"].as_u64().unwrap_or(u64::MAX));
    problems.truncate(count);
    let mut out = Vec::new();
    for p in problems.iter_mut() {
        let n = p["n"].as_u64()? as usize;
        let offset = p["byte_offset"].as_u64()? as usize;
        let size = (21 * n).div_ceil(4) * 4;
        p["byte_offset"] = out.len().into();
        out.extend_from_slice(bin.get(offset..offset + size)?);
    }
    Some((serde_json::to_vec_pretty(&manifest).ok()?, out))
}

/// The first `count` records of a PnP results file.
pub fn reduce_results(path: &Path, count: usize) -> Option<Vec<u8>> {
    let mut doc: Value = serde_json::from_slice(&read(path)?).ok()?;
    doc["records"].as_array_mut()?.truncate(count);
    serde_json::to_vec_pretty(&doc).ok()
}

/// A safetensors file holding the `count` smallest tensors of a real one (distinct dtypes and
/// ranks first, so that 0-d, integer and byte tensors are among them).
pub fn reduce_safetensors(path: &Path, count: usize) -> Option<Vec<u8>> {
    let bytes = read(path)?;
    let tensors = safetensors::SafeTensors::deserialize(&bytes).ok()?;
    let mut views: Vec<(String, safetensors::tensor::TensorView<'_>)> =
        tensors.tensors().into_iter().collect();
    views.sort_by_key(|(name, v)| (v.data().len(), name.clone()));
    let mut chosen = Vec::new();
    let mut kinds = HashSet::new();
    for (name, view) in &views {
        if view.data().len() <= MAX_SEED_TENSOR_BYTES
            && kinds.insert((format!("{:?}", view.dtype()), view.shape().len()))
        {
            chosen.push((name.clone(), view.clone()));
        }
    }
    for (name, view) in &views {
        if chosen.len() >= count || view.data().len() > MAX_SEED_TENSOR_BYTES {
            break;
        }
        if !chosen.iter().any(|(n, _)| n == name) {
            chosen.push((name.clone(), view.clone()));
        }
    }
    chosen.truncate(count.max(1));
    safetensors::serialize(chosen, None).ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_reduced_npy_keeps_the_leading_block_in_file_order() {
        // (2, 600) Fortran: element (r, i) at r + 2i; the cut halves the long axis to 300 → 150
        let shape = [2usize, 600];
        let body: Vec<u8> = (0..1200u32).flat_map(|v| (v as f32).to_le_bytes()).collect();
        let small = reduce_npy(&npy_file("<f4", true, &shape, &body)).unwrap();
        let array = cfi2p_data::npy::NpyArray::<f32>::parse(&small).unwrap();
        assert_eq!(array.shape, vec![2, 150]);
        // C-order element (1, 3) is Fortran offset 1 + 2·3 = 7
        assert_eq!(array.data[150 + 3], 7.0);
    }
}
