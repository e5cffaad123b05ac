//! `rivulet train-recon` and `rivulet train-segment`: train the learned monocular
//! reconstruction ([`rivulet_vision::learned`]) and the learned segmenter's two networks
//! ([`rivulet_vision::segment_unet`], [`rivulet_vision::segment_net`]) on clip folders (the layout of `rivulet render --depth
//! --masks` plus `camera.toml` and `scene.toml`, as `bench/pathtraced/make_clips.py`
//! writes), and records what it cost in the model's metadata.

use std::path::{Path, PathBuf};
use std::time::Instant;

use glam::Vec3;
use rivulet_scene::Scene;
use rivulet_vision::images;
use rivulet_vision::learned::{self, DepthNet, Geometry, TrainLog, TrainOptions, TrainingFrame};
use rivulet_vision::segment::{segment, SegmentMethod, SegmentOptions};
use rivulet_vision::segment_net::{self, SegmentNet};
use rivulet_vision::segment_unet::{self, SegmentUNet};
use rivulet_vision::Camera;

use crate::{file_error, PipelineError};

/// Training pixels: every `PIXEL_STRIDE`-th in each direction.
pub const PIXEL_STRIDE: u32 = 2;

/// What a training reads of a clip folder.
#[derive(Clone, Copy, PartialEq, Eq)]
enum ClipNeeds {
    /// The camera, the scene and one true particle file per frame too (the learned
    /// reconstruction).
    Truth,
    /// Frames, masks and the clean plate only (the learned segmenter).
    Masks,
}

/// The files of a clip folder that training reads, one frame, mask (and particle file) per
/// frame (checked).
struct ClipFiles {
    /// The camera and scene files, when the truth is needed.
    setup: Vec<PathBuf>,
    plate: PathBuf,
    frames: Vec<PathBuf>,
    masks: Vec<PathBuf>,
    truth: Vec<PathBuf>,
}

impl ClipFiles {
    fn of(dir: &Path, needs: ClipNeeds) -> Result<ClipFiles, PipelineError> {
        let with_truth = needs == ClipNeeds::Truth;
        let files = ClipFiles {
            setup: if with_truth {
                vec![dir.join("camera.toml"), dir.join("scene.toml")]
            } else {
                Vec::new()
            },
            plate: dir.join("background/background.png"),
            frames: crate::recon_eval::frame_images(dir)?,
            masks: images::list_frames(&dir.join("masks"))?,
            truth: if with_truth {
                rivulet_particles::frame_files(&dir.join("truth"))?
            } else {
                Vec::new()
            },
        };
        let n = files.frames.len();
        if files.masks.len() != n || (with_truth && files.truth.len() != n) {
            let truth = if with_truth {
                format!(" and {} true particle frames", files.truth.len())
            } else {
                String::new()
            };
            return Err(file_error(
                dir,
                format!(
                    "{n} frames, {} masks{truth}: one of each per frame is needed",
                    files.masks.len(),
                ),
            ));
        }
        Ok(files)
    }

    /// Every file, in a fixed order.
    fn all(&self) -> impl Iterator<Item = &PathBuf> {
        self.setup
            .iter()
            .chain([&self.plate])
            .chain(&self.frames)
            .chain(&self.masks)
            .chain(&self.truth)
    }
}

