//! A whole frame sequence through segmentation, reconstruction and refinement: what
//! `rivulet reconstruct` and the first stage of `rivulet run` do.
//!
//! [`SequenceParams`] holds everything; [`reconstruct_sequence`] checks the inputs before any
//! long work (frame sizes, side folders, the particle count, a container that holds the
//! fluid), then writes `fluid_NNNNN.ply`, `masks/mask_NNNNN.png`, `boundary.ply` and
//! `summary.json` into the output folder.
//!
//! **Resuming.** After every frame, `progress.json` records where the run stands (the
//! parameters, the count, the running survival estimate, the flags, the latest timings),
//! atomically; every 256 frames the timings so far move to a chunk file of `timings/`, so
//! the rewrite stays small however long the video. With
//! [`SequenceParams::resume`] a run killed at any moment continues after its last finished
//! frame and writes the same files an uninterrupted run writes.
//!
//! **No sequence dies halfway.** A frame that cannot give the requested particle count
//! within `max_inflation` is reconstructed as well as it can be (see [`FrameFlag`]): first
//! with up to four times the inflation, then unrefined with every site it has, grown by
//! lattice sites next to the cloud until the count is met. Such frames are flagged in the
//! summary and reported through the `on_event` callback.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use glam::Vec3;
use image::{GrayImage, RgbImage};
use rayon::prelude::*;
use rivulet_particles::{FormatError, FrameFormat, FrameWriter, ParticleSet};
use rivulet_scene::{Scene, SceneError};
use serde::{Deserialize, Serialize};

use crate::camera::{Camera, View};
use crate::images::{self, DepthMap};
use crate::learned::{DepthNet, Geometry};
use crate::mls::MlsOptions;
use crate::outlier::OutlierOptions;
use crate::pipeline::{refine_to_count, Refine};
use crate::reconstruct::{
    aggregate_background, candidates_with, Candidates, DepthPrior, ReconstructOptions,
};
use crate::segment::{median_background, segment, SegmentOptions};

