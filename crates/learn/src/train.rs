//! `rivulet train`: the CConv network trained alone (`--method cconv`, DLF's training) or end
//! to end with the energy solver's constraint solve after each network step
//! (`--method energy`: the loss taken after the solve, the paper's §3.3 and Algorithm 2).
//! Both run `rivulet_cconv::train::train_with`, the same loop over the same samples; only
//! the [`StepConstraint`] differs.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use glam::{Mat3, Vec3};
use rivulet_cconv::data::{load_split, DataError, Split};
use rivulet_cconv::model::{self, ModelError, ModelInfo};
use rivulet_cconv::train::{
    self, checkpoint_path, ConstraintGradients, Progress, StepConstraint, StepContext, TrainConfig,
    TrainError, TrainLog, TrainState, Unconstrained,
};
use rivulet_energy::{CgStats, EnergyError, Linearization, Solver, SolverConfig};
use serde::{Deserialize, Serialize};

/// The model metadata's method of an end-to-end trained model.
pub const ENERGY_METHOD: &str = "energy";

/// `--method`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum TrainMethod {
    /// The network alone (DLF).
    Cconv,
    /// The network followed by the constraint solve, trained end to end.
    Energy,
}

/// Why a training run was refused or stopped.
#[derive(Debug, thiserror::Error)]
pub enum TrainRunError {
    #[error(transparent)]
    Train(#[from] TrainError),
    #[error(transparent)]
    Data(#[from] DataError),
    #[error(transparent)]
    Model(#[from] ModelError),
    #[error("{}: {message}", path.display())]
    File { path: PathBuf, message: String },
    #[error("{0}")]
    Invalid(String),
}

fn file_error(path: &Path, message: impl std::fmt::Display) -> TrainRunError {
    TrainRunError::File {
        path: path.to_path_buf(),
        message: message.to_string(),
    }
}

/// The constraint solve after each network step of a training sample, with its VJP by
/// implicit differentiation of the projection at the solve's end state
/// ([`Linearization::vjp`]: the projector I − Jᵀ(J Jᵀ)⁻¹J onto the tangent space of the
/// active density and wall constraints, by conjugate gradients on matrix-free J·v, Jᵀ·λ).
///
/// Why this and not the alternatives: unrolling reverse mode through the Jacobi iterations
/// needs the derivative of every λ_i and of the spiky directions (a second hand-written
/// backward of the whole solve), and the straight-through identity ignores the constraints.
/// What it neglects is in rivulet-energy's `linear` module: curvature × multiplier, the
/// oblique (spiky) directions of PBF's Jacobi step, the overshoot of constraints into the
/// interior, unconverged solves and active-set changes. Its measured error against central
/// differences of the actual solve (a 245-particle block 10 % compressed, pressed on a
/// floor): 0.76 relative for the Jacobi solve, 0.41 for the global step, against 0.90 and
/// 0.46 for the straight-through identity; so it is a better, not an exact, gradient.
///
/// A network with a confidence output gives the solve its confidences a_i (the metric
/// of the projection), and the backward returns ∂L/∂a as well
/// ([`Linearization::vjp_with_confidence`]); otherwise they are uniform (a_i = 1), and the
/// straight-through gradient has none. The solve runs in the record's own frame (the
/// constraints do not depend on the sample's rotation about y), so each scene's solver
/// (its boundary volumes and cell list) is built once.
pub struct EnergyConstraint {
    pub config: SolverConfig,
    /// The VJP of the solve used in training.
    pub gradient: SolveGradient,
    /// β of [`StepConstraint::prediction_loss_weight`].
    pub prediction_loss_weight: f32,
    /// Conjugate-gradient limits of the VJP.
    pub cg_iterations: u32,
    pub cg_tolerance: f64,
    solvers: Mutex<HashMap<usize, Arc<Solver>>>,
    /// Totals over the run, for the log: solves, their iterations, unconverged solves, CG
    /// iterations.
    stats: Mutex<SolveTotals>,
}

/// Sums over a training run's constraint solves (the validation's included).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct SolveTotals {
    pub solves: u64,
    pub iterations: u64,
    pub unconverged: u64,
    pub cg_iterations: u64,
    /// VJPs whose CG stopped above its tolerance (their gradient is less accurate).
    pub cg_unconverged: u64,
    /// VJPs whose product was not finite, replaced by the straight-through gradient.
    pub straight_through: u64,
}

/// The forward's record for the VJP.
pub struct EnergyTape {
    linearization: Linearization,
    rotation: Mat3,
    confidence: Option<Vec<f32>>,
}

impl EnergyConstraint {
    pub fn new(config: SolverConfig) -> Result<Self, EnergyError> {
        config.validate()?;
        Ok(Self {
            config,
            gradient: SolveGradient::Implicit,
            prediction_loss_weight: 0.0,
            cg_iterations: 100,
            cg_tolerance: 1e-4,
            solvers: Mutex::new(HashMap::new()),
            stats: Mutex::new(SolveTotals::default()),
        })
    }

    pub fn totals(&self) -> SolveTotals {
        *self.stats.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn solver(&self, ctx: &StepContext) -> Result<Arc<Solver>, EnergyError> {
        let mut cache = self.solvers.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(s) = cache.get(&ctx.scene) {
            return Ok(s.clone());
        }
        let v3 = |p: &[[f32; 3]]| p.iter().map(|p| Vec3::from(*p)).collect::<Vec<_>>();
        let s = Arc::new(Solver::new(
            self.config.clone(),
            &v3(&ctx.record.boundary_positions),
            &v3(&ctx.record.boundary_normals),
        )?);
        cache.insert(ctx.scene, s.clone());
        Ok(s)
    }
}

fn constraint_error(e: EnergyError) -> TrainError {
    TrainError::Constraint(e.to_string())
}

impl StepConstraint for EnergyConstraint {
    type Tape = EnergyTape;

    fn forward(
        &self,
        ctx: &StepContext,
        x: &[[f32; 3]],
        predicted: Vec<[f32; 3]>,
        confidence: Option<&[f32]>,
    ) -> Result<(Vec<[f32; 3]>, EnergyTape), TrainError> {
        let solver = self.solver(ctx).map_err(constraint_error)?;
        let back = ctx.rotation.transpose();
        let xs: Vec<Vec3> = x.iter().map(|p| back * Vec3::from(*p)).collect();
        let start: Vec<Vec3> = predicted.iter().map(|p| back * Vec3::from(*p)).collect();
        // Ŷ = x' − x, SolveDynamics from Ŷ, x* = x + Y* (eq. 10).
        let y_hat: Vec<Vec3> = start.iter().zip(&xs).map(|(p, x)| *p - *x).collect();
        let sol = solver
            .solve_dynamics(&xs, &y_hat, confidence)
            .map_err(constraint_error)?;
        let end: Vec<Vec3> = xs.iter().zip(&sol.y).map(|(x, y)| *x + *y).collect();
        let linearization = solver
            .linearize(&xs, &start, &end)
            .map_err(constraint_error)?;
        {
            let mut t = self.stats.lock().unwrap_or_else(|e| e.into_inner());
            t.solves += 1;
            t.iterations += sol.iterations as u64;
            t.unconverged += u64::from(!sol.converged);
        }
        let out = end.iter().map(|p| (ctx.rotation * *p).into()).collect();
        Ok((
            out,
            EnergyTape {
                linearization,
                rotation: ctx.rotation,
                confidence: confidence.map(<[f32]>::to_vec),
            },
        ))
    }

    fn backward(&self, tape: &EnergyTape, grad: Vec<[f32; 3]>) -> ConstraintGradients {
        if self.gradient == SolveGradient::StraightThrough {
            return grad.into();
        }
        let back = tape.rotation.transpose();
        let g: Vec<Vec3> = grad.iter().map(|g| back * Vec3::from(*g)).collect();
        let (u, grad_confidence, cg): (Vec<Vec3>, Option<Vec<f32>>, CgStats) =
            match &tape.confidence {
                None => {
                    let (u, cg) = tape
                        .linearization
                        .vjp(&g, self.cg_iterations, self.cg_tolerance);
                    (u, None, cg)
                }
                Some(a) => {
                    let (u, ga, cg) = tape.linearization.vjp_with_confidence(
                        &g,
                        a,
                        self.cg_iterations,
                        self.cg_tolerance,
                    );
                    (u, Some(ga), cg)
                }
            };
        {
            let mut t = self.stats.lock().unwrap_or_else(|e| e.into_inner());
            t.cg_iterations += cg.iterations as u64;
            t.cg_unconverged += u64::from(cg.unconverged);
            t.straight_through += u64::from(cg.straight_through);
        }
        ConstraintGradients {
            positions: u.iter().map(|u| (tape.rotation * *u).into()).collect(),
            confidence: grad_confidence,
        }
    }

    fn prediction_loss_weight(&self) -> f32 {
        self.prediction_loss_weight
    }
}

/// The gradient of the loss through the constraint solve in `--method energy` training.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SolveGradient {
    /// Implicit differentiation of the projection onto the active constraints
    /// ([`Linearization::vjp`]).
    #[default]
    Implicit,
    /// The identity: the network is trained as if its prediction were the solved state,
    /// while the rollout's second step still starts from the solved state.
    StraightThrough,
}

impl SolveGradient {
    pub fn name(self) -> &'static str {
        match self {
            SolveGradient::Implicit => "implicit",
            SolveGradient::StraightThrough => "straight_through",
        }
    }
}

/// The energy training of one run: the solve, the gradient taken through it, and the
/// weight β of the loss of the network's prediction before the solve.
#[derive(Clone, Debug, PartialEq)]
pub struct EnergyTraining {
    pub solver: SolverConfig,
    pub gradient: SolveGradient,
    pub prediction_loss_weight: f32,
}

/// A training configuration file: [`TrainConfig`]'s keys plus, for `--method energy`, a
/// `[solver]` table with rivulet-energy's [`SolverConfig`] fields (missing ones take their
/// defaults), a top-level `solve_gradient = "implicit" | "straight_through"` (default
/// implicit) and `prediction_loss_weight = β` (0 to 100, default 0: the loss after the
/// solve alone).
#[derive(Clone, Debug, PartialEq)]
pub struct TrainFile {
    pub train: TrainConfig,
    pub solver: Option<SolverConfig>,
    pub solve_gradient: SolveGradient,
    pub prediction_loss_weight: f32,
}

impl TrainFile {
    /// Reads and validates `path`; the error names the file and the field.
    pub fn load(path: &Path) -> Result<Self, TrainRunError> {
        let text = std::fs::read_to_string(path).map_err(|e| file_error(path, e))?;
        Self::parse(&text).map_err(|m| file_error(path, m))
    }

