//! Output folders: never overwrite a user's data silently.

use std::path::Path;

use anyhow::{bail, Context, Result};

/// The marker a folder written by `rivulet demo` carries, so a rerun may replace it.
pub const DEMO_MARKER: &str = ".rivulet-demo";

/// Makes `dir` ready for a new run. An existing non-empty folder is an error unless
/// `force` is set (or it is a demo folder and `demo` is set) and it holds an earlier
/// rivulet run, in which case its contents are removed.
pub fn prepare_output_dir(dir: &Path, force: bool, demo: bool) -> Result<()> {
    if dir.exists() {
        if !dir.is_dir() {
            bail!("{}: exists and is not a folder", dir.display());
        }
        let non_empty = std::fs::read_dir(dir)
            .with_context(|| format!("{}: cannot list", dir.display()))?
            .next()
            .is_some();
        if non_empty {
            let is_demo = dir.join(DEMO_MARKER).exists();
            if !(force || (demo && is_demo)) {
                bail!(
                    "{}: output folder exists and is not empty; choose another --out or pass --force to replace it",
                    dir.display()
                );
            }
            // Even with --force, only a folder that holds an earlier rivulet run is cleared:
            // a mistyped --out must not wipe unrelated data.
            let ours =
                is_demo || dir.join("summary.json").exists() || dir.join("scene.toml").exists();
            if !ours {
                bail!(
                    "{}: not empty and not an earlier rivulet output (no summary.json); refusing to clear it even with --force",
                    dir.display()
                );
            }
            std::fs::remove_dir_all(dir)
                .with_context(|| format!("{}: cannot clear", dir.display()))?;
        }
    }
    std::fs::create_dir_all(dir).with_context(|| format!("{}: cannot create", dir.display()))?;
    if demo {
        std::fs::write(
            dir.join(DEMO_MARKER),
            "written by `rivulet demo`; a rerun replaces this folder\n",
        )
        .with_context(|| format!("{}: cannot write", dir.display()))?;
    }
    Ok(())
}
