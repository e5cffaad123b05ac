//! `rivulet render`, `rivulet reconstruct` and `rivulet eval-recon`: particles ↔ frames
//! (the paper's §3.1 and Table 1), over the `rivulet-vision` crate.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use glam::Vec3;
use image::{GrayImage, RgbImage};
use rivulet_particles::read_particles;
use rivulet_scene::Scene;
use rivulet_vision::images::{self, DepthMap};
use rivulet_vision::mls::MlsOptions;
use rivulet_vision::outlier::OutlierOptions;
use rivulet_vision::pipeline::{refine_to_count, Refine};
use rivulet_vision::reconstruct::{candidates, ReconstructOptions};
use rivulet_vision::render::{render_frames, Backdrop, RenderJob};
use rivulet_vision::segment::{segment, SegmentOptions};
use rivulet_vision::sequence::{
    ffmpeg_available, read_frames, reconstruct_sequence, EmptyFrames, Event, FrameSource,
    SequenceParams,
};
use rivulet_vision::{metrics, Camera};
use serde::Serialize;

use crate::commands::{bar, load_scene, simulate, SimulateOptions};
use crate::output::{prepare_output_dir, resume_output_dir};

/// The built-in frontal camera (`cameras/front.toml`), used when `--camera front`.
pub const FRONT_CAMERA: &str = include_str!("../../../cameras/front.toml");

/// Loads a camera file, or the built-in `front`.
pub fn load_camera(name: &str) -> Result<Camera> {
    if name == "front" && !Path::new(name).exists() {
        return Ok(Camera::from_toml(FRONT_CAMERA, Path::new("builtin:front"))?);
    }
    Ok(Camera::load(Path::new(name))?)
}

fn radius_of(scene: Option<&Scene>, radius: Option<f32>) -> f32 {
    radius
        .or(scene.map(|s| s.solver.particle_radius))
        .unwrap_or(0.025)
}

// ───────────────────────────── render ─────────────────────────────

#[derive(clap::Args)]
pub struct RenderArgs {
    /// A simulation folder (fluid_NNNNN.ply/.vtu/.bgeo frames, as `rivulet simulate` writes).
    pub simdir: PathBuf,
    /// A camera TOML file, or `front` for the built-in frontal camera.
    #[arg(long, default_value = "front")]
    pub camera: String,
    /// The scene whose container and obstacles to draw (default: SIMDIR/scene.toml if any).
    #[arg(long)]
    pub scene: Option<String>,
    #[arg(long)]
    pub out: PathBuf,
    /// Also write 16-bit depth PNGs (millimetres, planar camera z) into OUT/depth/.
    #[arg(long)]
    pub depth: bool,
    /// Also write fluid masks into OUT/masks/.
    #[arg(long)]
    pub masks: bool,
    /// Also encode the frames to this MP4 with the system ffmpeg.
    #[arg(long)]
    pub video: Option<PathBuf>,
    /// Frame rate of the video.
    #[arg(long, default_value_t = 50.0)]
    pub fps: f64,
    /// Particle radius (default: the scene's, else 0.025 m).
    #[arg(long)]
    pub radius: Option<f32>,
    /// Particles are drawn as spheres of this many radii, so that a liquid at spacing 2r
    /// shows no gaps between particles (1 = radius r).
    #[arg(long, default_value_t = 1.5)]
    pub splat_scale: f32,
    #[arg(long)]
    pub force: bool,
}

/// The particle frames of a simulation folder, sorted by name.
fn particle_frames(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("{}: cannot read the simulation folder", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            let n = p
                .file_name()
                .unwrap_or_default()
                .to_string_lossy()
                .to_lowercase();
            n.starts_with("fluid")
                && [".ply", ".vtu", ".bgeo", ".bgeo.gz", ".vtk"]
                    .iter()
                    .any(|e| n.ends_with(e))
        })
        .collect();
    v.sort();
    if v.is_empty() {
        bail!("{}: no fluid_*.ply/.vtu/.bgeo frames", dir.display());
    }
    Ok(v)
}

/// The scene's static backdrop seen from `camera`.
pub fn backdrop(camera: &Camera, scene: Option<&Scene>) -> Result<Backdrop> {
    let view = camera.view();
    match scene {
        Some(s) => Ok(Backdrop::of_scene(view, s)?),
        None => Ok(Backdrop::new(view, &[], 0.0)),
    }
}