    pub fn parse(text: &str) -> Result<Self, String> {
        let mut table: toml::Table = toml::from_str(text).map_err(|e| e.to_string())?;
        let solver = match table.remove("solver") {
            None => None,
            Some(v) => {
                let c: SolverConfig = v.try_into().map_err(|e| format!("[solver]: {e}"))?;
                c.validate().map_err(|e| format!("[solver]: {e}"))?;
                Some(c)
            }
        };
        let solve_gradient = match table.remove("solve_gradient") {
            None => SolveGradient::default(),
            Some(v) => v.try_into().map_err(|e| format!("solve_gradient: {e}"))?,
        };
        let prediction_loss_weight = match table.remove("prediction_loss_weight") {
            None => 0.0,
            Some(v) => {
                let b = v
                    .as_float()
                    .or_else(|| v.as_integer().map(|i| i as f64))
                    .ok_or_else(|| format!("prediction_loss_weight: {v} is not a number"))?;
                if !(0.0..=100.0).contains(&b) {
                    return Err(format!("prediction_loss_weight: {b} is not in 0 to 100"));
                }
                b as f32
            }
        };
        let train: TrainConfig = table.try_into().map_err(|e| e.to_string())?;
        train.validate().map_err(|e| e.to_string())?;
        Ok(Self {
            train,
            solver,
            solve_gradient,
            prediction_loss_weight,
        })
    }
}

/// What `rivulet train` does.
pub struct TrainJob {
    pub data: PathBuf,
    pub out: PathBuf,
    pub config: Option<PathBuf>,
    pub resume: bool,
    pub force: bool,
    pub stop_after: Option<usize>,
    pub method: TrainMethod,
    /// Start the weights from this model or checkpoint (fresh Adam).
    pub init: Option<PathBuf>,
}

/// What a training run tells its caller.
pub enum TrainEvent<'a> {
    Note(String),
    /// Training starts at `from` of `iterations`.
    Started {
        from: usize,
        iterations: usize,
    },
    Iteration(&'a Progress<'a>),
}

