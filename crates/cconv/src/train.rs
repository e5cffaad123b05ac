//! Training as DeepLagrangianFluids' `train_network_torch.py`: a two-step
//! rollout per sample, the neighbour-weighted loss, Adam with a step schedule, random
//! rotations about y, and batches, plus atomic checkpoints and an exact resume.
//!
//! Every iteration draws its samples from a generator seeded by (seed, iteration), so a
//! resumed run sees the same samples as an uninterrupted one; with the parameters and the
//! Adam moments restored bit for bit, it continues bit for bit.

use std::path::{Path, PathBuf};

use glam::{Mat3, Vec3};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use rivulet_dataset::SceneRecord;
use rivulet_neighbors::CellList;
use serde::{Deserialize, Serialize};

use crate::conv::MatmulPrecision;
use crate::eval;
use crate::model::{self, ModelInfo, CCONV_METHOD, MODEL_FORMAT};
use crate::network::{Architecture, BoundaryParticles, CConvNet, NetworkError, StepOutput};

/// The training configuration (`--config train.toml`; every key optional).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    pub iterations: usize,
    pub batch_size: usize,
    pub learning_rate: f32,
    pub adam_beta1: f32,
    pub adam_beta2: f32,
    pub adam_eps: f32,
    /// Fractions of `iterations` at which the learning rate is multiplied by `lr_decay`
    /// (DLF: 25k, 30k, 35k, 40k, 45k of 50k).
    pub lr_milestones: Vec<f64>,
    pub lr_decay: f32,
    /// The loss weight exp(−N_i · neighbor_scale) (DLF: 1/40).
    pub neighbor_scale: f32,
    /// The loss exponent on the distance (DLF: 0.5).
    pub gamma: f32,
    /// DLF multiplies the batch loss by 128.
    pub loss_scale: f32,
    pub random_rotation: bool,
    /// Backpropagate through the convolutions' geometry in the second step (the reference
    /// cannot: Open3D has no position gradients).
    pub position_gradients: bool,
    pub seed: u64,
    pub checkpoint_every: usize,
    /// Validation (err_n1, err_n2 on a subset of the validation scenes) every N iterations;
    /// 0 turns it off.
    pub validate_every: usize,
    pub validation_scenes: usize,
    pub validation_frame_stride: usize,
    /// The precision of the hidden convolutions' products in training (see
    /// [`CConvNet::with_matmul_precision`]); validation and every use of the trained model
    /// run in f32. Checkpoints written before this field existed were trained in f32.
    pub matmul_precision: MatmulPrecision,
    pub architecture: Architecture,
}

impl Default for TrainConfig {
    /// The CPU default: 1,800 iterations at batch 4 (about 22 minutes on the 2-core
    /// development machine with bf16 products, 1.4 iterations per second on the default
    /// dataset's scenes of 3,582 particles on average), against the reference's 50,000 at
    /// batch 16 on a GPU (about 110× fewer samples); the schedule is the reference's
    /// scaled to the run.
    fn default() -> Self {
        TrainConfig {
            iterations: 1800,
            batch_size: 4,
            learning_rate: 1e-3,
            adam_beta1: 0.9,
            adam_beta2: 0.999,
            adam_eps: 1e-6,
            lr_milestones: vec![0.5, 0.6, 0.7, 0.8, 0.9],
            lr_decay: 0.5,
            neighbor_scale: 1.0 / 40.0,
            gamma: 0.5,
            loss_scale: 128.0,
            random_rotation: true,
            position_gradients: false,
            seed: 0,
            checkpoint_every: 50,
            validate_every: 200,
            validation_scenes: 4,
            validation_frame_stride: 20,
            matmul_precision: MatmulPrecision::Bf16,
            architecture: Architecture::default(),
        }
    }
}

impl TrainConfig {
    pub fn load(path: &Path) -> Result<Self, TrainError> {
        let text = std::fs::read_to_string(path).map_err(|e| file_error(path, e))?;
        let c: TrainConfig = toml::from_str(&text).map_err(|e| file_error(path, e))?;
        c.validate().map_err(|e| file_error(path, e))?;
        Ok(c)
    }