#[derive(Serialize)]
struct RenderSummary {
    frames: usize,
    camera: Camera,
    splat_radius: f32,
    wall_s: f64,
    ms_per_frame: f64,
    video: Option<String>,
}

/// `rivulet render`.
pub fn render(args: &RenderArgs) -> Result<()> {
    let started = Instant::now();
    let camera = load_camera(&args.camera)?;
    let scene_name = args.scene.clone().or_else(|| {
        let p = args.simdir.join("scene.toml");
        p.exists().then(|| p.to_string_lossy().into_owned())
    });
    let scene = scene_name.as_deref().map(load_scene).transpose()?;
    let frames = particle_frames(&args.simdir)?;
    if let Some(v) = &args.video {
        if v.exists() && !args.force {
            bail!("{}: exists; pass --force to replace it", v.display());
        }
    }
    let _lock = prepare_output_dir(&args.out, args.force, false)?;
    let r = radius_of(scene.as_ref(), args.radius);
    let splat = r * args.splat_scale;
    let bd = backdrop(&camera, scene.as_ref())?;
    let pb = bar(
        frames.len() as u64,
        "{spinner} [{elapsed_precise}] {bar:40} {pos}/{len} frames rendered ({eta} left)",
    );
    render_frames(
        &RenderJob {
            frames: &frames,
            backdrop: &bd,
            splat_radius: splat,
            out: &args.out,
            depth: args.depth,
            masks: args.masks,
        },
        &|| pb.inc(1),
    )?;
    pb.finish_and_clear();
    let mut video = None;
    if let Some(v) = &args.video {
        if ffmpeg_available() {
            rivulet_vision::sequence::encode_video(&args.out, args.fps, v)?;
            video = Some(v.display().to_string());
        } else {
            eprintln!(
                "note: ffmpeg is not installed, so no {} was written; the PNG frames are in {} (install ffmpeg, e.g. `apt-get install ffmpeg`, and rerun for an MP4)",
                v.display(),
                args.out.display()
            );
        }
    }
    let wall = started.elapsed().as_secs_f64();
    let summary = RenderSummary {
        frames: frames.len(),
        camera,
        splat_radius: splat,
        wall_s: wall,
        ms_per_frame: wall * 1e3 / frames.len() as f64,
        video,
    };
    write_json(&args.out.join("summary.json"), &summary)?;
    eprintln!(
        "{} frames → {} ({:.1} ms per frame)",
        frames.len(),
        args.out.display(),
        summary.ms_per_frame
    );
    Ok(())
}

fn write_json<T: Serialize>(path: &Path, v: &T) -> Result<()> {
    let json = serde_json::to_string_pretty(v)?;
    rivulet_particles::atomic_write(path, |w| w.write_all(json.as_bytes()))
        .with_context(|| format!("{}: cannot write", path.display()))
}

// ─────────────────────────── reconstruct ───────────────────────────

