//! One job per output folder: [`OutputLock`].
//!
//! The lock is an advisory `flock` on `DIR/.rivulet.lock` (std's `File::try_lock`). The
//! kernel releases it when the owner exits, however it exits (`kill -9` included), so a
//! lock left by a dead job never blocks the next one; the file itself stays, holding the
//! last owner's process id for the message. It is never deleted: deleting it would let a
//! job that had opened the old file and a job that creates a new one both hold "the" lock.

use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

/// The lock file's name inside an output folder.
pub const LOCK_FILE: &str = ".rivulet.lock";

/// Why a folder could not be locked.
#[derive(Debug, thiserror::Error)]
pub enum LockError {
    #[error("{}: another rivulet job{} is writing it; wait for it to finish or choose another output", dir.display(), pid.map(|p| format!(" (process {p})")).unwrap_or_default())]
    Busy { dir: PathBuf, pid: Option<u32> },
    #[error("{}: {message}", dir.display())]
    Refused { dir: PathBuf, message: String },
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
}

/// Held while a job writes into a folder; released when dropped or when the process dies.
#[derive(Debug)]
pub struct OutputLock {
    _file: File,
    dir: PathBuf,
}

impl OutputLock {
    /// Creates `dir` if needed and takes its lock, or says which process holds it. Then
    /// removes the temporaries that killed jobs' atomic writes left in `dir` and its
    /// sub-folders (see [`crate::atomic::remove_stale_temporaries`]).
    pub fn acquire(dir: &Path) -> Result<OutputLock, LockError> {
        std::fs::create_dir_all(dir).map_err(|source| LockError::Io {
            path: dir.to_path_buf(),
            source,
        })?;
        let lock = Self::acquire_file(&dir.join(LOCK_FILE), dir)?;
        crate::atomic::remove_stale_temporaries(dir, "", true);
        Ok(lock)
    }

    /// The lock of one output file (e.g. a model and its checkpoint): `OUT.lock` beside it,
    /// whose folder must exist. Then removes the temporaries killed jobs left for `OUT`
    /// and the files named after it (`OUT.ckpt.safetensors`, ...).
    pub fn for_file(out: &Path) -> Result<OutputLock, LockError> {
        let lock = Self::acquire_file(&Self::file_lock_path(out), out)?;
        let dir = match out.parent() {
            Some(d) if !d.as_os_str().is_empty() => d,
            _ => Path::new("."),
        };
        let name = out.file_name().unwrap_or_default().to_string_lossy();
        crate::atomic::remove_stale_temporaries(dir, &name, false);
        Ok(lock)
    }

    /// `OUT.lock`, the lock file of [`OutputLock::for_file`]. Like a folder's lock file it
    /// outlives its job, so its presence tells that a job once started on `out`.
    pub fn file_lock_path(out: &Path) -> PathBuf {
        let mut name = out.file_name().unwrap_or_default().to_os_string();
        name.push(".lock");
        out.with_file_name(name)
    }

    /// Takes the lock file at `path`; `owner` names the output in the Busy message.
    fn acquire_file(path: &Path, owner: &Path) -> Result<OutputLock, LockError> {
        let dir = owner;
        let io = |path: &Path| {
            let path = path.to_path_buf();
            move |source| LockError::Io { path, source }
        };
        let path = path.to_path_buf();
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .map_err(io(&path))?;
        match file.try_lock() {
            Ok(()) => {}
            Err(std::fs::TryLockError::WouldBlock) => {
                let mut text = String::new();
                let _ = file.read_to_string(&mut text);
                return Err(LockError::Busy {
                    dir: dir.to_path_buf(),
                    pid: text.trim().parse().ok(),
                });
            }
            Err(std::fs::TryLockError::Error(e)) => return Err(io(&path)(e)),
        }
        file.set_len(0).map_err(io(&path))?;
        file.seek(SeekFrom::Start(0)).map_err(io(&path))?;
        writeln!(file, "{}", std::process::id()).map_err(io(&path))?;
        Ok(OutputLock {
            _file: file,
            dir: dir.to_path_buf(),
        })
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }
}

/// Whether a folder entry is the lock file (folder emptiness checks skip it).
pub fn is_lock_file(name: &std::ffi::OsStr) -> bool {
    name == LOCK_FILE
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A child spawned by one test holds, between its fork and its exec, a copy of every
    /// descriptor open in this process, locks included: the tests that spawn and the tests
    /// that expect a drop to release a lock at once take turns.
    static SPAWN: std::sync::Mutex<()> = std::sync::Mutex::new(());

    #[test]
    fn a_second_lock_is_refused_with_the_owner_and_released_on_drop() {
        let _turn = SPAWN.lock().unwrap_or_else(|e| e.into_inner());
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("out");
        let first = OutputLock::acquire(&out).unwrap();
        let e = OutputLock::acquire(&out).unwrap_err().to_string();
        assert!(e.contains("another rivulet job"), "{e}");
        assert!(
            e.contains(&format!("process {}", std::process::id())),
            "{e}"
        );
        drop(first);
        let again = OutputLock::acquire(&out).unwrap();
        assert_eq!(again.dir(), out);
    }

    #[test]
    fn a_file_lock_sits_beside_the_file_and_refuses_a_second_job() {
        let _turn = SPAWN.lock().unwrap_or_else(|e| e.into_inner());
        let dir = tempfile::tempdir().unwrap();
        let model = dir.path().join("m.safetensors");
        let first = OutputLock::for_file(&model).unwrap();
        assert!(dir.path().join("m.safetensors.lock").exists());
        let e = OutputLock::for_file(&model).unwrap_err().to_string();
        assert!(
            e.contains("m.safetensors") && e.contains("another rivulet job"),
            "{e}"
        );
        // Another file in the same folder is another output.
        let _other = OutputLock::for_file(&dir.path().join("n.safetensors")).unwrap();
        drop(first);
        OutputLock::for_file(&model).unwrap();
    }

    #[test]
    fn a_lock_file_left_by_a_dead_process_does_not_block() {
        let dir = tempfile::tempdir().unwrap();
        // What a job killed with -9 leaves: the file with its pid, and no lock held.
        std::fs::write(dir.path().join(LOCK_FILE), "4000000\n").unwrap();
        let lock = OutputLock::acquire(dir.path()).unwrap();
        let text = std::fs::read_to_string(dir.path().join(LOCK_FILE)).unwrap();
        assert_eq!(text.trim(), std::process::id().to_string());
        drop(lock);
    }

    #[test]
    fn another_process_holding_the_lock_is_refused() {
        // flock locks belong to the open file: a child process holding it must block us.
        let _turn = SPAWN.lock().unwrap_or_else(|e| e.into_inner());
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(LOCK_FILE);
        std::fs::write(&path, "").unwrap();
        let mut child = std::process::Command::new("flock")
            .arg(&path)
            .args(["-c", "sleep 5"])
            .spawn();
        // flock(1) is util-linux's, on every Debian machine this runs on.
        let child = child.as_mut().expect("flock(1) from util-linux");
        let mut refused = false;
        for _ in 0..50 {
            match OutputLock::acquire(dir.path()) {
                Err(LockError::Busy { .. }) => {
                    refused = true;
                    break;
                }
                Ok(lock) => drop(lock),
                Err(e) => panic!("{e}"),
            }
            std::thread::sleep(std::time::Duration::from_millis(50));
        }
        let _ = child.kill();
        let _ = child.wait();
        assert!(refused, "the child's flock never blocked acquire");
    }
}
