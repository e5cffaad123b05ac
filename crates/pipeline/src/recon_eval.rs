//! The paper's Table 1 for our data (`rivulet eval-recon`): scenes simulated by the
//! reference solver, filmed, segmented against the clean plate and reconstructed, every
//! frame compared with the true particles.
//!
//! Rows per scene: the raw silhouette-inflation cloud, + MLS, + MLS + outlier removal (the
//! paper's refinement), the reconstruction given the true depth (the bound), and the
//! lattice floor (the truth snapped to the reconstruction's lattice: the best any cloud on
//! it can score). Columns: Chamfer distance (eq. 13), EMD under the exact assignment, mask
//! IoU against the true masks, and the milliseconds per frame.

use std::path::PathBuf;
use std::time::Instant;

use crate::demo::Filming;

use glam::Vec3;
use image::{GrayImage, RgbImage};
use rivulet_scene::Scene;
use rivulet_vision::images::{self, DepthMap};
use rivulet_vision::learned::{DepthNet, Geometry};
use rivulet_vision::mls::MlsOptions;
use rivulet_vision::outlier::OutlierOptions;
use rivulet_vision::pipeline::Refine;
use rivulet_vision::reconstruct::{candidates_with, DepthPrior, ReconstructOptions};
use rivulet_vision::render::{Backdrop, SPLAT_SCALE};
use rivulet_vision::segment::{segment, SegmentOptions};
use rivulet_vision::sequence::{read_frames, reconstruct_at_count};
use rivulet_vision::{metrics, Camera};
use serde::Serialize;

use crate::{file_error, PipelineError};

/// What [`eval_recon`] evaluates.
#[derive(Clone, Debug)]
pub struct EvalReconParams {
    /// The scenes, with their fluid bodies.
    pub scenes: Vec<Scene>,
    /// Simulated seconds per scene, filmed at `fps` from t = 0.
    pub seconds: f64,
    pub fps: f64,
    pub camera: Camera,
    /// A prepared (empty, locked) working folder: per scene `NAME/sim/`, `NAME/frames/`.
    pub work: PathBuf,
    /// Side-by-side pictures of the last scored frame (input frame | mask | the refined
    /// inflation reconstruction | the learned one, rendered from the same camera),
    /// `NAME.png` in this folder.
    pub pictures: Option<PathBuf>,
    /// MLS search radius in metres (default 3r) and its surface-only option.
    pub mls_radius: Option<f32>,
    pub mls_surface_only: Option<f32>,
    pub outlier: OutlierOptions,
    /// The EMD columns (the exact assignment dominates the run time for large clouds).
    pub emd: bool,
    /// Footage of our own or of others, scored as it is (see [`eval_clip`]).
    pub clips: Vec<PathBuf>,
    /// The segmentation of every frame.
    pub segment: SegmentOptions,
    /// The learned reconstruction, for its two rows (without it they are left out).
    pub learned: Option<DepthNet>,
}

/// One row of the table.
#[derive(Serialize, Clone, Debug)]
pub struct EvalRow {
    pub shape: String,
    pub row: String,
    pub particles: usize,
    pub frames: usize,
    /// Mean over frames of eq. 13, m².
    pub chamfer_m2: f64,
    /// Mean over frames of the EMD: the mean distance ‖p − q‖ between matched particles under
    /// the exact one-to-one assignment minimising Σ‖p − q‖² (`rivulet_matching`), metres.
    pub emd_m: Option<f64>,
    /// Mean over frames of √(Σ‖p − q‖² / n) under that assignment (the 2-Wasserstein
    /// distance), metres.
    pub emd_rms_m: Option<f64>,
    pub mask_iou: f64,
    pub ms_per_frame: f64,
    /// Frames that could not be reconstructed as asked (more inflation, or lattice sites
    /// added; as `reconstruct` flags them), among `frames`.
    pub flagged_frames: usize,
    /// Frames whose segmentation found no fluid, or a silhouette too small to hold any
    /// lattice site in some row: left out of the CD and EMD means (their IoU counts).
    pub empty_frames: usize,
}