/// How a run ended.
pub struct TrainOutcome {
    /// The model file written (none when stopped early: resume the checkpoint).
    pub model: Option<PathBuf>,
    pub iteration: usize,
    pub iterations: usize,
    pub parameters: usize,
    pub solve: Option<SolveTotals>,
}

/// The weights of a model or checkpoint file, for `--init`: the architecture must be the
/// configuration's (the weights' layout); the other training settings may differ (a
/// fine-tune from another run), and the file's iteration count is recorded in the notes.
fn init_weights(
    path: &Path,
    config: &TrainConfig,
) -> Result<(rivulet_cconv::CConvNet, ModelInfo), TrainRunError> {
    let bytes = std::fs::read(path).map_err(|e| file_error(path, e))?;
    // A checkpoint carries the Adam moments as extra tensors; a model file does not.
    let m = model::decode_weights(&bytes, path)?;
    // A network without a confidence output starts a run that learns one: the new
    // channel begins at a_i = 1, so the start is the given model's prediction.
    let widen = config.architecture.confidence_output && !m.info.architecture.confidence_output;
    let net = if widen {
        m.net.with_confidence_output()
    } else {
        m.net
    };
    if net.architecture != config.architecture {
        return Err(file_error(
            path,
            format!(
                "--init: the model's architecture differs from the training configuration's \
                 ({:?} against {:?})",
                m.info.architecture, config.architecture
            ),
        ));
    }
    Ok((net, m.info))
}

