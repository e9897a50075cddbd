//! Errors of the engine layer: backend selection, GPU plumbing, tensor shapes.

use thiserror::Error;

/// Errors raised by the backends and the tensor ops.
#[derive(Debug, Error)]
pub enum Error {
    /// The requested backend cannot run here; the message says what was found and what to install.
    #[error("backend `{backend}` is not available: {reason}")]
    BackendUnavailable { backend: String, reason: String },

    /// A backend name that is not one of auto, gpu, fallback, cpu.
    #[error("unknown backend `{0}` (expected one of: auto, gpu, fallback, cpu)")]
    UnknownBackend(String),

    /// A configuration value outside its valid range.
    #[error("invalid configuration: {0}")]
    InvalidConfig(String),

    /// The adapter was found but the device could not be created or a GPU operation failed.
    #[error("GPU error: {0}")]
    Gpu(String),

    /// Tensor shapes that do not fit the operation.
    #[error("{op}: {msg}")]
    Shape { op: &'static str, msg: String },

    /// A file that cannot be read or written.
    #[error("{path}: {source}")]
    Io {
        path: std::path::PathBuf,
        source: std::io::Error,
    },

    /// A file whose contents are not what was expected (wrong dtype, shape, names, values).
    #[error("{path}: {msg}")]
    Format {
        path: std::path::PathBuf,
        msg: String,
    },

    /// An output another run is writing (its lock is held).
    #[error("{path}: {msg}")]
    Busy {
        path: std::path::PathBuf,
        msg: String,
    },

    /// An output path this command will not write over (README, "What a writer may replace").
    #[error("{path}: {msg}")]
    Refused {
        path: std::path::PathBuf,
        msg: String,
    },

    /// A tensor of one device handed to an op of another.
    #[error("{op}: tensor lives on `{found}` but the op runs on `{expected}`")]
    WrongDevice {
        op: &'static str,
        found: &'static str,
        expected: &'static str,
    },
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    /// An I/O failure on `path`, for `map_err`: `std::fs::read(p).map_err(Error::io(p))`.
    pub fn io(path: impl Into<std::path::PathBuf>) -> impl FnOnce(std::io::Error) -> Error {
        let path = path.into();
        move |source| Error::Io { path, source }
    }
}

/// Builds an [`Error::Shape`] with a formatted message.
macro_rules! shape_err {
    ($op:expr, $($arg:tt)*) => {
        $crate::error::Error::Shape { op: $op, msg: format!($($arg)*) }
    };
}
pub(crate) use shape_err;
