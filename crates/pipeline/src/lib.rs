//! rivulet-pipeline owns the paper's Algorithm 1 end to end, what `rivulet run` and
//! `rivulet demo` do: a video of a liquid and a description of the scene's solids in, the
//! reconstructed particles, their velocities and a prediction of the liquid after the video
//! ends out, with a report.
//!
//! [`run_pipeline`] takes one [`Parameters`] struct, with one sub-struct per stage:
//!
//! 1. **reconstruct** ([`rivulet_vision::sequence`]): segment, reconstruct and refine every
//!    frame at a constant particle count (§3.1); frames that cannot be reconstructed as
//!    asked are reconstructed as well as they can be and flagged;
//! 2. **velocity** ([`rivulet_matching`]): the optimal one-to-one assignment between
//!    consecutive frames (the paper's Hungarian matching, eq. 2), which also gives the
//!    particles one identity over the sequence; v = Δp/Δt;
//! 3. **fine-tune** (Algorithm 1, step 12): a bounded number of iterations of
//!    [`rivulet_cconv::train::train`] on the reconstructed, velocity-annotated sequence;
//! 4. **predict** ([`rivulet_learn::predict`]): from the last observed frame and its
//!    velocity, N frames;
//! 5. **report**: `report.html` (self-contained) and `summary.json`.
//!
//! Beside the stages: [`viscosity`] estimates the fluid's viscosity from the video
//! (analysis by synthesis with the reference solver) before fine-tuning; [`relax`] moves
//! reconstructed particles onto the liquid's density; [`demo`] is `rivulet demo`, a
//! simulated, filmed scene with a known future run through all of it; [`recon_eval`] is
//! `rivulet eval-recon`, the paper's Table 1 for simulated, filmed scenes;
//! [`velocity_eval`] is `rivulet eval-velocity`, its Table 2; [`velocity_files`] is
//! `rivulet velocity` and `rivulet match` on particle files.
//!
//! # Layout of the output folder
//! ```text
//! DIR/parameters.txt            the run's parameters (a resumed run must match them)
//! DIR/reconstruction/           fluid_NNNNN.ply, masks/, boundary.ply, summary.json
//! DIR/velocity/                 fluid_NNNNN.ply with vx vy vz, one particle order for all
//! DIR/finetune/                 model.safetensors, loss.json
//! DIR/prediction/               fluid_NNNNN.(ply|vtu|bgeo); frame 0 is the last observed
//!                               frame; summary.json
//! DIR/previews/                 PNG renders of inputs, masks, reconstructions, predictions
//! DIR/report.html, DIR/summary.json
//! ```
//! Each stage writes `DIR/<stage>/done.json` atomically after its outputs; `resume` skips
//! the stages that have one and redoes the first that does not, except the reconstruction,
//! which continues after its last finished frame (`reconstruction/progress.json`).
//!
//! Bad inputs fail before any long work: a scene whose container does not hold the
//! reconstructed fluid, fewer than two frames, a model file of another architecture.

pub mod demo;
pub mod recon_eval;
pub mod recon_train;
pub mod relax;
mod report;
pub mod velocity_eval;
pub mod velocity_files;
pub mod viscosity;

use std::path::{Path, PathBuf};
use std::time::Instant;

use glam::Vec3;
use rivulet_cconv::model;
use rivulet_cconv::train::{TrainConfig, TrainState};
use rivulet_dataset::SceneRecord;
use rivulet_learn::models::LoadedModel;
use rivulet_matching::velocity::{infer_velocities, Method, VelocityOptions};
use rivulet_particles::{FrameFormat, ParticleSet};
use rivulet_scene::Scene;
use rivulet_vision::sequence::{reconstruct_sequence, FrameFlag, SequenceParams};
use serde::{de::DeserializeOwned, Deserialize, Serialize};

pub use report::{previews, write_html, Previews};
pub use viscosity::{ViscosityFit, ViscosityFitMethod, VISCOSITY_GRID};

