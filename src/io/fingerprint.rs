//! Fingerprints of files and data: 64-bit FNV-1a, to tell whether two things made apart are
//! the same (a token set's episodes, a training run's data, an eval dump's settings). Not a
//! defence against forgery, only against mix-ups.

use crate::error::{Error, Result};
use std::path::Path;

/// FNV-1a over everything fed to it, in order.
#[derive(Clone, Copy, Debug)]
pub struct Fingerprint(u64);

impl Default for Fingerprint {
    fn default() -> Self {
        Self(0xcbf2_9ce4_8422_2325)
    }
}

impl Fingerprint {
    pub fn bytes(mut self, bytes: &[u8]) -> Self {
        for &x in bytes {
            self.0 = (self.0 ^ x as u64).wrapping_mul(0x0000_0100_0000_01b3);
        }
        self
    }

    /// A file's name and bytes (the name keeps two files' bytes from being read as one).
    pub fn file(self, path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(Error::io(path))?;
        let name = path.file_name().unwrap_or_default().to_string_lossy();
        Ok(self
            .bytes(name.as_bytes())
            .bytes(&(bytes.len() as u64).to_le_bytes())
            .bytes(&bytes))
    }

    pub fn value(self) -> u64 {
        self.0
    }

    /// As recorded in files: 16 hex digits.
    pub fn hex(self) -> String {
        format!("{:016x}", self.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fnv1a_of_known_strings() {
        // The reference values of FNV-1a 64.
        assert_eq!(Fingerprint::default().value(), 0xcbf29ce484222325);
        assert_eq!(
            Fingerprint::default().bytes(b"a").value(),
            0xaf63dc4c8601ec8c
        );
        assert_eq!(
            Fingerprint::default().bytes(b"foobar").hex(),
            "85944171f73967e8"
        );
    }
}
