//! The experiment file: one TOML with a table per concern (spec §4, §5).
//!
//! ```toml
//! [data]             # cfi2p_data::config::DataConfig (dataset, root, splits, processing)
//! [model]            # preset = "official" | "tiny"; [model.overrides] = any FineI2PConfig field
//! [supervision]      # cfi2p_supervision::SupervisionConfig (W^c kind, σ, fine τ, reductions)
//! [optimizer]        # Adam: betas, epsilon, L2 weight decay, gradient value clipping
//! [schedule.coarse]  # StepLR per stage: lr, gamma, step_epochs
//! [schedule.fine]
//! [train]            # seed; [train.coarse] / [train.fine]: epochs, batch sizes, validation
//! [evaluation]       # split, PnP method, count rule, metric thresholds
//! [output]           # where runs go
//! ```
//!
//! Every table rejects unknown keys; an error names the key and the file. `[model.overrides]`
//! is checked against the preset's own key tree, so a misspelled model key is an error too (the
//! Burn `Config` derive alone would ignore it, style-anchors §1.1).

use std::path::{Path, PathBuf};

use cfi2p_data::config::DataConfig;
use cfi2p_data::kitti::Split;
use cfi2p_geometry::metrics::MetricThresholds;
use cfi2p_geometry::pnp::{PnpMethod, RansacParams};
use cfi2p_model::DeviceSpec;
use cfi2p_model::fine::{CountRule, FineI2PConfig};
use cfi2p_supervision::{PatchGrid, SupervisionConfig};
use serde::{Deserialize, Serialize};

/// A config file that could not be read or is invalid; the message names the file.
#[derive(Debug, thiserror::Error)]
#[error("config {path}: {message}")]
pub struct ConfigError {
    /// The file.
    pub path: PathBuf,
    /// What is wrong (for an unknown key, the key).
    pub message: String,
}

/// The whole experiment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExperimentConfig {
    /// Dataset and processing.
    pub data: DataConfig,
    /// Network sizes.
    pub model: ModelSection,
    /// Targets and losses.
    #[serde(default)]
    pub supervision: SupervisionConfig,
    /// Adam settings shared by both stages.
    #[serde(default)]
    pub optimizer: OptimizerConfig,
    /// Learning-rate schedules.
    #[serde(default)]
    pub schedule: ScheduleSection,
    /// Stage lengths, batch sizes, validation.
    #[serde(default)]
    pub train: TrainSection,
    /// Test protocol.
    #[serde(default)]
    pub evaluation: EvaluationConfig,
    /// Output folders.
    #[serde(default)]
    pub output: OutputConfig,
}

/// The top-level tables of an experiment config.
const TABLES: [&str; 8] =
    ["data", "model", "supervision", "optimizer", "schedule", "train", "evaluation", "output"];

/// Names a misspelt top-level table before serde does: `[dta]` next to `[data.synthetic]`
/// would otherwise surface as a missing `kind` of `[data]`.
fn check_tables(text: &str) -> Result<(), String> {
    // a file that is not TOML at all gets toml's own error from the full parse
    let Ok(table) = text.parse::<toml::Table>() else { return Ok(()) };
    match table.keys().find(|k| !TABLES.contains(&k.as_str())) {
        Some(unknown) => Err(format!(
            "unknown table or key `{unknown}` at the top level (expected one of: {})",
            TABLES.join(", ")
        )),
        None => Ok(()),
    }
}

/// A named model size.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ModelPreset {
    /// The released KITTI configuration (8,546,524 parameters).
    Official,
    /// A small network for CPU demos and tests, sized for `SyntheticConfig::tiny()` with
    /// `tiny_processing()` (a 64×16 grid at 1/4 scale, 4096 points, 128 nodes).
    Tiny,
}

/// `[model]`: a preset and overrides of any [`FineI2PConfig`] field (the coarse sizes under
/// `coarse`, e.g. `[model.overrides.coarse.image] image_w = 80`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelSection {
    /// The starting sizes.
    pub preset: ModelPreset,
    /// Field overrides, same key tree as the preset's [`FineI2PConfig`].
    #[serde(default)]
    pub overrides: toml::Table,
}

impl ModelPreset {
    /// The preset's sizes.
    pub fn config(self) -> FineI2PConfig {
        match self {
            ModelPreset::Official => FineI2PConfig::new(),
            ModelPreset::Tiny => tiny_model(),
        }
    }
}

