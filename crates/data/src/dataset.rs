//! Datasets as indexable sample lists with deterministic seeding and parallel loading.
//!
//! Seeds: an evaluation sample `i` always uses `sample_seed(base, None, i)`, so every evaluation
//! of a test set sees the same point subsets, perturbations and nodes (the reference's test is
//! unseeded, spec §10); a training sample uses `sample_seed(base, Some(epoch), i)`, new draws
//! every epoch.

use rayon::prelude::*;

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::config::{BadSamples, DataConfig, DatasetChoice};
use crate::kitti::{KittiNpyLayout, KittiSampleRef, KittiSplits, Split};
use crate::kitti_raw::KittiRawLayout;
use crate::nuscenes::{AccumulationUsed, NuScenesConfig, NuScenesDevkit, NuScenesSampleRef};
use crate::nuscenes_npy::NuScenesNpyLayout;
use crate::process::{CameraFrame, Mode, ProcessingConfig, process_frame};
use crate::synthetic::{SyntheticConfig, SyntheticFrame};
use crate::{DataError, Sample, SeededDraws};

/// The seed of sample `index`: SplitMix64 of the base seed, the epoch (training) and the index.
pub fn sample_seed(base_seed: u64, epoch: Option<u64>, index: usize) -> u64 {
    let mut state = base_seed;
    let mut mix = |value: u64| {
        state = splitmix64(state ^ value.wrapping_mul(0x9E37_79B9_7F4A_7C15));
    };
    mix(epoch.map_or(u64::MAX, |e| e));
    mix(index as u64);
    state
}

fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Where KITTI frames come from.
#[derive(Debug, Clone)]
pub enum KittiSource {
    /// The official layout, voxelised on the fly.
    Raw(KittiRawLayout),
    /// The reference's preprocessed npy layout.
    Npy(KittiNpyLayout),
}

impl KittiSource {
    fn num_frames(&self, sequence: u32) -> Result<usize, DataError> {
        match self {
            Self::Raw(layout) => layout.num_frames(sequence),
            Self::Npy(layout) => layout.num_frames(sequence),
        }
    }

    fn load(&self, sample: KittiSampleRef) -> Result<CameraFrame, DataError> {
        match self {
            Self::Raw(layout) => layout.load(sample),
            Self::Npy(layout) => layout.load(sample),
        }
    }

    fn cache_calib(&mut self, sequence: u32) -> Result<(), DataError> {
        match self {
            Self::Raw(layout) => layout.calib(sequence).map(|_| ()),
            Self::Npy(layout) => layout.calib(sequence).map(|_| ()),
        }
    }
}

/// One KITTI split, processed with the reference pipeline.
#[derive(Debug, Clone)]
pub struct KittiDataset {
    source: KittiSource,
    samples: Vec<KittiSampleRef>,
    pub split: Split,
    pub mode: Mode,
    pub config: ProcessingConfig,
    pub base_seed: u64,
}

impl KittiDataset {
    /// Lists the split's samples and reads the calibrations of its sequences (a missing or bad
    /// calibration fails here, not in the middle of an epoch).
    pub fn open(
        mut source: KittiSource,
        splits: &KittiSplits,
        split: Split,
        config: ProcessingConfig,
        base_seed: u64,
    ) -> Result<Self, DataError> {
        let samples = splits.samples(split, |s| source.num_frames(s))?;
        let mut sequences: Vec<u32> = samples.iter().map(|s| s.sequence).collect();
        sequences.dedup();
        for sequence in sequences {
            source.cache_calib(sequence)?;
        }
        let mode = if split == Split::Train { Mode::Train } else { Mode::Eval };
        Ok(Self { source, samples, split, mode, config, base_seed })
    }

    pub fn len(&self) -> usize {
        self.samples.len()
    }

    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// The sample list (sequence, frame, camera), in order.
    pub fn samples(&self) -> &[KittiSampleRef] {
        &self.samples
    }