    pub fn validate(&self) -> Result<(), TrainError> {
        if self.iterations == 0 || self.batch_size == 0 || self.checkpoint_every == 0 {
            return Err(TrainError::Config(
                "`iterations`, `batch_size` and `checkpoint_every` must be positive".into(),
            ));
        }
        if !(self.learning_rate > 0.0 && self.adam_eps > 0.0 && self.gamma > 0.0) {
            return Err(TrainError::Config(
                "`learning_rate`, `adam_eps` and `gamma` must be positive".into(),
            ));
        }
        if self.lr_milestones.iter().any(|m| !(0.0..=1.0).contains(m)) {
            return Err(TrainError::Config(
                "`lr_milestones` are fractions of `iterations` in [0, 1]".into(),
            ));
        }
        Ok(self.architecture.validate()?)
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).unwrap_or_default()
    }

    /// The learning rate of iteration `it` (0-based).
    pub fn learning_rate_at(&self, it: usize) -> f32 {
        let passed = self
            .lr_milestones
            .iter()
            .filter(|&&m| it as f64 >= m * self.iterations as f64)
            .count();
        self.learning_rate * self.lr_decay.powi(passed as i32)
    }
}

/// The per-sample loss of DLF, mean_i exp(−N_i·s)·(|x_i − x̂_i|² + 1e−9)^(γ/2), and its
/// gradient with respect to the prediction, scaled by `weight`.
pub fn position_loss(
    predicted: &[[f32; 3]],
    target: &[[f32; 3]],
    neighbor_counts: &[usize],
    config: &TrainConfig,
    weight: f32,
) -> (f64, Vec<[f32; 3]>) {
    let n = predicted.len().max(1) as f32;
    let half_gamma = 0.5 * config.gamma;
    let mut loss = 0.0f64;
    let mut grad = Vec::with_capacity(predicted.len());
    for ((p, t), &count) in predicted.iter().zip(target).zip(neighbor_counts) {
        let e = [p[0] - t[0], p[1] - t[1], p[2] - t[2]];
        let d2 = e[0] * e[0] + e[1] * e[1] + e[2] * e[2] + 1e-9;
        let importance = (-(count as f32) * config.neighbor_scale).exp();
        loss += (importance * d2.powf(half_gamma)) as f64;
        // d/de (d2)^(γ/2) = γ · (d2)^(γ/2 − 1) · e
        let k = weight * importance * config.gamma * d2.powf(half_gamma - 1.0) / n;
        grad.push([k * e[0], k * e[1], k * e[2]]);
    }
    (loss * weight as f64 / n as f64, grad)
}

/// One training sample: a scene, a start frame and a rotation about y.
#[derive(Clone, Copy, Debug)]
pub struct Sample {
    pub scene: usize,
    pub frame: usize,
    pub angle: f32,
}

fn rotate(m: &Mat3, v: &[[f32; 3]]) -> Vec<[f32; 3]> {
    v.iter().map(|p| (*m * Vec3::from(*p)).into()).collect()
}

/// Where the network's step of a training sample happens: the scene, its index in the
/// training set, the sample's rotation about y and the rotated boundary.
pub struct StepContext<'a> {
    pub record: &'a SceneRecord,
    pub scene: usize,
    /// The sample's rotation (positions here are `rotation · record positions`).
    pub rotation: Mat3,
    pub boundary: &'a BoundaryParticles,
}

/// What holds the network's predicted positions x' to constraints before the loss (end
/// to end training, the loss taken after the constraint solve, as the paper's §3.3): a
/// forward map x' ↦ x* (given the state x the step started from) with a tape, and its
/// vector-Jacobian product ∂L/∂x* ↦ ∂L/∂x'. The next step starts from (x*, (x* − x)/dt),
/// eq. 10. A network with a confidence output also passes its confidences a_i (the
/// metric of a projection), and the backward may return ∂L/∂a. [`Unconstrained`] is plain
/// CConv; the energy solve lives in `rivulet-learn`.
pub trait StepConstraint: Sync {
    type Tape;
    fn forward(
        &self,
        ctx: &StepContext,
        x: &[[f32; 3]],
        predicted: Vec<[f32; 3]>,
        confidence: Option<&[f32]>,
    ) -> Result<(Vec<[f32; 3]>, Self::Tape), TrainError>;
    /// ∂L/∂x' (and ∂L/∂a) from ∂L/∂x* (the tape of the matching forward).
    fn backward(&self, tape: &Self::Tape, grad: Vec<[f32; 3]>) -> ConstraintGradients;
    /// β ≥ 0: the gradient also takes β × the position loss of the network's own
    /// prediction x' (before the constraint), so that the directions a projection removes
    /// from ∂L/∂x* still pull x' towards the truth. 0, the default: the loss after the
    /// constraint alone (the paper's).
    fn prediction_loss_weight(&self) -> f32 {
        0.0
    }
}