/// The tiny preset: [`FineI2PConfig::tiny`] (a 64×16 grid at 1/4 scale, for
/// `tiny_processing()`).
pub fn tiny_model() -> FineI2PConfig {
    FineI2PConfig::tiny()
}

impl ModelSection {
    /// The resolved model sizes: the preset with the overrides applied; an override naming a
    /// key the preset does not have is an error naming its dotted path.
    pub fn resolve(&self) -> Result<FineI2PConfig, String> {
        let base = toml::Value::try_from(self.preset.config()).map_err(|e| e.to_string())?;
        let mut merged = base;
        merge_checked(&mut merged, &self.overrides, "model.overrides")?;
        merged.try_into().map_err(|e: toml::de::Error| format!("model.overrides: {e}"))
    }
}

fn merge_checked(base: &mut toml::Value, overrides: &toml::Table, at: &str) -> Result<(), String> {
    let table = base.as_table_mut().ok_or_else(|| format!("`{at}` is not a table"))?;
    for (key, value) in overrides {
        let path = format!("{at}.{key}");
        let Some(slot) = table.get_mut(key) else {
            let mut known: Vec<&String> = table.keys().collect();
            known.sort();
            return Err(format!("unknown key `{path}` (known here: {known:?})"));
        };
        match (slot.is_table(), value) {
            (true, toml::Value::Table(inner)) => merge_checked(slot, inner, &path)?,
            (true, _) => return Err(format!("`{path}` must be a table")),
            (false, toml::Value::Table(_)) => return Err(format!("`{path}` is not a table")),
            (false, v) => *slot = v.clone(),
        }
    }
    Ok(())
}

/// `[optimizer]`: Adam with L2 weight decay added to the gradient (torch `Adam(weight_decay)`,
/// not AdamW) and element-wise gradient value clipping before the update.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OptimizerConfig {
    /// β₁.
    pub beta1: f32,
    /// β₂.
    pub beta2: f32,
    /// ε (torch's default 1e-8; Burn's own default is 1e-5).
    pub epsilon: f32,
    /// L2 coefficient added to the gradient.
    pub weight_decay: f32,
    /// `clip_grad_value_` bound; `None` disables clipping.
    pub grad_clip_value: Option<f32>,
}

impl Default for OptimizerConfig {
    fn default() -> Self {
        Self {
            beta1: 0.9,
            beta2: 0.99,
            epsilon: 1e-8,
            weight_decay: 1e-6,
            grad_clip_value: Some(1.0),
        }
    }
}

/// StepLR: `lr · gamma^⌊epoch / step_epochs⌋`, stepped once per epoch (torch `StepLR`), and
/// optionally a final annealing phase: from `anneal_from_epoch` on, the rate is also multiplied
/// by `anneal_factor` (a short run ends at a rate where checkpoints still differ a lot).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StepLrConfig {
    /// Initial learning rate.
    pub lr: f64,
    /// Decay factor.
    pub gamma: f64,
    /// Epochs between decays.
    pub step_epochs: usize,
    /// First epoch (0-based) of the annealing phase; none by default (the reference).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub anneal_from_epoch: Option<usize>,
    /// The annealing phase's extra factor, in (0, 1].
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub anneal_factor: f64,
}

fn one() -> f64 {
    1.0
}

fn is_one(x: &f64) -> bool {
    *x == 1.0
}

impl StepLrConfig {
    /// StepLR without annealing.
    pub fn step(lr: f64, gamma: f64, step_epochs: usize) -> Self {
        Self { lr, gamma, step_epochs, anneal_from_epoch: None, anneal_factor: 1.0 }
    }

    /// The learning rate of `epoch` (0-based).
    pub fn lr_at(&self, epoch: usize) -> f64 {
        let annealed = self.anneal_from_epoch.is_some_and(|from| epoch >= from);
        let factor = if annealed { self.anneal_factor } else { 1.0 };
        self.lr * self.gamma.powi((epoch / self.step_epochs.max(1)) as i32) * factor
    }
}

/// `[schedule]`: one StepLR per stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ScheduleSection {
    /// Coarse stage.
    pub coarse: StepLrConfig,
    /// Fine stage.
    pub fine: StepLrConfig,
}