#[derive(clap::Args)]
pub struct ReconstructArgs {
    /// A folder of colour frames (PNG/JPEG, sorted by name).
    #[arg(long, conflicts_with = "video", required_unless_present = "video")]
    pub frames: Option<PathBuf>,
    /// A video file, decoded with the system ffmpeg.
    #[arg(long)]
    pub video: Option<PathBuf>,
    /// A camera TOML file, or `front` for the built-in frontal camera.
    #[arg(long)]
    pub camera: String,
    /// The scene: its container bounds the fluid, its meshes give the static boundary and
    /// its fluid particle count the count to keep.
    #[arg(long)]
    pub scene: Option<String>,
    /// A folder of 16-bit depth PNGs (mm), one per colour frame: used directly.
    #[arg(long)]
    pub depth: Option<PathBuf>,
    /// A folder of fluid masks, one per colour frame, instead of segmenting.
    #[arg(long)]
    pub masks: Option<PathBuf>,
    /// A clean plate (the scene without fluid) as the background model; default: the
    /// per-pixel median of the frames.
    #[arg(long)]
    pub background: Option<PathBuf>,
    #[arg(long)]
    pub out: PathBuf,
    /// Particle radius r (default: the scene's, else 0.025 m); sites are spaced 2r.
    #[arg(long)]
    pub radius: Option<f32>,
    /// Particles per frame (default: the scene's fluid count, else frame 0's at inflation 1).
    #[arg(long)]
    pub count: Option<usize>,
    /// Planar depth of the fluid's mid-plane without depth frames (default: the look-at
    /// point's).
    #[arg(long)]
    pub mid_depth: Option<f32>,
    /// The largest silhouette inflation tried.
    #[arg(long, default_value_t = 3.0)]
    pub max_inflation: f32,
    /// Skip MLS refinement.
    #[arg(long)]
    pub no_mls: bool,
    /// MLS search radius in metres (default 3r).
    #[arg(long)]
    pub mls_radius: Option<f32>,
    /// MLS Gaussian parameter, PCL's sqr_gauss_param in m² (default: search radius²).
    #[arg(long)]
    pub mls_sqr_gauss: Option<f32>,
    /// Move only surface points: those whose neighbour centroid lies off them by more than
    /// this fraction of the MLS radius (default: every point, as PCL).
    #[arg(long)]
    pub mls_surface_only: Option<f32>,
    /// Skip statistical outlier removal.
    #[arg(long)]
    pub no_outlier: bool,
    /// Outlier removal: neighbours per point (PCL's MeanK).
    #[arg(long, default_value_t = 16)]
    pub outlier_k: usize,
    /// Outlier removal: standard deviations above the mean (PCL's StddevMulThresh).
    #[arg(long, default_value_t = 1.0)]
    pub outlier_std: f32,
    /// Segmentation: closing radius (3 = 7×7).
    #[arg(long, default_value_t = 3)]
    pub close_radius: u8,
    /// Segmentation: opening radius (1 = 3×3).
    #[arg(long, default_value_t = 1)]
    pub open_radius: u8,
    /// Segmentation: colour differences below this (0–255) are never fluid.
    #[arg(long, default_value_t = 20)]
    pub min_difference: u8,
    /// Skip frames where no fluid is found (default: stop with an error).
    #[arg(long)]
    pub skip_empty: bool,
    /// Replace the contents of an existing output folder.
    #[arg(long)]
    pub force: bool,
    /// Continue an interrupted reconstruction in --out after its last finished frame (the
    /// same inputs and options are needed).
    #[arg(long, conflicts_with = "force")]
    pub resume: bool,
}

impl ReconstructArgs {
    /// The library's parameters; the scene's fluid count (when it has fluid bodies) is the
    /// default particle count.
    pub fn params(&self) -> Result<SequenceParams> {
        let camera = load_camera(&self.camera)?;
        let scene = self.scene.as_deref().map(load_scene).transpose()?;
        let frames = match (&self.frames, &self.video) {
            (Some(d), _) => FrameSource::Dir(d.clone()),
            (None, Some(v)) => FrameSource::Video(v.clone()),
            (None, None) => bail!("give --frames DIR or --video FILE"),
        };
        let mut p = SequenceParams::new(frames, camera, scene)?;
        let r = self.radius.unwrap_or(p.recon.radius);
        if !(r.is_finite() && r > 0.0) {
            bail!("--radius must be positive, got {r}");
        }
        p.recon.radius = r;
        if let Some(d) = self.mid_depth {
            p.recon.mid_depth = d;
        }
        p.recon.max_inflation = self.max_inflation;
        if self.count.is_some() {
            p.count = self.count;
        }
        let mut mls = MlsOptions::for_radius(r);
        if let Some(m) = self.mls_radius {
            mls.search_radius = m;
        }
        mls.sqr_gauss_param = self.mls_sqr_gauss;
        mls.surface_only = self.mls_surface_only;
        p.depth = self.depth.clone();
        p.masks = self.masks.clone();
        p.background = self.background.clone();
        p.segment = SegmentOptions {
            open_radius: self.open_radius,
            close_radius: self.close_radius,
            min_difference: self.min_difference,
            ..Default::default()
        };
        p.refine = Refine {
            mls: (!self.no_mls).then_some(mls),
            outlier: (!self.no_outlier).then_some(OutlierOptions {
                mean_k: self.outlier_k,
                std_mul: self.outlier_std,
            }),
        };
        if self.skip_empty {
            p.empty = EmptyFrames::Skip;
        }
        p.resume = self.resume;
        Ok(p)
    }
}

