//! File reads and atomic file writes, with errors that name the file.

use std::fs;
use std::path::Path;

use crate::BundleError;

/// Reads a whole file with one read into a buffer sized from its metadata.
pub(crate) fn read_file(path: &Path) -> Result<Vec<u8>, BundleError> {
    fs::read(path).map_err(|source| BundleError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// Writes `bytes` to `path` atomically (see [`mnav_core::atomic_write::write_atomic`]), naming the
/// file in the error.
pub(crate) fn write_atomically(path: &Path, bytes: &[u8]) -> Result<(), BundleError> {
    mnav_core::atomic_write::write_atomic(path, bytes).map_err(|source| BundleError::Io {
        path: path.to_path_buf(),
        source,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn write_replaces_and_leaves_no_temporary_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("x.json");
        write_atomically(&path, b"one").unwrap();
        write_atomically(&path, b"two").unwrap();
        assert_eq!(fs::read(&path).unwrap(), b"two");
        assert_eq!(fs::read_dir(dir.path()).unwrap().count(), 1);
    }

    #[test]
    fn failed_write_names_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("no-such-folder").join("x.npy");
        let error = write_atomically(&path, b"data").unwrap_err().to_string();
        assert!(error.contains("no-such-folder/x.npy"), "{error}");
        let error = read_file(&path).unwrap_err().to_string();
        assert!(error.contains("x.npy"), "{error}");
    }
}
