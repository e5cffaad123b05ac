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

/// Writes `value` as pretty-printed JSON through [`atomic_write`]; errors name the file.
pub fn write_json<T: serde::Serialize + ?Sized>(
    path: &Path,
    value: &T,
) -> Result<(), crate::FormatError> {
    let text = serde_json::to_string_pretty(value)
        .map_err(|e| crate::FormatError::invalid(path, format!("cannot encode: {e}")))?;
    atomic_write(path, |w| w.write_all(text.as_bytes()))
        .map_err(|e| crate::FormatError::io(path, e))
}

/// The target name and writer's process id of an atomic write's temporary:
/// `.NAME.PID.tmp` ([`atomic_write`]) or `.STEM.PID.tmp.EXT` (where a tool such as ffmpeg
/// needs the extension last).
fn temporary_parts(name: &str) -> Option<(&str, u32)> {
    let inner = name.strip_prefix('.')?;
    let inner = match inner.strip_suffix(".tmp") {
        Some(i) => i,
        None => match inner.rsplit_once(".tmp.") {
            Some((i, ext)) if !ext.is_empty() && !ext.contains('.') => i,
            _ => return None,
        },
    };
    let (target, pid) = inner.rsplit_once('.')?;
    if target.is_empty() || pid.is_empty() || !pid.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    Some((target, pid.parse().ok()?))
}

/// Whether `target` is `of` or a file named after it (`of.EXT...`); any when `of` is empty.
fn named_after(target: &str, of: &str) -> bool {
    of.is_empty()
        || target == of
        || target
            .strip_prefix(of)
            .is_some_and(|rest| rest.starts_with('.'))
}

/// Whether process `pid` may still be running: its /proc entry exists, or there is no
/// /proc to tell (then nothing counts as stale).
fn may_be_running(pid: u32) -> bool {
    let proc = Path::new("/proc");
    !proc.is_dir() || proc.join(pid.to_string()).exists()
}

/// Removes the temporaries that atomic writes left when their process was killed
/// mid-write: in `dir` (and with `recursive` its sub-folders, except those holding a
/// folder lock of their own), files `.NAME.PID.tmp` or `.STEM.PID.tmp.EXT` for NAME `of`
/// or named after it (empty: any) whose writer PID is no longer running. Call it while
/// holding the lock of what `dir` and `of` cover. Best effort: what cannot be read or
/// removed is left. Returns how many it removed.
pub fn remove_stale_temporaries(dir: &Path, of: &str, recursive: bool) -> usize {
    let Ok(entries) = fs::read_dir(dir) else {
        return 0;
    };
    let mut removed = 0;
    for entry in entries.flatten() {
        let path = entry.path();
        let Ok(kind) = entry.file_type() else {
            continue;
        };
        if kind.is_dir() {
            if recursive && !path.join(crate::lock::LOCK_FILE).exists() {
                removed += remove_stale_temporaries(&path, of, true);
            }
        } else if kind.is_file() {
            let name = entry.file_name();
            let stale = temporary_parts(&name.to_string_lossy())
                .is_some_and(|(target, pid)| named_after(target, of) && !may_be_running(pid));
            if stale && fs::remove_file(&path).is_ok() {
                removed += 1;
            }
        }
    }
    removed
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A process id that no running process has (the kernel's limit is at most 2²²).
    const DEAD: u32 = 999_999_999;

    #[test]
    fn temporaries_are_recognised_by_their_name() {
        assert_eq!(
            temporary_parts(".fluid_00003.ply.4242.tmp"),
            Some(("fluid_00003.ply", 4242))
        );
        assert_eq!(
            temporary_parts(".prediction.31337.tmp.mp4"),
            Some(("prediction", 31337))
        );
        for name in [
            "fluid_00003.ply",
            ".fluid.ply.tmp",
            ".fluid.ply.12a.tmp",
            "..12.tmp",
            ".rivulet.lock",
            "x.4242.tmp",
            ".prediction.31337.tmp.a.mp4",
        ] {
            assert_eq!(temporary_parts(name), None, "{name}");
        }
        assert!(named_after("m.safetensors", "m.safetensors"));
        assert!(named_after(
            "m.safetensors.ckpt.safetensors",
            "m.safetensors"
        ));
        assert!(!named_after("m.safetensors2", "m.safetensors"));
        assert!(!named_after("n.safetensors", "m.safetensors"));
        assert!(named_after("anything", ""));
    }

    #[test]
    fn stale_temporaries_go_and_other_files_stay() {
        let tmp = tempfile::tempdir().unwrap();
        let d = tmp.path();
        let write = |p: &Path| {
            fs::create_dir_all(p.parent().unwrap()).unwrap();
            fs::write(p, b"x").unwrap();
        };
        let me = std::process::id();
        write(&d.join(format!(".fluid_00001.ply.{DEAD}.tmp")));
        write(&d.join("fluid_00000.ply"));
        // A live writer's temporary (this process) stays.
        write(&d.join(format!(".fluid_00002.ply.{me}.tmp")));
        write(&d.join(format!("sub/.summary.json.{DEAD}.tmp")));
        // Another job's folder (its own lock file) is not touched.
        write(&d.join("job/.rivulet.lock"));
        write(&d.join(format!("job/.fluid_00001.ply.{DEAD}.tmp")));
        // A file lock's sweep takes only the files named after its output.
        write(&d.join(format!(".m.safetensors.ckpt.safetensors.{DEAD}.tmp")));
        write(&d.join(format!(".m.safetensors2.{DEAD}.tmp")));
        assert_eq!(remove_stale_temporaries(d, "m.safetensors", false), 1);
        assert!(d.join(format!(".m.safetensors2.{DEAD}.tmp")).exists());
        assert_eq!(remove_stale_temporaries(d, "", false), 2);
        assert_eq!(remove_stale_temporaries(d, "", true), 1);
        assert!(d.join("fluid_00000.ply").exists());
        assert!(d.join(format!(".fluid_00002.ply.{me}.tmp")).exists());
        assert!(d.join(format!("job/.fluid_00001.ply.{DEAD}.tmp")).exists());
        assert!(!d.join(format!("sub/.summary.json.{DEAD}.tmp")).exists());
        // A folder that cannot be read: nothing, no error.
        assert_eq!(remove_stale_temporaries(&d.join("missing"), "", true), 0);
    }
}
