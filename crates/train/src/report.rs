//! Progress display, the JSON-lines metrics log and the loss-curve PNG.
//!
//! Bars are drawn only when stderr is a terminal; otherwise plain log lines go to stdout
//! (every [`LOG_EVERY_STEPS`] steps and at every validation). Curves use plotters with the Hack
//! font embedded by `epaint_default_fonts`, so no system font is needed.

use std::fs::{File, OpenOptions};
use std::io::{IsTerminal, Read, Seek, SeekFrom, Write};
use std::path::Path;
use std::sync::Once;
use std::time::Instant;

use indicatif::{MultiProgress, ProgressBar, ProgressStyle};
use plotters::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{Result, TrainError};

/// Plain-log interval when no bar is shown.
pub const LOG_EVERY_STEPS: usize = 10;

/// One line of `metrics.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MetricRecord {
    /// `coarse` or `fine`.
    pub stage: String,
    /// Global step after the update (0 for the initial validation).
    pub step: usize,
    /// Epoch of the step.
    pub epoch: usize,
    /// `train`, `val`, or `nonfinite` (a skipped step).
    pub kind: String,
    /// The loss.
    pub loss: Option<f32>,
    /// Learning rate used (train lines).
    pub lr: Option<f64>,
    /// Training throughput (train lines).
    pub samples_per_s: Option<f64>,
    /// Fine candidates in the batch (fine lines), or validation batches without any.
    pub candidates: Option<usize>,
    /// What went non-finite, and in which samples (`nonfinite` lines).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub note: Option<String>,
    /// Device → host reads of the step (train lines; `cfi2p_kernels::readback`): on a GPU each
    /// is a transfer and a synchronisation, so a backend that reads more than flex shows here.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub host_reads: Option<u64>,
}

/// One line of `registration.jsonl`: the test protocol run during training.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RegistrationRecord {
    /// `fine`.
    pub stage: String,
    /// Global step of the model evaluated.
    pub step: usize,
    /// Training wall time of the run at that step, seconds.
    pub elapsed_s: f64,
    /// Pairs evaluated.
    pub n_pairs: usize,
    /// The model's registration recall.
    pub registration_recall: f64,
    /// `(τ_d, mean IR)` at each τ_d of `[evaluation.thresholds]`.
    pub inlier_ratios: Vec<(f64, f64)>,
    /// The model's median RTE over all pairs (`None` when most pairs have no pose).
    pub median_rte_m: Option<f64>,
    /// The model's median RRE over all pairs.
    pub median_rre_deg: Option<f64>,
    /// Registration recall of the no-motion pose on the same pairs.
    pub no_motion_rr: f64,
    /// Median RTE / RRE of the no-motion pose.
    pub no_motion_median_rte_m: Option<f64>,
    /// Median RRE of the no-motion pose.
    pub no_motion_median_rre_deg: Option<f64>,
    /// Registration recall of the oracle.
    pub oracle_rr: f64,
}

/// Appends a line to a JSON-lines file.
fn append_line<T: Serialize + serde::de::DeserializeOwned>(path: &Path, record: &T) -> Result<()> {
    let io = |e| TrainError::io(path, e);
    let mut f = OpenOptions::new().create(true).read(true).append(true).open(path).map_err(io)?;
    repair_torn_tail::<T>(&mut f).map_err(io)?;
    let mut line = serde_json::to_string(record).expect("record serialises");
    line.push('\n');
    // one write of a few hundred bytes: a kill lands before or after it, not between the
    // record and its newline (`writeln!` writes them separately)
    f.write_all(line.as_bytes()).map_err(io)
}

/// A run killed inside a write may leave the last line without its newline, and the resumed
/// run's first record would then share its line. A whole record there gets its newline; a
/// partial one (a torn write) is cut, as it cannot be read back anyway.
fn repair_torn_tail<T: serde::de::DeserializeOwned>(f: &mut File) -> std::io::Result<()> {
    if f.metadata()?.len() == 0 {
        return Ok(());
    }
    let mut last = [0u8];
    f.seek(SeekFrom::End(-1))?;
    f.read_exact(&mut last)?;
    if last[0] == b'\n' {
        return Ok(());
    }
    // rare (once per kill), and the file holds one short line per step
    let mut text = Vec::new();
    f.seek(SeekFrom::Start(0))?;
    f.read_to_end(&mut text)?;
    let start = text.iter().rposition(|&b| b == b'\n').map_or(0, |i| i + 1);
    if serde_json::from_slice::<T>(&text[start..]).is_ok() {
        f.write_all(b"\n")
    } else {
        f.set_len(start as u64)
    }
}

