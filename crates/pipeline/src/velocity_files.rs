//! `rivulet velocity` and `rivulet match` on particle files: two frames (or a folder of
//! numbered frames) read in any particle format, their velocities or their optimal
//! one-to-one assignment written out.

use std::path::{Path, PathBuf};
use std::time::Instant;

use rivulet_matching::velocity::{infer_velocities, VelocityOptions};
use rivulet_matching::{optimal_assignment, Assignment, AssignmentOptions};
use rivulet_particles::output::refuse_existing_file;
use rivulet_particles::{read_particles, FrameFormat, FrameWriter, ParticleSet};
use serde::Serialize;

use crate::{file_error, PipelineError};

/// A particle file that must hold particles.
fn read_cloud(path: &Path) -> Result<ParticleSet, PipelineError> {
    let set = read_particles(path)?;
    if set.is_empty() {
        return Err(file_error(path, "the file holds no particles"));
    }
    Ok(set)
}

/// Reads both clouds and infers the velocities of `from`'s particles; the assignment comes
/// with them where the method is the optimal one.
pub fn velocity_between_files(
    from: &Path,
    to: &Path,
    opts: &VelocityOptions,
) -> Result<(ParticleSet, Option<Assignment>), PipelineError> {
    let (a, b) = (read_cloud(from)?, read_cloud(to)?);
    let field = infer_velocities(&a.positions, &b.positions, opts).map_err(|e| {
        PipelineError::Invalid(format!("{} → {}: {e}", from.display(), to.display()))
    })?;
    let set = ParticleSet {
        positions: a.positions,
        velocities: Some(field.velocities),
        ..Default::default()
    };
    Ok((set, field.assignment))
}

/// The particle frames of a folder (`boundary.ply` and hidden files left out), sorted by
/// frame number; two with one number, or fewer than two, are refused.
pub fn numbered_frames(dir: &Path) -> Result<Vec<(u64, PathBuf)>, PipelineError> {
    let mut frames = Vec::new();
    let entries =
        std::fs::read_dir(dir).map_err(|e| file_error(dir, format!("cannot list: {e}")))?;
    for entry in entries {
        let path = entry
            .map_err(|e| file_error(dir, format!("cannot list: {e}")))?
            .path();
        let name = path
            .file_name()
            .map(|n| n.to_string_lossy().to_ascii_lowercase())
            .unwrap_or_default();
        let particle = [".ply", ".vtu", ".vtk", ".bgeo", ".bgeo.gz"]
            .iter()
            .any(|e| name.ends_with(e));
        if particle && !name.starts_with('.') && name != "boundary.ply" {
            if let Some(k) = rivulet_dataset::frame_number(&path) {
                frames.push((k, path));
            }
        }
    }
    frames.sort();
    if let Some(w) = frames.windows(2).find(|w| w[0].0 == w[1].0) {
        return Err(file_error(
            dir,
            format!(
                "two frames numbered {} ({} and {})",
                w[0].0,
                w[0].1.display(),
                w[1].1.display()
            ),
        ));
    }
    if frames.len() < 2 {
        return Err(file_error(
            dir,
            format!(
                "needs at least two numbered particle frames, found {}",
                frames.len()
            ),
        ));
    }
    Ok(frames)
}

/// The velocities of every frame of `dir` but the last, against the next, as
/// `out/velocity_NNNNN.ply` (the frame's own number; time = number · dt). Existing
/// outputs are refused, before any work, unless `force`. `tick` is called per frame pair.
/// Returns the number of frames written.
pub fn velocity_folder(
    dir: &Path,
    out: &Path,
    opts: &VelocityOptions,
    force: bool,
    tick: impl Fn(usize, usize),
) -> Result<usize, PipelineError> {
    let frames = numbered_frames(dir)?;
    for (k, _) in &frames[..frames.len() - 1] {
        refuse_existing_file(&out.join(format!("velocity_{k:05}.ply")), force)?;
    }
    let mut writer = FrameWriter::new(out, FrameFormat::Ply, "velocity")?;
    let pairs = frames.len() - 1;
    for (done, w) in frames.windows(2).enumerate() {
        let ((k, a), (_, b)) = (&w[0], &w[1]);
        let (set, _) = velocity_between_files(a, b, opts)?;
        writer.write_frame(*k as usize, *k as f64 * opts.dt, &set)?;
        tick(done + 1, pairs);
    }
    Ok(pairs)
}

