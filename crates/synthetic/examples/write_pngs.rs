//! Renders a few scenes to PNGs for looking at (the image, and the image with the LiDAR points
//! drawn on it coloured by depth) and prints the time per frame:
//!
//! ```sh
//! cargo run --release -p cfi2p-synthetic --example write_pngs -- [OUT_DIR]
//! ```

use std::time::Instant;

use cfi2p_synthetic::{SyntheticConfig, SyntheticFrame, generate};

/// Depth at which the overlay colour saturates, metres.
const OVERLAY_MAX_DEPTH_M: f32 = 40.0;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let dir = std::env::args().nth(1).map_or_else(std::env::temp_dir, Into::into);
    std::fs::create_dir_all(&dir)?;
    for (name, config) in [
        ("kitti", SyntheticConfig::default()),
        ("demo", SyntheticConfig::small_demo()),
        ("tiny", SyntheticConfig::tiny()),
    ] {
        for seed in 0..3 {
            let start = Instant::now();
            let frame = generate(&config, seed)?;
            println!("{name} seed {seed}: {:?}, {} points", start.elapsed(), frame.points.len());
            for overlay in [false, true] {
                let suffix = if overlay { "-overlay" } else { "" };
                let path = dir.join(format!("synthetic-{name}-{seed}{suffix}.png"));
                image(&frame, overlay).save(&path)?;
            }
        }
    }
    println!("wrote {}", dir.display());
    Ok(())
}

fn image(frame: &SyntheticFrame, overlay: bool) -> image::RgbImage {
    let mut rgb = frame.image_rgb.clone();
    if overlay {
        for p in &frame.points {
            if let Some((pixel, z)) = frame.pixel_of(p) {
                let t = (z / OVERLAY_MAX_DEPTH_M).clamp(0.0, 1.0);
                rgb[3 * pixel..3 * pixel + 3].copy_from_slice(&[
                    (255.0 * (1.0 - t)) as u8,
                    (255.0 * t) as u8,
                    64,
                ]);
            }
        }
    }
    image::RgbImage::from_raw(frame.width as u32, frame.height as u32, rgb)
        .expect("the frame's buffer is width × height × 3")
}