/// What [`StepConstraint::backward`] returns.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ConstraintGradients {
    /// ∂L/∂x', the network's predicted positions.
    pub positions: Vec<[f32; 3]>,
    /// ∂L/∂a_i of the confidences it was given (`None`: they do not matter).
    pub confidence: Option<Vec<f32>>,
}

impl From<Vec<[f32; 3]>> for ConstraintGradients {
    fn from(positions: Vec<[f32; 3]>) -> Self {
        Self {
            positions,
            confidence: None,
        }
    }
}

/// The identity: plain CConv training, DLF's.
#[derive(Clone, Copy, Debug, Default)]
pub struct Unconstrained;

impl StepConstraint for Unconstrained {
    type Tape = ();
    fn forward(
        &self,
        _: &StepContext,
        _: &[[f32; 3]],
        predicted: Vec<[f32; 3]>,
        _: Option<&[f32]>,
    ) -> Result<(Vec<[f32; 3]>, ()), TrainError> {
        Ok((predicted, ()))
    }
    fn backward(&self, _: &(), grad: Vec<[f32; 3]>) -> ConstraintGradients {
        grad.into()
    }
}

/// v = (x_new − x)/dt, as the network computes it (so that the identity constraint keeps
/// its bits).
fn velocities(x_new: &[[f32; 3]], x: &[[f32; 3]], dt: f32) -> Vec<[f32; 3]> {
    let inv_dt = 1.0 / dt;
    x_new
        .iter()
        .zip(x)
        .map(|(p, q)| {
            [
                (p[0] - q[0]) * inv_dt,
                (p[1] - q[1]) * inv_dt,
                (p[2] - q[2]) * inv_dt,
            ]
        })
        .collect()
}

/// Loss and parameter gradient (accumulated into `grad`) of one sample's two-step
/// rollout, `0.5·L(n+1) + 0.5·L(n+2)`, scaled by `weight` (plain CConv).
pub fn sample_gradient(
    net: &CConvNet,
    record: &SceneRecord,
    sample: Sample,
    config: &TrainConfig,
    weight: f32,
    grad: &mut [f32],
) -> f64 {
    sample_gradient_with(&Unconstrained, net, record, sample, config, weight, grad)
        .expect("the identity constraint cannot fail")
}

/// A network step's positions must be finite before a constraint sees them: a diverged
/// network is [`TrainError::NonFinite`], not the constraint's refusal of its input. The
/// iteration is filled in by the training loop.
fn finite_prediction(out: &StepOutput, step: usize, sample: &Sample) -> Result<(), TrainError> {
    let what = if let Some(i) = out
        .positions
        .iter()
        .position(|p| !p.iter().all(|c| c.is_finite()))
    {
        format!("put particle {i} at {:?}", out.positions[i])
    } else if let Some((i, a)) = out
        .confidence
        .iter()
        .flatten()
        .enumerate()
        .find(|(_, a)| !a.is_finite())
    {
        format!("gave particle {i} the confidence {a}")
    } else {
        return Ok(());
    };
    Err(TrainError::NonFinite {
        iteration: 0,
        what: format!(
            "the network's step {step} from frame {} of training scene {} {what}",
            sample.frame, sample.scene
        ),
    })
}

