//! Files of SPEC.md section 9: `.npy` arrays (token sets are `crate::tokens`). Every error names the file and
//! what is wrong with it; every write goes to a temporary file that is renamed into place.

pub mod npy;

use crate::error::{Error, Result};
use std::path::Path;

/// Writes `bytes` to `path` through `path.tmp` and a rename, so a crash never leaves a
/// half-written file under the real name.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let io = |source| Error::Io {
        path: path.to_path_buf(),
        source,
    };
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(io)?;
    }
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    std::fs::write(&tmp, bytes).map_err(io)?;
    std::fs::rename(&tmp, path).map_err(io)
}
