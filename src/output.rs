//! Atomic output: every file of a command is written under a temporary name and renamed
//! into place only once all of them are complete, so a failed command leaves nothing
//! half-written.

use std::path::{Path, PathBuf};

/// Writes `files` (name, bytes) into `dir`, creating it if needed, all or nothing.
pub fn write_all(dir: &Path, files: &[(String, Vec<u8>)]) -> std::io::Result<()> {
    std::fs::create_dir_all(dir)?;
    let mut staged: Vec<(PathBuf, PathBuf)> = Vec::new();
    let pid = std::process::id();
    for (name, bytes) in files {
        let dst = dir.join(name);
        let tmp = dir.join(format!(".{name}.{pid}.tmp"));
        if let Err(e) = std::fs::write(&tmp, bytes) {
            for (t, _) in &staged {
                let _ = std::fs::remove_file(t);
            }
            let _ = std::fs::remove_file(&tmp);
            return Err(e);
        }
        staged.push((tmp, dst));
    }
    for (tmp, dst) in &staged {
        std::fs::rename(tmp, dst)?;
    }
    Ok(())
}

/// Writes one file atomically.
pub fn write_one(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let name = path
        .file_name()
        .ok_or_else(|| {
            std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                "the path has no file name",
            )
        })?
        .to_string_lossy()
        .into_owned();
    write_all(dir, &[(name, bytes.to_vec())])
}