/// [`sample_gradient`] with each network step followed by `constraint`, the loss taken
/// after it, and the backward through its VJP (plus, with
/// [`StepConstraint::prediction_loss_weight`] β > 0, β × the loss of each step's prediction
/// before the constraint, in the returned loss and its gradient). A non-finite network
/// step is [`TrainError::NonFinite`] with iteration 0 (the caller knows the iteration).
pub fn sample_gradient_with<C: StepConstraint>(
    constraint: &C,
    net: &CConvNet,
    record: &SceneRecord,
    sample: Sample,
    config: &TrainConfig,
    weight: f32,
    grad: &mut [f32],
) -> Result<f64, TrainError> {
    let rot = Mat3::from_rotation_y(sample.angle);
    let k = sample.frame;
    // The particles in the cell order of x0: a scene's particles keep the order of its
    // first frame, which splashing scrambles, and the convolutions gather each particle's
    // neighbours' features (the loss and the network do not depend on the order).
    let order: Vec<usize> = CellList::new(
        &record
            .frame_positions(k)
            .iter()
            .map(|p| Vec3::from(*p))
            .collect::<Vec<_>>(),
        net.architecture.conv_radius,
    )
    .order()
    .iter()
    .map(|&i| i as usize)
    .collect();
    let sorted = |v: &[[f32; 3]]| -> Vec<[f32; 3]> { order.iter().map(|&i| v[i]).collect() };
    let x0 = rotate(&rot, &sorted(record.frame_positions(k)));
    let v0 = rotate(&rot, &sorted(record.frame_velocities(k)));
    let x1 = rotate(&rot, &sorted(record.frame_positions(k + 1)));
    let x2 = rotate(&rot, &sorted(record.frame_positions(k + 2)));
    let viscosity: Vec<f32> = order.iter().map(|&i| record.viscosity[i]).collect();
    let boundary = BoundaryParticles::new(
        rotate(&rot, &record.boundary_positions),
        rotate(&rot, &record.boundary_normals),
        net.architecture.conv_radius,
    );
    let ctx = StepContext {
        record,
        scene: sample.scene,
        rotation: rot,
        boundary: &boundary,
    };
    let dt = net.architecture.dt;
    let nu = Some(viscosity.as_slice());
    let s1 = net.step(&x0, &v0, nu, &boundary, true);
    let tape1 = s1.tape.as_ref().expect("recorded");
    finite_prediction(&s1, 1, &sample)?;
    let beta = constraint.prediction_loss_weight();
    let predicted1 = (beta > 0.0).then(|| s1.positions.clone());
    let (p1, c_tape1) = constraint.forward(&ctx, &x0, s1.positions, s1.confidence.as_deref())?;
    let v1 = velocities(&p1, &x0, dt);
    let (l1, g1) = position_loss(&p1, &x1, &tape1.neighbor_counts(), config, 0.5 * weight);
    let s2 = net.step(&p1, &v1, nu, &boundary, true);
    let tape2 = s2.tape.as_ref().expect("recorded");
    finite_prediction(&s2, 2, &sample)?;
    let predicted2 = (beta > 0.0).then(|| s2.positions.clone());
    let (p2, c_tape2) = constraint.forward(&ctx, &p1, s2.positions, s2.confidence.as_deref())?;
    let (l2, g2) = position_loss(&p2, &x2, &tape2.neighbor_counts(), config, 0.5 * weight);
    let ConstraintGradients {
        positions: mut g2,
        confidence: ga2,
    } = constraint.backward(&c_tape2, g2);
    let mut before = add_prediction_loss(
        &predicted2,
        &x2,
        || tape2.neighbor_counts(),
        config,
        weight * beta,
        &mut g2,
    );
    let back2 = net.backward_with_confidence(
        tape2,
        &boundary,
        &g2,
        ga2.as_deref(),
        grad,
        config.position_gradients,
    );
    // Step 2 starts from (x1*, v1*): x*₂ = x1* + dt·v1* + dt²g/2, v*₂ = v1* + dt·g,
    // x2' = x*₂ + Δx; and v1* = (x1* − x0)/dt (eq. 10).
    let mut g_x1 = g1;
    for i in 0..g_x1.len() {
        let mut d_xstar = g2[i];
        if let Some(p) = &back2.positions {
            for a in 0..3 {
                d_xstar[a] += p[i][a];
            }
        }
        for a in 0..3 {
            let d_v1 = dt * d_xstar[a] + back2.velocities[i][a];
            g_x1[i][a] += d_xstar[a] + d_v1 / dt;
        }
    }
    let ConstraintGradients {
        positions: mut g_x1,
        confidence: ga1,
    } = constraint.backward(&c_tape1, g_x1);
    before += add_prediction_loss(
        &predicted1,
        &x1,
        || tape1.neighbor_counts(),
        config,
        weight * beta,
        &mut g_x1,
    );
    net.backward_parameters(tape1, &boundary, &g_x1, ga1.as_deref(), grad);
    Ok(l1 + l2 + before)
}

