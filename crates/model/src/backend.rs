//! Run-time backend selection: the device is always created explicitly (never
//! `Device::default()`, which changes with the cargo features unified into the build, see
//! `shared/docs/burn-notes.md` §5.3).

use std::fmt;
use std::str::FromStr;

use burn::prelude::Device;
use serde::{Deserialize, Serialize};

/// A compute backend, as chosen with a `--backend` flag or a config file.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Backend {
    /// Burn's pure-Rust CPU backend (cargo feature `flex`, the default).
    #[default]
    Flex,
    /// Burn's deprecated ndarray CPU backend (cargo feature `ndarray`).
    Ndarray,
    /// GPU through wgpu (cargo feature `wgpu`).
    Wgpu,
}

/// Errors of [`Backend`] parsing and device creation.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum BackendError {
    /// The name is not one of `flex`, `ndarray`, `wgpu`.
    #[error("unknown backend `{0}` (expected one of: flex, ndarray, wgpu)")]
    Unknown(String),
    /// The backend exists but its cargo feature was not compiled in.
    #[error("backend `{0}` is not compiled in (enable the cfi2p-model cargo feature `{0}`)")]
    NotCompiled(Backend),
}

impl Backend {
    /// All backends, in `--help` order.
    pub const ALL: [Backend; 3] = [Backend::Flex, Backend::Ndarray, Backend::Wgpu];

    /// The lowercase name used on the command line and in configs.
    pub fn name(self) -> &'static str {
        match self {
            Backend::Flex => "flex",
            Backend::Ndarray => "ndarray",
            Backend::Wgpu => "wgpu",
        }
    }

    /// Whether this backend's cargo feature is compiled into this build.
    pub fn is_compiled(self) -> bool {
        match self {
            Backend::Flex => cfg!(feature = "flex"),
            Backend::Ndarray => cfg!(feature = "ndarray"),
            Backend::Wgpu => cfg!(feature = "wgpu"),
        }
    }

    /// Creates this backend's device (without autodiff; call `.autodiff()` on it to train).
    pub fn device(self) -> Result<Device, BackendError> {
        match self {
            #[cfg(feature = "flex")]
            Backend::Flex => Ok(Device::flex()),
            #[cfg(feature = "ndarray")]
            #[allow(deprecated)]
            // burn-ndarray is deprecated upstream; kept for comparison
            Backend::Ndarray => Ok(Device::ndarray()),
            #[cfg(feature = "wgpu")]
            Backend::Wgpu => Ok(Device::wgpu(burn::tensor::DeviceKind::DefaultDevice)),
            #[allow(unreachable_patterns)]
            other => Err(BackendError::NotCompiled(other)),
        }
    }
}

impl fmt::Display for Backend {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Backend {
    type Err = BackendError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Backend::ALL
            .into_iter()
            .find(|b| b.name().eq_ignore_ascii_case(s.trim()))
            .ok_or_else(|| BackendError::Unknown(s.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_and_displays_every_backend() {
        for b in Backend::ALL {
            assert_eq!(b.name().parse::<Backend>(), Ok(b));
            assert_eq!(b.to_string(), b.name());
        }
        assert_eq!(" FLEX ".parse::<Backend>(), Ok(Backend::Flex));
        assert_eq!("cuda".parse::<Backend>(), Err(BackendError::Unknown("cuda".into())));
    }

    #[test]
    fn serde_uses_lowercase_names() {
        let json = serde_json::to_string(&Backend::Ndarray).unwrap();
        assert_eq!(json, "\"ndarray\"");
        let back: Backend = serde_json::from_str("\"wgpu\"").unwrap();
        assert_eq!(back, Backend::Wgpu);
    }

    #[test]
    fn compiled_backends_create_their_device() {
        for b in Backend::ALL {
            match b.device() {
                Ok(_) => assert!(b.is_compiled()),
                Err(e) => {
                    assert!(!b.is_compiled());
                    assert_eq!(e, BackendError::NotCompiled(b));
                }
            }
        }
        assert!(Backend::default().is_compiled());
        // the selector used by the wgpu arm exists in every build
        assert_eq!(burn::tensor::DeviceKind::default(), burn::tensor::DeviceKind::DefaultDevice);
    }
}