    /// The seed sample `index` uses in `epoch` (ignored outside training).
    pub fn seed(&self, index: usize, epoch: u64) -> u64 {
        let epoch = (self.mode == Mode::Train).then_some(epoch);
        sample_seed(self.base_seed, epoch, index)
    }

    /// Loads the raw frame of sample `index`.
    pub fn frame(&self, index: usize) -> Result<CameraFrame, DataError> {
        let sample = *self.samples.get(index).ok_or_else(|| {
            DataError::Config(format!("sample index {index} outside 0..{}", self.samples.len()))
        })?;
        self.source.load(sample)
    }

    /// Loads and processes sample `index` with its deterministic seed.
    pub fn get(&self, index: usize, epoch: u64) -> Result<Sample, DataError> {
        let frame = self.frame(index)?;
        process_frame(
            &frame,
            &self.config,
            self.mode,
            &mut SeededDraws::new(self.seed(index, epoch)),
        )
    }

    /// Loads several samples in parallel (rayon); the result is in `indices` order and equal to
    /// calling [`Self::get`] one by one.
    pub fn get_many(&self, indices: &[usize], epoch: u64) -> Result<Vec<Sample>, DataError> {
        indices.par_iter().map(|&i| self.get(i, epoch)).collect()
    }
}

/// Scene-name lists of the nuScenes splits (CorrI2P: train = v1.0-trainval, test = v1.0-test,
/// val = the first 400 test samples; with one devkit version, name the scenes of each split),
/// with optional half-open keyframe ranges within each named scene, to split one scene by time
/// (`train_keyframe_range = [0, 30]`, `test_keyframe_range = [30, 41]`).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NuScenesSplits {
    pub train: Vec<String>,
    pub val: Vec<String>,
    pub test: Vec<String>,
    pub train_keyframe_range: Option<[usize; 2]>,
    pub val_keyframe_range: Option<[usize; 2]>,
    pub test_keyframe_range: Option<[usize; 2]>,
}

impl NuScenesSplits {
    /// The scenes and keyframe range of a split.
    fn of(&self, split: Split) -> (&[String], Option<[usize; 2]>) {
        match split {
            Split::Train => (&self.train, self.train_keyframe_range),
            Split::Val => (&self.val, self.val_keyframe_range),
            Split::Test => (&self.test, self.test_keyframe_range),
        }
    }
}

/// Keeps the keyframes of `range` in each scene; a range that is empty or passes a scene's last
/// keyframe is an error naming the split and the scene.
fn keyframes_in_range(
    samples: Vec<NuScenesSampleRef>,
    split: Split,
    range: Option<[usize; 2]>,
) -> Result<Vec<NuScenesSampleRef>, DataError> {
    let Some([start, end]) = range else { return Ok(samples) };
    if start >= end {
        return Err(DataError::Config(format!(
            "{split:?} keyframe range [{start}, {end}) is empty"
        )));
    }
    let mut scenes: Vec<&str> = samples.iter().map(|s| s.scene.as_str()).collect();
    scenes.dedup();
    for scene in scenes {
        let count = samples.iter().filter(|s| s.scene == scene).count();
        if end > count {
            return Err(DataError::Config(format!(
                "{split:?} keyframe range [{start}, {end}) of {scene} passes its last keyframe \
                 ({count} keyframes)"
            )));
        }
    }
    Ok(samples.into_iter().filter(|s| (start..end).contains(&s.index)).collect())
}

/// Counts of a dataset screening: samples kept, rejected (with the reason) and how clouds were
/// accumulated. Without a screening (`screened` false) `kept` counts the listed samples, any
/// of which may still be rejected when first read.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct DatasetSummary {
    pub screened: bool,
    pub kept: usize,
    pub rejected: BTreeMap<String, usize>,
    pub accumulation: BTreeMap<String, usize>,
}

impl std::fmt::Display for DatasetSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        if !self.screened {
            return write!(
                f,
                "{} samples listed, not screened: a bad one is an error when it is first read",
                self.kept
            );
        }
        write!(f, "{} samples kept", self.kept)?;
        for (reason, n) in &self.rejected {
            write!(f, ", {n} rejected ({reason})")?;
        }
        for (how, n) in &self.accumulation {
            write!(f, ", {n} × {how}")?;
        }
        Ok(())
    }
}