/// The loss of a step's prediction before the constraint (weighted as each step's loss,
/// × β in `weight`), its gradient added to `grad` (∂L/∂x'); 0 without a prediction kept.
fn add_prediction_loss(
    predicted: &Option<Vec<[f32; 3]>>,
    target: &[[f32; 3]],
    neighbor_counts: impl FnOnce() -> Vec<usize>,
    config: &TrainConfig,
    weight: f32,
    grad: &mut [[f32; 3]],
) -> f64 {
    let Some(p) = predicted else {
        return 0.0;
    };
    let (loss, g) = position_loss(p, target, &neighbor_counts(), config, 0.5 * weight);
    for (a, b) in grad.iter_mut().zip(&g) {
        for k in 0..3 {
            a[k] += b[k];
        }
    }
    loss
}

/// A [`TrainError::NonFinite`] from a sample (iteration 0) at iteration `it`.
fn with_iteration(e: TrainError, it: usize) -> TrainError {
    match e {
        TrainError::NonFinite { what, .. } => TrainError::NonFinite {
            iteration: it,
            what,
        },
        e => e,
    }
}

/// err_n1, err_n2 of the network followed by `constraint` (the validation of training:
/// what the trained model predicts, the solve included; with [`Unconstrained`] the bits of
/// [`eval::step_errors`]). The validation scenes' [`StepContext::scene`] indices follow the
/// `train_scenes` training scenes'.
pub fn validation_errors<C: StepConstraint>(
    constraint: &C,
    net: &CConvNet,
    train_scenes: usize,
    records: &[SceneRecord],
    stride: usize,
) -> Result<eval::StepErrors, TrainError> {
    let dt = net.architecture.dt;
    let mut sums = eval::StepErrorSums::default();
    for (i, r) in records.iter().enumerate() {
        let boundary = eval::boundary_of(r, &net.architecture);
        let ctx = StepContext {
            record: r,
            scene: train_scenes + i,
            rotation: Mat3::IDENTITY,
            boundary: &boundary,
        };
        let step = |x: &[[f32; 3]], v: &[[f32; 3]], nu: &[f32]| -> Result<_, TrainError> {
            let out = net.step(x, v, Some(nu), &boundary, false);
            if out.positions.iter().flatten().any(|c| !c.is_finite()) {
                return Ok((out.positions, out.velocities));
            }
            let (p, _) = constraint.forward(&ctx, x, out.positions, out.confidence.as_deref())?;
            let v = velocities(&p, x, dt);
            Ok((p, v))
        };
        sums = sums + eval::record_step_errors(r, stride, step)?;
    }
    Ok(sums.mean())
}

/// Adam (Kingma & Ba; torch's update with bias correction).
#[derive(Clone, Debug, PartialEq)]
pub struct Adam {
    pub m: Vec<f32>,
    pub v: Vec<f32>,
    /// Updates done.
    pub step: usize,
}

impl Adam {
    pub fn new(n: usize) -> Self {
        Adam {
            m: vec![0.0; n],
            v: vec![0.0; n],
            step: 0,
        }
    }

    pub fn update(&mut self, params: &mut [f32], grad: &[f32], lr: f32, c: &TrainConfig) {
        self.step += 1;
        let t = self.step as i32;
        let bc1 = 1.0 - c.adam_beta1.powi(t);
        let bc2 = 1.0 - c.adam_beta2.powi(t);
        for i in 0..params.len() {
            let g = grad[i];
            self.m[i] = c.adam_beta1 * self.m[i] + (1.0 - c.adam_beta1) * g;
            self.v[i] = c.adam_beta2 * self.v[i] + (1.0 - c.adam_beta2) * g * g;
            let denom = (self.v[i] / bc2).sqrt() + c.adam_eps;
            params[i] -= lr * (self.m[i] / bc1) / denom;
        }
    }
}

/// Where a training run keeps its checkpoint: beside the model, `MODEL.ckpt.safetensors`.
pub fn checkpoint_path(model: &Path) -> PathBuf {
    let mut name = model.file_name().unwrap_or_default().to_os_string();
    name.push(".ckpt.safetensors");
    model.with_file_name(name)
}

/// Training state that a checkpoint restores.
#[derive(Debug)]
pub struct TrainState {
    pub net: CConvNet,
    pub adam: Adam,
    /// Iterations done.
    pub iteration: usize,
}

