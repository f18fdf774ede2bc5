//! The `[data]` section of a config file: which dataset, where, its splits and processing.
//!
//! ```toml
//! [data]
//! kind = "kitti"  # "kitti" (official layout), "kitti-npy", "nuscenes", "nuscenes-npy", "synthetic"
//! root = "../shared/data/kitti-odometry"
//! seed = 0
//!
//! [data.kitti]              # sequence lists (defaults: train 0–8, val/test 9–10, P2 and P3)
//! test = [4]
//!
//! [data.processing]         # any field of ProcessingConfig; defaults per kind
//! num_points = 40960
//! ```

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::DataError;
use crate::dataset::NuScenesSplits;
use crate::kitti::KittiSplits;
use crate::nuscenes::{NuScenesConfig, nuscenes_processing};
use crate::process::ProcessingConfig;
use crate::synthetic::{SyntheticConfig, tiny_processing};

/// Which dataset a config names.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DatasetChoice {
    /// KITTI Odometry, official layout (`sequences/`, `poses/`).
    Kitti,
    /// KITTI Odometry, the reference's npy layout.
    KittiNpy,
    /// nuScenes, devkit layout.
    Nuscenes,
    /// nuScenes, CorrI2P's preprocessed npy layout.
    NuscenesNpy,
    /// Synthetic street scenes (no files needed).
    Synthetic,
}

/// The nuScenes options.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NuScenesSection {
    /// Devkit version folder (`v1.0-mini`, `v1.0-trainval`).
    pub version: String,
    pub splits: NuScenesSplits,
    pub preprocessing: NuScenesConfig,
    /// Keep samples with more than this many in-picture points (CorrI2P: 6000 of 40960).
    pub min_in_picture: usize,
    /// Drop rejected samples when the dataset is opened (processes every sample once).
    pub screen: bool,
}

impl Default for NuScenesSection {
    fn default() -> Self {
        Self {
            version: "v1.0-trainval".into(),
            splits: NuScenesSplits::default(),
            preprocessing: NuScenesConfig::default(),
            min_in_picture: 6000,
            screen: false,
        }
    }
}

/// A preset of the synthetic scenes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SyntheticPreset {
    /// 1226×370 images, 64 beams, the KITTI processing.
    KittiLike,
    /// 256×80 images, 32 beams, [`tiny_processing`].
    Tiny,
}

/// The synthetic-scene options.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SyntheticSection {
    pub preset: SyntheticPreset,
    /// Overrides of the preset's scene/sensor sizes.
    pub scene: Option<SyntheticConfig>,
    pub train_scenes: usize,
    pub val_scenes: usize,
    pub test_scenes: usize,
}

impl Default for SyntheticSection {
    fn default() -> Self {
        Self {
            preset: SyntheticPreset::Tiny,
            scene: None,
            train_scenes: 512,
            val_scenes: 32,
            test_scenes: 64,
        }
    }
}

impl SyntheticSection {
    pub fn scene_config(&self) -> SyntheticConfig {
        self.scene.clone().unwrap_or_else(|| match self.preset {
            SyntheticPreset::KittiLike => SyntheticConfig::default(),
            SyntheticPreset::Tiny => SyntheticConfig::tiny(),
        })
    }
}

/// What to do with a sample whose files are bad (missing, truncated, non-finite, too small).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum BadSamples {
    /// Fail with the error (the default).
    #[default]
    Error,
    /// Leave the sample out of the batch and count it by kind ([`crate::dataset::SkipCounts`]).
    SkipAndCount,
}

/// The `[data]` section.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataConfig {
    pub kind: DatasetChoice,
    /// Dataset root (unused for synthetic scenes); relative paths are relative to the config file.
    #[serde(default)]
    pub root: Option<PathBuf>,
    /// Base seed of the per-sample seeds.
    #[serde(default)]
    pub seed: u64,
    #[serde(default)]
    pub kitti: KittiSplits,
    #[serde(default)]
    pub nuscenes: NuScenesSection,
    #[serde(default)]
    pub synthetic: SyntheticSection,
    /// Processing overrides; left out, the dataset's reference processing.
    #[serde(default)]
    pub processing: Option<ProcessingConfig>,
    #[serde(default)]
    pub bad_samples: BadSamples,
}