/// Why a sequence cannot be reconstructed. Every message names the file or the option.
#[derive(Debug, thiserror::Error)]
pub enum SequenceError {
    #[error(transparent)]
    Format(#[from] FormatError),
    #[error(transparent)]
    Scene(#[from] SceneError),
    #[error(transparent)]
    Lock(#[from] rivulet_particles::LockError),
    #[error("{path}: {message}")]
    Input { path: PathBuf, message: String },
    #[error("{0}")]
    Invalid(String),
}

fn input(path: &Path, message: impl Into<String>) -> SequenceError {
    SequenceError::Input {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

/// Where the colour frames come from.
#[derive(Clone, Debug)]
pub enum FrameSource {
    /// A folder of PNG/JPEG frames, sorted by name.
    Dir(PathBuf),
    /// A video file, decoded with the system `ffmpeg` into `OUT/input_frames/`.
    Video(PathBuf),
}

/// What to do with a frame in which segmentation finds no fluid.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EmptyFrames {
    /// Stop before reconstructing anything, naming the frames.
    Fail,
    /// Leave them out (no `fluid_NNNNN.ply` for them).
    Skip,
    /// Repeat the previous frame's particles and flag the frame; frames before the first
    /// that shows fluid take that frame's particles.
    Repeat,
}

/// Everything a sequence reconstruction needs.
#[derive(Clone, Debug)]
pub struct SequenceParams {
    pub frames: FrameSource,
    pub camera: Camera,
    /// The scene: its container bounds the fluid (`recon.bounds` should be its bounds) and
    /// its solids give the static boundary. It may describe only the solids.
    pub scene: Option<Scene>,
    /// A folder of 16-bit depth PNGs (mm), one per colour frame.
    pub depth: Option<PathBuf>,
    /// A folder of fluid masks, one per colour frame, instead of segmenting.
    pub masks: Option<PathBuf>,
    /// A clean plate; default: the per-pixel median of the frames.
    pub background: Option<PathBuf>,
    pub recon: ReconstructOptions,
    pub segment: SegmentOptions,
    pub refine: Refine,
    /// Particles per frame; default: frame 0's count at the disc-exact inflation s = 1.
    pub count: Option<usize>,
    pub empty: EmptyFrames,
    /// Without `depth`: predict each frame's per-pixel mid-surface with this network (the
    /// learned reconstruction, [`crate::learned`]) instead of silhouette inflation's one
    /// mid-plane.
    pub learned_depth: Option<DepthNet>,
    /// The fewest frames accepted (velocities need two).
    pub min_frames: usize,
    /// Continue after the last frame that `progress.json` in the output folder records
    /// (the parameters must be the same); without one, start from frame 0.
    pub resume: bool,
}

impl SequenceParams {
    /// The defaults for `frames` seen by `camera` in `scene`: the scene's particle radius
    /// (else 0.025 m) and container bounds; the fluid's mid-plane at the camera's look-at
    /// depth; inflation up to 3; the default segmentation; MLS and outlier refinement;
    /// frame 0's particle count; an empty frame is an error; one frame suffices.
    pub fn new(
        frames: FrameSource,
        camera: Camera,
        scene: Option<Scene>,
    ) -> Result<SequenceParams, SequenceError> {
        let r = scene.as_ref().map_or(0.025, |s| s.solver.particle_radius);
        let count = None;
        let bounds = scene
            .as_ref()
            .map(|s| s.build_boundary().map(|b| b.bounds))
            .transpose()?;
        let mid_depth = camera.view().depth_of(Vec3::from(camera.look_at));
        Ok(SequenceParams {
            frames,
            camera,
            scene,
            depth: None,
            masks: None,
            background: None,
            recon: ReconstructOptions {
                radius: r,
                mid_depth,
                max_inflation: 3.0,
                bounds,
            },
            segment: SegmentOptions::default(),
            refine: Refine {
                mls: Some(MlsOptions::for_radius(r)),
                outlier: Some(OutlierOptions::default()),
            },
            count,
            empty: EmptyFrames::Fail,
            learned_depth: None,
            min_frames: 1,
            resume: false,
        })
    }

    /// The parameters as `progress.json` records them: everything but `resume`.
    fn fingerprint(&self) -> String {
        let mut p = self.clone();
        p.resume = false;
        format!("{p:?}")
    }
}

/// `progress.json`: where a reconstruction stands, rewritten atomically after every frame.
#[derive(Serialize, Deserialize)]
struct SequenceProgress {
    /// [`SequenceParams::fingerprint`] of the run.
    parameters: String,
    particles_per_frame: usize,
    /// Frames `0..next` are done.
    next: usize,
    /// The running survival estimate of the refinement, as `f64::to_bits` (JSON floats do
    /// not round-trip every bit).
    survival_bits: u64,
    skipped: Vec<usize>,
    flagged: Vec<FrameFlag>,
    /// The timings of frames `timings_flushed..next`; those before are in the chunk files
    /// of [`TIMINGS_DIR`], so that each rewrite of this file stays small however long the
    /// video.
    timings: Vec<FrameTiming>,
    #[serde(default)]
    timings_flushed: usize,
}

/// The name of the progress file in the output folder.
pub const PROGRESS_FILE: &str = "progress.json";

/// The folder of the timing chunks of a long reconstruction, `timings_NNNNNN.json` (the
/// number is the chunk's first frame), each of [`TIMING_CHUNK`] frames.
pub const TIMINGS_DIR: &str = "timings";

/// Frames per timing chunk.
pub const TIMING_CHUNK: usize = 256;

fn chunk_path(out: &Path, first: usize) -> PathBuf {
    out.join(TIMINGS_DIR)
        .join(format!("timings_{first:06}.json"))
}

/// Writes the whole chunks of `timings` from `flushed` on (atomically, each a file) and
/// returns the new count of timings in chunk files.
fn flush_timing_chunks(
    out: &Path,
    timings: &[FrameTiming],
    mut flushed: usize,
    chunk: usize,
) -> Result<usize, SequenceError> {
    while timings.len() - flushed >= chunk {
        let dir = out.join(TIMINGS_DIR);
        std::fs::create_dir_all(&dir).map_err(|e| input(&dir, format!("cannot create: {e}")))?;
        write_json(
            &chunk_path(out, flushed),
            &timings[flushed..flushed + chunk],
        )?;
        flushed += chunk;
    }
    Ok(flushed)
}

/// The timings of frames `0..flushed` from their chunk files.
fn load_timing_chunks(
    out: &Path,
    flushed: usize,
    chunk: usize,
) -> Result<Vec<FrameTiming>, SequenceError> {
    let mut all = Vec::with_capacity(flushed);
    for first in (0..flushed).step_by(chunk.max(1)) {
        let path = chunk_path(out, first);
        let text = std::fs::read_to_string(&path)
            .map_err(|e| input(&path, format!("cannot read: {e}")))?;
        let part: Vec<FrameTiming> =
            serde_json::from_str(&text).map_err(|e| input(&path, format!("corrupt: {e}")))?;
        if part.len() != chunk || part.first().map(|t| t.frame) != Some(first) {
            return Err(input(
                &path,
                format!(
                    "holds {} timings, not frames {first}.. of {chunk}",
                    part.len()
                ),
            ));
        }
        all.extend(part);
    }
    Ok(all)
}

/// Why a frame was not reconstructed as asked.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct FrameFlag {
    pub frame: usize,
    pub reason: String,
}

/// Per-frame timings and the inflation used.
#[derive(Serialize, Deserialize, Default, Clone, Debug)]
pub struct FrameTiming {
    pub frame: usize,
    pub segment_ms: f64,
    pub carve_ms: f64,
    pub refine_ms: f64,
    pub total_ms: f64,
    pub inflation: Option<f32>,
    pub skipped: bool,
}

/// `summary.json` of a reconstruction.
#[derive(Serialize, Deserialize, Clone, Debug)]
pub struct SequenceSummary {
    pub frames: usize,
    pub frames_written: usize,
    pub skipped: Vec<usize>,
    /// Frames reconstructed as well as they could be, not as asked.
    pub flagged: Vec<FrameFlag>,
    pub particles_per_frame: usize,
    pub radius: f32,
    pub mid_depth: f32,
    pub depth_given: bool,
    /// The mid-surface predicted by the learned reconstruction (no depth given).
    #[serde(default)]
    pub learned_depth: bool,
    pub masks_given: bool,
    pub background: String,
    pub boundary: String,
    pub boundary_particles: usize,
    pub mls: Option<String>,
    pub outlier: Option<String>,
    pub wall_s: f64,
    pub ms_per_frame: f64,
    pub timings: Vec<FrameTiming>,
    /// The colour frames read, in order.
    pub frame_files: Vec<PathBuf>,
}

/// What [`reconstruct_sequence`] reports while it runs.
pub enum Event<'a> {
    /// The frames to reconstruct are known.
    Start { frames: usize },
    /// Frame `frame` is done.
    Frame { frame: usize },
    /// A frame needed a fallback, or was skipped.
    Warning(&'a str),
}

/// Whether the system `ffmpeg` runs.
pub fn ffmpeg_available() -> bool {
    Command::new("ffmpeg")
        .arg("-version")
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false)
}

/// Decodes a video into PNG frames `frame_NNNNN.png` in `dir` with the system ffmpeg.
pub fn decode_video(video: &Path, dir: &Path) -> Result<(), SequenceError> {
    if !video.is_file() {
        return Err(input(video, "video file not found"));
    }
    if !ffmpeg_available() {
        return Err(input(video, "reading a video needs ffmpeg on the PATH (e.g. `apt-get install ffmpeg`); or extract the frames yourself and pass --frames DIR"));
    }
    std::fs::create_dir_all(dir).map_err(|e| input(dir, format!("cannot create: {e}")))?;
    let status = Command::new("ffmpeg")
        .args(["-loglevel", "error", "-y", "-i"])
        .arg(video)
        .arg(dir.join("frame_%05d.png"))
        .status()
        .map_err(|e| input(video, format!("cannot run ffmpeg: {e}")))?;
    if !status.success() {
        return Err(input(
            video,
            format!("ffmpeg could not decode it ({status})"),
        ));
    }
    Ok(())
}

/// Encodes `dir/frame_NNNNN.png` into a video at `fps` with the system ffmpeg (H.264 in
/// the container `out`'s extension names), atomically: ffmpeg writes a temporary file
/// beside `out`, renamed over it once complete.
pub fn encode_video(dir: &Path, fps: f64, out: &Path) -> Result<(), SequenceError> {
    if !ffmpeg_available() {
        return Err(input(
            out,
            "writing a video needs ffmpeg on the PATH (e.g. `apt-get install ffmpeg`)",
        ));
    }
    let parent = out
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let stem = out.file_stem().unwrap_or_default().to_string_lossy();
    let ext = out.extension().unwrap_or_default().to_string_lossy();
    // The extension stays last: ffmpeg picks the container by it.
    let tmp = parent.join(format!(".{stem}.{}.tmp.{ext}", std::process::id()));
    let status = Command::new("ffmpeg")
        .args([
            "-loglevel",
            "error",
            "-y",
            "-framerate",
            &fps.to_string(),
            "-i",
        ])
        .arg(dir.join("frame_%05d.png"))
        .args([
            "-pix_fmt",
            "yuv420p",
            "-vf",
            "pad=ceil(iw/2)*2:ceil(ih/2)*2",
        ])
        .arg(&tmp)
        .status()
        .map_err(|e| input(out, format!("cannot run ffmpeg: {e}")));
    let done = match status {
        Ok(s) if s.success() => {
            std::fs::rename(&tmp, out).map_err(|e| input(out, format!("cannot write: {e}")))
        }
        Ok(s) => Err(input(
            out,
            format!(
                "ffmpeg could not encode the frames of {} ({s})",
                dir.display()
            ),
        )),
        Err(e) => Err(e),
    };
    if done.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    done
}

/// Reads colour frames and checks that they share the camera's size.
pub fn read_frames(paths: &[PathBuf], camera: &Camera) -> Result<Vec<RgbImage>, SequenceError> {
    let frames: Vec<RgbImage> = paths
        .par_iter()
        .map(|p| images::read_rgb(p).map_err(SequenceError::from))
        .collect::<Result<_, _>>()?;
    let Some(first) = frames.first() else {
        return Ok(frames);
    };
    let (w, h) = first.dimensions();
    if (w, h) != (camera.width, camera.height) {
        return Err(input(
            &paths[0],
            format!(
                "the frame is {w}×{h} but the camera says {}×{}",
                camera.width, camera.height
            ),
        ));
    }
    for (p, f) in paths.iter().zip(&frames) {
        if f.dimensions() != (w, h) {
            return Err(input(
                p,
                format!(
                    "frames differ in size ({}×{} here, {w}×{h} in {})",
                    f.width(),
                    f.height(),
                    paths[0].display()
                ),
            ));
        }
    }
    Ok(frames)
}

/// Per-frame files of a side folder (depth or masks), checked against the colour frames.
fn side_files(dir: &Path, what: &str, n: usize) -> Result<Vec<PathBuf>, SequenceError> {
    let v = images::list_frames(dir)?;
    if v.len() != n {
        return Err(input(
            dir,
            format!(
                "{} {what} files for {n} colour frames; they must match one to one",
                v.len()
            ),
        ));
    }
    Ok(v)
}

fn check_size(
    path: &Path,
    what: &str,
    (w, h): (u32, u32),
    (fw, fh): (u32, u32),
) -> Result<(), SequenceError> {
    if (w, h) != (fw, fh) {
        return Err(input(
            path,
            format!("the {what} is {w}×{h} but the colour frames are {fw}×{fh}"),
        ));
    }
    Ok(())
}

/// The colour frame files of `source` (decoding a video into `out/input_frames`).
pub fn frame_files(source: &FrameSource, out: &Path) -> Result<Vec<PathBuf>, SequenceError> {
    let dir = match source {
        FrameSource::Dir(d) => d.clone(),
        FrameSource::Video(v) => {
            let d = out.join("input_frames");
            decode_video(v, &d)?;
            d
        }
    };
    Ok(images::list_frames(&dir)?)
}

/// Fills `n` particles from candidates that have fewer than `n` sites (or whose refinement
/// cannot keep `n`): every site, unrefined, then lattice sites (spacing 2r) next to the
/// cloud, nearest to its centroid first, inside `bounds`. Returns the points and how many
/// were added.
///
/// Hand-written: a breadth-first growth over the 6-neighbour lattice, which no image or
/// point-cloud crate here offers for 3D lattices.
pub fn grow_to_count(
    sites: &[Vec3],
    n: usize,
    r: f32,
    bounds: Option<(Vec3, Vec3)>,
) -> (Vec<Vec3>, usize) {
    use std::collections::{BTreeSet, BinaryHeap};
    let spacing = 2.0 * r;
    let mut pts: Vec<Vec3> = sites.iter().take(n).copied().collect();
    if pts.len() >= n || pts.is_empty() {
        return (pts, 0);
    }
    let origin = pts[0];
    let key = |p: Vec3| ((p - origin) / spacing).round().as_ivec3().to_array();
    let centroid = pts.iter().copied().sum::<Vec3>() / pts.len() as f32;
    let mut taken: BTreeSet<[i32; 3]> = pts.iter().map(|p| key(*p)).collect();
    let inside = |p: Vec3| {
        bounds.is_none_or(|(lo, hi)| {
            p.cmpge(lo + Vec3::splat(r)).all() && p.cmple(hi - Vec3::splat(r)).all()
        })
    };
    // Max-heap on the negated, quantised distance to the centroid, then the key: a
    // deterministic order.
    let mut heap: BinaryHeap<(i64, std::cmp::Reverse<[i32; 3]>)> = BinaryHeap::new();
    let at = |k: [i32; 3]| origin + Vec3::new(k[0] as f32, k[1] as f32, k[2] as f32) * spacing;
    let push = |k: [i32; 3], heap: &mut BinaryHeap<(i64, std::cmp::Reverse<[i32; 3]>)>| {
        let d = (at(k) - centroid).length();
        heap.push((-((d * 1e5) as i64), std::cmp::Reverse(k)));
    };
    const NEIGHBOURS: [[i32; 3]; 6] = [
        [1, 0, 0],
        [-1, 0, 0],
        [0, 1, 0],
        [0, -1, 0],
        [0, 0, 1],
        [0, 0, -1],
    ];
    let frontier: Vec<[i32; 3]> = taken.iter().copied().collect();
    let mut queued: BTreeSet<[i32; 3]> = BTreeSet::new();
    for k in frontier {
        for d in NEIGHBOURS {
            let m = [k[0] + d[0], k[1] + d[1], k[2] + d[2]];
            if !taken.contains(&m) && inside(at(m)) && queued.insert(m) {
                push(m, &mut heap);
            }
        }
    }
    let before = pts.len();
    while pts.len() < n {
        let Some((_, std::cmp::Reverse(k))) = heap.pop() else {
            break;
        };
        if !taken.insert(k) {
            continue;
        }
        pts.push(at(k));
        for d in NEIGHBOURS {
            let m = [k[0] + d[0], k[1] + d[1], k[2] + d[2]];
            if !taken.contains(&m) && inside(at(m)) && queued.insert(m) {
                push(m, &mut heap);
            }
        }
    }
    let added = pts.len() - before;
    (pts, added)
}

/// The fewest points of frame 0's reconstruction, as a fraction, that may lie outside the
/// scene's container before the scene is refused as not holding the fluid.
pub const OUTSIDE_CONTAINER_LIMIT: f64 = 0.2;

/// One frame reconstructed at a fixed count ([`reconstruct_at_count`]).
pub struct CountedFrame {
    pub points: Vec<Vec3>,
    /// The inflation the count needed, where known.
    pub inflation: Option<f32>,
    /// Why the frame could not be reconstructed as asked, when it could not.
    pub fallback: Option<String>,
}

/// One frame reconstructed at `n` particles from its first `candidates` (made with
/// `recon`): refined as asked; else with more inflation (×2, ×4); else every site,
/// unrefined, grown by neighbouring lattice sites to the count ([`grow_to_count`]). The last
/// two are fallbacks, and say why. An empty silhouette gives no points.
#[allow(clippy::too_many_arguments)]
pub fn reconstruct_at_count(
    view: &View,
    (mask, prior): (&GrayImage, DepthPrior),
    recon: &ReconstructOptions,
    refine: &Refine,
    n: usize,
    survival: &mut f64,
    first: Candidates,
) -> CountedFrame {
    if let Some(points) = refine_to_count(&first, n, refine, survival) {
        return CountedFrame {
            points,
            inflation: first.inflation_for(n),
            fallback: None,
        };
    }
    let asked = recon.max_inflation;
    let short = first.sites.len();
    // More inflation first: the silhouette may just be thinner than the prior says.
    let mut best = first;
    for factor in [2.0f32, 4.0] {
        let mut o = recon.clone();
        o.max_inflation = asked * factor;
        let c = candidates_with(view, mask, prior, &o);
        if let Some(points) = refine_to_count(&c, n, refine, survival) {
            let inflation = c.inflation_for(n);
            return CountedFrame {
                points,
                inflation,
                fallback: Some(format!(
                    "only {short} sites fit the silhouette within inflation {asked}; {n} particles needed inflation {:.2}",
                    inflation.unwrap_or(f32::NAN)
                )),
            };
        }
        best = c;
    }
    // Every site, unrefined, grown by neighbouring lattice sites to the count.
    let (points, added) = grow_to_count(&best.sites, n, recon.radius, recon.bounds);
    CountedFrame {
        points,
        inflation: best.inflation.last().copied(),
        fallback: Some(format!(
            "only {short} sites fit the silhouette within inflation {asked} ({} within {}); {n} particles are needed: kept them unrefined and added {added} lattice sites next to the cloud",
            best.sites.len(),
            asked * 4.0
        )),
    }
}

/// [`reconstruct_at_count`] with the sequence's options, timed into `timing`.
fn reconstruct_frame(
    view: &View,
    images: (&GrayImage, DepthPrior),
    params: &SequenceParams,
    n: usize,
    survival: &mut f64,
    first: Candidates,
    timing: &mut FrameTiming,
) -> (Vec<Vec3>, Option<String>) {
    let t2 = Instant::now();
    let f = reconstruct_at_count(
        view,
        images,
        &params.recon,
        &params.refine,
        n,
        survival,
        first,
    );
    timing.refine_ms = t2.elapsed().as_secs_f64() * 1e3;
    timing.inflation = f.inflation;
    (f.points, f.fallback)
}

/// Reconstructs the sequence into `out` (an existing folder). See the module doc.
pub fn reconstruct_sequence(
    params: &SequenceParams,
    out: &Path,
    mut on_event: impl FnMut(Event),
) -> Result<SequenceSummary, SequenceError> {
    let started = Instant::now();
    let r = params.recon.radius;
    if !(r.is_finite() && r > 0.0) {
        return Err(SequenceError::Invalid(format!(
            "the particle radius must be positive, got {r}"
        )));
    }
    if params.count == Some(0) {
        return Err(SequenceError::Invalid(
            "the particle count must be positive".into(),
        ));
    }
    let paths = frame_files(&params.frames, out)?;
    if paths.len() < params.min_frames {
        let dir = match &params.frames {
            FrameSource::Dir(d) => d.clone(),
            FrameSource::Video(v) => v.clone(),
        };
        return Err(input(
            &dir,
            format!(
                "{} frame(s); at least {} are needed (velocities come from consecutive frames)",
                paths.len(),
                params.min_frames
            ),
        ));
    }
    let frames = read_frames(&paths, &params.camera)?;
    let size = frames[0].dimensions();
    let depth: Option<Vec<DepthMap>> = match &params.depth {
        None => None,
        Some(d) => Some(
            side_files(d, "depth", frames.len())?
                .iter()
                .map(|p| {
                    let m = images::read_depth(p)?;
                    check_size(p, "depth frame", (m.width, m.height), size)?;
                    Ok(m)
                })
                .collect::<Result<_, SequenceError>>()?,
        ),
    };
    let given_masks = params.masks.is_some();
    let (masks, background_note): (Vec<GrayImage>, String) = match &params.masks {
        Some(d) => (
            side_files(d, "mask", frames.len())?
                .iter()
                .map(|p| {
                    let m = images::read_mask(p)?;
                    check_size(p, "mask", m.dimensions(), size)?;
                    Ok(m)
                })
                .collect::<Result<_, SequenceError>>()?,
            "none (masks given)".into(),
        ),
        None => {
            let (bg, note) = match &params.background {
                Some(p) => {
                    let b = images::read_rgb(p)?;
                    check_size(p, "clean plate", b.dimensions(), size)?;
                    (b, format!("clean plate {}", p.display()))
                }
                None => (
                    median_background(&frames),
                    format!("median of {} frames", frames.len()),
                ),
            };
            (
                frames
                    .par_iter()
                    .map(|f| segment(f, &bg, &params.segment).mask)
                    .collect(),
                note,
            )
        }
    };
    let segment_ms = started.elapsed().as_secs_f64() * 1e3 / frames.len() as f64;
    // Empty frames are known before any reconstruction.
    let empty: Vec<usize> = (0..masks.len())
        .filter(|&k| masks[k].pixels().all(|p| p.0[0] == 0))
        .collect();
    let hint = "check --background / --min-difference, or the masks";
    if let (Some(&k), EmptyFrames::Fail) = (empty.first(), params.empty) {
        return Err(input(
            &paths[k],
            format!(
                "no fluid found in this frame{} (pass --skip-empty to skip such frames, or {hint})",
                if empty.len() > 1 {
                    format!(" and {} others", empty.len() - 1)
                } else {
                    String::new()
                }
            ),
        ));
    }
    let view = params.camera.view();
    // The learned reconstruction: a predicted mid-surface per frame, when no depth is given,
    // made when the frame is reconstructed (not kept for the whole video).
    let given_depth = depth.is_some();
    let geometry = Geometry::of_reconstruction(view, &params.recon);
    let learned_at = |k: usize| -> Option<DepthMap> {
        match (&depth, &params.learned_depth) {
            (None, Some(net)) => Some(net.depth_map(&frames[k], &masks[k], &geometry)),
            _ => None,
        }
    };
    fn prior_for<'a>(
        depth: &'a Option<Vec<DepthMap>>,
        k: usize,
        learned: &'a Option<DepthMap>,
    ) -> DepthPrior<'a> {
        match (depth, learned) {
            (Some(d), _) => DepthPrior::Surface(&d[k]),
            (None, Some(l)) => DepthPrior::MidSurface(l),
            (None, None) => DepthPrior::MidPlane,
        }
    }
    let boundary_depth = depth.as_deref();
    if let Some((lo, hi)) = params.recon.bounds {
        if !view.sees_box(lo, hi) {
            return Err(SequenceError::Invalid(format!(
                "the camera's view does not contain the container ({lo} to {hi})"
            )));
        }
    }
    if empty.len() == masks.len() {
        if params.empty != EmptyFrames::Skip {
            return Err(input(
                &paths[0],
                format!("no fluid found in any frame ({hint})"),
            ));
        }
        // Asked to skip empty frames, and every frame is: nothing to write but the summary.
        for p in &paths {
            on_event(Event::Warning(&format!(
                "{}: no fluid found; skipped",
                p.display()
            )));
        }
        let (boundary, note) = static_boundary(params, &view, &masks, boundary_depth)?;
        let summary = SequenceSummary {
            frames: frames.len(),
            frames_written: 0,
            skipped: empty,
            flagged: Vec::new(),
            particles_per_frame: 0,
            radius: r,
            mid_depth: params.recon.mid_depth,
            depth_given: given_depth,
            learned_depth: params.learned_depth.is_some() && !given_depth,
            masks_given: given_masks,
            background: background_note,
            boundary: note,
            boundary_particles: boundary.len(),
            mls: None,
            outlier: None,
            wall_s: started.elapsed().as_secs_f64(),
            ms_per_frame: segment_ms,
            timings: Vec::new(),
            frame_files: paths,
        };
        write_json(&out.join("summary.json"), &summary)?;
        return Ok(summary);
    }
    // Frame 0 decides the count and shows whether the container holds the fluid.
    let k0 = (0..masks.len()).find(|k| !empty.contains(k)).unwrap_or(0);
    let t0 = Instant::now();
    let learned0 = learned_at(k0);
    let c0 = candidates_with(
        &view,
        &masks[k0],
        prior_for(&depth, k0, &learned0),
        &params.recon,
    );
    let carve0_ms = t0.elapsed().as_secs_f64() * 1e3;
    let n = params.count.unwrap_or_else(|| c0.natural_count());
    if let (Some(scene), Some(_)) = (&params.scene, params.recon.bounds) {
        // Carved without the container's support, frame 0 must lie (mostly) inside it.
        let mut free = params.recon.clone();
        free.bounds = None;
        let c = candidates_with(&view, &masks[k0], prior_for(&depth, k0, &learned0), &free);
        let probe = c.take(n.min(c.sites.len())).unwrap_or_default();
        let solids = scene.build_boundary()?;
        let outside = solids.count_penetrations(&probe);
        if probe.is_empty()
            || outside as f64 > OUTSIDE_CONTAINER_LIMIT * probe.len() as f64
            || c0.sites.is_empty()
        {
            let (lo, hi) = solids.bounds;
            return Err(input(
                &scene.source,
                format!(
                    "the container ({lo} to {hi}) does not contain the fluid reconstructed from {}: {outside} of {} particles lie outside it or inside an obstacle (check the scene, the camera and --mid-depth)",
                    paths[k0].display(),
                    probe.len()
                ),
            ));
        }
    }
    if n == 0 {
        return Err(input(
            &paths[k0],
            "the silhouette gives no particle at inflation 1 (pass --count N)",
        ));
    }

