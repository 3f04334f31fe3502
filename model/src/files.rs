//! Bounded reads of user files: only regular files (a device, FIFO or directory named where a
//! file belongs is refused, never read), at most a stated size, each error naming the path.

use std::io::Read;
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum FileError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: is {kind}, expected a regular file")]
    NotRegular { path: PathBuf, kind: &'static str },
    #[error("{path}: is {size} bytes, more than the {max} a {what} may have")]
    TooLarge { path: PathBuf, size: u64, max: u64, what: &'static str },
    #[error("{path}: not UTF-8 text")]
    NotText { path: PathBuf },
}

/// Size caps of the JSON files uniworld reads.
pub const MAX_SCENE_JSON: u64 = 64 << 20;
pub const MAX_SMALL_JSON: u64 = 4 << 20;
pub const MAX_RESULTS_JSON: u64 = 512 << 20;

fn kind_of(meta: &std::fs::Metadata) -> &'static str {
    use std::os::unix::fs::FileTypeExt;
    let t = meta.file_type();
    if t.is_dir() {
        "a directory"
    } else if t.is_char_device() || t.is_block_device() {
        "a device"
    } else if t.is_fifo() {
        "a pipe"
    } else if t.is_socket() {
        "a socket"
    } else {
        "not a regular file"
    }
}

/// `path`'s metadata (links followed), refusing anything but a regular file.
pub fn regular_file(path: &Path) -> Result<std::fs::Metadata, FileError> {
    let meta = std::fs::metadata(path).map_err(|source| FileError::Io { path: path.to_path_buf(), source })?;
    if !meta.is_file() {
        return Err(FileError::NotRegular { path: path.to_path_buf(), kind: kind_of(&meta) });
    }
    Ok(meta)
}

/// The whole of a regular file of at most `max` bytes (`what` names it in the error).
pub fn read_bounded(path: &Path, max: u64, what: &'static str) -> Result<Vec<u8>, FileError> {
    let size = regular_file(path)?.len();
    if size > max {
        return Err(FileError::TooLarge { path: path.to_path_buf(), size, max, what });
    }
    let io = |source| FileError::Io { path: path.to_path_buf(), source };
    let mut buf = Vec::with_capacity(size as usize);
    // The file may grow after the check: read one byte past the cap at most.
    std::fs::File::open(path).map_err(io)?.take(max + 1).read_to_end(&mut buf).map_err(io)?;
    if buf.len() as u64 > max {
        return Err(FileError::TooLarge { path: path.to_path_buf(), size: buf.len() as u64, max, what });
    }
    Ok(buf)
}

/// `read_bounded` as UTF-8 text.
pub fn read_text(path: &Path, max: u64, what: &'static str) -> Result<String, FileError> {
    String::from_utf8(read_bounded(path, max, what)?).map_err(|_| FileError::NotText { path: path.to_path_buf() })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn devices_directories_and_oversized_files_are_refused_with_the_path() {
        let dir = tempfile::tempdir().unwrap();
        let err = read_bounded(Path::new("/dev/zero"), 10, "test file").unwrap_err().to_string();
        assert!(err.contains("/dev/zero") && err.contains("a device"), "{err}");
        let err = read_bounded(dir.path(), 10, "test file").unwrap_err().to_string();
        assert!(err.contains("a directory"), "{err}");
        let big = dir.path().join("big.json");
        std::fs::write(&big, vec![b' '; 11]).unwrap();
        let err = read_text(&big, 10, "test file").unwrap_err().to_string();
        assert!(err.contains("big.json") && err.contains("11 bytes") && err.contains("test file"), "{err}");
        std::fs::write(&big, b"{}").unwrap();
        assert_eq!(read_text(&big, 10, "test file").unwrap(), "{}");
    }
}

/// How a file is named where others will read it (a recording's properties): its path relative
/// to this project for files the project ships, else its file name alone — never the recording
/// machine's absolute path. Pair it with the file's SHA-256 to identify it.
pub fn shareable_name(path: &Path) -> String {
    let project = Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap_or(Path::new("."));
    let abs = std::fs::canonicalize(path).unwrap_or_else(|_| path.to_path_buf());
    let project = std::fs::canonicalize(project).unwrap_or_else(|_| project.to_path_buf());
    match abs.strip_prefix(&project) {
        Ok(rel) => rel.display().to_string(),
        Err(_) => path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| path.display().to_string()),
    }
}

#[cfg(test)]
mod shareable_tests {
    use super::shareable_name;
    use std::path::Path;

    #[test]
    fn shipped_files_are_named_relative_to_the_project_others_by_file_name() {
        let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join("../checkpoints/small-depth.safetensors");
        assert_eq!(shareable_name(&shipped), "checkpoints/small-depth.safetensors");
        assert_eq!(shareable_name(Path::new("/home/someone/runs/ckpt.safetensors")), "ckpt.safetensors");
    }
}
