//! Where results go. Files are written to `FILE.partial` and renamed to `FILE` once complete
//! (removed on any error, and on a forced exit); standard output is written without panicking
//! (a closed pipe ends the program quietly, other write errors are errors).

use crate::record::signals::{finished, unfinished};
use anyhow::{bail, Context, Result};
use std::io::Write;
use std::path::{Path, PathBuf};

/// Writes `text` to standard output.
pub fn print(text: &str) -> Result<()> {
    let mut out = std::io::stdout().lock();
    match out.write_all(text.as_bytes()).and_then(|_| out.flush()) {
        Ok(()) => Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => std::process::exit(0),
        Err(e) => Err(anyhow::anyhow!("writing to standard output: {e}")),
    }
}

/// Checks, before any work, that `out` can be written: not a directory, its folder exists.
pub fn check_file(out: &Path, what: &str) -> Result<()> {
    if out.is_dir() {
        bail!("{what} {}: is a directory, expected a file name", out.display());
    }
    let dir = out.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    if !dir.is_dir() {
        bail!("{what} {}: folder {} does not exist", out.display(), dir.display());
    }
    Ok(())
}

/// Writes `bytes` to `out` whole or not at all.
pub fn write_atomically(out: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = partial_path(out);
    unfinished(&tmp);
    let written = std::fs::write(&tmp, bytes)
        .with_context(|| format!("writing {}", tmp.display()))
        .and_then(|_| std::fs::rename(&tmp, out).with_context(|| format!("renaming {} to {}", tmp.display(), out.display())));
    if written.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    finished(&tmp);
    written
}

/// Checks that `out` may be written, before any work is done.
pub fn check_output(out: &Path, force: bool) -> Result<PathBuf> {
    if out.extension().is_none_or(|e| e != "rrd") {
        bail!("{}: the output must end in .rrd", out.display());
    }
    let dir = out.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    if !dir.is_dir() {
        bail!("{}: output folder does not exist", dir.display());
    }
    let probe = dir.join(format!(".uniworld-write-test-{}", std::process::id()));
    std::fs::write(&probe, b"").with_context(|| format!("{}: output folder is not writable", dir.display()))?;
    let _ = std::fs::remove_file(&probe);
    if out.is_dir() {
        bail!("{}: is a directory; --out names the recording file to write", out.display());
    }
    if out.exists() && !force {
        bail!("{}: already exists (use --force to overwrite)", out.display());
    }
    Ok(partial_path(out))
}

pub fn partial_path(out: &Path) -> PathBuf {
    let mut p = out.as_os_str().to_owned();
    p.push(".partial");
    PathBuf::from(p)
}