impl TrainState {
    /// Training that starts from `net`: fresh Adam moments, no iteration done.
    pub fn start(net: CConvNet) -> TrainState {
        let n = net.parameter_count();
        TrainState {
            net,
            adam: Adam::new(n),
            iteration: 0,
        }
    }
}

/// The record of a model trained with `config` on the dataset `dataset_hash`.
pub fn model_info(
    config: &TrainConfig,
    dataset_hash: &str,
    iteration: usize,
    net: &CConvNet,
) -> ModelInfo {
    ModelInfo {
        format: MODEL_FORMAT.into(),
        architecture: config.architecture.clone(),
        training: config.to_toml(),
        dataset_hash: dataset_hash.into(),
        iterations: iteration,
        parameters: net.parameter_count(),
        notes: [(
            "samples_seen".to_string(),
            (iteration * config.batch_size).to_string(),
        )]
        .into(),
        method: CCONV_METHOD.into(),
        solver: None,
    }
}

/// The wall time a training run cost, kept beside its checkpoint (the checkpoint's name plus `.log.json`)
/// rather than in it, so that a checkpoint stays a pure function of the configuration,
/// the dataset and the iteration count (a resumed run writes the same bytes).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TrainLog {
    pub runs: Vec<TrainRun>,
}

/// One invocation of [`train`]: the iterations it did and the wall time they took.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TrainRun {
    pub from_iteration: usize,
    pub to_iteration: usize,
    pub wall_s: f64,
    pub threads: usize,
}

impl TrainLog {
    /// The log beside `checkpoint`.
    pub fn path(checkpoint: &Path) -> PathBuf {
        let mut name = checkpoint.file_name().unwrap_or_default().to_os_string();
        name.push(".log.json");
        checkpoint.with_file_name(name)
    }

    /// Reads the log; a missing file is an empty log.
    pub fn load(path: &Path) -> Result<TrainLog, TrainError> {
        match std::fs::read_to_string(path) {
            Ok(text) => serde_json::from_str(&text)
                .map_err(|e| file_error(path, format!("not a training log: {e}"))),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(TrainLog::default()),
            Err(e) => Err(file_error(path, e)),
        }
    }

    pub fn save(&self, path: &Path) -> Result<(), TrainError> {
        let text = serde_json::to_string_pretty(self).map_err(|e| file_error(path, e))?;
        rivulet_particles::atomic_write(path, |w| w.write_all(text.as_bytes()))
            .map_err(|e| file_error(path, e))
    }

    /// Wall time of all runs, in seconds.
    pub fn total_wall_s(&self) -> f64 {
        self.runs.iter().map(|r| r.wall_s).sum()
    }

    /// Drops runs beyond `iteration` (a fresh start, or a checkpoint older than the log).
    fn truncate_to(&mut self, iteration: usize) {
        self.runs.retain(|r| r.to_iteration <= iteration);
    }
}

/// The record of a finished model: [`model_info`] plus what the training cost
/// (`train_wall_s`, summed over resumed runs, and `train_runs`).
pub fn final_model_info(
    config: &TrainConfig,
    dataset_hash: &str,
    state: &TrainState,
    log: &TrainLog,
) -> ModelInfo {
    let mut info = model_info(config, dataset_hash, state.iteration, &state.net);
    info.notes
        .insert("train_wall_s".into(), format!("{:.0}", log.total_wall_s()));
    info.notes
        .insert("train_runs".into(), log.runs.len().to_string());
    info
}

pub fn save_checkpoint(
    path: &Path,
    state: &TrainState,
    config: &TrainConfig,
    dataset_hash: &str,
) -> Result<(), TrainError> {
    let mut info = model_info(config, dataset_hash, state.iteration, &state.net);
    info.notes
        .insert("adam_step".into(), state.adam.step.to_string());
    Ok(model::save(
        path,
        &state.net,
        &info,
        &[("adam_m", &state.adam.m), ("adam_v", &state.adam.v)],
    )?)
}