    let masks_dir = out.join("masks");
    std::fs::create_dir_all(&masks_dir)
        .map_err(|e| input(&masks_dir, format!("cannot create: {e}")))?;
    masks.par_iter().enumerate().try_for_each(|(k, m)| {
        images::write_gray(&masks_dir.join(format!("mask_{k:05}.png")), m)
    })?;
    let mut writer = FrameWriter::new(out, FrameFormat::Ply, "fluid")?;
    on_event(Event::Start {
        frames: frames.len(),
    });
    let fingerprint = params.fingerprint();
    let progress_path = out.join(PROGRESS_FILE);
    let mut progress = SequenceProgress {
        parameters: fingerprint.clone(),
        particles_per_frame: n,
        next: 0,
        survival_bits: 1.0f64.to_bits(),
        skipped: Vec::new(),
        flagged: Vec::new(),
        timings: Vec::new(),
        timings_flushed: 0,
    };
    let mut previous: Option<Vec<Vec3>> = None;
    if params.resume && progress_path.is_file() {
        let text = std::fs::read_to_string(&progress_path)
            .map_err(|e| input(&progress_path, format!("cannot read: {e}")))?;
        let p: SequenceProgress = serde_json::from_str(&text)
            .map_err(|e| input(&progress_path, format!("corrupt: {e}")))?;
        if p.parameters != fingerprint || p.particles_per_frame != n || p.next > frames.len() {
            return Err(input(
                &progress_path,
                "the earlier run had other parameters or frames; rerun it with the same ones to resume, or start over with --force",
            ));
        }
        // The last written frame, for a following empty frame that repeats it.
        if let Some(j) = (0..p.next).rev().find(|j| !p.skipped.contains(j)) {
            let path = out.join(format!("fluid_{j:05}.ply"));
            let set = rivulet_particles::formats::ply::read(&path)?;
            previous = Some(set.positions.iter().map(|&a| Vec3::from(a)).collect());
        }
        for k in 0..p.next {
            if !p.skipped.contains(&k) {
                writer.adopt(k, k as f64)?;
            }
            on_event(Event::Frame { frame: k });
        }
        progress = p;
    }
    let start = progress.next;
    let mut survival = f64::from_bits(progress.survival_bits);
    let mut timings = load_timing_chunks(out, progress.timings_flushed, TIMING_CHUNK)?;
    timings.append(&mut progress.timings);
    if timings.len() != start {
        return Err(input(
            &progress_path,
            format!(
                "records {} frames done but {} timings; start over with --force",
                start,
                timings.len()
            ),
        ));
    }
    let mut skipped = std::mem::take(&mut progress.skipped);
    let mut flagged = std::mem::take(&mut progress.flagged);
    let mut first = Some(c0);
    for k in start..frames.len() {
        let t0 = Instant::now();
        let mut timing = FrameTiming {
            frame: k,
            segment_ms,
            ..Default::default()
        };
        let pts = if empty.contains(&k) {
            match (params.empty, &previous) {
                (EmptyFrames::Repeat, Some(p)) => {
                    let why = "no fluid found; repeated the previous frame's particles".to_string();
                    on_event(Event::Warning(&format!("{}: {why}", paths[k].display())));
                    flagged.push(FrameFlag {
                        frame: k,
                        reason: why,
                    });
                    p.clone()
                }
                (EmptyFrames::Repeat, None) => {
                    // Leading frames without fluid (e.g. clear water not yet seen against a
                    // flat wall): the first frame that shows fluid stands in for them.
                    let prior = prior_for(&depth, k0, &learned0);
                    let c = candidates_with(&view, &masks[k0], prior, &params.recon);
                    let mut scratch = survival;
                    let mut t = FrameTiming::default();
                    let (p, _) = reconstruct_frame(
                        &view,
                        (&masks[k0], prior),
                        params,
                        n,
                        &mut scratch,
                        c,
                        &mut t,
                    );
                    let why = format!(
                        "no fluid found; used the particles of frame {k0}, the first that shows fluid"
                    );
                    on_event(Event::Warning(&format!("{}: {why}", paths[k].display())));
                    flagged.push(FrameFlag {
                        frame: k,
                        reason: why,
                    });
                    p
                }
                _ => {
                    on_event(Event::Warning(&format!(
                        "{}: no fluid found; skipped",
                        paths[k].display()
                    )));
                    timing.skipped = true;
                    skipped.push(k);
                    timings.push(timing);
                    save_progress(
                        out,
                        &mut progress,
                        (k + 1, survival),
                        (&skipped, &flagged, &timings),
                    )?;
                    on_event(Event::Frame { frame: k });
                    continue;
                }
            }
        } else {
            let t1 = Instant::now();
            let learned = if k == k0 { None } else { learned_at(k) };
            let d = prior_for(&depth, k, if k == k0 { &learned0 } else { &learned });
            let c = match first.take() {
                Some(c) if k == k0 => {
                    timing.carve_ms = carve0_ms;
                    c
                }
                _ => {
                    let c = candidates_with(&view, &masks[k], d, &params.recon);
                    timing.carve_ms = t1.elapsed().as_secs_f64() * 1e3;
                    c
                }
            };
            let (mut p, mut why) = reconstruct_frame(
                &view,
                (&masks[k], d),
                params,
                n,
                &mut survival,
                c,
                &mut timing,
            );
            if p.is_empty() {
                // Not one lattice site fits the silhouette, even inflated (a few pixels of
                // spray, or a silhouette outside the container): the run goes on with the
                // previous frame's particles rather than stopping mid-video.
                if let Some(prev) = &previous {
                    p = prev.clone();
                    why = Some(format!(
                        "no lattice site fits the silhouette even at inflation {}; repeated the previous frame's particles",
                        params.recon.max_inflation * 4.0
                    ));
                }
            }
            if let Some(why) = why {
                on_event(Event::Warning(&format!(
                    "{}: {why}; flagged",
                    paths[k].display()
                )));
                flagged.push(FrameFlag {
                    frame: k,
                    reason: why,
                });
            }
            p
        };
        if pts.len() < n {
            // Only when not even growth finds room (a container smaller than the fluid):
            // the count must stay fixed for the matching.
            return Err(input(
                &paths[k],
                format!(
                    "only {} particles fit in the container; {n} are needed",
                    pts.len()
                ),
            ));
        }
        let set = ParticleSet::from_positions(pts.iter().map(|p| p.to_array()).collect());
        writer.write_frame(k, k as f64, &set)?;
        previous = Some(pts);
        timing.total_ms = t0.elapsed().as_secs_f64() * 1e3 + segment_ms;
        timings.push(timing);
        save_progress(
            out,
            &mut progress,
            (k + 1, survival),
            (&skipped, &flagged, &timings),
        )?;
        on_event(Event::Frame { frame: k });
    }
    let (boundary, note) = static_boundary(params, &view, &masks, boundary_depth)?;
    if !boundary.is_empty() {
        rivulet_particles::formats::ply::write(
            &out.join("boundary.ply"),
            &ParticleSet::from_positions(boundary.iter().map(|p| p.to_array()).collect()),
        )?;
    }
    let written = frames.len() - skipped.len();
    let summary = SequenceSummary {
        frames: frames.len(),
        frames_written: written,
        skipped,
        flagged,
        particles_per_frame: n,
        radius: r,
        mid_depth: params.recon.mid_depth,
        depth_given: given_depth,
        learned_depth: params.learned_depth.is_some() && !given_depth,
        masks_given: given_masks,
        background: background_note,
        boundary: note,
        boundary_particles: boundary.len(),
        mls: params.refine.mls.as_ref().map(|m| format!("{m:?}")),
        outlier: params.refine.outlier.as_ref().map(|o| format!("{o:?}")),
        wall_s: started.elapsed().as_secs_f64(),
        ms_per_frame: timings.iter().map(|t| t.total_ms).sum::<f64>() / frames.len() as f64,
        timings,
        frame_files: paths,
    };
    write_json(&out.join("summary.json"), &summary)?;
    Ok(summary)
}

