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
    /// NVIDIA GPU through CubeCL's CUDA runtime (cargo feature `cuda`), device 0.
    Cuda,
}

/// Errors of [`Backend`] parsing and device creation.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum BackendError {
    /// The name is not one of `flex`, `ndarray`, `wgpu`, `cuda`.
    #[error("unknown backend `{0}` (expected one of: flex, ndarray, wgpu, cuda)")]
    Unknown(String),
    /// The backend exists but its cargo feature was not compiled in.
    #[error("backend `{0}` is not compiled in (enable the cfi2p-model cargo feature `{0}`)")]
    NotCompiled(Backend),
    /// The backend is compiled in but its device cannot run (no GPU, no driver).
    #[error("backend `{backend}` is compiled in but its device does not work here: {reason}")]
    Unavailable {
        /// The backend.
        backend: Backend,
        /// What the runtime said.
        reason: String,
    },
    /// A device index the backend does not have (the CPU backends have only 0).
    #[error("backend `{backend}` has no device {index} (only {backend}:0)")]
    NoSuchIndex {
        /// The backend.
        backend: Backend,
        /// The index asked for.
        index: usize,
    },
    /// A device name that is not `backend` or `backend:index`.
    #[error("device `{0}` is not `backend` or `backend:index` (e.g. `cuda:1`)")]
    BadDevice(String),
}

/// One device of a device list (`[train] devices`): `cuda:1`, `wgpu:0`, `flex` (index 0).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct DeviceSpec {
    /// The backend.
    pub backend: Backend,
    /// The hardware index.
    pub index: usize,
}

impl DeviceSpec {
    /// Creates and probes the device.
    pub fn device(self) -> Result<Device, BackendError> {
        self.backend.device_at(self.index)
    }
}

impl fmt::Display for DeviceSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}:{}", self.backend, self.index)
    }
}

impl FromStr for DeviceSpec {
    type Err = BackendError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let (name, index) = match s.trim().split_once(':') {
            Some((name, index)) => {
                let index = index.parse().map_err(|_| BackendError::BadDevice(s.to_string()))?;
                (name, index)
            }
            None => (s.trim(), 0),
        };
        let backend: Backend = name.parse()?;
        backend.check_index(index)?;
        Ok(DeviceSpec { backend, index })
    }
}

impl Backend {
    /// All backends, in `--help` order.
    pub const ALL: [Backend; 4] = [Backend::Flex, Backend::Ndarray, Backend::Wgpu, Backend::Cuda];

    /// The lowercase name used on the command line and in configs.
    pub fn name(self) -> &'static str {
        match self {
            Backend::Flex => "flex",
            Backend::Ndarray => "ndarray",
            Backend::Wgpu => "wgpu",
            Backend::Cuda => "cuda",
        }
    }

    /// Whether Burn implements collectives (`all_reduce`) for this backend: only CubeCL's CUDA
    /// runtime does, over NCCL. wgpu answers "no device transport"; the CPU backends have none.
    pub fn has_collectives(self) -> bool {
        self == Backend::Cuda
    }

    /// Whether this backend's cargo feature is compiled into this build.
    pub fn is_compiled(self) -> bool {
        match self {
            Backend::Flex => cfg!(feature = "flex"),
            Backend::Ndarray => cfg!(feature = "ndarray"),
            Backend::Wgpu => cfg!(feature = "wgpu"),
            Backend::Cuda => cfg!(feature = "cuda"),
        }
    }

    /// Creates this backend's device (without autodiff; call `.autodiff()` on it to train).
    ///
    /// A GPU device is probed with one tiny upload and read-back, so a machine without the GPU
    /// or its driver gets [`BackendError::Unavailable`] here rather than a panic deep inside
    /// the first layer.
    pub fn device(self) -> Result<Device, BackendError> {
        self.device_at(0)
    }

    /// The device with this hardware index: `cuda:N` is CUDA device N; `wgpu:0` the adapter
    /// wgpu prefers and `wgpu:N` (N ≥ 1) discrete GPU N in wgpu's list (0-based); the CPU
    /// backends have only index 0. Probed like [`Backend::device`].
    pub fn device_at(self, index: usize) -> Result<Device, BackendError> {
        let device = self.create(index)?;
        if matches!(self, Backend::Wgpu | Backend::Cuda) {
            probe(&device).map_err(|reason| BackendError::Unavailable { backend: self, reason })?;
        }
        Ok(device)
    }

    /// The CPU backends have one device, index 0.
    fn check_index(self, index: usize) -> Result<(), BackendError> {
        match self {
            Backend::Flex | Backend::Ndarray if index > 0 => {
                Err(BackendError::NoSuchIndex { backend: self, index })
            }
            _ => Ok(()),
        }
    }

    fn create(self, index: usize) -> Result<Device, BackendError> {
        self.check_index(index)?;
        match self {
            #[cfg(feature = "flex")]
            Backend::Flex => Ok(Device::flex()),
            #[cfg(feature = "ndarray")]
            #[allow(deprecated)]
            // burn-ndarray is deprecated upstream; kept for comparison
            Backend::Ndarray => Ok(Device::ndarray()),
            #[cfg(feature = "wgpu")]
            Backend::Wgpu => Ok(Device::wgpu(match index {
                // the adapter wgpu itself prefers, as before device lists existed
                0 => burn::tensor::DeviceKind::DefaultDevice,
                i => burn::tensor::DeviceKind::DiscreteGpu(i),
            })),
            #[cfg(feature = "cuda")]
            Backend::Cuda => Ok(Device::cuda(index)),
            #[allow(unreachable_patterns)]
            other => Err(BackendError::NotCompiled(other)),
        }
    }
}