pub fn load_checkpoint(
    path: &Path,
    config: &TrainConfig,
    dataset_hash: &str,
) -> Result<TrainState, TrainError> {
    let bytes = std::fs::read(path).map_err(|e| file_error(path, e))?;
    let (m, mut extras) = model::decode(&bytes, path, &model::CHECKPOINT_EXTRAS)?;
    let bad = |e: String| file_error(path, format!("bad stored configuration: {e}"));
    let mut table: toml::Table =
        toml::from_str(&m.info.training).map_err(|e| bad(e.to_string()))?;
    // Written before the field existed: those runs multiplied in f32.
    table
        .entry("matmul_precision")
        .or_insert_with(|| "f32".into());
    let stored: TrainConfig = table.try_into().map_err(|e| bad(format!("{e}")))?;
    if &stored != config {
        let field = first_difference(&stored, config);
        return Err(file_error(
            path,
            format!(
                "the checkpoint was made with a different training configuration \
                 (`{field}` differs); rerun with the same --config, or without --resume to start over"
            ),
        ));
    }
    if m.info.dataset_hash != dataset_hash {
        return Err(file_error(
            path,
            "the checkpoint was trained on a different dataset",
        ));
    }
    let step = m
        .info
        .notes
        .get("adam_step")
        .and_then(|s| s.parse().ok())
        .ok_or_else(|| file_error(path, "no Adam step count"))?;
    let v = extras.pop().unwrap_or_default();
    let mm = extras.pop().unwrap_or_default();
    Ok(TrainState {
        net: m.net,
        adam: Adam { m: mm, v, step },
        iteration: m.info.iterations,
    })
}