/// The `notes` key of the gradient an energy model was trained with (absent: implicit,
/// the only one before the straight-through option).
pub const SOLVE_GRADIENT_NOTE: &str = "solve_gradient";

/// The `notes` key of β, when not 0.
pub const PREDICTION_LOSS_NOTE: &str = "prediction_loss_weight";

/// The β an energy model was trained with (its [`PREDICTION_LOSS_NOTE`]; 0 without one), so
/// that a fine-tune continues with the loss it was trained on.
pub fn trained_prediction_loss_weight(info: &ModelInfo) -> f32 {
    info.notes
        .get(PREDICTION_LOSS_NOTE)
        .and_then(|b| b.parse().ok())
        .unwrap_or(0.0)
}

fn energy_info(
    info: &mut ModelInfo,
    method: TrainMethod,
    energy: &Option<EnergyTraining>,
    init: &Option<String>,
) {
    if let (TrainMethod::Energy, Some(e)) = (method, energy) {
        info.method = ENERGY_METHOD.into();
        info.solver = serde_json::to_value(&e.solver).ok();
        if e.gradient != SolveGradient::Implicit {
            info.notes
                .insert(SOLVE_GRADIENT_NOTE.into(), e.gradient.name().into());
        }
        if e.prediction_loss_weight != 0.0 {
            info.notes.insert(
                PREDICTION_LOSS_NOTE.into(),
                e.prediction_loss_weight.to_string(),
            );
        }
    }
    if let Some(note) = init {
        info.notes.insert("init".into(), note.clone());
    }
}

/// The method, solver, solve gradient and prediction loss weight of a model's metadata, as
/// one description (a resumed run must match its checkpoint's).
fn energy_settings(info: &ModelInfo) -> String {
    format!(
        "method `{}`, solver {}, solve gradient {}, prediction loss weight {}",
        info.method,
        info.solver
            .as_ref()
            .map_or("none".into(), |s| s.to_string()),
        info.notes
            .get(SOLVE_GRADIENT_NOTE)
            .map_or("implicit", |s| s),
        info.notes.get(PREDICTION_LOSS_NOTE).map_or("0", |s| s)
    )
}