/// Records that frames `..next` are done (with the running survival estimate, the flags
/// and the timings so far), atomically: whole chunks of timings first go to their own
/// files, then `progress.json` takes the rest.
fn save_progress(
    out: &Path,
    progress: &mut SequenceProgress,
    (next, survival): (usize, f64),
    (skipped, flagged, timings): (&[usize], &[FrameFlag], &[FrameTiming]),
) -> Result<(), SequenceError> {
    progress.timings_flushed =
        flush_timing_chunks(out, timings, progress.timings_flushed, TIMING_CHUNK)?;
    progress.next = next;
    progress.survival_bits = survival.to_bits();
    progress.skipped = skipped.to_vec();
    progress.flagged = flagged.to_vec();
    progress.timings = timings[progress.timings_flushed..].to_vec();
    write_json(&out.join(PROGRESS_FILE), progress)
}

/// Writes `value` as pretty JSON, atomically.
pub fn write_json<T: Serialize + ?Sized>(path: &Path, value: &T) -> Result<(), SequenceError> {
    Ok(rivulet_particles::write_json(path, value)?)
}

/// The static boundary: the scene's meshes sampled, or background points aggregated over
/// the frames when depth is given, or none.
fn static_boundary(
    params: &SequenceParams,
    view: &View,
    masks: &[GrayImage],
    depth: Option<&[DepthMap]>,
) -> Result<(Vec<Vec3>, String), SequenceError> {
    if let Some(s) = &params.scene {
        return Ok((
            s.build_boundary()?.boundary.positions,
            "sampled from the scene's meshes".into(),
        ));
    }
    if let Some(d) = depth {
        let pairs: Vec<(&GrayImage, &DepthMap)> = masks.iter().zip(d).collect();
        let pts = aggregate_background(view, &pairs, 2, 2.0 * params.recon.radius);
        return Ok((
            pts,
            "aggregated background points of the depth frames".into(),
        ));
    }
    Ok((
        Vec::new(),
        "none (give --scene, or --depth to aggregate background points)".into(),
    ))
}