/// The training frames of one clip: its camera and its scene's container, the mid-surface of
/// its true particles (`truth/`) as the target, and each frame four times, with its true
/// mask and with the masks of the colour, structure and learned (shipped) segmentations
/// against the clean plate (`background/background.png`), so that the network learns from
/// the masks it will see.
pub fn clip_frames(dir: &Path) -> Result<Vec<TrainingFrame>, PipelineError> {
    let files = ClipFiles::of(dir, ClipNeeds::Truth)?;
    let camera = Camera::load(&dir.join("camera.toml"))?;
    let scene = Scene::load(&dir.join("scene.toml"))?;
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
    let segmentations = [
        SegmentMethod::Colour,
        SegmentMethod::Structure,
        SegmentMethod::Learned,
    ]
    .map(SegmentOptions::for_method);
    let mut out = Vec::new();
    for (f, (m, t)) in files
        .frames
        .iter()
        .zip(files.masks.iter().zip(&files.truth))
    {
        let (rgb, mask) = read_frame_and_mask(f, m, &plate)?;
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
/// learned reconstruction's record of its training data.
pub fn clips_sha256(clips: &[PathBuf]) -> Result<String, PipelineError> {
    files_sha256(clips, ClipNeeds::Truth)
}

/// The SHA-256 (hex) over every file of `clips` that a training with `needs` reads.
fn files_sha256(clips: &[PathBuf], needs: ClipNeeds) -> Result<String, PipelineError> {
    use sha2::{Digest, Sha256};
    let mut h = Sha256::new();
    for dir in clips {
        for f in ClipFiles::of(dir, needs)?.all() {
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
    let names = clip_names(clips);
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

/// Training pixels of the learned segmenter drawn from each frame: this many of the liquid
/// (by the true mask) and as many of the rest.
pub const SEGMENT_PIXELS_PER_CLASS: usize = 1000;

/// Trains the learned segmenter ([`rivulet_vision::segment_net`]) on every frame of `clips`
/// (frames, `masks/` and `background/background.png`; nothing else is read) against their
/// true masks and clean plates, and returns the model, with its provenance
/// (clips and the SHA-256 of their files, frames, pixels, iterations, seed, wall time, final
/// loss) in its metadata, and the log. Deterministic for a seed.
pub fn train_segmenter(
    clips: &[PathBuf],
    opts: &segment_net::TrainOptions,
    tick: impl FnMut(usize, Option<&segment_net::TrainLog>),
) -> Result<(SegmentNet, Vec<segment_net::TrainLog>), PipelineError> {
    use rand::SeedableRng;
    let started = Instant::now();
    let frames = masked_frames(clips)?;
    let mut samples = segment_net::Samples::default();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(opts.seed);
    for f in &frames {
        samples.add_frame(
            &f.frame,
            &f.plate,
            &f.mask,
            SEGMENT_PIXELS_PER_CLASS,
            &mut rng,
        );
    }
    let (mut net, log) = segment_net::train(&samples, opts, tick)?;
    let last = log.last().expect("at least one iteration");
    for (k, v) in [
        ("data_sha256", files_sha256(clips, ClipNeeds::Masks)?),
        ("clips", clip_names(clips).join(",")),
        ("frames", frames.len().to_string()),
        ("pixels", samples.len().to_string()),
        ("iterations", opts.iterations.to_string()),
        ("batch", opts.batch.to_string()),
        ("learning_rate", opts.learning_rate.to_string()),
        ("seed", opts.seed.to_string()),
        ("wall_s", format!("{:.1}", started.elapsed().as_secs_f64())),
        ("threads", rayon::current_num_threads().to_string()),
        ("final_cross_entropy", format!("{:.4}", last.loss)),
    ] {
        net.metadata.insert(k.into(), v);
    }
    Ok((net, log))
}

/// Trains the convolutional segmenter ([`rivulet_vision::segment_unet`]) on every frame of
/// `clips` (frames, `masks/` and `background/background.png`; nothing else is read) against
/// their true masks and clean plates, and returns the model, with its provenance (clips and
/// the SHA-256 of their files, frames, iterations, batch, crop, seed, wall time of this run
/// and of all runs, final loss) in its metadata, and the log. Deterministic for a seed,
/// whatever the thread count; with a checkpoint, a killed run resumes bit for bit, and a
/// checkpoint of other clips or options is refused.
pub fn train_unet_segmenter(
    clips: &[PathBuf],
    opts: &segment_unet::TrainOptions,
    checkpoint: Option<segment_unet::Checkpoint>,
    tick: impl FnMut(usize, Option<&segment_unet::TrainLog>),
) -> Result<(SegmentUNet, Vec<segment_unet::TrainLog>), PipelineError> {
    let started = Instant::now();
    let data_sha256 = files_sha256(clips, ClipNeeds::Masks)?;
    let frames = masked_frames(clips)?;
    // A checkpoint of other clips is not resumed.
    let checkpoint = checkpoint.map(|mut c| {
        c.metadata
            .insert("data_sha256".to_string(), data_sha256.clone());
        c
    });
    let (mut net, log) = segment_unet::train(&frames, opts, checkpoint.as_ref(), tick)?;
    let last = log.last().expect("at least one iteration");
    for (k, v) in [
        ("data_sha256", data_sha256),
        ("clips", clip_names(clips).join(",")),
        ("frames", frames.len().to_string()),
        ("iterations", opts.iterations.to_string()),
        ("batch", opts.batch.to_string()),
        ("crop", opts.crop.to_string()),
        ("learning_rate", opts.learning_rate.to_string()),
        ("seed", opts.seed.to_string()),
        ("wall_s", format!("{:.1}", started.elapsed().as_secs_f64())),
        ("threads", rayon::current_num_threads().to_string()),
        ("final_loss", format!("{:.4}", last.loss)),
    ] {
        net.metadata.insert(k.into(), v);
    }
    Ok((net, log))
}

/// Every frame of the clip folders `clips` with its true mask and its clip's clean plate,
/// in order (checked to be one size, one mask per frame).
fn masked_frames(clips: &[PathBuf]) -> Result<Vec<segment_unet::TrainFrame>, PipelineError> {
    let mut frames = Vec::new();
    for dir in clips {
        let files = ClipFiles::of(dir, ClipNeeds::Masks)?;
        let plate = std::sync::Arc::new(images::read_rgb(&files.plate)?);
        for (f, m) in files.frames.iter().zip(&files.masks) {
            let (frame, mask) = read_frame_and_mask(f, m, &plate)?;
            frames.push(segment_unet::TrainFrame {
                frame,
                plate: plate.clone(),
                mask,
            });
        }
    }
    Ok(frames)
}

/// A clip's frame and its true mask, both the size of the clean plate `plate` (checked).
fn read_frame_and_mask(
    frame: &Path,
    mask: &Path,
    plate: &image::RgbImage,
) -> Result<(image::RgbImage, image::GrayImage), PipelineError> {
    let rgb = images::read_rgb(frame)?;
    let mask = images::read_mask(mask)?;
    if mask.dimensions() != rgb.dimensions() || plate.dimensions() != rgb.dimensions() {
        return Err(file_error(
            frame,
            "the frame, its mask and the clean plate differ in size",
        ));
    }
    Ok((rgb, mask))
}

/// The folder names of `clips`, for a model's metadata.
fn clip_names(clips: &[PathBuf]) -> Vec<String> {
    clips
        .iter()
        .map(|c| {
            c.file_name().map_or_else(
                || c.display().to_string(),
                |n| n.to_string_lossy().into_owned(),
            )
        })
        .collect()
}