impl DataConfig {
    /// Reads the `[data]` table of a TOML file (other tables are left to their owners);
    /// a relative `root` is resolved against the file's folder.
    pub fn from_file(path: impl AsRef<Path>) -> Result<Self, DataError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
        let bad = |reason: String| DataError::Config(format!("{}: {reason}", path.display()));
        let mut table: toml::Table =
            text.parse().map_err(|e: toml::de::Error| bad(e.to_string()))?;
        let data = table.remove("data").ok_or_else(|| bad("no [data] table".into()))?;
        let mut config: DataConfig =
            data.try_into().map_err(|e: toml::de::Error| bad(e.to_string()))?;
        if let (Some(root), Some(dir)) = (&config.root, path.parent())
            && root.is_relative()
        {
            config.root = Some(dir.join(root));
        }
        Ok(config)
    }

    /// The processing: the override if given, else the dataset's reference one.
    pub fn processing(&self) -> ProcessingConfig {
        self.processing.clone().unwrap_or_else(|| match self.kind {
            DatasetChoice::Kitti | DatasetChoice::KittiNpy => ProcessingConfig::kitti(),
            DatasetChoice::Nuscenes | DatasetChoice::NuscenesNpy => nuscenes_processing(),
            DatasetChoice::Synthetic => match self.synthetic.preset {
                SyntheticPreset::KittiLike => ProcessingConfig::kitti(),
                SyntheticPreset::Tiny => tiny_processing(),
            },
        })
    }

    /// The root, or an error naming the dataset kind that needs one.
    pub fn root(&self) -> Result<&Path, DataError> {
        self.root.as_deref().ok_or_else(|| {
            DataError::Config(format!("`root` is required for kind {:?}", self.kind))
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Parses `text` from a file of its own (tests run in parallel), removed afterwards.
    fn parse(text: &str) -> Result<DataConfig, DataError> {
        static NEXT: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
        let n = NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let dir = std::env::temp_dir().join(format!("cfi2p-config-{}-{n}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("config.toml");
        std::fs::write(&path, text).unwrap();
        let result = DataConfig::from_file(&path);
        std::fs::remove_dir_all(&dir).unwrap();
        result
    }

    #[test]
    fn sections_parse_with_defaults() {
        let config = parse("[train]\nepochs = 3\n[data]\nkind = \"kitti\"\nroot = \"kitti\"\n[data.kitti]\ntest = [4]\n[data.processing]\nnum_points = 1024\n").unwrap();
        assert_eq!(config.kind, DatasetChoice::Kitti);
        assert!(
            config.root().unwrap().ends_with("kitti")
                && config.root().unwrap().is_absolute() == std::env::temp_dir().is_absolute()
        );
        assert_eq!(config.kitti.test, vec![4]);
        assert_eq!(config.kitti.train, (0..9).collect::<Vec<_>>());
        let processing = config.processing();
        assert_eq!((processing.num_points, processing.num_nodes), (1024, 1280));

        let synthetic = parse("[data]\nkind = \"synthetic\"\n").unwrap();
        assert_eq!(synthetic.processing(), tiny_processing());
        assert!(synthetic.root().is_err());
    }

    #[test]
    fn typos_are_rejected_with_the_file_name() {
        let message =
            parse("[data]\nkind = \"kitti\"\n[data.kitti]\ntset = [4]\n").unwrap_err().to_string();
        assert!(message.contains("tset") && message.contains(".toml"), "{message}");
        assert!(parse("[data]\nkind = \"kiti\"\n").is_err());
        assert!(parse("[model]\n").unwrap_err().to_string().contains("[data]"));
    }
}