/// The rows of each scene, in order.
pub const ROWS: [&str; 7] = [
    "raw",
    "+MLS",
    "+MLS+outlier",
    "depth-given",
    "lattice floor",
    "learned",
    "learned+MLS+outlier",
];

/// Where a row's depth comes from.
#[derive(Clone, Copy, PartialEq)]
enum DepthSource {
    /// Silhouette inflation about the mid-plane.
    None,
    /// The true depth frames (the bound).
    True,
    /// The learned reconstruction's prediction.
    Learned,
}

/// Evaluates every scene (see the module doc).
pub fn eval_recon(p: &EvalReconParams) -> Result<Vec<EvalRow>, PipelineError> {
    if let Some(dir) = &p.pictures {
        std::fs::create_dir_all(dir).map_err(|e| file_error(dir, format!("cannot create: {e}")))?;
    }
    for (i, a) in p.scenes.iter().enumerate() {
        if p.scenes[..i].iter().any(|b| b.name == a.name) {
            return Err(PipelineError::Invalid(format!(
                "two scenes are named `{}`: their folders in {} would be one",
                a.name,
                p.work.display()
            )));
        }
    }
    let mut rows = Vec::new();
    for scene in &p.scenes {
        let (truth, frames_dir) = simulate_and_film(p, scene)?;
        let footage = Footage {
            name: scene.name.clone(),
            scene: scene.clone(),
            camera: p.camera.clone(),
            frames_dir,
            truth,
        };
        rows.extend(score_footage(p, &footage)?);
    }
    for dir in &p.clips {
        rows.extend(eval_clip(p, dir)?);
    }
    Ok(rows)
}

/// The truth snapped to the reconstruction's lattice (sites at (k + ½)·2r), duplicates
/// merged: the best any cloud on that lattice can score, the floor of eq. 13 here.
fn lattice_floor(truth: &[Vec3], r: f32) -> Vec<Vec3> {
    let s = 2.0 * r;
    let mut keys: Vec<[i64; 3]> = truth
        .iter()
        .map(|p| (*p / s - 0.5).round().as_i64vec3().to_array())
        .collect();
    keys.sort_unstable();
    keys.dedup();
    keys.iter()
        .map(|k| (glam::I64Vec3::from_array(*k).as_vec3() + 0.5) * s)
        .collect()
}

/// Simulates `scene` into `NAME/sim/` and films it into `NAME/frames/` (with depth and
/// masks): the true particles per frame.
fn simulate_and_film(
    p: &EvalReconParams,
    scene: &Scene,
) -> Result<(Vec<Vec<Vec3>>, PathBuf), PipelineError> {
    let mut scene = scene.clone();
    scene.duration = Some(p.seconds);
    scene.fps = p.fps;
    let dir = p.work.join(&scene.name);
    let (sim, frames) = (dir.join("sim"), dir.join("frames"));
    let files = crate::demo::simulate_and_film(
        &scene,
        &Filming {
            sim: &sim,
            film: &frames,
            camera: &p.camera,
            last: None,
            depth_and_masks: true,
        },
        &mut |_| {},
        &mut |w| eprintln!("note: {w}"),
    )?;
    Ok((read_positions(&files)?, frames))
}

/// The positions of each particle file.
pub(crate) fn read_positions(files: &[PathBuf]) -> Result<Vec<Vec<Vec3>>, PipelineError> {
    files
        .iter()
        .map(|f| {
            Ok(rivulet_particles::read_particles(f)?
                .positions
                .iter()
                .map(|q| Vec3::from(*q))
                .collect())
        })
        .collect()
}

/// The colour frames of a clip or render folder (`frame_*`, sorted), not its plate, masks
/// or depth.
pub(crate) fn frame_images(dir: &std::path::Path) -> Result<Vec<PathBuf>, PipelineError> {
    Ok(images::list_frames(dir)?
        .into_iter()
        .filter(|f| {
            f.file_name()
                .is_some_and(|n| n.to_string_lossy().starts_with("frame_"))
        })
        .collect())
}