/// Runs `rivulet train`.
pub fn run_training(
    job: &TrainJob,
    mut events: impl FnMut(TrainEvent),
) -> Result<TrainOutcome, TrainRunError> {
    let file = match &job.config {
        Some(p) => TrainFile::load(p)?,
        None => TrainFile {
            train: TrainConfig::default(),
            solver: None,
            solve_gradient: SolveGradient::default(),
            prediction_loss_weight: 0.0,
        },
    };
    let config = file.train;
    let energy_training = match job.method {
        // The same file serves both methods of an ablation: plain CConv ignores [solver].
        TrainMethod::Cconv => None,
        TrainMethod::Energy => Some(EnergyTraining {
            solver: file.solver.unwrap_or_default(),
            gradient: file.solve_gradient,
            prediction_loss_weight: file.prediction_loss_weight,
        }),
    };
    if let Some(s) = energy_training.as_ref().map(|e| &e.solver) {
        if (s.particle_radius - config.architecture.particle_radius).abs() > 1e-6 {
            return Err(TrainRunError::Invalid(format!(
                "[solver] particle_radius {} m differs from the architecture's {} m",
                s.particle_radius, config.architecture.particle_radius
            )));
        }
    }
    // One training per model file: a second `train` (or a `--resume`) of the same model
    // is refused while this one runs.
    if let Some(dir) = job.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| file_error(dir, format!("cannot create: {e}")))?;
    }
    let started_before = rivulet_particles::OutputLock::file_lock_path(&job.out).is_file();
    let _lock = rivulet_particles::OutputLock::for_file(&job.out)
        .map_err(|e| TrainRunError::Invalid(e.to_string()))?;
    let ckpt = checkpoint_path(&job.out);
    // A run killed before its first checkpoint left only its lock file: --resume starts it
    // over, as the uninterrupted run would have started.
    let resume = if job.resume && started_before && !ckpt.exists() && !job.out.exists() {
        events(TrainEvent::Note(format!(
            "{}: no checkpoint yet (the earlier run stopped before its first); starting from iteration 0",
            ckpt.display()
        )));
        false
    } else {
        job.resume
    };
    if !resume && !job.force && (job.out.exists() || ckpt.exists()) {
        return Err(file_error(
            &job.out,
            "a model or checkpoint exists; pass --resume to continue it or --force to start over",
        ));
    }
    let t0 = std::time::Instant::now();
    let train_set = load_split(&job.data, Split::Train)?;
    if let Some(note) = &train_set.note {
        events(TrainEvent::Note(note.clone()));
    }
    let val_set = match load_split(&job.data, Split::Validation) {
        Ok(v) => v.records,
        Err(e) => {
            events(TrainEvent::Note(format!(
                "no validation scenes ({e}); training without validation"
            )));
            Vec::new()
        }
    };
    let particles: usize = train_set.records.iter().map(|r| r.particles).sum();
    events(TrainEvent::Note(format!(
        "loaded {} training scenes ({} particles on average) and {} validation scenes in {:.1} s",
        train_set.records.len(),
        particles / train_set.records.len().max(1),
        val_set.len(),
        t0.elapsed().as_secs_f64()
    )));
    let hash = train_set.dataset_hash.clone();
    let mut init = None;
    let mut state = if resume {
        let s = train::load_checkpoint(&ckpt, &config, &hash)?;
        // The checkpoint's method and solver must be this run's too (its metadata: the
        // tensors were read and checked by load_checkpoint).
        let bytes = std::fs::read(&ckpt).map_err(|e| file_error(&ckpt, e))?;
        let info = model::read_info(&bytes, &ckpt)?;
        let mut expected = ModelInfo::default();
        energy_info(&mut expected, job.method, &energy_training, &None);
        if energy_settings(&info) != energy_settings(&expected) {
            return Err(file_error(
                &ckpt,
                format!(
                    "the checkpoint was trained with {}, this run asks for {}; rerun with \
                     the same --method and --config",
                    energy_settings(&info),
                    energy_settings(&expected)
                ),
            ));
        }
        if let Some(i) = info.notes.get("init") {
            init = Some(i.clone());
        }
        events(TrainEvent::Note(format!(
            "resuming at iteration {} of {}",
            s.iteration, config.iterations
        )));
        s
    } else {
        let net = match &job.init {
            Some(p) => {
                let (net, info) = init_weights(p, &config)?;
                events(TrainEvent::Note(format!(
                    "weights from {} ({} iterations, method {}), fresh Adam",
                    p.display(),
                    info.iterations,
                    info.method
                )));
                init = Some(format!(
                    "{} ({} iterations)",
                    p.file_name().unwrap_or_default().to_string_lossy(),
                    info.iterations
                ));
                net
            }
            None => rivulet_cconv::CConvNet::new(config.architecture.clone(), config.seed)
                .map_err(TrainError::from)?,
        };
        TrainState::start(net)
    };
    // A resumed --init run keeps the note as the checkpoint has it.
    let init_note = init.clone();
    // Stopping early keeps the schedule of the full run: only the loop bound changes.
    let stop_at = job
        .stop_after
        .map_or(config.iterations, |k| state.iteration + k);
    events(TrainEvent::Started {
        from: state.iteration,
        iterations: config.iterations,
    });
    let mut last_val = None;
    let save = |state: &TrainState, _: usize| -> Result<(), TrainError> {
        save_checkpoint(
            &ckpt,
            state,
            &config,
            &hash,
            job.method,
            &energy_training,
            &init_note,
        )
    };
    let on_iteration = |p: &Progress| {
        if let Some(v) = p.validation {
            last_val = Some(v);
        }
        events(TrainEvent::Iteration(p));
    };
    let energy = match &energy_training {
        Some(e) => {
            let mut c = EnergyConstraint::new(e.solver.clone())
                .map_err(|e| TrainRunError::Invalid(format!("[solver]: {e}")))?;
            c.gradient = e.gradient;
            c.prediction_loss_weight = e.prediction_loss_weight;
            Some(c)
        }
        None => None,
    };
    match &energy {
        None => train::train_with(
            &Unconstrained,
            save,
            &mut state,
            &train_set.records,
            &val_set,
            &config,
            stop_at,
            &ckpt,
            on_iteration,
        )?,
        Some(e) => train::train_with(
            e,
            save,
            &mut state,
            &train_set.records,
            &val_set,
            &config,
            stop_at,
            &ckpt,
            on_iteration,
        )?,
    }
    let solve = energy.as_ref().map(|e| e.totals());
    let mut outcome = TrainOutcome {
        model: None,
        iteration: state.iteration,
        iterations: config.iterations,
        parameters: state.net.parameter_count(),
        solve,
    };
    if state.iteration < config.iterations {
        return Ok(outcome);
    }
    // The last iteration is always validated; a run resumed from the last checkpoint did
    // no iteration (killed between the checkpoint and the model), so it validates here.
    if last_val.is_none() && config.validate_every > 0 && !val_set.is_empty() {
        let subset = &val_set[..config.validation_scenes.clamp(1, val_set.len())];
        let (n, stride) = (train_set.records.len(), config.validation_frame_stride);
        let e = match &energy {
            None => train::validation_errors(&Unconstrained, &state.net, n, subset, stride)?,
            Some(c) => train::validation_errors(c, &state.net, n, subset, stride)?,
        };
        last_val = Some((e.err_n1, e.err_n2));
    }
    let log = TrainLog::load(&TrainLog::path(&ckpt))?;
    let mut info = train::final_model_info(&config, &hash, &state, &log);
    energy_info(&mut info, job.method, &energy_training, &init_note);
    if let Some((a, b)) = last_val {
        info.notes
            .insert("validation_err_n1".into(), format!("{a:.6e}"));
        info.notes
            .insert("validation_err_n2".into(), format!("{b:.6e}"));
    }
    model::save(&job.out, &state.net, &info, &[])?;
    outcome.model = Some(job.out.clone());
    Ok(outcome)
}

/// [`train::save_checkpoint`] with the method, the solver configuration and the --init
/// note in the metadata.
pub fn save_checkpoint(
    path: &Path,
    state: &TrainState,
    config: &TrainConfig,
    dataset_hash: &str,
    method: TrainMethod,
    energy: &Option<EnergyTraining>,
    init: &Option<String>,
) -> Result<(), TrainError> {
    if method == TrainMethod::Cconv && init.is_none() {
        // Plain CConv from scratch: the bytes of rivulet-cconv's checkpoint.
        return train::save_checkpoint(path, state, config, dataset_hash);
    }
    let mut info = train::model_info(config, dataset_hash, state.iteration, &state.net);
    info.notes
        .insert("adam_step".into(), state.adam.step.to_string());
    energy_info(&mut info, method, energy, init);
    Ok(model::save(
        path,
        &state.net,
        &info,
        &[("adam_m", &state.adam.m), ("adam_v", &state.adam.v)],
    )?)
}