/// One nuScenes split: CAM_FRONT keyframes of the named scenes, CorrI2P preprocessing, then the
/// reference processing ([`crate::nuscenes::nuscenes_processing`]).
#[derive(Debug, Clone)]
pub struct NuScenesDataset {
    devkit: NuScenesDevkit,
    samples: Vec<NuScenesSampleRef>,
    pub split: Split,
    pub mode: Mode,
    pub config: ProcessingConfig,
    pub preprocessing: NuScenesConfig,
    pub base_seed: u64,
    /// CorrI2P keeps a sample only with more than this many of the `N` points in the picture
    /// (6000 of 40960).
    pub min_in_picture: usize,
}

impl NuScenesDataset {
    /// CorrI2P's threshold on in-picture points.
    pub const REFERENCE_MIN_IN_PICTURE: usize = 6000;

    /// Lists the split's keyframes; unknown scene names are an error.
    pub fn open(
        devkit: NuScenesDevkit,
        splits: &NuScenesSplits,
        split: Split,
        config: ProcessingConfig,
        preprocessing: NuScenesConfig,
        base_seed: u64,
    ) -> Result<Self, DataError> {
        let (scenes, range) = splits.of(split);
        let samples = keyframes_in_range(devkit.samples(scenes)?, split, range)?;
        let mode = if split == Split::Train { Mode::Train } else { Mode::Eval };
        Ok(Self {
            devkit,
            samples,
            split,
            mode,
            config,
            preprocessing,
            base_seed,
            min_in_picture: Self::REFERENCE_MIN_IN_PICTURE,
        })
    }

    pub fn len(&self) -> usize {
        self.samples.len()
    }

    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    pub fn samples(&self) -> &[NuScenesSampleRef] {
        &self.samples
    }

    pub fn seed(&self, index: usize, epoch: u64) -> u64 {
        let epoch = (self.mode == Mode::Train).then_some(epoch);
        sample_seed(self.base_seed, epoch, index)
    }

    fn get_with_accumulation(
        &self,
        index: usize,
        epoch: u64,
    ) -> Result<(Sample, AccumulationUsed), DataError> {
        let sample_ref = self.samples.get(index).ok_or_else(|| {
            DataError::Config(format!("sample index {index} outside 0..{}", self.samples.len()))
        })?;
        let loaded = self.devkit.load(sample_ref, &self.preprocessing)?;
        let sample = process_frame(
            &loaded.frame,
            &self.config,
            self.mode,
            &mut SeededDraws::new(self.seed(index, epoch)),
        )?;
        let in_picture = sample.num_in_picture();
        if in_picture <= self.min_in_picture {
            return Err(DataError::Rejected {
                sample: format!(
                    "{} #{} ({})",
                    sample_ref.scene, sample_ref.index, sample_ref.sample_token
                ),
                reason: format!(
                    "{in_picture} of {} points in the picture, > {} required",
                    sample.num_points(),
                    self.min_in_picture
                ),
            });
        }
        Ok((sample, loaded.accumulation))
    }

    /// Loads and processes sample `index`; a sample failing the in-picture rule is
    /// [`DataError::Rejected`] (run [`Self::screen`] first to drop those).
    pub fn get(&self, index: usize, epoch: u64) -> Result<Sample, DataError> {
        self.get_with_accumulation(index, epoch).map(|(sample, _)| sample)
    }

    /// Loads several samples in parallel, in `indices` order.
    pub fn get_many(&self, indices: &[usize], epoch: u64) -> Result<Vec<Sample>, DataError> {
        indices.par_iter().map(|&i| self.get(i, epoch)).collect()
    }

