//! `rivulet train-recon`: trains the learned monocular reconstruction
//! ([`rivulet_vision::learned`]) on clip folders (the layout of `rivulet render --depth
//! --masks` plus `camera.toml` and `scene.toml`, as `bench/pathtraced/make_clips.py`
//! writes), and records what it cost in the model's metadata.

use std::path::{Path, PathBuf};
use std::time::Instant;

use glam::Vec3;
use rivulet_scene::Scene;
use rivulet_vision::images;
use rivulet_vision::learned::{self, DepthNet, Geometry, TrainLog, TrainOptions, TrainingFrame};
use rivulet_vision::segment::{segment, SegmentMethod, SegmentOptions};
use rivulet_vision::Camera;

use crate::{file_error, PipelineError};

/// Training pixels: every `PIXEL_STRIDE`-th in each direction.
pub const PIXEL_STRIDE: u32 = 2;

/// The files of a clip folder that training reads, one frame, mask and particle file per
/// frame (checked).
struct ClipFiles {
    camera: PathBuf,
    scene: PathBuf,
    plate: PathBuf,
    frames: Vec<PathBuf>,
    masks: Vec<PathBuf>,
    truth: Vec<PathBuf>,
}

impl ClipFiles {
    fn of(dir: &Path) -> Result<ClipFiles, PipelineError> {
        let files = ClipFiles {
            camera: dir.join("camera.toml"),
            scene: dir.join("scene.toml"),
            plate: dir.join("background/background.png"),
            frames: crate::recon_eval::frame_images(dir)?,
            masks: images::list_frames(&dir.join("masks"))?,
            truth: rivulet_particles::frame_files(&dir.join("truth"))?,
        };
        let n = files.frames.len();
        if files.masks.len() != n || files.truth.len() != n {
            return Err(file_error(
                dir,
                format!(
                    "{n} frames, {} masks and {} true particle frames: one of each per frame is needed",
                    files.masks.len(),
                    files.truth.len()
                ),
            ));
        }
        Ok(files)
    }

    /// Every file, in a fixed order.
    fn all(&self) -> impl Iterator<Item = &PathBuf> {
        [&self.camera, &self.scene, &self.plate]
            .into_iter()
            .chain(&self.frames)
            .chain(&self.masks)
            .chain(&self.truth)
    }
}

/// The training frames of one clip: its camera and its scene's container, the mid-surface of
/// its true particles (`truth/`) as the target, and each frame three times, with its true
/// mask and with the masks of both segmentations against the clean plate
/// (`background/background.png`), so that the network learns from the masks it will see.
pub fn clip_frames(dir: &Path) -> Result<Vec<TrainingFrame>, PipelineError> {
    let files = ClipFiles::of(dir)?;
    let camera = Camera::load(&files.camera)?;
    let scene = Scene::load(&files.scene)?;
    let (_, bounds) = scene.meshes()?;
    let view = camera.view();
    let g = Geometry {
        view,
        bounds: Some(bounds),
        reference_depth: view.depth_of(Vec3::from(camera.look_at)),
    };
    let r = scene.solver.particle_radius;
    let spacing = 2.0 * r;
    let plate = images::read_rgb(&files.plate)?;
    let segmentations =
        [SegmentMethod::Colour, SegmentMethod::Structure].map(SegmentOptions::for_method);
    let mut out = Vec::new();
    for (f, (m, t)) in files
        .frames
        .iter()
        .zip(files.masks.iter().zip(&files.truth))
    {
        let rgb = images::read_rgb(f)?;
        let mask = images::read_mask(m)?;
        if mask.dimensions() != rgb.dimensions() || plate.dimensions() != rgb.dimensions() {
            return Err(file_error(
                f,
                "the frame, its mask and the clean plate differ in size".to_string(),
            ));
        }
        let particles = crate::recon_eval::read_positions(std::slice::from_ref(t))?.remove(0);
        let z = learned::mid_depth_map(&view, &particles, r, rgb.dimensions());
        out.push(TrainingFrame::new(
            &rgb,
            &mask,
            &z,
            &g,
            spacing,
            PIXEL_STRIDE,
        ));
        for opts in &segmentations {
            let seg = segment(&rgb, &plate, opts).mask;
            out.push(TrainingFrame::new(
                &rgb,
                &seg,
                &z,
                &g,
                spacing,
                PIXEL_STRIDE,
            ));
        }
    }
    Ok(out)
}

/// The SHA-256 (hex) over every file [`clip_frames`] reads from `clips`, in order: the
/// model's record of its training data.
pub fn clips_sha256(clips: &[PathBuf]) -> Result<String, PipelineError> {
    use sha2::{Digest, Sha256};
    let mut h = Sha256::new();
    for dir in clips {
        for f in ClipFiles::of(dir)?.all() {
            let bytes = std::fs::read(f).map_err(|e| file_error(f, format!("cannot read: {e}")))?;
            h.update((bytes.len() as u64).to_le_bytes());
            h.update(&bytes);
        }
    }
    Ok(h.finalize().iter().map(|b| format!("{b:02x}")).collect())
}

/// Trains on every frame of `clips` and returns the model, with its provenance (clips and
/// the SHA-256 of their files, frames, iterations, seed, wall time, final losses) in its
/// metadata, and the log.
pub fn train_recon(
    clips: &[PathBuf],
    opts: &TrainOptions,
    tick: impl FnMut(usize, Option<&TrainLog>),
) -> Result<(DepthNet, Vec<TrainLog>), PipelineError> {
    let started = Instant::now();
    let mut frames = Vec::new();
    for c in clips {
        frames.extend(clip_frames(c)?);
    }
    let (mut net, log) = learned::train(&frames, opts, tick)?;
    let names: Vec<String> = clips
        .iter()
        .map(|c| {
            c.file_name().map_or_else(
                || c.display().to_string(),
                |n| n.to_string_lossy().into_owned(),
            )
        })
        .collect();
    let last = log.last().expect("at least one iteration");
    for (k, v) in [
        ("data_sha256", clips_sha256(clips)?),
        ("clips", names.join(",")),
        ("frames", frames.len().to_string()),
        ("iterations", opts.iterations.to_string()),
        ("learning_rate", opts.learning_rate.to_string()),
        ("orth_weight", opts.orth_weight.to_string()),
        ("seed", opts.seed.to_string()),
        ("wall_s", format!("{:.1}", started.elapsed().as_secs_f64())),
        ("threads", rayon::current_num_threads().to_string()),
        ("final_chamfer_spacing2", format!("{:.4}", last.chamfer)),
        ("final_orth", format!("{:.4}", last.orth)),
    ] {
        net.metadata.insert(k.into(), v);
    }
    Ok((net, log))
}
