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

/// Writes a bundle folder all at once: the files go into a hidden sibling folder that is
/// renamed to `dir` when complete (a previous `dir` is replaced only then), so the
/// bundle appears complete or not at all. Shell scripts (`*.sh`) are made executable.
pub fn write_bundle(dir: &Path, files: &[(String, Vec<u8>)]) -> std::io::Result<()> {
    let name = dir
        .file_name()
        .ok_or_else(|| {
            std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                "the output path has no folder name",
            )
        })?
        .to_string_lossy()
        .into_owned();
    let parent = dir
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent)?;
    let pid = std::process::id();
    let stage = parent.join(format!(".{name}.{pid}.partial"));
    let _ = std::fs::remove_dir_all(&stage);
    std::fs::create_dir(&stage)?;
    let result = (|| {
        for (f, bytes) in files {
            std::fs::write(stage.join(f), bytes)?;
            #[cfg(unix)]
            if f.ends_with(".sh") {
                use std::os::unix::fs::PermissionsExt;
                std::fs::set_permissions(stage.join(f), std::fs::Permissions::from_mode(0o755))?;
            }
        }
        if dir.exists() {
            if !dir.is_dir() {
                return Err(std::io::Error::new(
                    std::io::ErrorKind::AlreadyExists,
                    format!("{} exists and is not a folder", dir.display()),
                ));
            }
            let old = parent.join(format!(".{name}.{pid}.old"));
            std::fs::rename(dir, &old)?;
            std::fs::rename(&stage, dir)?;
            std::fs::remove_dir_all(&old)?;
        } else {
            std::fs::rename(&stage, dir)?;
        }
        Ok(())
    })();
    if result.is_err() {
        let _ = std::fs::remove_dir_all(&stage);
    }
    result
}