#[cfg(test)]
mod tests {
    #[test]
    fn timings_go_to_chunk_files_and_come_back() {
        let tmp = tempfile::tempdir().unwrap();
        let out = tmp.path();
        let timings: Vec<FrameTiming> = (0..10)
            .map(|frame| FrameTiming {
                frame,
                total_ms: frame as f64,
                ..Default::default()
            })
            .collect();
        // Chunks of 4: frames 0..8 in two files, 8 and 9 left for progress.json.
        let flushed = flush_timing_chunks(out, &timings[..6], 0, 4).unwrap();
        assert_eq!(flushed, 4);
        let flushed = flush_timing_chunks(out, &timings, flushed, 4).unwrap();
        assert_eq!(flushed, 8);
        assert!(chunk_path(out, 4).is_file() && !chunk_path(out, 8).exists());
        let back = load_timing_chunks(out, flushed, 4).unwrap();
        assert_eq!(
            back.iter().map(|t| t.frame).collect::<Vec<_>>(),
            (0..8).collect::<Vec<_>>()
        );
        // A missing or short chunk is refused, naming the file.
        std::fs::write(chunk_path(out, 4), "[]").unwrap();
        let e = load_timing_chunks(out, 8, 4).unwrap_err().to_string();
        assert!(
            e.contains("timings_000004.json") && e.contains("holds 0"),
            "{e}"
        );
        std::fs::remove_file(chunk_path(out, 4)).unwrap();
        let e = load_timing_chunks(out, 8, 4).unwrap_err().to_string();
        assert!(e.contains("cannot read"), "{e}");
    }