/// The samples of iteration `it`.
pub fn draw_samples(records: &[SceneRecord], config: &TrainConfig, it: usize) -> Vec<Sample> {
    let mut rng =
        ChaCha8Rng::seed_from_u64(config.seed ^ (it as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
    (0..config.batch_size)
        .map(|_| {
            let scene = rng.random_range(0..records.len());
            let frame = rng.random_range(0..records[scene].frames - 2);
            let angle = if config.random_rotation {
                rng.random_range(0.0..std::f32::consts::TAU)
            } else {
                0.0
            };
            Sample {
                scene,
                frame,
                angle,
            }
        })
        .collect()
}

/// What a training callback sees after each iteration.
pub struct Progress<'a> {
    pub iteration: usize,
    pub loss: f64,
    pub learning_rate: f32,
    pub validation: Option<(f64, f64)>,
    pub state: &'a TrainState,
}

/// Why training was refused or stopped early.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("training diverged at iteration {}: {what}; the last checkpoint is kept", iteration + 1)]
    NonFinite { iteration: usize, what: String },
    /// A configuration, checkpoint or log file that cannot be read, written or used.
    #[error("{}: {message}", path.display())]
    File { path: PathBuf, message: String },
    #[error(transparent)]
    Model(#[from] model::ModelError),
    /// A training configuration out of range (not from a file).
    #[error("training configuration: {0}")]
    Config(String),
    #[error("architecture: {0}")]
    Architecture(#[from] NetworkError),
    /// The step constraint refused its input (see [`StepConstraint`]).
    #[error("step constraint: {0}")]
    Constraint(String),
}

fn file_error(path: &Path, message: impl std::fmt::Display) -> TrainError {
    TrainError::File {
        path: path.to_path_buf(),
        message: message.to_string(),
    }
}

/// The first top-level key in which two configurations differ (as TOML), for the error
/// of a resume with another configuration.
pub fn first_difference(a: &TrainConfig, b: &TrainConfig) -> String {
    let table = |c: &TrainConfig| toml::Table::try_from(c).unwrap_or_default();
    let (ta, tb) = (table(a), table(b));
    ta.keys()
        .chain(tb.keys())
        .find(|k| ta.get(*k) != tb.get(*k))
        .cloned()
        .unwrap_or_else(|| "?".into())
}

/// Runs iterations `state.iteration..stop_at` (at most `config.iterations`), writing
/// checkpoints to `checkpoint` every `checkpoint_every` iterations and when it stops.
#[allow(clippy::too_many_arguments)]
pub fn train(
    state: &mut TrainState,
    train: &[SceneRecord],
    validation: &[SceneRecord],
    config: &TrainConfig,
    stop_at: usize,
    dataset_hash: &str,
    checkpoint: &Path,
    on_iteration: impl FnMut(&Progress),
) -> Result<(), TrainError> {
    train_with(
        &Unconstrained,
        |state, _| save_checkpoint(checkpoint, state, config, dataset_hash),
        state,
        train,
        validation,
        config,
        stop_at,
        checkpoint,
        on_iteration,
    )
}

/// [`train`] with each network step followed by `constraint` (see [`StepConstraint`]);
/// `save(state, iteration)` writes the checkpoint (the caller's metadata). Validation
/// figures are the network's alone.
#[allow(clippy::too_many_arguments)]
pub fn train_with<C: StepConstraint>(
    constraint: &C,
    mut save: impl FnMut(&TrainState, usize) -> Result<(), TrainError>,
    state: &mut TrainState,
    train: &[SceneRecord],
    validation: &[SceneRecord],
    config: &TrainConfig,
    stop_at: usize,
    checkpoint: &Path,
    mut on_iteration: impl FnMut(&Progress),
) -> Result<(), TrainError> {
    let n = state.net.parameter_count();
    let mut grad = vec![0.0f32; n];
    let stop_at = stop_at.min(config.iterations);
    let log_path = TrainLog::path(checkpoint);
    let mut log = TrainLog::load(&log_path)?;
    log.truncate_to(state.iteration);
    let started = std::time::Instant::now();
    let run = log.runs.len();
    log.runs.push(TrainRun {
        from_iteration: state.iteration,
        to_iteration: state.iteration,
        wall_s: 0.0,
        threads: rayon::current_num_threads(),
    });
    while state.iteration < stop_at {
        let it = state.iteration;
        grad.fill(0.0);
        let weight = config.loss_scale / config.batch_size as f32;
        // The batch's samples in parallel, each into a gradient of its own, summed in
        // sample order (so the result does not depend on the thread count). The
        // convolutions split their own work too, so a thread that finishes a small scene
        // helps with a large one.
        let samples = draw_samples(train, config, it);
        let net = state.net.with_matmul_precision(config.matmul_precision);
        let per_sample: Vec<Result<(f64, Vec<f32>), TrainError>> = samples
            .par_iter()
            .map(|&s| {
                let mut g = vec![0.0f32; n];
                let l = sample_gradient_with(
                    constraint,
                    &net,
                    &train[s.scene],
                    s,
                    config,
                    weight,
                    &mut g,
                )?;
                Ok((l, g))
            })
            .collect();
        let mut loss = 0.0;
        for r in per_sample {
            let (l, g) = r.map_err(|e| with_iteration(e, it))?;
            loss += l;
            grad.par_iter_mut().zip(&g).for_each(|(a, b)| *a += b);
        }
        if !loss.is_finite() {
            return Err(TrainError::NonFinite {
                iteration: it,
                what: format!("the loss is {loss}"),
            });
        }
        if let Some(k) = grad.iter().position(|g| !g.is_finite()) {
            let name = state
                .net
                .tensors
                .iter()
                .find(|t| (t.offset..t.offset + t.len).contains(&k))
                .map_or("?".to_string(), |t| t.name.clone());
            return Err(TrainError::NonFinite {
                iteration: it,
                what: format!("a gradient of `{name}` is not finite"),
            });
        }
        let lr = config.learning_rate_at(it);
        let mut params = std::mem::take(&mut state.net.params);
        state.adam.update(&mut params, &grad, lr, config);
        if params.iter().any(|p| !p.is_finite()) {
            return Err(TrainError::NonFinite {
                iteration: it,
                what: "a parameter became non-finite".into(),
            });
        }
        state.net.params = params;
        state.iteration += 1;
        let done = state.iteration == config.iterations;
        if state.iteration.is_multiple_of(config.checkpoint_every) || state.iteration == stop_at {
            save(state, state.iteration)?;
            log.runs[run].to_iteration = state.iteration;
            log.runs[run].wall_s = started.elapsed().as_secs_f64();
            log.save(&log_path)?;
        }
        let validation_due = config.validate_every > 0
            && !validation.is_empty()
            && (state.iteration.is_multiple_of(config.validate_every) || done);
        let val = match validation_due {
            false => None,
            true => {
                let subset = &validation[..config.validation_scenes.clamp(1, validation.len())];
                let e = validation_errors(
                    constraint,
                    &state.net,
                    train.len(),
                    subset,
                    config.validation_frame_stride,
                )
                .map_err(|e| with_iteration(e, state.iteration))?;
                Some((e.err_n1, e.err_n2))
            }
        };
        on_iteration(&Progress {
            iteration: state.iteration,
            loss: loss / config.loss_scale as f64,
            learning_rate: lr,
            validation: val,
            state,
        });
    }
    Ok(())
}