/// Appends a registration record.
pub fn append_registration(path: &Path, record: &RegistrationRecord) -> Result<()> {
    append_line(path, record)
}

/// Reads `registration.jsonl`; for a step evaluated twice (a resumed run) the later line wins.
pub fn read_registration(path: &Path) -> Result<Vec<RegistrationRecord>> {
    let mut out: Vec<RegistrationRecord> = read_lines(path)?;
    let mut seen = std::collections::HashSet::new();
    out.reverse();
    out.retain(|r| seen.insert((r.stage.clone(), r.step)));
    out.reverse();
    Ok(out)
}

fn read_lines<T: serde::de::DeserializeOwned>(path: &Path) -> Result<Vec<T>> {
    let text = std::fs::read_to_string(path).map_err(|e| TrainError::io(path, e))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, line)| {
            serde_json::from_str(line)
                .map_err(|e| TrainError::Other(format!("{}: line {}: {e}", path.display(), i + 1)))
        })
        .collect()
}

/// Appends a record to a JSON-lines file.
pub fn append_jsonl(path: &Path, record: &MetricRecord) -> Result<()> {
    append_line(path, record)
}

/// Reads `metrics.jsonl`; for a step logged twice (a resumed run redoes the steps after its
/// last checkpoint) the later line wins.
pub fn read_jsonl(path: &Path) -> Result<Vec<MetricRecord>> {
    let mut out: Vec<MetricRecord> = Vec::new();
    for r in read_lines::<MetricRecord>(path)? {
        out.retain(|o| !(o.stage == r.stage && o.kind == r.kind && o.step == r.step));
        out.push(r);
    }
    Ok(out)
}

/// An epoch bar over a step bar (or plain lines when stderr is not a terminal).
#[derive(Debug)]
pub struct Progress {
    bars: Option<Bars>,
    label: String,
    total: usize,
    started: Instant,
    start_step: usize,
    quiet: bool,
}

#[derive(Debug)]
struct Bars {
    multi: MultiProgress,
    epochs: ProgressBar,
    steps: ProgressBar,
}

impl Progress {
    /// Bars for `epochs` epochs and `total` steps, resuming at step `start` of epoch
    /// `start_epoch`; `quiet` shows nothing.
    pub fn new(
        label: &str,
        start: usize,
        total: usize,
        start_epoch: usize,
        epochs: usize,
        quiet: bool,
    ) -> Self {
        let bars = (!quiet && std::io::stderr().is_terminal()).then(|| {
            let multi = MultiProgress::new();
            let epoch_bar = multi.add(ProgressBar::new(epochs as u64));
            epoch_bar.set_style(
                ProgressStyle::with_template("{prefix} epochs {bar:30} {pos}/{len}")
                    .expect("valid template"),
            );
            epoch_bar.set_prefix(label.to_string());
            epoch_bar.set_position(start_epoch as u64);
            let steps = multi.add(ProgressBar::new(total as u64));
            steps.set_style(
                ProgressStyle::with_template(
                    "{prefix} steps  {bar:30} {pos}/{len} [{elapsed_precise} < {eta_precise}] {msg}",
                )
                .expect("valid template"),
            );
            steps.set_prefix(label.to_string());
            steps.set_position(start as u64);
            Bars { multi, epochs: epoch_bar, steps }
        });
        Self { bars, label: label.into(), total, started: Instant::now(), start_step: start, quiet }
    }