/// `rivulet reconstruct`.
pub fn reconstruct(args: &ReconstructArgs) -> Result<()> {
    let params = args.params()?;
    let _lock = if args.resume {
        resume_output_dir(&args.out)?
    } else {
        prepare_output_dir(&args.out, args.force, false)?
    };
    let mut pb: Option<indicatif::ProgressBar> = None;
    let summary = reconstruct_sequence(&params, &args.out, |e| match e {
        Event::Start { frames } => pb = Some(bar(
            frames as u64,
            "{spinner} [{elapsed_precise}] {bar:40} {pos}/{len} frames reconstructed ({eta} left)",
        )),
        Event::Frame { .. } => {
            if let Some(p) = &pb {
                p.inc(1)
            }
        }
        Event::Warning(w) => match &pb {
            Some(p) => p.suspend(|| eprintln!("warning: {w}")),
            None => eprintln!("warning: {w}"),
        },
    });
    if let Some(p) = pb {
        p.finish_and_clear();
    }
    let summary = summary?;
    eprintln!(
        "{} frames of {} particles → {} ({:.1} ms per frame; boundary: {}){}",
        summary.frames_written,
        summary.particles_per_frame,
        args.out.display(),
        summary.ms_per_frame,
        summary.boundary,
        if summary.flagged.is_empty() {
            String::new()
        } else {
            format!(
                "; {} frame(s) flagged in summary.json: {:?}",
                summary.flagged.len(),
                summary.flagged.iter().map(|f| f.frame).collect::<Vec<_>>()
            )
        }
    );
    Ok(())
}

// ─────────────────────────── eval-recon ───────────────────────────

#[derive(clap::Args)]
pub struct EvalReconArgs {
    /// Built-in scenes or scene files to evaluate (default: the four falling shapes).
    #[arg(long = "shape")]
    pub shapes: Vec<String>,
    /// Simulated seconds per shape (frames at --fps from t = 0).
    #[arg(long, default_value_t = 0.4)]
    pub seconds: f64,
    #[arg(long, default_value_t = 10.0)]
    pub fps: f64,
    /// A camera TOML file, or `front`.
    #[arg(long, default_value = "front")]
    pub camera: String,
    /// Working folder for simulations, renders and reconstructions.
    #[arg(long, default_value = "out/eval-recon")]
    pub work: PathBuf,
    /// Also write the results as JSON.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Write side-by-side pictures (input frame | render of the refined reconstruction from
    /// the same camera), one per shape, into this folder.
    #[arg(long)]
    pub pictures: Option<PathBuf>,
    /// MLS search radius in metres (default 3r).
    #[arg(long)]
    pub mls_radius: Option<f32>,
    /// MLS: move only surface points (see `rivulet reconstruct --mls-surface-only`).
    #[arg(long)]
    pub mls_surface_only: Option<f32>,
    /// Outlier removal: neighbours per point.
    #[arg(long, default_value_t = 16)]
    pub outlier_k: usize,
    /// Outlier removal: standard deviations above the mean.
    #[arg(long, default_value_t = 1.0)]
    pub outlier_std: f32,
    /// Skip the EMD column (the exact assignment dominates the run time for large clouds).
    #[arg(long)]
    pub no_emd: bool,
    /// Replace an earlier --work folder, --json file and pictures.
    #[arg(long)]
    pub force: bool,
}

#[derive(Serialize, Clone)]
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
}

const ROWS: [&str; 5] = [
    "raw",
    "+MLS",
    "+MLS+outlier",
    "depth-given",
    "lattice floor",
];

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

/// `rivulet eval-recon`: Table 1 for our data.
pub fn eval_recon(args: &EvalReconArgs) -> Result<Vec<EvalRow>> {
    let shapes: Vec<String> = if args.shapes.is_empty() {
        crate::builtin::FALLING_SHAPES.map(String::from).to_vec()
    } else {
        args.shapes.clone()
    };
    let pictures = shapes.iter().filter_map(|sh| {
        let name = load_scene(sh).ok()?.name;
        args.pictures
            .as_ref()
            .map(|p| p.join(format!("{name}.png")))
    });
    for p in args.json.iter().cloned().chain(pictures) {
        if p.exists() && !args.force {
            bail!("{}: exists; pass --force to replace it", p.display());
        }
    }
    let _lock = prepare_output_dir(&args.work, args.force, false)?;
    if let Some(p) = &args.pictures {
        std::fs::create_dir_all(p).with_context(|| format!("{}: cannot create", p.display()))?;
    }
    let camera = load_camera(&args.camera)?;
    let mut rows = Vec::new();
    for shape in &shapes {
        rows.extend(eval_shape(args, &camera, shape)?);
    }
    let md = markdown(&rows);
    println!("{md}");
    write_json(&args.work.join("summary.json"), &rows)?;
    if let Some(j) = &args.json {
        write_json(j, &rows)?;
    }
    Ok(rows)
}