impl Default for ScheduleSection {
    fn default() -> Self {
        Self { coarse: StepLrConfig::step(1e-3, 0.8, 6), fine: StepLrConfig::step(5e-4, 0.6, 1) }
    }
}

/// One training stage's length, batches and validation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StageConfig {
    /// Epochs.
    pub epochs: usize,
    /// Training batch size (the last incomplete batch is dropped, as `drop_last = True`).
    pub batch_size: usize,
    /// Validation batch size.
    pub val_batch_size: usize,
    /// Validate every this many global steps, step 0 included.
    pub val_every_steps: usize,
    /// Validate on at most this many batches (`None`: the whole split).
    #[serde(default)]
    pub val_max_batches: Option<usize>,
    /// Stop after this many steps in all (`None`: run every epoch).
    #[serde(default)]
    pub max_steps: Option<usize>,
    /// Write the last checkpoint every this many steps, besides each validation and the end.
    #[serde(default)]
    pub checkpoint_every_steps: Option<usize>,
    /// Fine stage only: run the test protocol (`[evaluation]`: split, `max_pairs`, PnP) at step
    /// 0, every this many steps and at the end, into `registration.jsonl` and
    /// `registration.png` (RR, IR, median RTE / RRE against training wall time).
    #[serde(default)]
    pub eval_every_steps: Option<usize>,
    /// Which checkpoint `best.json` names (what evaluation and the fine stage load).
    #[serde(default)]
    pub best: BestCheckpoint,
}

/// What `best.json` of a stage points at.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BestCheckpoint {
    /// The lowest validation loss (the released scripts).
    #[default]
    ValLoss,
    /// The last validated one: for a fine stage validated on predicted candidates, whose loss
    /// can favour an untrained head that sends everything to the dustbins.
    Last,
}

/// `[train]`: the seed and both stages.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainSection {
    /// Seeds the model initialisation, dropout and the fine sampling's random fills (per step).
    pub seed: u64,
    /// A step whose loss or gradients are NaN or infinite is skipped (no update of weights,
    /// BatchNorm statistics or optimiser); this many in a row stop the run with an error.
    pub max_nonfinite_in_a_row: usize,
    /// Data-parallel training: one replica per device (`["cuda:0", "cuda:1"]`), each on a
    /// disjoint shard of every batch, gradients averaged with Burn's `all_reduce` (module
    /// `parallel`). Empty (the default): the single device of `--backend`. Every entry must be
    /// of the `--backend` backend; two or more need a backend with collectives (cuda), and
    /// each stage's batch size a multiple of their count.
    pub devices: Vec<String>,
    /// Coarse stage.
    pub coarse: StageConfig,
    /// Fine stage.
    pub fine: StageConfig,
}

impl TrainSection {
    /// `devices`, parsed: all of one backend, each named once.
    pub fn device_specs(&self) -> Result<Vec<DeviceSpec>, String> {
        let mut specs: Vec<DeviceSpec> = Vec::with_capacity(self.devices.len());
        for name in &self.devices {
            let spec: DeviceSpec = name.parse().map_err(|e| format!("train.devices: {e}"))?;
            if let Some(first) = specs.first().filter(|f| f.backend != spec.backend) {
                return Err(format!(
                    "train.devices: `{name}` is not a {} device like `{first}` (one backend per run)",
                    first.backend
                ));
            }
            if specs.contains(&spec) {
                return Err(format!("train.devices: `{spec}` is listed twice"));
            }
            specs.push(spec);
        }
        Ok(specs)
    }
}

impl Default for TrainSection {
    fn default() -> Self {
        Self {
            seed: 2023,
            max_nonfinite_in_a_row: 5,
            devices: Vec::new(),
            coarse: StageConfig {
                epochs: 60,
                batch_size: 8,
                val_batch_size: 8,
                val_every_steps: 500,
                val_max_batches: None,
                max_steps: None,
                checkpoint_every_steps: None,
                eval_every_steps: None,
                best: BestCheckpoint::ValLoss,
            },
            fine: StageConfig {
                epochs: 5,
                batch_size: 3,
                val_batch_size: 8,
                val_every_steps: 500,
                val_max_batches: None,
                max_steps: None,
                checkpoint_every_steps: None,
                eval_every_steps: None,
                best: BestCheckpoint::ValLoss,
            },
        }
    }
}