    /// Reports a finished step.
    pub fn step(&self, step: usize, epoch: usize, loss: f32, lr: f64, samples_per_s: f64) {
        let msg = format!("epoch {epoch} loss {loss:.4} lr {lr:.2e} {samples_per_s:.1} samples/s");
        match &self.bars {
            Some(bars) => {
                bars.epochs.set_position(epoch as u64);
                bars.steps.set_position(step as u64);
                bars.steps.set_message(msg);
            }
            None if !self.quiet && (step.is_multiple_of(LOG_EVERY_STEPS) || step == self.total) => {
                let done = step.saturating_sub(self.start_step).max(1) as f64;
                let eta = self.started.elapsed().as_secs_f64() / done
                    * (self.total.saturating_sub(step)) as f64;
                println!("{} step {step}/{} {msg} eta {eta:.0}s", self.label, self.total);
            }
            None => {}
        }
    }

    /// Prints a line without breaking the bars.
    pub fn println(&self, line: &str) {
        match &self.bars {
            Some(bars) => {
                // Printing can only fail if the terminal went away; the line is lost then anyway.
                let _ = bars.multi.println(line);
            }
            None if !self.quiet => println!("{line}"),
            None => {}
        }
    }

    /// Removes the bars.
    pub fn finish(&self) {
        if let Some(bars) = &self.bars {
            bars.epochs.finish_and_clear();
            bars.steps.finish_and_clear();
        }
    }
}

static FONT: Once = Once::new();

/// Registers the embedded font as plotters' `sans-serif` (once per process).
pub fn register_font() {
    FONT.call_once(|| {
        // the bytes are a valid TrueType font shipped by the crate
        let _ = plotters::style::register_font(
            "sans-serif",
            FontStyle::Normal,
            epaint_default_fonts::HACK_REGULAR,
        );
    });
}

/// A named series of points for [`line_plot`].
#[derive(Debug, Clone)]
pub struct Series {
    /// Legend label.
    pub label: String,
    /// Points.
    pub points: Vec<(f64, f64)>,
    /// Colour index.
    pub color: usize,
}

/// Draws line series into a PNG (written to a temporary file, then renamed).
pub fn line_plot(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series],
) -> Result<()> {
    register_font();
    let tmp = path.with_extension("tmp.png");
    draw_lines(&tmp, title, x_label, y_label, series)
        .map_err(|e| TrainError::Other(format!("{}: plot failed: {e}", path.display())))?;
    std::fs::rename(&tmp, path).map_err(|e| TrainError::io(path, e))
}

fn draw_lines(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series],
) -> std::result::Result<(), Box<dyn std::error::Error>> {
    let root = BitMapBackend::new(path, (900, 540)).into_drawing_area();
    root.fill(&WHITE)?;
    let pts = series.iter().flat_map(|s| s.points.iter());
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for &(x, y) in pts.filter(|(x, y)| x.is_finite() && y.is_finite()) {
        (x0, x1, y0, y1) = (x0.min(x), x1.max(x), y0.min(y), y1.max(y));
    }
    if x0 > x1 {
        (x0, x1, y0, y1) = (0.0, 1.0, 0.0, 1.0);
    }
    if x1 - x0 < 1e-9 {
        x1 = x0 + 1.0;
    }
    let pad = ((y1 - y0) * 0.05).max(1e-6);
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(x0..x1, (y0 - pad)..(y1 + pad))?;
    chart.configure_mesh().x_desc(x_label).y_desc(y_label).draw()?;
    for s in series {
        let color = Palette99::pick(s.color).to_rgba();
        chart
            .draw_series(LineSeries::new(s.points.iter().copied(), color.stroke_width(2)))?
            .label(s.label.clone())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], color));
    }
    chart.configure_series_labels().background_style(WHITE.mix(0.8)).border_style(BLACK).draw()?;
    root.present()?;
    Ok(())
}

/// Redraws `loss.png` from `metrics.jsonl`: train and validation losses of both stages.
pub fn plot_losses(metrics: &Path, png: &Path) -> Result<()> {
    let records = read_jsonl(metrics)?;
    let mut series = Vec::new();
    for (i, (stage, kind)) in
        [("coarse", "train"), ("coarse", "val"), ("fine", "train"), ("fine", "val")]
            .iter()
            .enumerate()
    {
        let points: Vec<(f64, f64)> = records
            .iter()
            .filter(|r| r.stage == *stage && r.kind == *kind)
            .filter_map(|r| r.loss.map(|l| (r.step as f64, l as f64)))
            .collect();
        if !points.is_empty() {
            series.push(Series { label: format!("{stage} {kind}"), points, color: i });
        }
    }
    line_plot(png, "loss", "step", "loss", &series)
}