/// Filmed frames with their truth: a folder laid out as `rivulet render --depth --masks`
/// writes it (`frame_NNNNN.png`, `background/background.png`, `masks/`, `depth/`).
struct Footage {
    name: String,
    scene: Scene,
    camera: Camera,
    frames_dir: PathBuf,
    /// The true particles of each frame.
    truth: Vec<Vec<Vec3>>,
}

/// Scores a clip folder as it is, such as those `bench/pathtraced/make_clips.py` renders
/// with Blender: the layout `rivulet render --depth --masks` writes, plus `camera.toml`,
/// `scene.toml` and `truth/` (the true particles of each frame, any particle format). The
/// row names are the folder's name.
pub fn eval_clip(
    p: &EvalReconParams,
    dir: &std::path::Path,
) -> Result<Vec<EvalRow>, PipelineError> {
    let camera = Camera::load(&dir.join("camera.toml"))?;
    let scene = Scene::load(&dir.join("scene.toml"))?;
    let truth = read_positions(&rivulet_particles::frame_files(&dir.join("truth"))?)?;
    let name = dir.file_name().map_or_else(
        || dir.display().to_string(),
        |n| n.to_string_lossy().into_owned(),
    );
    score_footage(
        p,
        &Footage {
            name,
            scene,
            camera,
            frames_dir: dir.to_path_buf(),
            truth,
        },
    )
}