/// `[evaluation]`: the test protocol (spec §5).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvaluationConfig {
    /// Which split to evaluate.
    pub split: SplitName,
    /// Evaluate at most this many pairs (`None`: all).
    pub max_pairs: Option<usize>,
    /// The PnP solver.
    pub pnp: PnpMethod,
    /// RANSAC inlier threshold, pixels at 1/4 scale (the reference's `reprojectionError = 1`
    /// on its 128×40 grid); the local-optimisation gates scale with it.
    pub ransac_threshold_px: f64,
    /// How many points each candidate keeps (spec §5 step 2).
    pub count_rule: CountRule,
    /// Success and inlier thresholds (τ_t, τ_r, τ_d, τ_m).
    pub thresholds: MetricThresholds,
    /// Test-time refinement: after the pose, run the network again on the cloud moved by it
    /// (a nearly aligned pair) and compose the two poses, this many times. 0 (the reference's
    /// protocol) solves once. IR and FMR are always the first pass's matches.
    pub refine_passes: usize,
    /// Which of the poses (the first and each pass's) refinement returns.
    pub refine_select: RefineSelect,
    /// In each refinement pass, drop the matches whose point, under the pose being refined,
    /// lies behind the camera or projects more than this many pixels (1/4 scale) outside the
    /// grid: the network places points it cannot see at the picture's edge, and after the
    /// first pose it is known which those are. `None` (the default) keeps every match.
    pub refine_view_margin_px: Option<f64>,
}

/// `[evaluation] refine_select`: the pose test-time refinement returns.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RefineSelect {
    /// The pose, among the first and every pass's, that reprojects the most of all passes'
    /// matches (each pass's cloud mapped back) within the RANSAC threshold; ties keep the
    /// earlier pose. A pass that goes astray is outvoted by the matches of the others.
    #[default]
    Consensus,
    /// The last pass's pose, whatever its support.
    Last,
}

/// More refinement passes than this is a typo, not a protocol (each pass is a full forward).
pub const MAX_REFINE_PASSES: usize = 8;

impl Default for EvaluationConfig {
    fn default() -> Self {
        Self {
            split: SplitName::Test,
            max_pairs: None,
            pnp: PnpMethod::Default,
            ransac_threshold_px: RansacParams::default().threshold_px,
            count_rule: CountRule::Code,
            thresholds: MetricThresholds::default(),
            refine_passes: 0,
            refine_select: RefineSelect::default(),
            refine_view_margin_px: None,
        }
    }
}

impl EvaluationConfig {
    /// The RANSAC parameters of the chosen method (the reference call's controls).
    pub fn ransac(&self) -> RansacParams {
        let base = RansacParams::default();
        let scale = self.ransac_threshold_px / base.threshold_px;
        RansacParams {
            method: self.pnp,
            threshold_px: self.ransac_threshold_px,
            lo_thresholds_px: base.lo_thresholds_px.iter().map(|t| t * scale).collect(),
            ..base
        }
    }
}

/// A split name in a config.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SplitName {
    /// Training split.
    Train,
    /// Validation split.
    Val,
    /// Test split.
    Test,
}

impl From<SplitName> for Split {
    fn from(s: SplitName) -> Split {
        match s {
            SplitName::Train => Split::Train,
            SplitName::Val => Split::Val,
            SplitName::Test => Split::Test,
        }
    }
}

/// `[output]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OutputConfig {
    /// Folder holding the runs (relative paths are relative to the working directory).
    pub dir: PathBuf,
    /// Run name prefix (the run folder is `<name>-<unix time>`).
    pub name: String,
}

impl Default for OutputConfig {
    fn default() -> Self {
        Self { dir: PathBuf::from("runs"), name: "run".into() }
    }
}

impl ExperimentConfig {
    /// Reads and checks a config file; a relative `data.root` is resolved against the file's
    /// folder.
    pub fn from_file(path: impl AsRef<Path>) -> Result<Self, ConfigError> {
        let path = path.as_ref();
        let err = |message: String| ConfigError { path: path.to_path_buf(), message };
        let text = std::fs::read_to_string(path).map_err(|e| err(format!("cannot read: {e}")))?;
        check_tables(&text).map_err(err)?;
        let mut config: ExperimentConfig = toml::from_str(&text).map_err(|e| err(e.to_string()))?;
        if let (Some(root), Some(dir)) = (&config.data.root, path.parent())
            && root.is_relative()
        {
            config.data.root = Some(dir.join(root));
        }
        config.validate().map_err(err)?;
        Ok(config)
    }

