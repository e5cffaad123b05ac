use std::fs;
use std::io::{self, BufWriter, Write};
use std::path::Path;

/// Writes a file atomically: the content goes to a temporary file in the same folder,
/// which is flushed, synced and then renamed over `path`. A crash or an error leaves
/// either the old file or the new one, never a half-written one.
pub fn atomic_write<F>(path: &Path, write: F) -> io::Result<()>
where
    F: FnOnce(&mut dyn Write) -> io::Result<()>,
{
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    let name = path
        .file_name()
        .ok_or_else(|| io::Error::new(io::ErrorKind::InvalidInput, "path has no file name"))?;
    let tmp = dir.join(format!(
        ".{}.{}.tmp",
        name.to_string_lossy(),
        std::process::id()
    ));
    let result = (|| {
        let file = fs::File::create(&tmp)?;
        let mut w = BufWriter::new(file);
        write(&mut w)?;
        let file = w.into_inner().map_err(|e| e.into_error())?;
        file.sync_all()?;
        fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = fs::remove_file(&tmp);
    }
    result
}

/// Whether `name` is a temporary of an atomic write for a file whose name starts with
/// `prefix`: `.NAME.PID.tmp` ([`atomic_write`]) or `.STEM.PID.tmp.EXT` (where a tool such
/// as ffmpeg needs the extension last).
fn is_temporary(name: &str, prefix: &str) -> bool {
    let Some(inner) = name.strip_prefix('.') else {
        return false;
    };
    let inner = match inner.strip_suffix(".tmp") {
        Some(i) => i,
        None => match inner.rsplit_once(".tmp.") {
            Some((i, ext)) if !ext.is_empty() && !ext.contains('.') => i,
            _ => return false,
        },
    };
    match inner.rsplit_once('.') {
        Some((target, pid)) => {
            !target.is_empty()
                && target.starts_with(prefix)
                && !pid.is_empty()
                && pid.bytes().all(|b| b.is_ascii_digit())
        }
        None => false,
    }
}

/// Removes the temporaries that atomic writes left in `dir` when their process was killed
/// mid-write: files `.NAME.PID.tmp` (or `.STEM.PID.tmp.EXT`) whose NAME starts with
/// `prefix` (empty: any), and with
/// `recursive` those in sub-folders too, except sub-folders that hold a lock file of their
/// own (another job's output). Call it only while holding the lock of what `dir` and
/// `prefix` cover, so that no live writer's temporary is taken. Returns how many it removed.
pub fn remove_stale_temporaries(dir: &Path, prefix: &str, recursive: bool) -> io::Result<usize> {
    let mut removed = 0;
    for entry in fs::read_dir(dir)? {
        let entry = entry?;
        let path = entry.path();
        let kind = entry.file_type()?;
        if kind.is_dir() {
            if recursive && !path.join(crate::lock::LOCK_FILE).exists() {
                removed += remove_stale_temporaries(&path, prefix, true)?;
            }
        } else if kind.is_file() && is_temporary(&entry.file_name().to_string_lossy(), prefix) {
            fs::remove_file(&path)?;
            removed += 1;
        }
    }
    Ok(removed)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn temporaries_are_recognised_by_their_name() {
        assert!(is_temporary(".fluid_00003.ply.4242.tmp", ""));
        assert!(is_temporary(
            ".model.safetensors.ckpt.safetensors.7.tmp",
            "model.safetensors"
        ));
        assert!(!is_temporary(
            ".other.safetensors.7.tmp",
            "model.safetensors"
        ));
        assert!(is_temporary(".prediction.31337.tmp.mp4", ""));
        assert!(!is_temporary(".prediction.31337.tmp.a.mp4", ""));
        for name in [
            "fluid_00003.ply",
            ".fluid.ply.tmp",
            ".fluid.ply.12a.tmp",
            "..12.tmp",
            ".rivulet.lock",
            "x.4242.tmp",
        ] {
            assert!(!is_temporary(name, ""), "{name}");
        }
    }

    #[test]
    fn stale_temporaries_go_and_other_files_stay() {
        let tmp = tempfile::tempdir().unwrap();
        let d = tmp.path();
        let write = |p: &Path| {
            fs::create_dir_all(p.parent().unwrap()).unwrap();
            fs::write(p, b"x").unwrap();
        };
        write(&d.join(".fluid_00001.ply.99.tmp"));
        write(&d.join("fluid_00000.ply"));
        write(&d.join("sub/.summary.json.12.tmp"));
        // Another job's folder (its own lock file) is not touched.
        write(&d.join("job/.rivulet.lock"));
        write(&d.join("job/.fluid_00001.ply.7.tmp"));
        assert_eq!(remove_stale_temporaries(d, "", false).unwrap(), 1);
        assert_eq!(remove_stale_temporaries(d, "", true).unwrap(), 1);
        assert!(d.join("fluid_00000.ply").exists());
        assert!(d.join("job/.fluid_00001.ply.7.tmp").exists());
        assert!(!d.join("sub/.summary.json.12.tmp").exists());
    }
}
