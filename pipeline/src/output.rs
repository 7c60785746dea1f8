//! Atomic output: every file of a command is written under a temporary name and renamed
//! into place only once all of them are complete, so a failed command leaves nothing
//! half-written; a bundle or quantised folder is staged whole, flushed and swapped in
//! (`write_bundle`), so a killed or concurrent run never leaves a mix.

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

/// Writes a bundle folder all at once, crash-safe: the files go into a hidden sibling
/// folder, each file and the folder are flushed to disk, and the folder then takes `dir`'s
/// place in one step (on Linux an atomic exchange, so a previous bundle stays in place
/// until the new one is complete, and a killed or concurrent run leaves one whole bundle,
/// never a mix). A previous `dir` is replaced only when it is empty, a Trellis bundle (a
/// `report.json` naming a board and a model) or a quantised folder (a
/// `trellis-quantized/1` record), without sub-folders: any other folder is refused, never
/// deleted. Staging folders left by killed runs are removed. Shell
/// scripts (`*.sh`) are made executable.
pub fn write_bundle(dir: &Path, files: &[(String, Vec<u8>)]) -> std::io::Result<()> {
    use std::io::{Error, ErrorKind};
    let name = dir
        .file_name()
        .ok_or_else(|| {
            Error::new(
                ErrorKind::InvalidInput,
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
    check_replaceable(dir)?;
    remove_stale_stages(parent, &name);
    // unique per process and call: runs and threads writing the same bundle never share one
    static CALLS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let call = CALLS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let stage = parent.join(format!(".{name}.{}-{call}.partial", std::process::id()));
    let _ = std::fs::remove_dir_all(&stage);
    std::fs::create_dir(&stage)?;
    let result = (|| {
        for (f, bytes) in files {
            let path = stage.join(f);
            // artefacts in a subfolder of the bundle (a FINN bundle's hls/)
            if let Some(dir) = path.parent().filter(|d| *d != stage) {
                std::fs::create_dir_all(dir)?;
            }
            let mut file = std::fs::File::create(&path)?;
            std::io::Write::write_all(&mut file, bytes)?;
            #[cfg(unix)]
            if f.ends_with(".sh") {
                use std::os::unix::fs::PermissionsExt;
                file.set_permissions(std::fs::Permissions::from_mode(0o755))?;
            }
            file.sync_all()?;
        }
        sync_dir(&stage)?;
        put_in_place(&stage, dir)?;
        sync_dir(parent)
    })();
    // after an exchange the stage holds the previous bundle; after a failure, a partial one
    let _ = std::fs::remove_dir_all(&stage);
    result
}

/// Refuses to replace a folder that is neither empty nor Trellis' own earlier output
/// (commands call it before any work, and `write_bundle` again before writing).
pub fn check_replaceable(dir: &Path) -> std::io::Result<()> {
    use std::io::{Error, ErrorKind};
    let Ok(meta) = std::fs::symlink_metadata(dir) else {
        return Ok(());
    };
    let refuse = |why: &str| {
        Err(Error::new(
            ErrorKind::AlreadyExists,
            format!(
                "{} exists and {why}: Trellis replaces only an empty folder or its own \
                 earlier output; choose another output folder or remove it",
                dir.display()
            ),
        ))
    };
    if !meta.is_dir() {
        return refuse("is not a folder");
    }
    let mut entries = std::fs::read_dir(dir)?.peekable();
    if entries.peek().is_none() {
        return Ok(());
    }
    let mut has_hls = false;
    for e in entries {
        let e = e?;
        if e.file_type()?.is_dir() {
            // a FINN bundle's HLS project is its only sub-folder
            if e.file_name() == "hls" {
                has_hls = true;
            } else {
                return refuse("has sub-folders, so it is not a Trellis bundle");
            }
        }
    }
    let json = |f: &str| {
        std::fs::read(dir.join(f))
            .ok()
            .and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok())
    };
    let bundle =
        json("report.json").is_some_and(|r| r.get("board").is_some() && r.get("model").is_some());
    let quantised = json("quantized.json")
        .is_some_and(|r| r.get("format").and_then(|f| f.as_str()) == Some("trellis-quantized/1"));
    if bundle || (quantised && !has_hls) {
        Ok(())
    } else {
        refuse("holds files but is neither a Trellis bundle nor a quantised folder")
    }
}

/// Removes `.NAME.PID-N.partial` siblings whose process is gone (a run killed mid-write).
/// Only where a process's liveness can be read (`/proc`); elsewhere they stay.
fn remove_stale_stages(parent: &Path, name: &str) {
    if !Path::new("/proc/self").exists() {
        return;
    }
    let Ok(entries) = std::fs::read_dir(parent) else {
        return;
    };
    let prefix = format!(".{name}.");
    for e in entries.flatten() {
        let file = e.file_name().to_string_lossy().into_owned();
        let pid = file
            .strip_prefix(&prefix)
            .and_then(|rest| rest.strip_suffix(".partial"))
            .and_then(|rest| rest.split_once('-'))
            .and_then(|(pid, call)| {
                call.parse::<u64>().ok()?;
                pid.parse::<u32>().ok()
            });
        if let Some(pid) = pid
            && !Path::new(&format!("/proc/{pid}")).exists()
        {
            let _ = std::fs::remove_dir_all(e.path());
        }
    }
}

/// Flushes a folder's entries to disk.
fn sync_dir(dir: &Path) -> std::io::Result<()> {
    #[cfg(unix)]
    std::fs::File::open(dir)?.sync_all()?;
    #[cfg(not(unix))]
    let _ = dir;
    Ok(())
}

/// Moves the complete `stage` to `dir`: a plain rename when `dir` does not exist, else an
/// exchange of the two (atomic on Linux; elsewhere two renames, between which `dir` is
/// briefly absent), leaving the previous folder in `stage`.
fn put_in_place(stage: &Path, dir: &Path) -> std::io::Result<()> {
    loop {
        if std::fs::symlink_metadata(dir).is_err() {
            match std::fs::rename(stage, dir) {
                Ok(()) => return Ok(()),
                // another run put its bundle there first: exchange with it instead
                Err(e)
                    if matches!(
                        e.kind(),
                        std::io::ErrorKind::DirectoryNotEmpty | std::io::ErrorKind::AlreadyExists
                    ) => {}
                Err(e) => return Err(e),
            }
        }
        match exchange(stage, dir) {
            Ok(()) => return Ok(()),
            // the other run's folder vanished in between (it was exchanged away): retry
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => continue,
            Err(e) => return Err(e),
        }
    }
}

#[cfg(target_os = "linux")]
fn exchange(a: &Path, b: &Path) -> std::io::Result<()> {
    use std::ffi::CString;
    use std::os::unix::ffi::OsStrExt;
    let c = |p: &Path| {
        CString::new(p.as_os_str().as_bytes())
            .map_err(|_| std::io::Error::new(std::io::ErrorKind::InvalidInput, "NUL in a path"))
    };
    let (ca, cb) = (c(a)?, c(b)?);
    // SAFETY: both are valid NUL-terminated paths that live across the call.
    let rc = unsafe {
        libc::renameat2(
            libc::AT_FDCWD,
            ca.as_ptr(),
            libc::AT_FDCWD,
            cb.as_ptr(),
            libc::RENAME_EXCHANGE,
        )
    };
    if rc == 0 {
        Ok(())
    } else {
        let e = std::io::Error::last_os_error();
        // file systems without exchange support (EINVAL): fall back to two renames
        if e.raw_os_error() == Some(libc::EINVAL) {
            exchange_by_renames(a, b)
        } else {
            Err(e)
        }
    }
}

#[cfg(not(target_os = "linux"))]
fn exchange(a: &Path, b: &Path) -> std::io::Result<()> {
    exchange_by_renames(a, b)
}

/// `b` moves aside, `a` takes its place, and the old `b` ends at `a`.
fn exchange_by_renames(a: &Path, b: &Path) -> std::io::Result<()> {
    let aside = a.with_extension("old");
    std::fs::rename(b, &aside)?;
    std::fs::rename(a, b)?;
    std::fs::rename(&aside, a)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;

    fn scratch(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("trellis-output-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    fn bundle(board: &str, extra: &str) -> Vec<(String, Vec<u8>)> {
        vec![
            (
                "report.json".into(),
                format!("{{\"board\": \"{board}\", \"model\": \"m\"}}").into_bytes(),
            ),
            (format!("{board}.bin"), vec![7; 4096]),
            (extra.into(), board.as_bytes().to_vec()),
        ]
    }

    fn contents(dir: &Path) -> BTreeMap<String, Vec<u8>> {
        std::fs::read_dir(dir)
            .unwrap()
            .map(|e| {
                let e = e.unwrap();
                (
                    e.file_name().to_string_lossy().into_owned(),
                    std::fs::read(e.path()).unwrap(),
                )
            })
            .collect()
    }

    fn as_map(files: &[(String, Vec<u8>)]) -> BTreeMap<String, Vec<u8>> {
        files.iter().cloned().collect()
    }

    /// A bundle replaces an earlier one whole (no file of the old one stays), and an empty
    /// folder; nothing is left beside it.
    #[test]
    fn a_bundle_replaces_an_earlier_bundle_whole() {
        let root = scratch("replace");
        let dir = root.join("b");
        std::fs::create_dir(&dir).unwrap();
        let a = bundle("a", "only_a.txt");
        write_bundle(&dir, &a).unwrap();
        assert_eq!(contents(&dir), as_map(&a));
        let b = bundle("b", "only_b.txt");
        write_bundle(&dir, &b).unwrap();
        assert_eq!(contents(&dir), as_map(&b));
        let names: Vec<_> = std::fs::read_dir(&root)
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names, ["b"], "no staging folder is left");
        std::fs::remove_dir_all(&root).unwrap();
    }

    /// A folder that is not Trellis' output is refused and left as it was: one with other
    /// files, one with a sub-folder, a file; a quantised folder is Trellis' own.
    #[test]
    fn a_foreign_folder_is_refused_and_kept() {
        let root = scratch("foreign");
        let dir = root.join("thesis");
        std::fs::create_dir(&dir).unwrap();
        std::fs::write(dir.join("thesis.tex"), "precious").unwrap();
        let e = write_bundle(&dir, &bundle("a", "x")).unwrap_err();
        assert!(e.to_string().contains("neither a Trellis bundle"), "{e}");
        assert_eq!(std::fs::read(dir.join("thesis.tex")).unwrap(), b"precious");
        assert_eq!(contents(&dir).len(), 1);

        std::fs::remove_file(dir.join("thesis.tex")).unwrap();
        write_bundle(&dir, &bundle("a", "x")).unwrap();
        std::fs::create_dir(dir.join("sub")).unwrap();
        let e = write_bundle(&dir, &bundle("b", "y")).unwrap_err();
        assert!(e.to_string().contains("sub-folders"), "{e}");
        assert!(dir.join("a.bin").is_file() && dir.join("sub").is_dir());

        let file = root.join("file");
        std::fs::write(&file, "x").unwrap();
        assert!(
            write_bundle(&file, &bundle("a", "x"))
                .unwrap_err()
                .to_string()
                .contains("not a folder")
        );

        let q = root.join("q");
        std::fs::create_dir(&q).unwrap();
        std::fs::write(
            q.join("quantized.json"),
            r#"{"format": "trellis-quantized/1"}"#,
        )
        .unwrap();
        write_bundle(&q, &bundle("a", "x")).unwrap();
        std::fs::remove_dir_all(&root).unwrap();
    }

    /// A staging folder of a process that no longer runs is removed; a live one is kept.
    #[test]
    fn stale_staging_folders_are_removed() {
        let root = scratch("stale");
        let dead = root.join(".b.4294967295-0.partial");
        let live = root.join(format!(".b.{}-999999.partial", std::process::id()));
        let other = root.join(".bb.4294967295-0.partial");
        for d in [&dead, &live, &other] {
            std::fs::create_dir(d).unwrap();
        }
        write_bundle(&root.join("b"), &bundle("a", "x")).unwrap();
        assert!(!dead.exists(), "the dead process's stage is gone");
        assert!(
            live.exists() && other.exists(),
            "a live stage and another bundle's stay"
        );
        std::fs::remove_dir_all(&root).unwrap();
    }

    /// Eight writers of different bundles into one folder at once end with one of the
    /// bundles, whole, and no staging folder (five rounds).
    #[test]
    fn concurrent_writers_leave_one_whole_bundle() {
        let root = scratch("concurrent");
        let dir = root.join("b");
        let bundles: Vec<_> = (0..8)
            .map(|k| bundle(&format!("w{k}"), &format!("only{k}")))
            .collect();
        for _ in 0..5 {
            std::thread::scope(|s| {
                for b in &bundles {
                    s.spawn(|| write_bundle(&dir, b).unwrap());
                }
            });
            let got = contents(&dir);
            assert!(
                bundles.iter().any(|b| as_map(b) == got),
                "a mix: {:?}",
                got.keys()
            );
            assert_eq!(
                std::fs::read_dir(&root).unwrap().count(),
                1,
                "no stage left"
            );
        }
        std::fs::remove_dir_all(&root).unwrap();
    }
}