fn score_footage(p: &EvalReconParams, footage: &Footage) -> Result<Vec<EvalRow>, PipelineError> {
    let (name, scene, truth, frames_dir) = (
        footage.name.clone(),
        &footage.scene,
        &footage.truth,
        &footage.frames_dir,
    );
    let paths = frame_images(frames_dir)?;
    if paths.len() != truth.len() {
        return Err(file_error(
            frames_dir,
            format!(
                "{} frames but {} true particle frames",
                paths.len(),
                truth.len()
            ),
        ));
    }
    let camera = &footage.camera;
    let frames = read_frames(&paths, camera)?;
    let plate = images::read_rgb(&frames_dir.join("background/background.png"))?;
    let truth_masks: Vec<GrayImage> = images::list_frames(&frames_dir.join("masks"))?
        .iter()
        .map(|f| images::read_mask(f))
        .collect::<Result<_, _>>()?;
    let truth_depth: Vec<DepthMap> = images::list_frames(&frames_dir.join("depth"))?
        .iter()
        .map(|f| images::read_depth(f))
        .collect::<Result<_, _>>()?;
    let r = scene.solver.particle_radius;
    let view = camera.view();
    let recon = ReconstructOptions {
        radius: r,
        mid_depth: view.depth_of(Vec3::from(camera.look_at)),
        max_inflation: 3.0,
        bounds: Some(scene.build_boundary()?.bounds),
    };
    let n = truth[0].len();
    let mut mls = MlsOptions::for_radius(r);
    mls.search_radius = p.mls_radius.unwrap_or(mls.search_radius);
    mls.surface_only = p.mls_surface_only;
    let full = Refine {
        mls: Some(mls.clone()),
        outlier: Some(p.outlier.clone()),
    };
    // (row, refinement, depth) of every reconstructed row; row 4 is the lattice floor.
    let mut plan = vec![
        (0, Refine::default(), DepthSource::None),
        (
            1,
            Refine {
                mls: Some(mls),
                outlier: None,
            },
            DepthSource::None,
        ),
        (2, full.clone(), DepthSource::None),
        (3, Refine::default(), DepthSource::True),
    ];
    if p.learned.is_some() {
        plan.push((5, Refine::default(), DepthSource::Learned));
        plan.push((6, full, DepthSource::Learned));
    }
    let geometry = Geometry::of_reconstruction(view, &recon);
    let mut cd = [0.0f64; ROWS.len()];
    let mut emd = [0.0f64; ROWS.len()];
    let mut emd_rms = [0.0f64; ROWS.len()];
    let mut ms = [0.0f64; ROWS.len()];
    let mut iou = 0.0;
    let mut last = Vec::new();
    let mut last_learned = Vec::new();
    let mut survival = [1.0f64; ROWS.len()];
    let mut flagged = [0usize; ROWS.len()];
    let mut empty = 0usize;
    let mut last_mask = GrayImage::new(1, 1);
    let mut last_frame = 0;
    for (k, frame) in frames.iter().enumerate() {
        let t0 = Instant::now();
        let mask = segment(frame, &plate, &p.segment).mask;
        let seg_ms = t0.elapsed().as_secs_f64() * 1e3;
        iou += metrics::mask_iou(&mask, &truth_masks[k]);
        if mask.pixels().all(|q| q.0[0] == 0) {
            empty += 1;
            continue;
        }
        let t_learned = Instant::now();
        let learned = p
            .learned
            .as_ref()
            .map(|net| net.depth_map(frame, &mask, &geometry));
        let learned_ms = t_learned.elapsed().as_secs_f64() * 1e3;
        let mut done = Vec::with_capacity(plan.len());
        for (row, refine, source) in &plan {
            let t = Instant::now();
            let (d, extra_ms) = match (source, &learned) {
                (DepthSource::True, _) => (DepthPrior::Surface(&truth_depth[k]), 0.0),
                (DepthSource::Learned, Some(l)) => (DepthPrior::MidSurface(l), learned_ms),
                _ => (DepthPrior::MidPlane, 0.0),
            };
            let c = candidates_with(&view, &mask, d, &recon);
            let f =
                reconstruct_at_count(&view, (&mask, d), &recon, refine, n, &mut survival[*row], c);
            done.push((*row, f, seg_ms + extra_ms + t.elapsed().as_secs_f64() * 1e3));
        }
        // A silhouette too small to hold any site scores as an empty frame.
        if done.iter().any(|(_, f, _)| f.points.is_empty()) {
            empty += 1;
            continue;
        }
        let floor = lattice_floor(&truth[k], r);
        cd[4] += metrics::chamfer(&floor, &truth[k]);
        for (row, f, t_ms) in done {
            ms[row] += t_ms;
            flagged[row] += usize::from(f.fallback.is_some());
            let pts = f.points;
            cd[row] += metrics::chamfer(&pts, &truth[k]);
            if p.emd {
                let (mean, rms) = emd_of(&pts, &truth[k]).map_err(|e| {
                    PipelineError::Invalid(format!(
                        "{name}: frame {k}: EMD of row {}: {e}",
                        ROWS[row]
                    ))
                })?;
                emd[row] += mean;
                emd_rms[row] += rms;
            }
            if row == 2 {
                last = pts;
                last_mask = mask.clone();
                last_frame = k;
            } else if row == 5 {
                last_learned = pts;
            }
        }
    }
    if empty == frames.len() {
        return Err(file_error(
            frames_dir,
            "segmentation found no fluid in any frame".to_string(),
        ));
    }
    if let Some(pics) = &p.pictures {
        // Input frame | mask | the refined inflation reconstruction | the learned one (raw),
        // each rendered by rivulet from the same camera.
        let bd = Backdrop::of_scene(view, scene)?;
        let render = |pts: &[Vec3]| {
            bd.render(
                &pts.iter().map(|q| q.to_array()).collect::<Vec<_>>(),
                SPLAT_SCALE * r,
            )
            .rgb
        };
        let input = &frames[last_frame];
        let (w, h) = input.dimensions();
        let mut panels = vec![
            input.clone(),
            image::DynamicImage::ImageLuma8(last_mask).to_rgb8(),
            render(&last),
        ];
        if !last_learned.is_empty() {
            panels.push(render(&last_learned));
        }
        let mut side = RgbImage::new(panels.len() as u32 * w, h);
        for (i, panel) in panels.iter().enumerate() {
            image::imageops::overlay(&mut side, panel, i as i64 * w as i64, 0);
        }
        images::write_rgb(&pics.join(format!("{name}.png")), &side)?;
    }
    let scored = (frames.len() - empty) as f64;
    let m = scored;
    let rows_made: Vec<usize> = (0..5)
        .chain(plan.iter().map(|e| e.0).filter(|r| *r > 4))
        .collect();
    Ok(rows_made
        .into_iter()
        .map(|row| (row, ROWS[row]))
        .map(|(row, label)| EvalRow {
            shape: name.clone(),
            row: label.to_string(),
            particles: n,
            frames: frames.len(),
            chamfer_m2: cd[row] / m,
            // The lattice floor has fewer points than the truth (duplicates merged): no EMD.
            emd_m: (row != 4 && p.emd).then(|| emd[row] / m),
            emd_rms_m: (row != 4 && p.emd).then(|| emd_rms[row] / m),
            mask_iou: iou / frames.len() as f64,
            ms_per_frame: if row == 4 { 0.0 } else { ms[row] / m },
            flagged_frames: flagged[row],
            empty_frames: empty,
        })
        .collect())
}