/// Redraws `registration.png` from `registration.jsonl`: on the left the model's RR and IR at
/// the largest τ_d (%) with the no-motion and oracle RR, on the right the model's and the
/// no-motion pose's median RTE (m) and RRE (°); both against training wall time (minutes).
pub fn plot_registration(records: &Path, png: &Path) -> Result<()> {
    let mut points = read_registration(records)?;
    points.sort_by(|a, b| a.elapsed_s.total_cmp(&b.elapsed_s));
    register_font();
    let tmp = png.with_extension("tmp.png");
    draw_registration(&tmp, &points)
        .map_err(|e| TrainError::Other(format!("{}: plot failed: {e}", png.display())))?;
    std::fs::rename(&tmp, png).map_err(|e| TrainError::io(png, e))
}

fn draw_registration(
    path: &Path,
    points: &[RegistrationRecord],
) -> std::result::Result<(), Box<dyn std::error::Error>> {
    let root = BitMapBackend::new(path, (1400, 540)).into_drawing_area();
    root.fill(&WHITE)?;
    let (left, right) = root.split_horizontally(700);
    let minutes = |r: &RegistrationRecord| r.elapsed_s / 60.0;
    let series = |f: &dyn Fn(&RegistrationRecord) -> Option<f64>| -> Vec<(f64, f64)> {
        points.iter().filter_map(|r| f(r).map(|v| (minutes(r), v))).collect()
    };
    let tau = points.first().and_then(|r| r.inlier_ratios.last()).map_or(0.0, |t| t.0);
    let recall = [
        ("model RR".to_string(), series(&|r| Some(100.0 * r.registration_recall)), 0),
        (format!("model IR@{tau}"), series(&|r| r.inlier_ratios.last().map(|t| 100.0 * t.1)), 1),
        ("no-motion RR".to_string(), series(&|r| Some(100.0 * r.no_motion_rr)), 2),
        ("oracle RR".to_string(), series(&|r| Some(100.0 * r.oracle_rr)), 3),
    ];
    let errors = [
        ("model median RTE (m)".to_string(), series(&|r| r.median_rte_m), 0),
        ("model median RRE (°)".to_string(), series(&|r| r.median_rre_deg), 1),
        ("no-motion median RTE (m)".to_string(), series(&|r| r.no_motion_median_rte_m), 2),
        ("no-motion median RRE (°)".to_string(), series(&|r| r.no_motion_median_rre_deg), 3),
    ];
    let x1 = points.iter().map(minutes).fold(1e-3, f64::max);
    for (area, title, y_label, lines, y_max) in [
        (&left, "registration recall and inlier ratio", "%", &recall, 100.0),
        (&right, "median pose errors over all pairs", "m / °", &errors, 0.0),
    ] {
        let top = lines
            .iter()
            .flat_map(|l| l.1.iter().map(|p| p.1))
            .filter(|v| v.is_finite())
            .fold(y_max, f64::max)
            .max(1.0);
        let mut chart = ChartBuilder::on(area)
            .caption(title, ("sans-serif", 22))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(0.0..x1 * 1.02, 0.0..top * 1.05)?;
        chart.configure_mesh().x_desc("training wall time (min)").y_desc(y_label).draw()?;
        for (label, pts, color) in lines.iter() {
            let color = Palette99::pick(*color).to_rgba();
            chart
                .draw_series(LineSeries::new(pts.iter().copied(), color.stroke_width(2)))?
                .label(label.clone())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], color));
            chart.draw_series(pts.iter().map(|&p| Circle::new(p, 3, color.filled())))?;
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()?;
    }
    root.present()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_append_after_a_kill_mid_write_keeps_every_whole_record() {
        let dir = std::env::temp_dir().join(format!("cfi2p-torn-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("metrics.jsonl");
        let rec = |step| MetricRecord {
            stage: "coarse".into(),
            step,
            epoch: 0,
            kind: "train".into(),
            loss: Some(1.0),
            lr: Some(1e-3),
            samples_per_s: None,
            candidates: None,
            note: None,
            host_reads: None,
        };
        let line = |step| serde_json::to_string(&rec(step)).unwrap();
        // killed between a whole record and its newline: the record stays
        std::fs::write(&path, format!("{}\n{}", line(1), line(2))).unwrap();
        append_jsonl(&path, &rec(3)).unwrap();
        let steps = |p: &Path| read_jsonl(p).unwrap().iter().map(|r| r.step).collect::<Vec<_>>();
        assert_eq!(steps(&path), vec![1, 2, 3]);
        // killed inside a record: the fragment is cut, the records before it stay
        let torn = line(2);
        std::fs::write(&path, format!("{}\n{}", line(1), &torn[..torn.len() / 2])).unwrap();
        append_jsonl(&path, &rec(3)).unwrap();
        assert_eq!(steps(&path), vec![1, 3]);
        // a file that is only a fragment, and a fresh one
        std::fs::write(&path, &torn[..5]).unwrap();
        append_jsonl(&path, &rec(4)).unwrap();
        assert_eq!(steps(&path), vec![4]);
        std::fs::remove_file(&path).unwrap();
        append_jsonl(&path, &rec(5)).unwrap();
        assert_eq!(std::fs::read_to_string(&path).unwrap(), format!("{}\n", line(5)));
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn jsonl_round_trip_keeps_the_last_line_per_step_and_plots() {
        let dir = std::env::temp_dir().join(format!("cfi2p-report-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("metrics.jsonl");
        let _ = std::fs::remove_file(&path);
        let rec = |step, loss| MetricRecord {
            stage: "coarse".into(),
            step,
            epoch: 0,
            kind: "train".into(),
            loss: Some(loss),
            lr: Some(1e-3),
            samples_per_s: None,
            candidates: None,
            note: None,
            host_reads: None,
        };
        for (s, l) in [(1, 3.0), (2, 2.0), (2, 2.5), (3, 1.0)] {
            append_jsonl(&path, &rec(s, l)).unwrap();
        }
        let back = read_jsonl(&path).unwrap();
        assert_eq!(back.iter().map(|r| r.step).collect::<Vec<_>>(), vec![1, 2, 3]);
        assert_eq!(back[1].loss, Some(2.5));
        let png = dir.join("loss.png");
        plot_losses(&path, &png).unwrap();
        let img = image::open(&png).unwrap();
        assert_eq!((img.width(), img.height()), (900, 540));
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn registration_records_keep_the_last_line_per_step_and_plot() {
        let dir = std::env::temp_dir().join(format!("cfi2p-report-reg-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("registration.jsonl");
        let _ = std::fs::remove_file(&path);
        let rec = |step, rr| RegistrationRecord {
            stage: "fine".into(),
            step,
            elapsed_s: 60.0 * step as f64,
            n_pairs: 8,
            registration_recall: rr,
            inlier_ratios: vec![(1.0, 0.1), (3.0, 0.4)],
            median_rte_m: (rr > 0.5).then_some(1.5),
            median_rre_deg: Some(12.0),
            no_motion_rr: 0.125,
            no_motion_median_rte_m: Some(4.0),
            no_motion_median_rre_deg: Some(40.0),
            oracle_rr: 1.0,
        };
        // step 10 evaluated twice (a resume): the second line wins
        for (s, rr) in [(0, 0.0), (10, 0.25), (10, 0.375), (20, 0.75)] {
            append_registration(&path, &rec(s, rr)).unwrap();
        }
        let back = read_registration(&path).unwrap();
        assert_eq!(back.iter().map(|r| r.step).collect::<Vec<_>>(), vec![0, 10, 20]);
        assert_eq!(back[1].registration_recall, 0.375);
        assert_eq!(back[2], rec(20, 0.75));
        let png = dir.join("registration.png");
        plot_registration(&path, &png).unwrap();
        let img = image::open(&png).unwrap();
        assert_eq!((img.width(), img.height()), (1400, 540));
        std::fs::write(&path, "{\"stage\": \"fine\"}\n").unwrap();
        let err = read_registration(&path).unwrap_err().to_string();
        assert!(err.contains("registration.jsonl") && err.contains("line 1"), "{err}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