/// Why a run stopped. Every message names the file or the stage.
#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    #[error(transparent)]
    Sequence(#[from] rivulet_vision::sequence::SequenceError),
    #[error(transparent)]
    Format(#[from] rivulet_particles::FormatError),
    #[error(transparent)]
    Lock(#[from] rivulet_particles::LockError),
    #[error(transparent)]
    Scene(#[from] rivulet_scene::SceneError),
    #[error(transparent)]
    Model(#[from] rivulet_cconv::model::ModelError),
    #[error(transparent)]
    Learn(#[from] rivulet_learn::LearnError),
    #[error("velocity: {0}")]
    Match(#[from] rivulet_matching::MatchError),
    #[error("fine-tuning: {0}")]
    Train(String),
    #[error("{path}: {message}")]
    File { path: PathBuf, message: String },
    #[error("{0}")]
    Invalid(String),
}

/// Per frame, one `[x, y, z]` per particle.
type Frames = Vec<Vec<[f32; 3]>>;

fn file_error(path: &Path, message: impl Into<String>) -> PipelineError {
    PipelineError::File {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

/// Stage 2: velocities by matching consecutive frames (as `rivulet velocity --method
/// hungarian`).
#[derive(Clone, Debug)]
pub struct VelocityParams {
    /// Time between frames, seconds (the model's 1/50 s).
    pub dt: f64,
    /// Average each velocity over neighbours within this radius (metres): lattice
    /// reconstructions move in steps of 2r per frame, so single matches are quantised.
    pub smooth: Option<f32>,
    /// Give every particle the mean velocity (the paper's free-fall case).
    pub mean: bool,
    /// Half-width (frames) of the window of the per-particle quadratic fit that gives each
    /// frame's velocity (Savitzky–Golay differentiation over the matched trajectories);
    /// 0: the paper's difference to the next frame, v = Δp/Δt (eq. 2). A reconstruction on
    /// a 2r lattice moves in steps of 2r, so one difference is quantised; a quadratic
    /// is exact under constant acceleration (free fall).
    pub window: usize,
    /// Relax every observed frame to the liquid's density and the walls, positions only,
    /// after the velocities are taken ([`relax::Relaxation`]): the fine-tuning and the
    /// prediction then start from states the liquid can be in.
    pub relax: bool,
}

impl Default for VelocityParams {
    fn default() -> Self {
        Self {
            dt: 0.02,
            smooth: Some(0.15),
            mean: false,
            window: 3,
            relax: false,
        }
    }
}

/// Stage 3: fine-tuning the network on the observed sequence (Algorithm 1, step 12).
#[derive(Clone, Debug)]
pub struct FinetuneParams {
    /// Iterations of [`rivulet_cconv::train::train`]; 0 skips fine-tuning.
    pub iterations: usize,
    pub batch_size: usize,
    pub learning_rate: f32,
    pub seed: u64,
    /// Fit the viscosity to the observed sequence first (see [`viscosity`]); the
    /// estimate (clamped to the network's training range, [`ViscosityFit::network_input`])
    /// then replaces `PredictParams::viscosity` as the network's input.
    pub fit_viscosity: Option<ViscosityFitMethod>,
    /// The hidden convolutions' products ([`rivulet_cconv::MatmulPrecision`]). f32 here,
    /// unlike `rivulet train`'s bf16: a few iterations gain little from bf16, and f32 keeps
    /// a run's figures and its `--resume` those of earlier versions.
    pub matmul_precision: rivulet_cconv::MatmulPrecision,
}

impl Default for FinetuneParams {
    /// A bounded budget: 30 iterations of one sample at a tenth of the training rate, a
    /// few tens of seconds on 2 cores for a few thousand particles.
    fn default() -> Self {
        Self {
            iterations: 30,
            batch_size: 1,
            learning_rate: 1e-4,
            seed: 0,
            fit_viscosity: None,
            matmul_precision: rivulet_cconv::MatmulPrecision::F32,
        }
    }
}

/// Stage 4: the prediction.
#[derive(Clone, Debug)]
pub struct PredictParams {
    /// A model file, or `default` for the shipped model.
    pub model: String,
    /// Frames to predict after the last observed one.
    pub frames: usize,
    pub format: FrameFormat,
    /// Push particles that crossed a solid back out after each step.
    pub project_boundary: bool,
    /// The PBD density and boundary constraint solve after each step (Algorithm 2): a CConv
    /// model gets one, an energy model runs its own; off, either runs its network alone.
    pub constrain: bool,
    pub max_speed: f32,
    /// The viscosity input (kinematic, m²/s) of the predicted fluid.
    pub viscosity: f32,
    /// Also write a surface mesh of every predicted frame, `surface_NNNNN.obj`
    /// (splashsurf's marching cubes; see [`rivulet_geometry::surface_mesh`]).
    pub surface: Option<rivulet_geometry::SurfaceOptions>,
}

impl Default for PredictParams {
    /// The shipped model, 150 PLY frames (3 s), its constraint solve and the boundary
    /// projection after each step, water-like viscosity 0.01 m²/s, no meshes.
    fn default() -> Self {
        Self {
            model: "default".into(),
            frames: 150,
            format: FrameFormat::Ply,
            project_boundary: true,
            constrain: true,
            max_speed: 200.0,
            viscosity: 0.01,
            surface: None,
        }
    }
}

/// Stage 5: the report.
#[derive(Clone, Debug)]
pub struct ReportParams {
    /// A simulation folder with the true frames (frame k of the video is its frame k):
    /// error against frame.
    pub truth: Option<PathBuf>,
    /// Preview renders per row of the report.
    pub previews: usize,
}

impl Default for ReportParams {
    fn default() -> Self {
        Self {
            truth: None,
            previews: 5,
        }
    }
}

/// Everything a run needs, one sub-struct per stage.
#[derive(Clone, Debug)]
pub struct Parameters {
    pub out: PathBuf,
    /// The scene's solids (it may describe only them); the container must hold the fluid.
    pub scene: Scene,
    pub reconstruct: SequenceParams,
    pub velocity: VelocityParams,
    pub finetune: FinetuneParams,
    pub predict: PredictParams,
    pub report: ReportParams,
    /// Continue from the last finished stage of an earlier run in `out`.
    pub resume: bool,
}

impl Parameters {
    /// `rivulet run`'s defaults for the video that `reconstruct` describes, into `out`:
    /// the particle count from frame 0 (not from the scene's fluid bodies: the fluid is the
    /// video's), empty frames repeating the previous one, at least two frames; every other
    /// stage at its `Default`, the shipped model and 150 predicted frames (3 s).
    pub fn new(out: PathBuf, scene: Scene, mut reconstruct: SequenceParams) -> Parameters {
        reconstruct.count = None;
        reconstruct.empty = rivulet_vision::sequence::EmptyFrames::Repeat;
        reconstruct.min_frames = 2;
        Parameters {
            out,
            scene,
            reconstruct,
            velocity: VelocityParams::default(),
            finetune: FinetuneParams::default(),
            predict: PredictParams::default(),
            report: ReportParams::default(),
            resume: false,
        }
    }
}

/// What [`run_pipeline`] reports while it runs.
pub enum Progress<'a> {
    /// A stage begins.
    Stage(&'a str),
    /// A stage was finished by an earlier run (`resume`).
    Resumed(&'a str),
    /// Within the current stage: `done` of `total`, with a short message.
    Step {
        done: usize,
        total: usize,
        message: String,
    },
    /// Something the user should know (a flagged frame, particles left out).
    Warning(&'a str),
}

/// The seconds each stage took (0 for stages done by an earlier run, which keep theirs).
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct StageTimes {
    pub reconstruct_s: f64,
    pub velocity_s: f64,
    pub finetune_s: f64,
    pub predict_s: f64,
    pub report_s: f64,
}

/// The velocity stage's record.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct VelocityDone {
    pub frames: usize,
    pub particles: usize,
    /// Mean matched distance per pair, metres.
    pub mean_distance: Vec<f64>,
    /// The optimal assignment's certified relative gap, worst pair.
    pub worst_gap_ratio: f64,
    /// With `relax`: per frame, the mean over particles of max(ρ/ρ0 − 1, 0) in % of the
    /// reconstruction before it was relaxed.
    #[serde(default)]
    pub compression_before_relax_pct: Option<Vec<f64>>,
    pub seconds: f64,
}

/// The fine-tuning stage's record.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct FinetuneDone {
    pub iterations: usize,
    /// The model the prediction uses (`default`, a file, or the fine-tuned file).
    pub model: String,
    /// err_n1 / err_n2 (mean position error after one and two steps, metres, as DLF) of the
    /// network on the observed sequence, before and after.
    pub err_n1_before: f64,
    pub err_n2_before: f64,
    pub err_n1_after: f64,
    pub err_n2_after: f64,
    /// The training loss per iteration.
    pub loss: Vec<f64>,
    pub note: Option<String>,
    /// The viscosity fit, when asked.
    pub viscosity: Option<ViscosityFit>,
    pub seconds: f64,
}

/// The prediction stage's record.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct PredictDone {
    pub frames: usize,
    pub particles: usize,
    /// Particles of the last observed frame left out of the initial state because they lay
    /// inside a solid or outside the container.
    pub dropped_in_solids: usize,
    pub penetrations: usize,
    /// Penetrations per predicted frame (index 0 is frame 1).
    pub penetrations_per_frame: Vec<usize>,
    pub density_error_avg_pct: f64,
    pub density_error_max_pct: f64,
    /// Per predicted frame, the mean over particles of max(ρ/ρ0 − 1, 0), in %.
    pub density_error_per_frame_pct: Vec<f64>,
    /// Per predicted frame, kinetic + potential energy per unit mass (J/kg).
    pub energy_per_frame: Vec<f64>,
    pub ms_per_step: f64,
    pub status: String,
    /// Surface meshes written (`surface_NNNNN.obj`, one per frame), when asked.
    #[serde(default)]
    pub surface_meshes: usize,
    pub seconds: f64,
}

/// Error against the true frames.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TruthErrors {
    pub truth: String,
    /// Chamfer distance (eq. 13, m²) per prediction frame (index 0 is frame 0, the last
    /// observed frame, against its truth), for the frames the truth has.
    pub chamfer_per_frame: Vec<f64>,
    /// Mean of `chamfer_per_frame` over the predicted frames (1..).
    pub chamfer_mean: f64,
    /// The same for the reconstructed frames against their truth.
    pub reconstruction_chamfer: Vec<f64>,
}

/// `DIR/summary.json`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RunSummary {
    pub status: String,
    pub out: PathBuf,
    pub scene: String,
    pub frames_observed: usize,
    pub particles: usize,
    pub flagged_frames: Vec<FrameFlag>,
    pub stage_times_s: StageTimes,
    pub wall_s: f64,
    pub finetune: FinetuneDone,
    pub prediction: PredictDone,
    pub truth: Option<TruthErrors>,
    /// The fitted kinematic viscosity (m²/s) and its interval, with `fit_viscosity`.
    pub viscosity_estimate: Option<f64>,
    pub viscosity_interval: Option<[f64; 2]>,
    pub parameters: Vec<(String, String)>,
}

/// The stage folders, in order.
pub const STAGES: [&str; 5] = [
    "reconstruction",
    "velocity",
    "finetune",
    "prediction",
    "previews",
];

fn done_path(out: &Path, stage: &str) -> PathBuf {
    out.join(stage).join("done.json")
}

fn write_json<T: Serialize>(path: &Path, v: &T) -> Result<(), PipelineError> {
    Ok(rivulet_particles::write_json(path, v)?)
}

fn read_json<T: DeserializeOwned>(path: &Path) -> Result<T, PipelineError> {
    let text =
        std::fs::read_to_string(path).map_err(|e| file_error(path, format!("cannot read: {e}")))?;
    serde_json::from_str(&text).map_err(|e| file_error(path, format!("corrupt: {e}")))
}

/// A stage's record from an earlier run, when resuming and it finished.
fn finished<T: DeserializeOwned>(p: &Parameters, stage: &str) -> Result<Option<T>, PipelineError> {
    let path = done_path(&p.out, stage);
    if p.resume && path.is_file() {
        return read_json(&path).map(Some);
    }
    Ok(None)
}

/// A fresh, empty stage folder.
fn fresh_stage(out: &Path, stage: &str) -> Result<PathBuf, PipelineError> {
    let dir = out.join(stage);
    if dir.exists() {
        std::fs::remove_dir_all(&dir)
            .map_err(|e| file_error(&dir, format!("cannot clear: {e}")))?;
    }
    std::fs::create_dir_all(&dir).map_err(|e| file_error(&dir, format!("cannot create: {e}")))?;
    Ok(dir)
}

/// Loads the model the prediction starts from (`default`, `default-cconv`,
/// `default-energy` or a file), as `rivulet predict` does.
pub fn load_model(spec: &str) -> Result<LoadedModel, PipelineError> {
    Ok(rivulet_learn::models::load(spec)?)
}

/// The run's parameters as name/value lines (the report's table; a resumed run must match).
pub fn parameter_lines(p: &Parameters) -> Vec<(String, String)> {
    let r = &p.reconstruct;
    let frames = match &r.frames {
        rivulet_vision::sequence::FrameSource::Dir(d) => format!("frames {}", d.display()),
        rivulet_vision::sequence::FrameSource::Video(v) => format!("video {}", v.display()),
    };
    vec![
        ("input".into(), frames),
        ("scene".into(), p.scene.source.display().to_string()),
        ("camera".into(), format!("{:?}", r.camera)),
        ("radius".into(), r.recon.radius.to_string()),
        ("count".into(), format!("{:?}", r.count)),
        ("max_inflation".into(), r.recon.max_inflation.to_string()),
        ("mid_depth".into(), r.recon.mid_depth.to_string()),
        ("refine".into(), format!("{:?}", r.refine)),
        ("segment".into(), format!("{:?}", r.segment)),
        ("masks".into(), format!("{:?}", r.masks)),
        ("depth".into(), format!("{:?}", r.depth)),
        ("background".into(), format!("{:?}", r.background)),
        ("velocity".into(), format!("{:?}", p.velocity)),
        ("finetune".into(), format!("{:?}", p.finetune)),
        ("model".into(), p.predict.model.clone()),
        ("predict_frames".into(), p.predict.frames.to_string()),
        ("format".into(), p.predict.format.to_string()),
        (
            "project_boundary".into(),
            p.predict.project_boundary.to_string(),
        ),
        ("constrain".into(), p.predict.constrain.to_string()),
        ("max_speed".into(), p.predict.max_speed.to_string()),
        ("viscosity".into(), p.predict.viscosity.to_string()),
        ("surface".into(), format!("{:?}", p.predict.surface)),
        ("truth".into(), format!("{:?}", p.report.truth)),
    ]
}

fn parameters_text(p: &Parameters) -> String {
    parameter_lines(p)
        .iter()
        .map(|(k, v)| format!("{k} = {v}\n"))
        .collect()
}

/// The checks that need no long work: the model loads and suits the scene, the options
/// are sane, a resumed run has the same parameters. Frame-level checks (two frames at
/// least, a container that holds frame 0) run at the start of the reconstruction.
pub fn check(p: &Parameters) -> Result<LoadedModel, PipelineError> {
    let m = load_model(&p.predict.model)?;
    let arch = &m.net().architecture;
    if (p.scene.solver.particle_radius - arch.particle_radius).abs() > 1e-6
        || (p.reconstruct.recon.radius - arch.particle_radius).abs() > 1e-6
    {
        return Err(PipelineError::Invalid(format!(
            "{}: particle radius {} m (reconstruction {} m), but the model {} was trained for {} m",
            p.scene.source.display(),
            p.scene.solver.particle_radius,
            p.reconstruct.recon.radius,
            p.predict.model,
            arch.particle_radius
        )));
    }
    if (p.velocity.dt - arch.dt as f64).abs() > 1e-9 {
        return Err(PipelineError::Invalid(format!(
            "the frame step is {} s but the model steps {} s: give a video at {} fps",
            p.velocity.dt,
            arch.dt,
            (1.0 / arch.dt).round()
        )));
    }
    if p.predict.frames == 0 {
        return Err(PipelineError::Invalid(
            "--predict must be at least 1".into(),
        ));
    }
    if !(p.predict.viscosity.is_finite() && p.predict.viscosity >= 0.0) {
        return Err(PipelineError::Invalid(format!(
            "the viscosity must be non-negative, got {}",
            p.predict.viscosity
        )));
    }
    if p.finetune.iterations > 0
        && (p.finetune.batch_size == 0
            || !(p.finetune.learning_rate.is_finite() && p.finetune.learning_rate > 0.0))
    {
        return Err(PipelineError::Invalid(
            "fine-tuning needs a positive batch size and learning rate".into(),
        ));
    }
    if let Some(t) = &p.report.truth {
        if !t.is_dir() {
            return Err(file_error(t, "the truth folder does not exist"));
        }
    }
    if p.reconstruct.scene.is_none() || p.reconstruct.recon.bounds.is_none() {
        return Err(PipelineError::Invalid(
            "the reconstruction needs the scene and its container's bounds".into(),
        ));
    }
    let params_path = p.out.join("parameters.txt");
    let text = parameters_text(p);
    if p.resume {
        match std::fs::read_to_string(&params_path) {
            Ok(old) if old != text => {
                return Err(file_error(
                    &params_path,
                    "the earlier run had other parameters; rerun with the same ones to resume, or without --resume (and with --force) to start over",
                ))
            }
            Ok(_) => {}
            // A run stopped before it wrote its parameters finished nothing: it starts over.
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(file_error(&params_path, format!("cannot read: {e}"))),
        }
    }
    Ok(m)
}

/// The particle frames `fluid_NNNNN.*` of a folder, in order.
pub fn particle_frames(dir: &Path) -> Result<Vec<PathBuf>, PipelineError> {
    Ok(rivulet_particles::frame_files(dir)?)
}

/// The weights w_j of frames `lo..lo + w.len()` such that Σ_j w_j x_j is the derivative at
/// frame `f` of the least-squares quadratic through them (a line for two frames): the
/// window of 2·`half` + 1 frames centred on `f`, shifted to fit in `0..k`.
///
/// Needs k ≥ 2 frames; a `half` of 0 is taken as 1 (the shortest window that has a
/// derivative).
pub fn derivative_weights(f: usize, k: usize, half: usize, dt: f64) -> (usize, Vec<f64>) {
    let k = k.max(2);
    let half = half.max(1);
    // The window keeps 2·half + 1 frames where the sequence has them, shifted inwards at
    // its ends (the last frame, the prediction's start, gets a one-sided fit).
    let width = 2 * half;
    let hi = (f.saturating_sub(half) + width).min(k - 1);
    let lo = hi.saturating_sub(width);
    let ts: Vec<f64> = (lo..=hi).map(|j| (j as f64 - f as f64) * dt).collect();
    if ts.len() < 3 {
        // Two frames: the difference.
        let d = ts[1] - ts[0];
        return (lo, vec![-1.0 / d, 1.0 / d]);
    }
    // Normal equations of x(t) = a + b t + c t²: (AᵀA) [a b c]ᵀ = Aᵀ x; b's row of
    // (AᵀA)⁻¹Aᵀ gives the weights.
    let mut m = [[0.0f64; 3]; 3];
    for &t in &ts {
        let row = [1.0, t, t * t];
        for r in 0..3 {
            for c in 0..3 {
                m[r][c] += row[r] * row[c];
            }
        }
    }
    let inv = glam::DMat3::from_cols_array_2d(&m).inverse();
    let b_row = inv.row(1);
    let w = ts
        .iter()
        .map(|&t| b_row.x + b_row.y * t + b_row.z * t * t)
        .collect();
    (lo, w)
}

/// Stage 2: one particle order for the whole sequence (particle i of frame k+1 is the
/// optimal match of particle i of frame k), and velocities: with a window of 0, the
/// forward difference (x_{k+1} − x_k)/Δt of eq. 2 (the backward one for the last frame);
/// otherwise the derivative of the least-squares quadratic over the window
/// ([`derivative_weights`]).
fn velocity_stage(
    p: &Parameters,
    frames: &[Vec<[f32; 3]>],
    dir: &Path,
    progress: &mut dyn FnMut(Progress),
) -> Result<(VelocityDone, Frames, Frames), PipelineError> {
    let t0 = Instant::now();
    let k = frames.len();
    let mut ordered: Vec<Vec<[f32; 3]>> = vec![frames[0].clone()];
    let mut vel: Vec<Vec<[f32; 3]>> = Vec::with_capacity(k);
    let mut mean_distance = Vec::new();
    let mut worst_gap: f64 = 0.0;
    let opts = VelocityOptions {
        method: Method::Hungarian,
        mean: false,
        smooth: None,
        dt: p.velocity.dt,
        ..Default::default()
    };
    // The pairs are independent: solve them in parallel, in chunks (for the progress), on
    // the reconstruction's own order, then chain the assignments into one order.
    use rayon::prelude::*;
    let mut fields = Vec::with_capacity(k - 1);
    let chunk = 2 * rayon::current_num_threads().max(1);
    let mut start = 0;
    while start < k - 1 {
        let end = (start + chunk).min(k - 1);
        let part: Vec<_> = (start..end)
            .into_par_iter()
            .map(|i| infer_velocities(&frames[i], &frames[i + 1], &opts))
            .collect::<Result<_, _>>()?;
        fields.extend(part);
        progress(Progress::Step {
            done: end,
            total: k - 1,
            message: "frame pairs matched".into(),
        });
        start = end;
    }
    // order[j]: the index in the reconstruction's frame i of particle j.
    let mut order: Vec<usize> = (0..frames[0].len()).collect();
    for (i, field) in fields.iter().enumerate() {
        if let Some(a) = &field.assignment {
            mean_distance.push(a.mean_distance(&frames[i], &frames[i + 1]));
            if a.cost > 0.0 {
                worst_gap = worst_gap.max(a.gap_bound / a.cost);
            }
        }
        vel.push(order.iter().map(|&o| field.velocities[o]).collect());
        order = order.iter().map(|&o| field.targets[o]).collect();
        ordered.push(order.iter().map(|&o| frames[i + 1][o]).collect());
    }
    // The last frame: the backward difference.
    let inv = 1.0 / p.velocity.dt as f32;
    let last: Vec<[f32; 3]> = ordered[k - 2]
        .iter()
        .zip(&ordered[k - 1])
        .map(|(x, y)| [0, 1, 2].map(|d| (y[d] - x[d]) * inv))
        .collect();
    vel.push(last);
    if p.velocity.window > 0 {
        vel = (0..k)
            .map(|f| {
                let (lo, weights) = derivative_weights(f, k, p.velocity.window, p.velocity.dt);
                (0..ordered[0].len())
                    .map(|i| {
                        let mut v = [0.0f64; 3];
                        for (j, w) in weights.iter().enumerate() {
                            let x = ordered[lo + j][i];
                            for d in 0..3 {
                                v[d] += w * x[d] as f64;
                            }
                        }
                        v.map(|c| c as f32)
                    })
                    .collect()
            })
            .collect();
    }
    for f in 0..k {
        if p.velocity.mean {
            let n = vel[f].len() as f32;
            let m = [0, 1, 2].map(|d| vel[f].iter().map(|x| x[d]).sum::<f32>() / n);
            vel[f].iter_mut().for_each(|x| *x = m);
        } else if let Some(r) = p.velocity.smooth {
            vel[f] = rivulet_matching::velocity::smooth_velocities(&ordered[f], &vel[f], r);
        }
    }
    let mut compression = None;
    if p.velocity.relax {
        let b = p.scene.build_boundary()?;
        let v3 = |v: &[[f32; 3]]| -> Vec<Vec3> { v.iter().map(|p| Vec3::from(*p)).collect() };
        let relaxation = relax::Relaxation::new(
            p.scene.solver.particle_radius,
            &b.boundary.positions,
            &b.boundary.normals,
        )
        .map_err(|e| PipelineError::Invalid(format!("velocity: relaxation: {e}")))?;
        let mut before = Vec::with_capacity(k);
        for (f, x) in ordered.iter_mut().enumerate() {
            let relaxing = |e: rivulet_energy::EnergyError| {
                PipelineError::Invalid(format!("velocity: relaxing frame {f}: {e}"))
            };
            let x3 = v3(x);
            before.push(relaxation.compression(&x3).map_err(relaxing)? * 100.0);
            *x = relaxation
                .relax(&x3)
                .map_err(relaxing)?
                .into_iter()
                .map(<[f32; 3]>::from)
                .collect();
            progress(Progress::Step {
                done: f + 1,
                total: k,
                message: "frames relaxed".into(),
            });
        }
        compression = Some(before);
    }
    for (i, (x, v)) in ordered.iter().zip(&vel).enumerate() {
        let set = ParticleSet {
            positions: x.clone(),
            velocities: Some(v.clone()),
            density: None,
            viscosity: None,
        };
        rivulet_particles::formats::ply::write(&dir.join(format!("fluid_{i:05}.ply")), &set)?;
    }
    let done = VelocityDone {
        frames: k,
        particles: frames[0].len(),
        mean_distance,
        worst_gap_ratio: worst_gap,
        compression_before_relax_pct: compression,
        seconds: t0.elapsed().as_secs_f64(),
    };
    Ok((done, ordered, vel))
}

/// The observed sequence as a training record, in the scene's solids.
fn observed_record(
    scene: &Scene,
    positions: &[Vec<[f32; 3]>],
    velocities: &[Vec<[f32; 3]>],
    viscosity: f32,
    dt: f64,
) -> Result<SceneRecord, PipelineError> {
    let b = scene.build_boundary()?;
    let n = positions[0].len();
    let density = scene.fluids.first().map_or(1000.0, |f| f.density);
    Ok(SceneRecord {
        name: format!("{} (observed)", scene.name),
        fps: 1.0 / dt,
        particle_radius: scene.solver.particle_radius,
        frames: positions.len(),
        particles: n,
        positions: positions.concat(),
        velocities: velocities.concat(),
        boundary_positions: b.boundary.positions.iter().map(|p| (*p).into()).collect(),
        boundary_normals: b.boundary.normals.iter().map(|p| (*p).into()).collect(),
        rest_density: vec![density; n],
        viscosity: vec![viscosity; n],
        metadata: Default::default(),
    })
}

/// The reconstruction stage's fluid masks, as the solver viscosity fit's reference.
fn observed_masks(p: &Parameters) -> Result<viscosity::MaskMismatch, PipelineError> {
    let dir = p.out.join("reconstruction").join("masks");
    let masks = rivulet_vision::images::list_frames(&dir)?
        .iter()
        .map(|f| rivulet_vision::images::read_mask(f))
        .collect::<Result<Vec<_>, _>>()?;
    let backdrop =
        rivulet_vision::render::Backdrop::of_scene(p.reconstruct.camera.view(), &p.scene)?;
    viscosity::MaskMismatch::new(
        backdrop,
        rivulet_vision::render::SPLAT_SCALE * p.scene.solver.particle_radius,
        &masks,
    )
    .map_err(|e| file_error(&dir, e.to_string()))
}

/// Stage 3: Algorithm 1's step 12, a bounded fine-tuning on the observed sequence.
fn finetune_stage(
    p: &Parameters,
    model: &LoadedModel,
    record: &SceneRecord,
    dir: &Path,
    progress: &mut dyn FnMut(Progress),
) -> Result<FinetuneDone, PipelineError> {
    let t0 = Instant::now();
    let mut fitted = None;
    let owned;
    let mut record = record;
    let fit = match p.finetune.fit_viscosity {
        Some(ViscosityFitMethod::Solver) => {
            let params = viscosity::SolverFitParams::new(p.scene.solver.clone());
            match observed_masks(p).and_then(|score| {
                viscosity::fit_viscosity_solver(record, &score, &params, progress)
                    .map_err(|e| PipelineError::Invalid(e.to_string()))
            }) {
                Ok(fit) => Some(fit),
                Err(e) => {
                    progress(Progress::Warning(&format!(
                        "{e}; the prediction keeps viscosity {} m²/s",
                        p.predict.viscosity
                    )));
                    None
                }
            }
        }
        Some(ViscosityFitMethod::Network) => {
            let fit = viscosity::fit_viscosity_network(model.net(), record, progress);
            if fit.is_none() {
                progress(Progress::Warning(&format!(
                    "viscosity fit skipped: {} observed frames give no finite two-step error; the prediction keeps viscosity {} m²/s",
                    record.frames, p.predict.viscosity
                )));
            }
            fit
        }
        None => None,
    };
    if let Some(fit) = &fit {
        for note in &fit.notes {
            progress(Progress::Warning(&format!("viscosity fit: {note}")));
        }
    }
    if let Some(fit) = fit {
        let mut r = record.clone();
        r.viscosity
            .iter_mut()
            .for_each(|v| *v = fit.network_input as f32);
        owned = r;
        fitted = Some(fit);
        record = &owned;
    }
    let records = std::slice::from_ref(record);
    let stride = (record.frames / 10).max(1);
    let before = rivulet_cconv::eval::step_errors(model.net(), records, stride);
    let f = &p.finetune;
    let mut done = FinetuneDone {
        iterations: 0,
        model: p.predict.model.clone(),
        err_n1_before: before.err_n1,
        err_n2_before: before.err_n2,
        err_n1_after: before.err_n1,
        err_n2_after: before.err_n2,
        loss: Vec::new(),
        note: None,
        viscosity: fitted,
        seconds: 0.0,
    };
    if f.iterations == 0 {
        done.note = Some("fine-tuning off (0 iterations)".into());
        done.seconds = t0.elapsed().as_secs_f64();
        return Ok(done);
    }
    if record.frames < 3 {
        // A training sample needs a frame and the two after it.
        let msg = format!(
            "fine-tuning skipped: {} observed frames, a training sample needs 3",
            record.frames
        );
        progress(Progress::Warning(&msg));
        done.note = Some(msg);
        done.seconds = t0.elapsed().as_secs_f64();
        return Ok(done);
    }
    let config = TrainConfig {
        iterations: f.iterations,
        batch_size: f.batch_size,
        learning_rate: f.learning_rate,
        lr_milestones: Vec::new(),
        seed: f.seed,
        checkpoint_every: f.iterations,
        validate_every: 0,
        matmul_precision: f.matmul_precision,
        architecture: model.net().architecture.clone(),
        ..TrainConfig::default()
    };
    let mut state = TrainState::start(model.net().clone());
    let model_path = dir.join("model.safetensors");
    let checkpoint = rivulet_cconv::train::checkpoint_path(&model_path);
    let mut loss = Vec::new();
    let on_iteration = |pr: &rivulet_cconv::train::Progress| {
        loss.push(pr.loss);
        progress(Progress::Step {
            done: pr.iteration,
            total: f.iterations,
            message: format!("loss {:.4}", pr.loss),
        });
    };
    let save = |state: &TrainState, _: usize| {
        rivulet_cconv::train::save_checkpoint(&checkpoint, state, &config, "observed-sequence")
    };
    // An energy model is fine-tuned as it was trained, end to end through its own
    // constraint solve (as `rivulet train --method energy`); a CConv model without one.
    match model.solver() {
        Some(solver) => {
            let mut constraint = rivulet_learn::train::EnergyConstraint::new(solver.clone())
                .map_err(|e| PipelineError::Train(e.to_string()))?;
            constraint.prediction_loss_weight =
                rivulet_learn::train::trained_prediction_loss_weight(&model.info);
            rivulet_cconv::train::train_with(
                &constraint,
                save,
                &mut state,
                records,
                &[],
                &config,
                f.iterations,
                &checkpoint,
                on_iteration,
            )
        }
        None => rivulet_cconv::train::train_with(
            &rivulet_cconv::train::Unconstrained,
            save,
            &mut state,
            records,
            &[],
            &config,
            f.iterations,
            &checkpoint,
            on_iteration,
        ),
    }
    .map_err(|e| PipelineError::Train(e.to_string()))?;
    let after = rivulet_cconv::eval::step_errors(&state.net, records, stride);
    let mut info =
        rivulet_cconv::train::model_info(&config, "observed-sequence", state.iteration, &state.net);
    info.notes
        .insert("fine_tuned_from".into(), p.predict.model.clone());
    // An energy model stays one: the fine-tuned network keeps its constraint solve.
    info.method = model.info.method.clone();
    info.solver = model.info.solver.clone();
    model::save(&model_path, &state.net, &info, &[])?;
    // The checkpoint and its log only serve a resumed training; the model is the result.
    let _ = std::fs::remove_file(&checkpoint);
    let _ = std::fs::remove_file(rivulet_cconv::train::TrainLog::path(&checkpoint));
    done.iterations = state.iteration;
    done.model = model_path.display().to_string();
    done.err_n1_after = after.err_n1;
    done.err_n2_after = after.err_n2;
    done.loss = loss;
    done.seconds = t0.elapsed().as_secs_f64();
    Ok(done)
}

/// Kinetic plus potential energy per unit mass, ½|v|² − g·x, averaged over particles.
fn energy(x: &[[f32; 3]], v: &[[f32; 3]], gravity: [f32; 3]) -> f64 {
    let n = x.len().max(1) as f64;
    x.iter()
        .zip(v)
        .map(|(x, v)| {
            let ke = 0.5 * (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]) as f64;
            let pe = -(gravity[0] * x[0] + gravity[1] * x[1] + gravity[2] * x[2]) as f64;
            ke + pe
        })
        .sum::<f64>()
        / n
}

/// Stage 4: the prediction from the last observed frame, through `rivulet_learn::predict`.
fn predict_stage(
    p: &Parameters,
    model_spec: &str,
    x: &[[f32; 3]],
    v: &[[f32; 3]],
    dir: &Path,
    progress: &mut dyn FnMut(Progress),
) -> Result<PredictDone, PipelineError> {
    use rivulet_learn::predict::{PredictOptions, Prediction};
    let t0 = Instant::now();
    // Reconstructed particles can lie in an obstacle that the silhouette overlaps; the
    // prediction refuses such a state, so they are left out and reported.
    let solids = p.scene.build_boundary()?;
    let keep: Vec<usize> = (0..x.len())
        .filter(|&i| solids.count_penetrations(&[Vec3::from(x[i])]) == 0)
        .collect();
    let dropped = x.len() - keep.len();
    if dropped > 0 {
        progress(Progress::Warning(&format!(
            "{dropped} of {} particles of the last observed frame lie inside a solid or outside the container; left out of the prediction",
            x.len()
        )));
    }
    if keep.is_empty() {
        return Err(PipelineError::Invalid(
            "every particle of the last observed frame lies in a solid".into(),
        ));
    }
    let init = ParticleSet {
        positions: keep.iter().map(|&i| x[i]).collect(),
        velocities: Some(keep.iter().map(|&i| v[i]).collect()),
        density: None,
        viscosity: Some(vec![p.predict.viscosity; keep.len()]),
    };
    let init_path = p.out.join("finetune").join("initial_state.ply");
    rivulet_particles::formats::ply::write(&init_path, &init)?;
    // An energy model runs its own constraint solve after every step, unless `constrain`
    // is off (then the network alone); `constrain` adds the solve after a CConv model.
    let model = load_model(model_spec)?;
    let prediction = Prediction::prepare(
        PredictOptions {
            model: model_spec.to_string(),
            init: Some(init_path),
            frames: p.predict.frames,
            project_boundary: p.predict.project_boundary,
            constrain: p.predict.constrain && model.solver().is_none(),
            method: None,
            constraint_config: None,
            max_speed: p.predict.max_speed,
            network_only: !p.predict.constrain,
        },
        &p.scene,
    )?;
    let total = p.predict.frames;
    let summary = prediction.run(dir, p.predict.format, |k, pen| {
        progress(Progress::Step {
            done: k,
            total,
            message: format!("{pen} penetrations"),
        })
    });
    let status = match &summary {
        Ok(_) => "ok".to_string(),
        Err(e) => e.to_string(),
    };
    let summary = match summary {
        Ok(s) => Some(s),
        Err(rivulet_learn::LearnError::Stopped { .. }) => {
            progress(Progress::Warning(&format!("prediction: {status}")));
            None
        }
        Err(e) => return Err(e.into()),
    };
    // Per-frame measures from the written frames.
    let frames = particle_frames(dir)?;
    let gravity = model.net().architecture.gravity;
    let probe = rivulet_cconv::eval::DensityProbe::new(
        &solids
            .boundary
            .positions
            .iter()
            .map(|p| (*p).into())
            .collect::<Vec<_>>(),
        p.scene.solver.particle_radius,
    );
    let mut pen = Vec::new();
    let mut dens = Vec::new();
    let mut en = Vec::new();
    for f in frames.iter().skip(1) {
        let s = rivulet_particles::read_particles(f)?;
        let pts: Vec<Vec3> = s.positions.iter().map(|q| Vec3::from(*q)).collect();
        pen.push(solids.count_penetrations(&pts));
        // As `rivulet eval`'s density error: the mean of max(ρ/ρ0 − 1, 0), in %.
        let ratios = probe.ratios(&s.positions);
        dens.push(
            ratios
                .iter()
                .map(|r| (*r as f64 - 1.0).max(0.0) * 100.0)
                .sum::<f64>()
                / ratios.len().max(1) as f64,
        );
        en.push(energy(
            &s.positions,
            s.velocities.as_deref().unwrap_or(&[]),
            gravity,
        ));
    }
    let (avg, max, ms, n) = summary.as_ref().map_or(
        (
            dens.iter().sum::<f64>() / dens.len().max(1) as f64,
            0.0,
            0.0,
            keep.len(),
        ),
        |s| {
            (
                s.density_error_avg_pct,
                s.density_error_max_pct,
                s.ms_per_step,
                s.particles,
            )
        },
    );
    let surface_meshes = match &p.predict.surface {
        Some(opts) => write_surfaces(&frames, p.scene.solver.particle_radius, opts, progress)?,
        None => 0,
    };
    Ok(PredictDone {
        frames: frames.len().saturating_sub(1),
        particles: n,
        dropped_in_solids: dropped,
        penetrations: pen.iter().sum(),
        penetrations_per_frame: pen,
        density_error_avg_pct: avg,
        density_error_max_pct: max,
        density_error_per_frame_pct: dens,
        energy_per_frame: en,
        ms_per_step: ms,
        status,
        surface_meshes,
        seconds: t0.elapsed().as_secs_f64(),
    })
}

/// A surface mesh `surface_NNNNN.obj` beside every frame `fluid_NNNNN.*`, meshed in parallel
/// (one frame per thread), each written atomically. Returns how many were written.
fn write_surfaces(
    frames: &[PathBuf],
    r: f32,
    opts: &rivulet_geometry::SurfaceOptions,
    progress: &mut dyn FnMut(Progress),
) -> Result<usize, PipelineError> {
    use rayon::prelude::*;
    let chunk = rayon::current_num_threads().max(1) * 2;
    for (c, group) in frames.chunks(chunk).enumerate() {
        group
            .par_iter()
            .try_for_each(|f| -> Result<(), PipelineError> {
                let set = rivulet_particles::read_particles(f)?;
                let mesh = rivulet_geometry::surface_mesh(&set.positions, r, opts)
                    .map_err(|e| file_error(f, e.to_string()))?;
                let name = f.file_name().unwrap_or_default().to_string_lossy();
                let stem = name.split('.').next().unwrap_or_default();
                let out = f.with_file_name(format!("{}.obj", stem.replacen("fluid", "surface", 1)));
                let text = mesh.to_obj();
                rivulet_particles::atomic_write(&out, |w| w.write_all(text.as_bytes()))
                    .map_err(|e| file_error(&out, format!("cannot write: {e}")))
            })?;
        progress(Progress::Step {
            done: (c * chunk + group.len()).min(frames.len()),
            total: frames.len(),
            message: "surface meshes".into(),
        });
    }
    Ok(frames.len())
}

fn read_frames(paths: &[PathBuf]) -> Result<Vec<Vec<[f32; 3]>>, PipelineError> {
    use rayon::prelude::*;
    paths
        .par_iter()
        .map(|p| Ok(rivulet_particles::read_particles(p)?.positions))
        .collect()
}

fn read_states(paths: &[PathBuf]) -> Result<(Frames, Frames), PipelineError> {
    let mut xs = Vec::new();
    let mut vs = Vec::new();
    for p in paths {
        let s = rivulet_particles::read_particles(p)?;
        vs.push(
            s.velocities
                .ok_or_else(|| file_error(p, "no velocities (an interrupted velocity stage?)"))?,
        );
        xs.push(s.positions);
    }
    Ok((xs, vs))
}

/// Error against the truth: Chamfer distance (eq. 13) per frame; the prediction has no
/// particle identity with the truth (it comes from a reconstruction), so no per-particle
/// error exists.
fn truth_errors(
    truth: &Path,
    observed: usize,
    reconstruction: &[PathBuf],
    prediction: &[PathBuf],
) -> Result<TruthErrors, PipelineError> {
    use rayon::prelude::*;
    let truth_frames = particle_frames(truth)?;
    if truth_frames.is_empty() {
        return Err(file_error(truth, "no fluid_NNNNN frames"));
    }
    let cd = |a: &Path, b: &Path| -> Result<f64, PipelineError> {
        let x: Vec<Vec3> = rivulet_particles::read_particles(a)?
            .positions
            .iter()
            .map(|q| Vec3::from(*q))
            .collect();
        let y: Vec<Vec3> = rivulet_particles::read_particles(b)?
            .positions
            .iter()
            .map(|q| Vec3::from(*q))
            .collect();
        Ok(rivulet_vision::metrics::chamfer(&x, &y))
    };
    let recon: Vec<f64> = reconstruction
        .par_iter()
        .enumerate()
        .filter(|(k, _)| *k < truth_frames.len())
        .map(|(k, p)| cd(p, &truth_frames[k]))
        .collect::<Result<_, _>>()?;
    let pred: Vec<f64> = prediction
        .par_iter()
        .enumerate()
        .filter(|(j, _)| observed - 1 + j < truth_frames.len())
        .map(|(j, p)| cd(p, &truth_frames[observed - 1 + j]))
        .collect::<Result<_, _>>()?;
    let mean = if pred.len() > 1 {
        pred[1..].iter().sum::<f64>() / (pred.len() - 1) as f64
    } else {
        f64::NAN
    };
    Ok(TruthErrors {
        truth: truth.display().to_string(),
        chamfer_per_frame: pred,
        chamfer_mean: mean,
        reconstruction_chamfer: recon,
    })
}

/// Algorithm 1: see the crate documentation. `out` must exist (a fresh folder, or an
/// earlier run's with `resume`).
pub fn run_pipeline(
    p: &Parameters,
    progress: &mut dyn FnMut(Progress),
) -> Result<RunSummary, PipelineError> {
    let started = Instant::now();
    let model = check(p)?;
    std::fs::create_dir_all(&p.out)
        .map_err(|e| file_error(&p.out, format!("cannot create: {e}")))?;
    let params_path = p.out.join("parameters.txt");
    let text = parameters_text(p);
    rivulet_particles::atomic_write(&params_path, |w| w.write_all(text.as_bytes()))
        .map_err(|e| file_error(&params_path, format!("cannot write: {e}")))?;
    let summary_path = p.out.join("summary.json");
    if !summary_path.exists() {
        // Marks the folder as a rivulet run from the start (for --force and --resume).
        rivulet_particles::atomic_write(&summary_path, |w| {
            w.write_all(b"{\"status\": \"running\"}\n")
        })
        .map_err(|e| file_error(&summary_path, format!("cannot write: {e}")))?;
    }
    // Once a stage is redone, every later stage is too.
    let mut redo = false;

    // 1. Reconstruction.
    let recon_dir = p.out.join("reconstruction");
    let recon: rivulet_vision::sequence::SequenceSummary = match finished(p, "reconstruction")? {
        Some(s) => {
            progress(Progress::Resumed("reconstruction"));
            s
        }
        None => {
            redo = true;
            progress(Progress::Stage("reconstruction"));
            // A resumed run continues the reconstruction after its last finished frame.
            let mut params = p.reconstruct.clone();
            params.resume = p.resume;
            let dir = if p.resume {
                std::fs::create_dir_all(&recon_dir)
                    .map_err(|e| file_error(&recon_dir, format!("cannot create: {e}")))?;
                recon_dir.clone()
            } else {
                fresh_stage(&p.out, "reconstruction")?
            };
            let mut total = 0;
            let s = reconstruct_sequence(&params, &dir, |e| match e {
                rivulet_vision::sequence::Event::Start { frames } => total = frames,
                rivulet_vision::sequence::Event::Frame { frame } => progress(Progress::Step {
                    done: frame + 1,
                    total,
                    message: "frames reconstructed".into(),
                }),
                rivulet_vision::sequence::Event::Warning(w) => progress(Progress::Warning(w)),
            })?;
            write_json(&done_path(&p.out, "reconstruction"), &s)?;
            s
        }
    };
    let recon_frames = particle_frames(&recon_dir)?;
    if recon_frames.len() < 2 {
        return Err(file_error(
            &recon_dir,
            format!(
                "{} reconstructed frame(s); velocities need two",
                recon_frames.len()
            ),
        ));
    }

    // 2. Velocities.
    let vel_dir = p.out.join("velocity");
    let (vdone, xs, vs): (VelocityDone, _, _) = match (!redo)
        .then(|| finished::<VelocityDone>(p, "velocity"))
        .transpose()?
        .flatten()
    {
        Some(d) => {
            progress(Progress::Resumed("velocity"));
            let (xs, vs) = read_states(&particle_frames(&vel_dir)?)?;
            (d, xs, vs)
        }
        None => {
            redo = true;
            progress(Progress::Stage("velocity"));
            let dir = fresh_stage(&p.out, "velocity")?;
            let frames = read_frames(&recon_frames)?;
            let (d, xs, vs) = velocity_stage(p, &frames, &dir, progress)?;
            write_json(&done_path(&p.out, "velocity"), &d)?;
            (d, xs, vs)
        }
    };

    // 3. Fine-tuning.
    let fdone: FinetuneDone = match (!redo)
        .then(|| finished::<FinetuneDone>(p, "finetune"))
        .transpose()?
        .flatten()
    {
        Some(d) => {
            progress(Progress::Resumed("finetune"));
            d
        }
        None => {
            redo = true;
            progress(Progress::Stage("finetune"));
            let dir = fresh_stage(&p.out, "finetune")?;
            let record = observed_record(&p.scene, &xs, &vs, p.predict.viscosity, p.velocity.dt)?;
            let d = finetune_stage(p, &model, &record, &dir, progress)?;
            write_json(&done_path(&p.out, "finetune"), &d)?;
            d
        }
    };

    // 4. Prediction.
    let pred_dir = p.out.join("prediction");
    let pdone: PredictDone = match (!redo)
        .then(|| finished::<PredictDone>(p, "prediction"))
        .transpose()?
        .flatten()
    {
        Some(d) => {
            progress(Progress::Resumed("prediction"));
            d
        }
        None => {
            progress(Progress::Stage("prediction"));
            let dir = fresh_stage(&p.out, "prediction")?;
            let last = xs.len() - 1;
            let mut pp = p.clone();
            if let Some(v) = &fdone.viscosity {
                pp.predict.viscosity = v.network_input as f32;
            }
            let d = predict_stage(&pp, &fdone.model, &xs[last], &vs[last], &dir, progress)?;
            write_json(&done_path(&p.out, "prediction"), &d)?;
            d
        }
    };

    // 5. Truth, report, summary (always redone: cheap).
    progress(Progress::Stage("report"));
    let t = Instant::now();
    let truth = match &p.report.truth {
        Some(t) => Some(truth_errors(
            t,
            recon_frames.len(),
            &recon_frames,
            &particle_frames(&pred_dir)?,
        )?),
        None => None,
    };
    let previews = report::previews(p, &recon, progress)?;
    let times = StageTimes {
        reconstruct_s: recon.wall_s,
        velocity_s: vdone.seconds,
        finetune_s: fdone.seconds,
        predict_s: pdone.seconds,
        report_s: t.elapsed().as_secs_f64(),
    };
    let viscosity = fdone.viscosity.clone();
    let summary = RunSummary {
        status: pdone.status.clone(),
        out: p.out.clone(),
        scene: p.scene.name.clone(),
        frames_observed: vdone.frames,
        particles: vdone.particles,
        flagged_frames: recon.flagged.clone(),
        stage_times_s: times,
        wall_s: started.elapsed().as_secs_f64(),
        finetune: fdone,
        prediction: pdone,
        truth,
        viscosity_estimate: viscosity.as_ref().map(|v| v.viscosity_estimate),
        viscosity_interval: viscosity.as_ref().map(|v| v.viscosity_interval),
        parameters: parameter_lines(p),
    };
    report::write_html(&p.out.join("report.html"), &summary, &previews)?;
    write_json(&summary_path, &summary)?;
    Ok(summary)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn derivative_weights_are_exact_for_quadratics() {
        // x(t) = 0.3 + 1.7 t − 4.905 t² (free fall): x'(t) = 1.7 − 9.81 t, at every frame
        // of an 8-frame sequence, windows clipped at both ends.
        let dt = 0.02;
        let x = |j: usize| {
            let t = j as f64 * dt;
            0.3 + 1.7 * t - 4.905 * t * t
        };
        for half in [1, 2, 3] {
            for f in 0..8 {
                let (lo, w) = derivative_weights(f, 8, half, dt);
                let v: f64 = w.iter().enumerate().map(|(j, w)| w * x(lo + j)).sum();
                let exact = 1.7 - 9.81 * f as f64 * dt;
                assert!(
                    (v - exact).abs() < 1e-9,
                    "half {half} frame {f}: {v} vs {exact}"
                );
            }
        }
        // Two frames: the plain difference Δx/Δt.
        let (lo, w) = derivative_weights(1, 2, 3, dt);
        assert_eq!(lo, 0);
        assert!((w[0] + 1.0 / dt).abs() < 1e-12 && (w[1] - 1.0 / dt).abs() < 1e-12);
    }
}