fn eval_shape(args: &EvalReconArgs, camera: &Camera, shape: &str) -> Result<Vec<EvalRow>> {
    let scene = load_scene(shape)?;
    let name = scene.name.clone();
    let dir = args.work.join(&name);
    let sim = dir.join("sim");
    simulate(
        shape,
        &sim,
        &SimulateOptions {
            seconds: Some(args.seconds),
            fps: Some(args.fps),
            format: "ply".into(),
            force: false,
            resume: false,
            max_particles: None,
            checkpoint_every_s: crate::commands::CHECKPOINT_EVERY_S,
        },
    )?;
    let cam_path = dir.join("camera.toml");
    rivulet_particles::atomic_write(&cam_path, |w| w.write_all(camera.to_toml().as_bytes()))
        .with_context(|| format!("{}: cannot write", cam_path.display()))?;
    let frames_dir = dir.join("frames");
    render(&RenderArgs {
        simdir: sim.clone(),
        camera: cam_path.to_string_lossy().into_owned(),
        scene: None,
        out: frames_dir.clone(),
        depth: true,
        masks: true,
        video: None,
        fps: args.fps,
        radius: None,
        splat_scale: 1.5,
        force: false,
    })?;
    let truth: Vec<Vec<Vec3>> = particle_frames(&sim)?
        .iter()
        .map(|p| {
            Ok(read_particles(p)?
                .positions
                .iter()
                .map(|q| Vec3::from(*q))
                .collect())
        })
        .collect::<Result<_>>()?;
    let paths = images::list_frames(&frames_dir)?
        .into_iter()
        .filter(|p| {
            p.file_name()
                .is_some_and(|n| n.to_string_lossy().starts_with("frame_"))
        })
        .collect::<Vec<_>>();
    let frames = read_frames(&paths, camera)?;
    let plate = images::read_rgb(&frames_dir.join("background/background.png"))?;
    let truth_masks: Vec<GrayImage> = images::list_frames(&frames_dir.join("masks"))?
        .iter()
        .map(|p| images::read_mask(p).map_err(anyhow::Error::from))
        .collect::<Result<_>>()?;
    let truth_depth: Vec<DepthMap> = images::list_frames(&frames_dir.join("depth"))?
        .iter()
        .map(|p| images::read_depth(p).map_err(anyhow::Error::from))
        .collect::<Result<_>>()?;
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
    mls.search_radius = args.mls_radius.unwrap_or(mls.search_radius);
    mls.surface_only = args.mls_surface_only;
    let outlier = OutlierOptions {
        mean_k: args.outlier_k,
        std_mul: args.outlier_std,
    };
    let refines = [
        Refine::default(),
        Refine {
            mls: Some(mls.clone()),
            outlier: None,
        },
        Refine {
            mls: Some(mls),
            outlier: Some(outlier),
        },
        Refine::default(),
    ];
    let mut cd = [0.0f64; 5];
    let mut emd = [0.0f64; 5];
    let mut emd_rms = [0.0f64; 5];
    let mut ms = [0.0f64; 5];
    let mut iou = 0.0;
    let mut last = Vec::new();
    let mut survival = [1.0f64; 4];
    let opts = SegmentOptions::default();
    for (k, frame) in frames.iter().enumerate() {
        let t0 = Instant::now();
        let mask = segment(frame, &plate, &opts).mask;
        let seg_ms = t0.elapsed().as_secs_f64() * 1e3;
        iou += metrics::mask_iou(&mask, &truth_masks[k]);
        let floor = lattice_floor(&truth[k], r);
        cd[4] += metrics::chamfer(&floor, &truth[k]);
        for (row, refine) in refines.iter().enumerate() {
            let t = Instant::now();
            let d = (row == 3).then_some(&truth_depth[k]);
            let c = candidates(&view, &mask, d, &recon);
            let pts = refine_to_count(&c, n, refine, &mut survival[row]).with_context(|| {
                format!("{name}: frame {k}: the silhouette holds fewer than {n} sites")
            })?;
            ms[row] += seg_ms + t.elapsed().as_secs_f64() * 1e3;
            cd[row] += metrics::chamfer(&pts, &truth[k]);
            if !args.no_emd {
                let (mean, rms) = emd_of(&pts, &truth[k])
                    .with_context(|| format!("{name}: frame {k}: EMD of row {}", ROWS[row]))?;
                emd[row] += mean;
                emd_rms[row] += rms;
            }
            if row == 2 && k + 1 == frames.len() {
                last = pts;
            }
        }
    }
    if let Some(pics) = &args.pictures {
        let bd = backdrop(camera, Some(&scene))?;
        let rec = bd.render(
            &last.iter().map(|p| p.to_array()).collect::<Vec<_>>(),
            1.5 * r,
        );
        let input = frames.last().expect("frames");
        let (w, h) = input.dimensions();
        let mut side = RgbImage::new(2 * w, h);
        image::imageops::overlay(&mut side, input, 0, 0);
        image::imageops::overlay(&mut side, &rec.rgb, w as i64, 0);
        images::write_rgb(&pics.join(format!("{name}.png")), &side)?;
    }
    let m = frames.len() as f64;
    Ok(ROWS
        .iter()
        .enumerate()
        .map(|(row, label)| EvalRow {
            shape: name.clone(),
            row: label.to_string(),
            particles: n,
            frames: frames.len(),
            chamfer_m2: cd[row] / m,
            // The lattice floor has fewer points than the truth (duplicates merged): no EMD.
            emd_m: (row != 4 && !args.no_emd).then(|| emd[row] / m),
            emd_rms_m: (row != 4 && !args.no_emd).then(|| emd_rms[row] / m),
            mask_iou: iou / m,
            ms_per_frame: if row == 4 { 0.0 } else { ms[row] / m },
        })
        .collect())
}