    /// Processes every sample once (evaluation seeds, in parallel), drops the rejected ones and
    /// returns the counts; any other error (a missing file, a bad table) is returned as is.
    pub fn screen(&mut self) -> Result<DatasetSummary, DataError> {
        let outcomes: Vec<Result<AccumulationUsed, DataError>> = (0..self.samples.len())
            .into_par_iter()
            .map(|i| self.get_with_accumulation(i, 0).map(|(_, a)| a))
            .collect();
        let mut summary = DatasetSummary { screened: true, ..DatasetSummary::default() };
        let mut kept = Vec::new();
        for (sample, outcome) in self.samples.drain(..).zip(outcomes) {
            match outcome {
                Ok(used) => {
                    let how = match used {
                        AccumulationUsed::Sweeps(_) => "sweeps",
                        AccumulationUsed::Keyframes(_) => "keyframes (sweeps absent)",
                        AccumulationUsed::Single => "single keyframe",
                    };
                    *summary.accumulation.entry(how.to_string()).or_default() += 1;
                    kept.push(sample);
                }
                Err(DataError::Rejected { .. }) => {
                    let reason = format!("≤ {} points in the picture", self.min_in_picture);
                    *summary.rejected.entry(reason).or_default() += 1;
                }
                Err(other) => return Err(other),
            }
        }
        summary.kept = kept.len();
        self.samples = kept;
        Ok(summary)
    }
}

/// Synthetic street scenes: `len` scenes per split, scene `i` of a split generated from a seed
/// derived from the base seed, the split and `i` (so splits never share a scene).
#[derive(Debug, Clone)]
pub struct SyntheticDataset {
    pub scene: SyntheticConfig,
    pub config: ProcessingConfig,
    pub split: Split,
    pub mode: Mode,
    pub len: usize,
    pub base_seed: u64,
}

impl SyntheticDataset {
    pub fn new(
        scene: SyntheticConfig,
        config: ProcessingConfig,
        split: Split,
        len: usize,
        base_seed: u64,
    ) -> Self {
        let mode = if split == Split::Train { Mode::Train } else { Mode::Eval };
        Self { scene, config, split, mode, len, base_seed }
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The seed of scene `index` (fixed across epochs).
    pub fn scene_seed(&self, index: usize) -> u64 {
        let salt = match self.split {
            Split::Train => 0x7261_696e,
            Split::Val => 0x0076_616c,
            Split::Test => 0x7465_7374,
        };
        sample_seed(self.base_seed ^ salt, None, index)
    }

    /// The seed of the processing draws of sample `index` in `epoch` (ignored outside training).
    pub fn seed(&self, index: usize, epoch: u64) -> u64 {
        let epoch = (self.mode == Mode::Train).then_some(epoch);
        sample_seed(self.base_seed, epoch, index)
    }

    /// Generates and captures scene `index` (image, scan, object ids).
    pub fn frame(&self, index: usize) -> Result<SyntheticFrame, DataError> {
        if index >= self.len {
            return Err(DataError::Config(format!("sample index {index} outside 0..{}", self.len)));
        }
        Ok(crate::synthetic::generate(&self.scene, self.scene_seed(index))?)
    }

    /// Generates scene `index` as the pipeline's [`CameraFrame`].
    pub fn camera_frame(&self, index: usize) -> Result<CameraFrame, DataError> {
        Ok(crate::synthetic::camera_frame(&self.frame(index)?, index))
    }

    pub fn get(&self, index: usize, epoch: u64) -> Result<Sample, DataError> {
        process_frame(
            &self.camera_frame(index)?,
            &self.config,
            self.mode,
            &mut SeededDraws::new(self.seed(index, epoch)),
        )
    }

    pub fn get_many(&self, indices: &[usize], epoch: u64) -> Result<Vec<Sample>, DataError> {
        indices.par_iter().map(|&i| self.get(i, epoch)).collect()
    }
}

/// nuScenes in CorrI2P's npy layout ([`NuScenesNpyLayout`]).
#[derive(Debug, Clone)]
pub struct NuScenesNpyDataset {
    pub layout: NuScenesNpyLayout,
    pub split: Split,
    pub mode: Mode,
    pub config: ProcessingConfig,
    pub base_seed: u64,
    len: usize,
}

impl NuScenesNpyDataset {
    pub fn open(
        layout: NuScenesNpyLayout,
        split: Split,
        config: ProcessingConfig,
        base_seed: u64,
    ) -> Result<Self, DataError> {
        let len = layout.num_samples(split)?;
        let mode = if split == Split::Train { Mode::Train } else { Mode::Eval };
        Ok(Self { layout, split, mode, config, base_seed, len })
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn seed(&self, index: usize, epoch: u64) -> u64 {
        let epoch = (self.mode == Mode::Train).then_some(epoch);
        sample_seed(self.base_seed, epoch, index)
    }

    pub fn get(&self, index: usize, epoch: u64) -> Result<Sample, DataError> {
        if index >= self.len {
            return Err(DataError::Config(format!("sample index {index} outside 0..{}", self.len)));
        }
        let frame = self.layout.load(self.split, index)?;
        process_frame(
            &frame,
            &self.config,
            self.mode,
            &mut SeededDraws::new(self.seed(index, epoch)),
        )
    }
}

/// Any of the datasets, opened from a [`DataConfig`].
#[derive(Debug, Clone)]
pub enum Dataset {
    Kitti(KittiDataset),
    /// Boxed: its tables make it much larger than the other variants.
    NuScenes(Box<NuScenesDataset>),
    NuScenesNpy(NuScenesNpyDataset),
    /// Boxed: the scene config is large next to the other variants.
    Synthetic(Box<SyntheticDataset>),
}

/// Skipped samples by kind of problem: count and the first message seen.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SkipCounts {
    pub by_kind: BTreeMap<&'static str, (usize, String)>,
}

impl SkipCounts {
    pub fn total(&self) -> usize {
        self.by_kind.values().map(|(n, _)| n).sum()
    }