    use super::*;

    #[test]
    fn growth_fills_the_count_with_lattice_neighbours() {
        let r = 0.025;
        let s = 2.0 * r;
        // A 3×3×3 block of sites; grow to 40.
        let mut sites = Vec::new();
        for i in 0..3 {
            for j in 0..3 {
                for k in 0..3 {
                    sites.push(Vec3::new(i as f32, j as f32, k as f32) * s + Vec3::splat(1.0));
                }
            }
        }
        let (pts, added) = grow_to_count(&sites, 40, r, None);
        assert_eq!((pts.len(), added), (40, 13));
        // Brute force: every point is distinct, on the lattice, and 2r from another one.
        for (a, p) in pts.iter().enumerate() {
            let q = (*p - Vec3::splat(1.0)) / s;
            assert!((q - q.round()).abs().max_element() < 1e-3, "{p}");
            let nearest = pts
                .iter()
                .enumerate()
                .filter(|(b, _)| *b != a)
                .map(|(_, o)| (*o - *p).length())
                .fold(f32::INFINITY, f32::min);
            assert!((nearest - s).abs() < 1e-4, "{nearest}");
        }
        // Bounds that leave no room: nothing is added beyond them.
        let lo = Vec3::splat(1.0 - r);
        let hi = Vec3::splat(1.0 + 2.0 * s + r);
        let (pts, added) = grow_to_count(&sites, 40, r, Some((lo, hi)));
        assert_eq!((pts.len(), added), (27, 0));
        // Enough sites: the first n, unchanged.
        let (pts, added) = grow_to_count(&sites, 10, r, None);
        assert_eq!((pts, added), (sites[..10].to_vec(), 0));
    }
}