/// EMD between equal-size clouds: (mean distance, RMS distance) under the exact assignment
/// minimising the sum of squared distances.
fn emd_of(a: &[Vec3], b: &[Vec3]) -> Result<(f64, f64)> {
    let (a, b): (Vec<[f32; 3]>, Vec<[f32; 3]>) = (
        a.iter().map(|p| p.to_array()).collect(),
        b.iter().map(|p| p.to_array()).collect(),
    );
    let asg = rivulet_matching::optimal_assignment(&a, &b, &Default::default())?;
    let n = a.len() as f64;
    let mean = a
        .iter()
        .zip(&asg.target_of)
        .map(|(p, &j)| (Vec3::from(*p) - Vec3::from(b[j])).length() as f64)
        .sum::<f64>()
        / n;
    Ok((mean, (asg.cost / n).sqrt()))
}

fn markdown(rows: &[EvalRow]) -> String {
    let mut s = String::from(
        "| shape | row | particles | CD (eq. 13, ×1e-3 m²) | EMD mean (m) | EMD RMS (m) | mask IoU | ms/frame |\n|---|---|---|---|---|---|---|---|\n",
    );
    for r in rows {
        s += &format!(
            "| {} | {} | {} | {:.3} | {} | {} | {:.3} | {:.1} |\n",
            r.shape,
            r.row,
            r.particles,
            r.chamfer_m2 * 1e3,
            r.emd_m.map_or("—".into(), |e| format!("{e:.4}")),
            r.emd_rms_m.map_or("—".into(), |e| format!("{e:.4}")),
            r.mask_iou,
            r.ms_per_frame
        );
    }
    for chunk in rows.chunks(ROWS.len()) {
        if let [raw, _, full, ..] = chunk {
            s += &format!(
                "\n{}: raw / (+MLS+outlier) CD ratio {:.2}, time {:+.0} %",
                raw.shape,
                raw.chamfer_m2 / full.chamfer_m2,
                (full.ms_per_frame / raw.ms_per_frame - 1.0) * 100.0
            );
        }
    }
    s
}
