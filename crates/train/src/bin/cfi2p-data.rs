//! `cfi2p-data inspect --config FILE [--split test] [--index I] [--out overlay.png] [--screen]`:
//! the dataset summary and one processed sample, with an overlay of its projected points.

use std::path::PathBuf;
use std::process::ExitCode;

use cfi2p_data::config::DataConfig;
use cfi2p_data::dataset::Dataset;
use cfi2p_data::kitti::Split;
use cfi2p_data::{DataError, Sample};
use clap::{Parser, Subcommand};

#[derive(Debug, Parser)]
#[command(name = "cfi2p-data", about = "Inspect the cfi2p datasets")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Print the dataset summary and the statistics of one sample; optionally write an overlay.
    Inspect {
        /// A TOML file with a [data] table.
        #[arg(long)]
        config: PathBuf,
        /// The split the sample is taken from (train, val, test).
        #[arg(long, default_value = "test")]
        split: String,
        #[arg(long, default_value_t = 0)]
        index: usize,
        /// Write the sample's image with its in-picture points coloured by depth.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Screen nuScenes splits for rejected samples (processes every sample once).
        #[arg(long)]
        screen: bool,
    },
}

fn main() -> ExitCode {
    // no `cfi2p_runtime::start`: inspection keeps the default allocator settings and pool
    cfi2p_runtime::run(|| Ok(run()?))
}

fn run() -> Result<(), DataError> {
    let Command::Inspect { config, split, index, out, screen } = Cli::parse().command;
    let split: Split = split.parse()?;
    let mut data = DataConfig::from_file(&config)?;
    data.nuscenes.screen |= screen;
    println!(
        "dataset {:?}{}",
        data.kind,
        data.root.as_ref().map(|r| format!(" at {}", r.display())).unwrap_or_default()
    );
    let mut chosen = None;
    for s in [Split::Train, Split::Val, Split::Test] {
        let opened = Dataset::open(&data, s);
        match &opened {
            Ok((dataset, summary)) => println!("  {s:?}: {} samples ({summary})", dataset.len()),
            Err(error) => println!("  {s:?}: unavailable: {error}"),
        }
        if s == split {
            chosen = Some(opened);
        }
    }
    // the chosen split's own error is the last line, not a generic one
    let (dataset, _) = chosen.expect("the loop visits every split")?;
    let sample = dataset.get(index, 0)?;
    print_sample(&sample, index, split);
    if let Some(path) = out {
        write_overlay(&sample, &path)?;
        println!("overlay written to {}", path.display());
    }
    Ok(())
}

fn print_sample(sample: &Sample, index: usize, split: Split) {
    let id = &sample.id;
    println!(
        "sample {index} of {split:?}: {:?} {} frame {} {} (seed {:?})",
        id.dataset, id.sequence, id.frame, id.camera, sample.seed
    );
    let in_front = sample.pcd_depths.iter().filter(|&&z| z > 0.0).count();
    println!(
        "  points {}, in picture {}, z > 0 {}",
        sample.num_points(),
        sample.num_in_picture(),
        in_front
    );
    // Patches are 8×8 cells of the 1/4-scale grid (spec conventions).
    let (patches_x, patches_y) = (sample.grid_width / 8, sample.grid_height / 8);
    let mut occupied = vec![false; patches_x * patches_y];
    for (p, _) in sample.pcd_pixels.iter().zip(&sample.pcd_masks).filter(|(_, m)| **m) {
        let (px, py) = (p[0] as usize / 8, p[1] as usize / 8);
        if px < patches_x && py < patches_y {
            occupied[py * patches_x + px] = true;
        }
    }
    println!(
        "  non-empty patches {} of {}",
        occupied.iter().filter(|&&o| o).count(),
        occupied.len()
    );
    let mut per_node = vec![0usize; sample.num_nodes()];
    sample.pcd_node_indices.iter().for_each(|&n| per_node[n as usize] += 1);
    let (min, max) =
        (per_node.iter().min().copied().unwrap_or(0), per_node.iter().max().copied().unwrap_or(0));
    let mean = sample.num_points() as f64 / per_node.len().max(1) as f64;
    println!(
        "  nodes {}, points per node min {min} / mean {mean:.1} / max {max}",
        sample.num_nodes()
    );
    let k = &sample.intrinsics;
    println!("  K (1/4 scale) fx {:.5} fy {:.5} cx {:.5} cy {:.5}", k.fx, k.fy, k.cx, k.cy);
    let t = &sample.gt_pose.translation;
    println!(
        "  perturbation draws {:?}; GT pose translation ({:.3}, {:.3}, {:.3})",
        sample.perturbation.draws, t.x, t.y, t.z
    );
}

/// A jet colour map over 0–50 m, reversed: near points red, far points blue.
fn depth_colour(z: f32) -> [u8; 3] {
    let f = (z / 50.0).clamp(0.0, 1.0);
    let r = (255.0 * (1.5 - (4.0 * f - 3.0).abs()).clamp(0.0, 1.0)) as u8;
    let g = (255.0 * (1.5 - (4.0 * f - 2.0).abs()).clamp(0.0, 1.0)) as u8;
    let b = (255.0 * (1.5 - (4.0 * f - 1.0).abs()).clamp(0.0, 1.0)) as u8;
    [b, g, r]
}

fn write_overlay(sample: &Sample, path: &std::path::Path) -> Result<(), DataError> {
    let (w, h) = (sample.img_width, sample.img_height);
    let plane = w * h;
    let mut rgb: Vec<u8> = (0..plane)
        .flat_map(|i| (0..3).map(move |c| (i, c)))
        .map(|(i, c)| (sample.img[c * plane + i] * 255.0).round() as u8)
        .collect();
    // Grid coordinates ×4 are input-image coordinates (K_grid = K/4, no half-pixel shift).
    for ((uv, &z), _) in sample
        .pcd_pixels_float
        .iter()
        .zip(&sample.pcd_depths)
        .zip(&sample.pcd_masks)
        .filter(|(_, m)| **m)
    {
        let (x, y) = ((uv[0] * 4.0).round() as i64, (uv[1] * 4.0).round() as i64);
        let colour = depth_colour(z);
        for dy in -1..=1 {
            for dx in -1..=1 {
                let (px, py) = (x + dx, y + dy);
                if px >= 0 && py >= 0 && (px as usize) < w && (py as usize) < h {
                    let i = (py as usize * w + px as usize) * 3;
                    rgb[i..i + 3].copy_from_slice(&colour);
                }
            }
        }
    }
    image::RgbImage::from_raw(w as u32, h as u32, rgb)
        .expect("sized buffer")
        .save(path)
        .map_err(|source| DataError::Image { path: path.to_path_buf(), source })
}