    /// Parses a config from text (relative roots stay as written).
    pub fn from_toml(text: &str) -> Result<Self, String> {
        check_tables(text)?;
        let config: ExperimentConfig = toml::from_str(text).map_err(|e| e.to_string())?;
        config.validate()?;
        Ok(config)
    }

    /// The config as TOML (the resolved file saved in each run).
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("an experiment config always serialises")
    }

    /// The model sizes (see [`ModelSection::resolve`]).
    pub fn model_config(&self) -> Result<FineI2PConfig, String> {
        self.model.resolve()
    }

    /// The supervision grid: the data's 1/4-scale grid cut into the model's patches.
    pub fn patch_grid(&self) -> Result<PatchGrid, String> {
        let model = self.model_config()?;
        let (width, height) = self.data.processing().grid_size();
        let grid = PatchGrid { width, height, patch_size: model.coarse.image.patch_size };
        grid.validate().map_err(|e| e.to_string())?;
        Ok(grid)
    }

    /// Cross-table checks: the model's image size equals the data grid, the point proxies fit
    /// in the nodes, every count is positive and every threshold in range.
    pub fn validate(&self) -> Result<(), String> {
        let processing = self.data.processing();
        // first: the processing's ranges are otherwise only checked at a run's first sample
        processing.validate().map_err(|e| format!("data.processing: {e}"))?;
        let model = self.model_config()?;
        let (gw, gh) = processing.grid_size();
        let image = &model.coarse.image;
        if (image.image_w, image.image_h) != (gw, gh) {
            return Err(format!(
                "model image {}×{} (model.overrides.coarse.image.image_w/_h) differs from the data \
                 grid {gw}×{gh} (crop × grid_scale)",
                image.image_w, image.image_h
            ));
        }
        if model.coarse.point.num_proxy > processing.num_nodes {
            return Err(format!(
                "model num_proxy {} exceeds data num_nodes {}",
                model.coarse.point.num_proxy, processing.num_nodes
            ));
        }
        self.patch_grid()?;
        self.supervision.validate().map_err(|e| format!("supervision: {e}"))?;
        self.evaluation.thresholds.validate().map_err(|e| format!("evaluation.thresholds: {e}"))?;
        self.evaluation
            .ransac()
            .validate()
            .map_err(|e| format!("evaluation.ransac_threshold_px: {e}"))?;
        if let Some(m) = self.evaluation.refine_view_margin_px
            && !(m.is_finite() && m >= 0.0)
        {
            return Err(format!(
                "evaluation.refine_view_margin_px = {m} (a finite number of pixels, at least 0)"
            ));
        }
        if self.evaluation.refine_passes > MAX_REFINE_PASSES {
            return Err(format!(
                "evaluation.refine_passes = {} (at most {MAX_REFINE_PASSES})",
                self.evaluation.refine_passes
            ));
        }
        for (name, stage) in
            [("train.coarse", &self.train.coarse), ("train.fine", &self.train.fine)]
        {
            if stage.batch_size == 0 || stage.val_batch_size == 0 || stage.val_every_steps == 0 {
                return Err(format!("{name}: batch sizes and val_every_steps must be ≥ 1"));
            }
            if stage.eval_every_steps == Some(0) {
                return Err(format!("{name}.eval_every_steps must be ≥ 1"));
            }
        }
        let devices = self.train.device_specs()?;
        if !devices.is_empty() {
            for (name, stage) in
                [("train.coarse", &self.train.coarse), ("train.fine", &self.train.fine)]
            {
                if !stage.batch_size.is_multiple_of(devices.len()) {
                    return Err(format!(
                        "{name}.batch_size = {} is not a multiple of the {} train.devices: every \
                         device gets an equal shard of each batch",
                        stage.batch_size,
                        devices.len()
                    ));
                }
            }
        }
        if self.train.max_nonfinite_in_a_row == 0 {
            return Err("train.max_nonfinite_in_a_row must be ≥ 1".into());
        }
        if self.train.coarse.eval_every_steps.is_some() {
            return Err("train.coarse.eval_every_steps: registration needs the fine stage; set \
                        it in [train.fine]"
                .into());
        }
        for (name, s) in
            [("schedule.coarse", &self.schedule.coarse), ("schedule.fine", &self.schedule.fine)]
        {
            if !(s.lr > 0.0 && s.gamma > 0.0) || s.step_epochs == 0 {
                return Err(format!("{name}: lr and gamma must be > 0 and step_epochs ≥ 1"));
            }
            if !(s.anneal_factor > 0.0 && s.anneal_factor <= 1.0) {
                return Err(format!("{name}: anneal_factor must be in (0, 1]"));
            }
        }
        let o = &self.optimizer;
        if !(0.0..1.0).contains(&o.beta1) || !(0.0..1.0).contains(&o.beta2) || !(o.epsilon > 0.0) {
            return Err("optimizer: betas must be in [0, 1) and epsilon > 0".into());
        }
        if o.grad_clip_value.is_some_and(|v| !(v > 0.0)) {
            return Err("optimizer.grad_clip_value must be > 0".into());
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MINIMAL: &str = "[data]\nkind = \"synthetic\"\n[model]\npreset = \"tiny\"\n";

    #[test]
    fn defaults_are_the_official_kitti_hyperparameters() {
        let c = ExperimentConfig::from_toml(MINIMAL).unwrap();
        assert_eq!((c.optimizer.beta1, c.optimizer.beta2), (0.9, 0.99));
        assert_eq!(c.optimizer.weight_decay, 1e-6);
        assert_eq!(c.optimizer.grad_clip_value, Some(1.0));
        assert_eq!(c.schedule.coarse, StepLrConfig::step(1e-3, 0.8, 6));
        assert_eq!((c.train.coarse.epochs, c.train.coarse.batch_size), (60, 8));
        assert_eq!((c.train.fine.epochs, c.train.fine.batch_size), (5, 3));
        assert_eq!(c.train.seed, 2023);
        assert!((c.schedule.coarse.lr_at(6) - 8e-4).abs() < 1e-12);
        assert_eq!(c.schedule.coarse.lr_at(5), 1e-3);
    }

    #[test]
    fn annealing_multiplies_the_step_schedule_from_its_epoch_on() {
        let text = format!(
            "{MINIMAL}[schedule.coarse]\nlr = 1e-3\ngamma = 0.5\nstep_epochs = 2\n\
             anneal_from_epoch = 3\nanneal_factor = 0.1\n"
        );
        let s = ExperimentConfig::from_toml(&text).unwrap().schedule.coarse;
        let rates: Vec<f64> = (0..5).map(|e| s.lr_at(e)).collect();
        let expected = [1e-3, 1e-3, 5e-4, 5e-5, 2.5e-5];
        for (r, e) in rates.iter().zip(expected) {
            assert!((r - e).abs() < 1e-15, "{rates:?}");
        }
        // the default schedule has no annealing phase
        assert_eq!(
            ExperimentConfig::from_toml(MINIMAL).unwrap().schedule.fine.anneal_from_epoch,
            None
        );
        let bad = text.replace("anneal_factor = 0.1", "anneal_factor = 1.5");
        let e = ExperimentConfig::from_toml(&bad).unwrap_err();
        assert!(e.contains("schedule.coarse") && e.contains("anneal_factor"), "{e}");
    }

    /// Fuzz finding (`cfi2p-fuzz --target experiment-toml --replay 0xabad30ac50becb84`, in
    /// `configs/nuscenes-scene0916.toml`): a NaN perturbation amplitude passed validation.
    #[test]
    fn a_nan_perturbation_is_rejected_when_the_config_is_read() {
        let bad = format!(
            "{MINIMAL}[data.processing.perturbation]\nrotation_max_rad = [0.0, 1.5707963, nan]\n"
        );
        let e = ExperimentConfig::from_toml(&bad).unwrap_err();
        assert!(e.contains("data.processing") && e.contains("rotation_max_rad[2]"), "{e}");
    }

    #[test]
    fn unknown_keys_are_named() {
        let bad = format!("{MINIMAL}[train]\nseeed = 3\n");
        let e = ExperimentConfig::from_toml(&bad).unwrap_err();
        assert!(e.contains("seeed"), "{e}");
        let bad = format!("{MINIMAL}[model.overrides]\nsinkhorn_iter = 3\n");
        let e = ExperimentConfig::from_toml(&bad).unwrap_err();
        assert!(e.contains("model.overrides.sinkhorn_iter"), "{e}");
        let bad = format!("{MINIMAL}[model.overrides.coarse.image]\npatch = 3\n");
        let e = ExperimentConfig::from_toml(&bad).unwrap_err();
        assert!(e.contains("model.overrides.coarse.image.patch"), "{e}");
        let e = ExperimentConfig::from_toml(&format!("{MINIMAL}[extra]\n")).unwrap_err();
        assert!(e.contains("extra"), "{e}");
    }

    #[test]
    fn the_table_list_is_the_config_s_own() {
        // `TABLES` repeats the struct's field names: a field added there must be added here
        let config = ExperimentConfig::from_toml(MINIMAL).unwrap();
        let value = toml::Table::try_from(&config).unwrap();
        let mut ours: Vec<&str> = value.keys().map(String::as_str).collect();
        let mut listed = TABLES.to_vec();
        ours.sort_unstable();
        listed.sort_unstable();
        assert_eq!(ours, listed);
    }

    #[test]
    fn a_misspelt_table_is_named_with_the_file() {
        // `[dta]` with the sub-tables still under `data`: serde alone says "missing field `kind`"
        let text = "[dta]\nkind = \"synthetic\"\n[data.synthetic]\ntrain_scenes = 2\n\
                    [model]\npreset = \"tiny\"\n";
        let dir = std::env::temp_dir().join(format!("cfi2p-dta-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("typo.toml");
        std::fs::write(&path, text).unwrap();
        let message = ExperimentConfig::from_file(&path).unwrap_err().to_string();
        std::fs::remove_dir_all(&dir).unwrap();
        assert!(
            message.contains("typo.toml") && message.contains("`dta`") && !message.contains("kind"),
            "{message}"
        );
    }

    #[test]
    fn overrides_apply_and_sizes_are_checked() {
        let text = format!("{MINIMAL}[model.overrides]\nsinkhorn_iters = 7\n");
        let c = ExperimentConfig::from_toml(&text).unwrap();
        assert_eq!(c.model_config().unwrap().sinkhorn_iters, 7);
        let text = format!("{MINIMAL}[model.overrides.coarse.image]\nimage_w = 80\n");
        let e = ExperimentConfig::from_toml(&text).unwrap_err();
        assert!(e.contains("differs from the data grid"), "{e}");
        let grid = ExperimentConfig::from_toml(MINIMAL).unwrap().patch_grid().unwrap();
        assert_eq!((grid.width, grid.height, grid.patch_size), (64, 16, 4));
    }

    #[test]
    fn eval_every_steps_is_for_the_fine_stage() {
        let with = |table: &str, v: &str| {
            ExperimentConfig::from_toml(&format!(
                "{MINIMAL}[train.{table}]\nepochs = 1\nbatch_size = 1\nval_batch_size = 1\n\
                 val_every_steps = 1\neval_every_steps = {v}\n"
            ))
        };
        assert_eq!(with("fine", "5").unwrap().train.fine.eval_every_steps, Some(5));
        assert!(with("fine", "0").unwrap_err().contains("eval_every_steps"));
        assert!(with("coarse", "5").unwrap_err().contains("[train.fine]"));
    }

    #[test]
    fn a_whole_model_config_is_a_valid_override() {
        // what the GPU tests do to train without dropout: the resolved sizes, changed, written
        // back as the overrides, resolve to themselves (and survive the run folder's round trip)
        let json = |m: &FineI2PConfig| serde_json::to_value(m).unwrap();
        let mut c = ExperimentConfig::from_toml(MINIMAL).unwrap();
        let model = c.model_config().unwrap().without_dropout();
        assert_ne!(json(&model), json(&c.model_config().unwrap()));
        c.model.overrides = toml::Table::try_from(&model).unwrap();
        assert_eq!(json(&c.model_config().unwrap()), json(&model));
        let back = ExperimentConfig::from_toml(&c.to_toml()).unwrap();
        assert_eq!(json(&back.model_config().unwrap()), json(&model));
    }

    #[test]
    fn device_lists_are_checked_when_the_config_is_read() {
        const STAGE: &str = "epochs = 1\nval_batch_size = 1\nval_every_steps = 1\n";
        let with = |devices: &str| {
            ExperimentConfig::from_toml(&format!(
                "{MINIMAL}[train]\ndevices = {devices}\n[train.coarse]\n{STAGE}batch_size = 4\n\
                 [train.fine]\n{STAGE}batch_size = 2\n"
            ))
        };
        let c = with(r#"["cuda:0", "cuda:1"]"#).unwrap();
        let specs = c.train.device_specs().unwrap();
        assert_eq!(specs.iter().map(|d| d.to_string()).collect::<Vec<_>>(), ["cuda:0", "cuda:1"]);
        assert!(
            ExperimentConfig::from_toml(MINIMAL).unwrap().train.device_specs().unwrap().is_empty()
        );
        let e = with(r#"["cuda:0", "cuda:1", "cuda:2"]"#).unwrap_err();
        assert!(
            e.contains("train.coarse.batch_size = 4") && e.contains("multiple of the 3"),
            "{e}"
        );
        let e = with(r#"["cuda:0", "wgpu:1"]"#).unwrap_err();
        assert!(e.contains("`wgpu:1` is not a cuda device"), "{e}");
        let e = with(r#"["cuda:1", "cuda:1"]"#).unwrap_err();
        assert!(e.contains("`cuda:1` is listed twice"), "{e}");
        let e = with(r#"["cuda:one"]"#).unwrap_err();
        assert!(e.contains("train.devices") && e.contains("cuda:one"), "{e}");
    }

    #[test]
    fn refinement_defaults_to_the_reference_protocol_and_is_bounded() {
        let c = ExperimentConfig::from_toml(MINIMAL).unwrap();
        assert_eq!(c.evaluation.refine_passes, 0);
        let text = format!("{MINIMAL}[evaluation]\nrefine_passes = 2\n");
        assert_eq!(ExperimentConfig::from_toml(&text).unwrap().evaluation.refine_passes, 2);
        let text = format!("{MINIMAL}[evaluation]\nrefine_passes = 100\n");
        let e = ExperimentConfig::from_toml(&text).unwrap_err().to_string();
        assert!(e.contains("refine_passes"), "{e}");
    }

    #[test]
    fn refinement_selects_by_consensus_unless_told() {
        let c = ExperimentConfig::from_toml(MINIMAL).unwrap();
        assert_eq!(c.evaluation.refine_select, RefineSelect::Consensus);
        let text = format!("{MINIMAL}[evaluation]\nrefine_select = \"last\"\n");
        let c = ExperimentConfig::from_toml(&text).unwrap();
        assert_eq!(c.evaluation.refine_select, RefineSelect::Last);
        let text = format!("{MINIMAL}[evaluation]\nrefine_view_margin_px = 1.5\n");
        let c = ExperimentConfig::from_toml(&text).unwrap();
        assert_eq!(c.evaluation.refine_view_margin_px, Some(1.5));
        for bad in ["-1.0", "nan"] {
            let text = format!("{MINIMAL}[evaluation]\nrefine_view_margin_px = {bad}\n");
            let e = ExperimentConfig::from_toml(&text).unwrap_err().to_string();
            assert!(e.contains("refine_view_margin_px"), "{e}");
        }
        let text = format!("{MINIMAL}[evaluation]\nrefine_select = \"best\"\n");
        let e = ExperimentConfig::from_toml(&text).unwrap_err();
        assert!(e.contains("best") && e.contains("consensus"), "{e}");
    }

    #[test]
    fn ransac_threshold_defaults_to_the_reference_and_scales_the_lo_gates() {
        let c = ExperimentConfig::from_toml(MINIMAL).unwrap();
        assert_eq!(c.evaluation.ransac(), RansacParams::default());
        let text = format!("{MINIMAL}[evaluation]\nransac_threshold_px = 2.0\n");
        let r = ExperimentConfig::from_toml(&text).unwrap().evaluation.ransac();
        assert_eq!(r.threshold_px, 2.0);
        assert_eq!(r.lo_thresholds_px, vec![8.0, 5.0]);
        for bad in ["0.0", "-1.0", "nan"] {
            let text = format!("{MINIMAL}[evaluation]\nransac_threshold_px = {bad}\n");
            let e = ExperimentConfig::from_toml(&text).unwrap_err();
            assert!(e.contains("ransac_threshold_px"), "{bad}: {e}");
        }
    }

    #[test]
    fn resolved_config_round_trips() {
        let text = format!("{MINIMAL}[model.overrides]\nsinkhorn_iters = 7\n");
        let c = ExperimentConfig::from_toml(&text).unwrap();
        let back = ExperimentConfig::from_toml(&c.to_toml()).unwrap();
        assert_eq!(back, c);
    }
}