/// One upload and read-back on `device`; the runtime's panic (no adapter, no `libcuda`) as text.
fn probe(device: &Device) -> Result<(), String> {
    let device = device.clone();
    let result = catching_panics(move || {
        burn::tensor::Tensor::<1>::from_floats([1.0, 2.0], &device).into_data().try_to_vec::<f32>()
    })?;
    match result {
        Ok(values) if values == [1.0, 2.0] => Ok(()),
        Ok(values) => Err(format!("a read-back gave {values:?} instead of [1, 2]")),
        Err(e) => Err(format!("{e:?}")),
    }
}

/// Runs `f`; a panic becomes the text of every panic seen while it ran, in order.
///
/// The runtimes report a missing device by panicking, often on their own device thread: that
/// thread's message is the cause (CUDA's: the driver library that would not load), and the
/// caller's own panic is only the closed channel after it (`RecvError`). So the hook collects
/// the messages of all threads while `f` runs, and keeps them off stderr, since the caller
/// reports them as an error.
fn catching_panics<T>(f: impl FnOnce() -> T + std::panic::UnwindSafe) -> Result<T, String> {
    // the hook is process-wide: one probe at a time, so that two cannot restore each other's
    static HOOK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _serial = HOOK.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    let messages = std::sync::Arc::new(std::sync::Mutex::new(Vec::<String>::new()));
    let sink = std::sync::Arc::clone(&messages);
    let hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        let text = panic_message(info.payload(), "the runtime panicked");
        let mut seen = sink.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        if !seen.contains(&text) {
            seen.push(text);
        }
    }));
    let result = std::panic::catch_unwind(f);
    std::panic::set_hook(hook);
    result.map_err(|panic| {
        let mut seen = messages.lock().unwrap_or_else(std::sync::PoisonError::into_inner).clone();
        let last = panic_message(panic.as_ref(), "the runtime panicked");
        if !seen.contains(&last) {
            seen.push(last);
        }
        seen.join("; then: ")
    })
}

/// The text of a caught panic (`otherwise` when it carries none): the GPU runtimes report a
/// missing device or a failed collective by panicking.
pub fn panic_message(panic: &(dyn std::any::Any + Send), otherwise: &str) -> String {
    panic
        .downcast_ref::<String>()
        .cloned()
        .or_else(|| panic.downcast_ref::<&str>().map(|s| (*s).to_string()))
        .unwrap_or_else(|| otherwise.into())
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
        assert_eq!("cuda".parse::<Backend>(), Ok(Backend::Cuda));
        assert_eq!("rocm".parse::<Backend>(), Err(BackendError::Unknown("rocm".into())));
    }

    #[test]
    fn device_specs_parse_with_and_without_an_index() {
        let spec = |s: &str| s.parse::<DeviceSpec>();
        assert_eq!(spec("cuda:1"), Ok(DeviceSpec { backend: Backend::Cuda, index: 1 }));
        assert_eq!(spec(" wgpu "), Ok(DeviceSpec { backend: Backend::Wgpu, index: 0 }));
        assert_eq!(spec("flex:0").unwrap().to_string(), "flex:0");
        assert_eq!(
            spec("flex:1"),
            Err(BackendError::NoSuchIndex { backend: Backend::Flex, index: 1 })
        );
        assert_eq!(spec("cuda:x"), Err(BackendError::BadDevice("cuda:x".into())));
        assert_eq!(spec("tpu:0"), Err(BackendError::Unknown("tpu".into())));
        assert!(Backend::Cuda.has_collectives());
        assert!(!Backend::Flex.has_collectives() && !Backend::Wgpu.has_collectives());
    }

    #[test]
    fn a_probe_reports_the_device_thread_s_panic_before_its_own() {
        // the shape of CUDA's failure without a driver: the runtime's device thread panics,
        // and the caller's receive then fails
        let err = catching_panics(|| {
            let thread = std::thread::spawn(|| -> u8 { panic!("Unable to load libcuda.so") });
            thread.join().map_err(|_| "RecvError").unwrap()
        })
        .unwrap_err();
        assert!(err.starts_with("Unable to load libcuda.so; then: "), "{err}");
        assert!(err.contains("RecvError"), "{err}");
        // no panic: the value, and the previous hook is back
        assert_eq!(catching_panics(|| 7), Ok(7));
        assert_eq!(catching_panics(|| -> u8 { panic!("once") }), Err("once".to_string()));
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
                // a GPU backend compiled in, on a machine without its device
                Err(BackendError::Unavailable { backend, reason }) => {
                    assert!(b.is_compiled() && matches!(b, Backend::Wgpu | Backend::Cuda));
                    assert_eq!(backend, b);
                    assert!(!reason.is_empty());
                }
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