    pub fn merge(&mut self, other: SkipCounts) {
        for (kind, (n, first)) in other.by_kind {
            self.by_kind.entry(kind).or_insert((0, first)).0 += n;
        }
    }
}

impl std::fmt::Display for SkipCounts {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} skipped", self.total())?;
        for (kind, (n, first)) in &self.by_kind {
            write!(f, "; {n} × {kind} (first: {first})")?;
        }
        Ok(())
    }
}

impl Dataset {
    /// Loads several samples in parallel; with [`BadSamples::SkipAndCount`] a sample failing on
    /// bad input is left out and counted (configuration errors still fail).
    pub fn get_many_or_skip(
        &self,
        indices: &[usize],
        epoch: u64,
        policy: BadSamples,
    ) -> Result<(Vec<Sample>, SkipCounts), DataError> {
        if policy == BadSamples::Error {
            return self.get_many(indices, epoch).map(|s| (s, SkipCounts::default()));
        }
        let outcomes: Vec<Result<Sample, DataError>> =
            indices.par_iter().map(|&i| self.get(i, epoch)).collect();
        let (mut samples, mut skipped) = (Vec::new(), SkipCounts::default());
        for outcome in outcomes {
            match outcome {
                Ok(sample) => samples.push(sample),
                Err(error @ DataError::Config(_)) => return Err(error),
                Err(error) => {
                    skipped.by_kind.entry(error.kind()).or_insert((0, error.to_string())).0 += 1;
                }
            }
        }
        Ok((samples, skipped))
    }