/// What `rivulet match --json` records.
#[derive(Debug, Serialize)]
pub struct MatchRecord {
    pub n: usize,
    pub cost: f64,
    pub gap_bound: f64,
    /// Wall time of the assignment (file reading and writing excluded).
    pub seconds: f64,
    pub lower_bound: f64,
    /// The EMD as the mean matched distance, metres.
    pub mean_distance: f64,
    pub candidate_edges: usize,
    pub added_edges: usize,
    pub phases: usize,
    pub rounds: usize,
    pub bids: u64,
    pub epsilon: f64,
}

/// The optimal one-to-one assignment from `from`'s particles to `to`'s, written atomically
/// to `out` as one `i j` line per point after a `#` line with n, the cost, the gap bound and
/// the seconds.
pub fn match_files(
    from: &Path,
    to: &Path,
    out: &Path,
    opts: &AssignmentOptions,
) -> Result<MatchRecord, PipelineError> {
    let (a, b) = (read_cloud(from)?, read_cloud(to)?);
    let t0 = Instant::now();
    let r = optimal_assignment(&a.positions, &b.positions, opts).map_err(|e| {
        PipelineError::Invalid(format!("{} → {}: {e}", from.display(), to.display()))
    })?;
    let seconds = t0.elapsed().as_secs_f64();
    let n = r.target_of.len();
    let mut text = String::with_capacity(16 * n + 100);
    text.push_str(&format!(
        "# n {n} cost {:e} gap_bound {:e} seconds {seconds:.6}\n",
        r.cost, r.gap_bound
    ));
    for (i, j) in r.target_of.iter().enumerate() {
        text.push_str(&format!("{i} {j}\n"));
    }
    rivulet_particles::atomic_write(out, |w| w.write_all(text.as_bytes()))
        .map_err(|e| file_error(out, format!("cannot write: {e}")))?;
    Ok(MatchRecord {
        n,
        cost: r.cost,
        gap_bound: r.gap_bound,
        seconds,
        lower_bound: r.lower_bound,
        mean_distance: r.mean_distance(&a.positions, &b.positions),
        candidate_edges: r.stats.candidate_edges,
        added_edges: r.stats.added_edges,
        phases: r.stats.phases,
        rounds: r.stats.rounds,
        bids: r.stats.bids,
        epsilon: r.stats.epsilon,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cloud(offset: f32) -> ParticleSet {
        ParticleSet::from_positions(
            (0..27)
                .map(|i| {
                    let (x, y, z) = ((i % 3) as f32, ((i / 3) % 3) as f32, (i / 9) as f32);
                    [0.05 * x + offset, 0.05 * y, 0.05 * z]
                })
                .collect(),
        )
    }

    #[test]
    fn folder_velocities_and_match_files_on_a_translated_cloud() {
        let dir = tempfile::tempdir().unwrap();
        let frames = dir.path().join("frames");
        std::fs::create_dir(&frames).unwrap();
        for k in 0..3 {
            let path = frames.join(format!("fluid_{k:05}.ply"));
            rivulet_particles::formats::ply::write(&path, &cloud(0.01 * k as f32)).unwrap();
        }
        let opts = VelocityOptions::default();
        let out = dir.path().join("v");
        let written = velocity_folder(&frames, &out, &opts, false, |_, _| {}).unwrap();
        assert_eq!(written, 2);
        let v = read_particles(&out.join("velocity_00001.ply")).unwrap();
        for vel in v.velocities.unwrap() {
            assert!((vel[0] - 0.01 / opts.dt as f32).abs() < 1e-3, "{vel:?}");
        }
        // A second run into the same folder is refused before any work.
        let e = velocity_folder(&frames, &out, &opts, false, |_, _| {}).unwrap_err();
        assert!(e.to_string().contains("velocity_00000.ply: exists"), "{e}");

        let pairs = dir.path().join("pairs.txt");
        let record = match_files(
            &frames.join("fluid_00000.ply"),
            &frames.join("fluid_00001.ply"),
            &pairs,
            &AssignmentOptions::default(),
        )
        .unwrap();
        assert_eq!(record.n, 27);
        assert!((record.mean_distance - 0.01).abs() < 1e-6);
        let text = std::fs::read_to_string(&pairs).unwrap();
        assert_eq!(text.lines().count(), 28);
        assert!(text.lines().skip(1).all(|l| {
            let mut it = l.split(' ');
            it.next() == it.next()
        }));
    }

    #[test]
    fn a_folder_with_one_frame_is_refused_by_name() {
        let dir = tempfile::tempdir().unwrap();
        rivulet_particles::formats::ply::write(&dir.path().join("fluid_00000.ply"), &cloud(0.0))
            .unwrap();
        let e = numbered_frames(dir.path()).unwrap_err().to_string();
        assert!(
            e.contains("needs at least two numbered particle frames, found 1"),
            "{e}"
        );
    }
}
