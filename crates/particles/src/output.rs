//! Output folders of the long jobs: never overwrite a user's data silently, one job per
//! folder ([`OutputLock`]), and `--resume` only where a job started.

use std::path::Path;

use crate::lock::{is_lock_file, LockError, OutputLock, LOCK_FILE};

fn refused(dir: &Path, message: &str) -> LockError {
    LockError::Refused {
        dir: dir.to_path_buf(),
        message: message.into(),
    }
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> LockError + '_ {
    move |source| LockError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Refuses to replace the file `path` unless `force`: what every command that writes one
/// file (a model, a converted frame, a JSON table, a video) checks before any work.
pub fn refuse_existing_file(path: &Path, force: bool) -> Result<(), LockError> {
    if path.exists() && !force {
        return Err(refused(path, "exists; pass --force to replace it"));
    }
    Ok(())
}

/// The marker a folder written by `rivulet demo` carries, so a rerun may replace it.
pub const DEMO_MARKER: &str = ".rivulet-demo";

/// Makes `dir` ready for a new run. An existing non-empty folder is an error unless
/// `force` is set (or it is a demo folder and `demo` is set) and it holds an earlier
/// rivulet run, in which case its contents are removed.
///
/// Returns the folder's [`OutputLock`], taken before anything is cleared: hold it until the
/// job ends, so that a second job into the same folder is refused, even with `--force`.
pub fn prepare_output_dir(dir: &Path, force: bool, demo: bool) -> Result<OutputLock, LockError> {
    if dir.exists() && !dir.is_dir() {
        return Err(refused(dir, "exists and is not a folder"));
    }
    // A lock file left by an earlier job does not make the folder non-empty.
    let entries: Vec<_> = match std::fs::read_dir(dir) {
        Ok(list) => list
            .filter_map(|e| e.ok())
            .filter(|e| !is_lock_file(&e.file_name()))
            .collect(),
        Err(_) if !dir.exists() => Vec::new(),
        Err(e) => return Err(io(dir)(e)),
    };
    if !entries.is_empty() {
        let is_demo = dir.join(DEMO_MARKER).exists();
        if !(force || (demo && is_demo)) {
            return Err(refused(
                dir,
                "output folder exists and is not empty; choose another --out or pass --force to replace it",
            ));
        }
        // Even with --force, only a folder that holds an earlier rivulet run is cleared:
        // a mistyped --out must not wipe unrelated data.
        let ours = is_demo || dir.join("summary.json").exists() || dir.join("scene.toml").exists();
        if !ours {
            return Err(refused(
                dir,
                "not empty and not an earlier rivulet output (no summary.json); refusing to clear it even with --force",
            ));
        }
    }
    // Taken before anything is cleared, so a running job's folder is never wiped.
    let lock = OutputLock::acquire(dir)?;
    for e in entries {
        let p = e.path();
        let removed = if p.is_dir() && !p.is_symlink() {
            std::fs::remove_dir_all(&p)
        } else {
            std::fs::remove_file(&p)
        };
        match removed {
            // Taking the lock removed a killed job's temporaries among them.
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            r => r.map_err(io(&p))?,
        }
    }
    if demo {
        std::fs::write(
            dir.join(DEMO_MARKER),
            "written by `rivulet demo`; a rerun replaces this folder\n",
        )
        .map_err(io(dir))?;
    }
    Ok(lock)
}

/// The lock of an output folder that an earlier job of this command started (`--resume`):
/// the folder must hold a rivulet lock file, which every job leaves behind, `kill -9`
/// included. A mistyped `--out` is refused rather than started afresh.
pub fn resume_output_dir(dir: &Path) -> Result<OutputLock, LockError> {
    if !started_here(dir) {
        return Err(refused(
            dir,
            "nothing to resume (no earlier rivulet job wrote into this folder)",
        ));
    }
    OutputLock::acquire(dir)
}

/// Whether a rivulet job started writing into `dir`: its lock file is there. The file
/// outlives the job (`kill -9` included), and nothing else creates it.
pub fn started_here(dir: &Path) -> bool {
    dir.join(LOCK_FILE).is_file()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_existing_file_is_refused_by_name_unless_forced() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("model.safetensors");
        refuse_existing_file(&path, false).unwrap();
        std::fs::write(&path, b"x").unwrap();
        let e = refuse_existing_file(&path, false).unwrap_err().to_string();
        assert_eq!(
            e,
            format!("{}: exists; pass --force to replace it", path.display())
        );
        refuse_existing_file(&path, true).unwrap();
        assert_eq!(
            std::fs::read(&path).unwrap(),
            b"x",
            "checking never touches it"
        );
    }
}