    /// Opens one split. nuScenes samples are screened here when the config asks for it (the
    /// summary is returned then, else an empty one).
    pub fn open(config: &DataConfig, split: Split) -> Result<(Self, DatasetSummary), DataError> {
        let processing = config.processing();
        let mut summary = DatasetSummary::default();
        let dataset = match config.kind {
            DatasetChoice::Kitti | DatasetChoice::KittiNpy => {
                let root = config.root()?;
                let source = if config.kind == DatasetChoice::Kitti {
                    KittiSource::Raw(KittiRawLayout::new(root))
                } else {
                    KittiSource::Npy(KittiNpyLayout::new(root))
                };
                let dataset =
                    KittiDataset::open(source, &config.kitti, split, processing, config.seed)?;
                summary.kept = dataset.len();
                Self::Kitti(dataset)
            }
            DatasetChoice::Nuscenes => {
                let section = &config.nuscenes;
                let devkit = NuScenesDevkit::open(config.root()?, &section.version)?;
                let mut dataset = NuScenesDataset::open(
                    devkit,
                    &section.splits,
                    split,
                    processing,
                    section.preprocessing.clone(),
                    config.seed,
                )?;
                dataset.min_in_picture = section.min_in_picture;
                if section.screen {
                    summary = dataset.screen()?;
                } else {
                    summary.kept = dataset.len();
                }
                Self::NuScenes(Box::new(dataset))
            }
            DatasetChoice::NuscenesNpy => {
                let layout = NuScenesNpyLayout::new(config.root()?);
                let dataset = NuScenesNpyDataset::open(layout, split, processing, config.seed)?;
                summary.kept = dataset.len();
                Self::NuScenesNpy(dataset)
            }
            DatasetChoice::Synthetic => {
                let section = &config.synthetic;
                let len = match split {
                    Split::Train => section.train_scenes,
                    Split::Val => section.val_scenes,
                    Split::Test => section.test_scenes,
                };
                summary.kept = len;
                Self::Synthetic(Box::new(SyntheticDataset::new(
                    section.scene_config(),
                    processing,
                    split,
                    len,
                    config.seed,
                )))
            }
        };
        Ok((dataset, summary))
    }

    pub fn len(&self) -> usize {
        match self {
            Self::Kitti(d) => d.len(),
            Self::NuScenes(d) => d.len(),
            Self::NuScenesNpy(d) => d.len(),
            Self::Synthetic(d) => d.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Sample `index` with its deterministic seed for `epoch` (the epoch only matters in
    /// training).
    pub fn get(&self, index: usize, epoch: u64) -> Result<Sample, DataError> {
        match self {
            Self::Kitti(d) => d.get(index, epoch),
            Self::NuScenes(d) => d.get(index, epoch),
            Self::NuScenesNpy(d) => d.get(index, epoch),
            Self::Synthetic(d) => d.get(index, epoch),
        }
    }

    /// Several samples in parallel, in `indices` order.
    pub fn get_many(&self, indices: &[usize], epoch: u64) -> Result<Vec<Sample>, DataError> {
        indices.par_iter().map(|&i| self.get(i, epoch)).collect()
    }

    /// The processing in use.
    pub fn processing(&self) -> &ProcessingConfig {
        match self {
            Self::Kitti(d) => &d.config,
            Self::NuScenes(d) => &d.config,
            Self::NuScenesNpy(d) => &d.config,
            Self::Synthetic(d) => &d.config,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_unscreened_summary_does_not_claim_samples_were_kept() {
        // what `inspect` prints without `--screen`: the listed count, not a kept one
        let listed = DatasetSummary { kept: 40, ..DatasetSummary::default() };
        let text = listed.to_string();
        assert!(
            text.contains("40 samples listed, not screened") && !text.contains("kept"),
            "{text}"
        );
        let mut screened = DatasetSummary { screened: true, kept: 39, ..DatasetSummary::default() };
        screened.rejected.insert("≤ 6000 points in the picture".into(), 1);
        assert_eq!(
            screened.to_string(),
            "39 samples kept, 1 rejected (≤ 6000 points in the picture)"
        );
    }

    #[test]
    fn seeds_are_stable_and_distinct() {
        assert_eq!(sample_seed(7, None, 3), sample_seed(7, None, 3));
        let seeds: std::collections::HashSet<u64> = (0..1000)
            .flat_map(|i| {
                [sample_seed(7, None, i), sample_seed(7, Some(0), i), sample_seed(7, Some(1), i)]
            })
            .collect();
        assert_eq!(seeds.len(), 3000);
        assert_ne!(sample_seed(7, None, 0), sample_seed(8, None, 0));
    }
}