/// EMD between equal-size clouds: (mean distance, RMS distance) under the exact assignment
/// minimising the sum of squared distances.
fn emd_of(a: &[Vec3], b: &[Vec3]) -> Result<(f64, f64), PipelineError> {
    let (a, b): (Vec<[f32; 3]>, Vec<[f32; 3]>) = (
        a.iter().map(|q| q.to_array()).collect(),
        b.iter().map(|q| q.to_array()).collect(),
    );
    let asg = rivulet_matching::optimal_assignment(&a, &b, &Default::default())?;
    let n = a.len() as f64;
    let mean = a
        .iter()
        .zip(&asg.target_of)
        .map(|(q, &j)| (Vec3::from(*q) - Vec3::from(b[j])).length() as f64)
        .sum::<f64>()
        / n;
    Ok((mean, (asg.cost / n).sqrt()))
}

/// The table as Markdown, with the raw / refined Chamfer ratio and time per scene.
pub fn markdown(rows: &[EvalRow]) -> String {
    let mut s = String::from(
        "| shape | row | particles | CD (eq. 13, ×1e-3 m²) | EMD mean (m) | EMD RMS (m) | mask IoU | ms/frame | flagged / empty frames |\n|---|---|---|---|---|---|---|---|---|\n",
    );
    for r in rows {
        s += &format!(
            "| {} | {} | {} | {:.3} | {} | {} | {:.3} | {:.1} | {} / {} of {} |\n",
            r.shape,
            r.row,
            r.particles,
            r.chamfer_m2 * 1e3,
            r.emd_m.map_or("—".into(), |e| format!("{e:.4}")),
            r.emd_rms_m.map_or("—".into(), |e| format!("{e:.4}")),
            r.mask_iou,
            r.ms_per_frame,
            r.flagged_frames,
            r.empty_frames,
            r.frames
        );
    }
    let find = |shape: &str, row: &str| rows.iter().find(|r| r.shape == shape && r.row == row);
    let mut shapes: Vec<&str> = rows.iter().map(|r| r.shape.as_str()).collect();
    shapes.dedup();
    for shape in shapes {
        for (raw, full) in [("raw", "+MLS+outlier"), ("learned", "learned+MLS+outlier")] {
            if let (Some(a), Some(b)) = (find(shape, raw), find(shape, full)) {
                s += &format!(
                    "\n{shape}: {raw} / ({full}) CD ratio {:.2}, time {:+.0} %",
                    a.chamfer_m2 / b.chamfer_m2,
                    (b.ms_per_frame / a.ms_per_frame - 1.0) * 100.0
                );
            }
        }
    }
    s
}
