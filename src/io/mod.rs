//! Files of SPEC.md section 9: `.npy` arrays (token sets are `crate::tokens`). Every error names the file and
//! what is wrong with it; every write goes to a temporary file that is renamed into place, and
//! every output is claimed first ([`Output`]: what it may replace, its lock).

pub mod fingerprint;
pub mod lock;
pub mod manifest;
pub mod npy;
pub mod output;
pub mod shard;

pub use lock::OutputLock;
pub use output::{DirKind, Output};
pub use shard::{Shard, ShardOf};

use crate::error::{Error, Result};
use std::io::Write;
use std::path::{Path, PathBuf};

/// Writes `bytes` to `path` through a temporary file of its own in the same directory
/// (`.NAME.unshuffle-PID-N.tmp`), flushed to disk and renamed into place, so a crash never leaves a
/// half-written file under the real name. The temporary is removed when the write fails.
///
/// The caller holds `path`'s output lock ([`Output`]), or writes inside the temporary
/// directory of a directory output: only then may the lock's next holder sweep a crashed
/// write's temporary.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let name = path.file_name().map(|n| n.to_string_lossy().to_string());
    write_atomic_as(path, name.as_deref().unwrap_or(""), bytes)
}

/// [`write_atomic`] through a temporary named after the output `lock_name`, for files written
/// beside an output under its lock.
pub(crate) fn write_atomic_as(path: &Path, lock_name: &str, bytes: &[u8]) -> Result<()> {
    let io = |source| Error::Io {
        path: path.to_path_buf(),
        source,
    };
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty());
    if let Some(dir) = dir {
        std::fs::create_dir_all(dir).map_err(io)?;
    }
    if path.file_name().is_none() || lock_name.is_empty() {
        return Err(io(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            "not a file name",
        )));
    }
    let tmp_name = lock::temporary_name(lock_name, lock::Kind::File);
    let tmp = dir.map_or_else(|| PathBuf::from(&tmp_name), |d| d.join(&tmp_name));
    let written = (|| {
        let mut f = std::fs::File::create_new(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if let Err(e) = written {
        let _ = std::fs::remove_file(&tmp);
        return Err(io(e));
    }
    sync_dir(dir.unwrap_or(Path::new(".")));
    Ok(())
}

/// Flushes a directory, so that a rename in it is durable (best effort: not every file system
/// lets a directory be opened for that).
pub(crate) fn sync_dir(dir: &Path) {
    if let Ok(d) = std::fs::File::open(dir) {
        let _ = d.sync_all();
    }
}
