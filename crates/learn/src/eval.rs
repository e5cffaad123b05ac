//! Evaluation of any [`Predictor`] as DeepLagrangianFluids' `evaluate_network.py`, plus the
//! paper's physical checks (the metrics are `rivulet_cconv::eval`'s): err_n1 and err_n2,
//! whole_seq, mse_T (eq. 15), the density error and the penetrations along the rollouts,
//! and the wall time per step.

use std::path::{Path, PathBuf};

use rivulet_cconv::data::{load_split, Scenes, Split};
use rivulet_cconv::eval::{
    distance, mean_nearest_distance, record_step_errors, DensityProbe, Solids, StepErrorSums,
    StepErrors,
};
use rivulet_cconv::Architecture;
use rivulet_dataset::SceneRecord;
use rivulet_energy::Method;
use serde::Serialize;

use crate::rollout::{rollout, Rollout, Stop};
use crate::{
    constraint_config, file_error, method_name, models, Boundary, Constrained, Inertial,
    LearnError, Predictor, Projected,
};

/// err_n1, err_n2 of a predictor, from every `stride`-th frame of each record.
pub fn step_errors<P: Predictor + ?Sized>(
    p: &P,
    records: &[SceneRecord],
    stride: usize,
) -> Result<StepErrors, LearnError> {
    let mut sums = StepErrorSums::default();
    for r in records {
        let boundary = Boundary::of_record(r, p.architecture());
        sums = sums + record_errors(p, r, &boundary, stride)?;
    }
    Ok(sums.mean())
}

fn record_errors<P: Predictor + ?Sized>(
    p: &P,
    r: &SceneRecord,
    boundary: &Boundary,
    stride: usize,
) -> Result<StepErrorSums, LearnError> {
    record_step_errors(r, stride, |x, v, nu| {
        let s = p.step(x, v, nu, boundary)?;
        Ok((s.positions, s.velocities))
    })
}

/// The rollout metrics of one scene.
#[derive(Clone, Debug, Default, Serialize)]
pub struct RolloutMetrics {
    pub whole_seq: f64,
    pub mse_t: f64,
    pub density_error_avg_pct: f64,
    pub density_error_max_pct: f64,
    pub penetrations: usize,
    /// The record's frames (the initial one included).
    pub frames: usize,
    pub step_seconds: f64,
    /// Steps taken, `frames − 1` unless the rollout diverged.
    pub steps: usize,
    pub solve_iterations: u64,
    /// Steps that ran a constraint solve, and those among them that stopped at N_max above
    /// c_threshold.
    pub solves: usize,
    pub unconverged_solves: usize,
    /// Why the rollout stopped early (non-finite positions), if it did: then whole_seq
    /// scores only the frames reached and mse_T the last state reached.
    #[serde(skip)]
    pub stop: Option<Stop>,
    /// The errors of every frame reached, the initial state first.
    #[serde(skip)]
    pub curve: Vec<FramePoint>,
}

/// The errors of one rollout frame (the per-frame terms of the rollout metrics, for the
/// error-against-frame curves of the paper's Figure 3).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct FramePoint {
    /// whole_seq's term, the mean distance from each ground-truth particle to the nearest
    /// predicted one (m); only at every `stride`-th frame, where whole_seq scores.
    pub nearest: Option<f64>,
    /// eq. 15 at this frame, ‖X^t − X̂^t‖² averaged over particles (m²); at the same frames.
    pub mse: Option<f64>,
    /// The mean compression max(ρ/ρ0 − 1, 0) of this frame, in % (0 for the initial state).
    pub density_error_pct: f64,
    /// Particles of this frame inside a solid, in % of the particles.
    pub penetrations_pct: f64,
}

/// Rolls out from frame 0 over the whole record.
pub fn rollout_metrics<P: Predictor + ?Sized>(
    p: &P,
    record: &SceneRecord,
    boundary: &Boundary,
    stride: usize,
) -> Result<RolloutMetrics, LearnError> {
    let probe = DensityProbe::new(&record.boundary_positions, record.particle_radius);
    let solids = Solids::of(record);
    let (mut seq, mut seq_n) = (0.0, 0);
    let mut density = DensityErrors::default();
    let mut curve = Vec::with_capacity(record.frames);
    let start = Rollout {
        positions: record.frame_positions(0),
        velocities: record.frame_velocities(0),
        viscosity: &record.viscosity,
        frames: record.frames.saturating_sub(1),
        max_speed: None,
    };
    let s = rollout(p, boundary, &solids, &start, |f| {
        let mut point = FramePoint {
            penetrations_pct: 100.0 * f.penetrations as f64 / f.positions.len().max(1) as f64,
            ..Default::default()
        };
        if f.index > 0 {
            let mut frame = DensityErrors::default();
            frame.add_frame(&probe, f.positions);
            point.density_error_pct = frame.avg_pct();
            density = density + frame;
        }
        if f.index % stride.max(1) == 0 {
            let truth = record.frame_positions(f.index);
            let d = mean_nearest_distance(truth, f.positions);
            seq += d;
            seq_n += 1;
            point.nearest = Some(d);
            point.mse = Some(mean_squared_distance(f.positions, truth));
        }
        curve.push(point);
        Ok(())
    })?;
    let truth = record.frame_positions(record.frames.saturating_sub(1));
    Ok(RolloutMetrics {
        whole_seq: seq / seq_n.max(1) as f64,
        mse_t: mean_squared_distance(&s.positions, truth),
        density_error_avg_pct: density.avg_pct(),
        density_error_max_pct: density.max_pct,
        penetrations: s.penetrations,
        frames: record.frames,
        step_seconds: s.step_seconds,
        steps: s.frames,
        solve_iterations: s.solve_iterations,
        solves: s.solves,
        unconverged_solves: s.unconverged_solves,
        stop: s.stop,
        curve,
    })
}

/// ‖X − X̂‖² averaged over particles (eq. 15).
fn mean_squared_distance(a: &[[f32; 3]], b: &[[f32; 3]]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(p, q)| distance(p, q).powi(2))
        .sum::<f64>()
        / a.len().max(1) as f64
}

/// The evaluation report of one predictor (`rivulet eval --json`).
#[derive(Clone, Debug, Default, Serialize)]
pub struct EvalReport {
    pub err_n1: f64,
    pub err_n2: f64,
    pub whole_seq: f64,
    #[serde(rename = "mse_T")]
    pub mse_t: f64,
    pub density_error_avg_pct: f64,
    pub density_error_max_pct: f64,
    pub penetrations: usize,
    pub ms_per_step: f64,
    pub scenes: usize,
    pub step_samples: usize,
    pub particle_frames: usize,
    /// Scenes whose rollout stopped on non-finite positions.
    pub diverged_scenes: usize,
    /// Mean constraint-solver iterations per rollout step, and the steps that stopped at
    /// N_max above c_threshold (both 0 without a constraint).
    pub solve_iterations_per_step: f64,
    pub unconverged_solves: usize,
    /// The rollout steps, and the constraint solves among them (0 without a constraint).
    pub rollout_steps: usize,
    pub solves: usize,
    /// The per-frame errors, each the mean over the rollouts that reached the frame.
    #[serde(skip)]
    pub curves: Vec<CurvePoint>,
}

/// The mean errors of one frame over the rollouts that reached it (see [`FramePoint`]).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct CurvePoint {
    pub frame: usize,
    /// Rollouts that reached this frame.
    pub rollouts: usize,
    pub nearest: Option<f64>,
    pub mse: Option<f64>,
    pub density_error_pct: f64,
    pub penetrations_pct: f64,
}

/// The sums behind an [`EvalReport`], one record at a time (so that `rivulet compare` can
/// interleave its models scene by scene).
#[derive(Clone, Debug, Default)]
pub struct Evaluation {
    r: EvalReport,
    seconds: f64,
    iterations: u64,
    dens_weighted: f64,
    sums: StepErrorSums,
    /// Per frame: the sum of each error, and how many rollouts gave it.
    curve: Vec<(CurvePoint, usize)>,
}

impl Evaluation {
    /// Adds one record's step errors and rollout.
    pub fn add<P: Predictor + ?Sized>(
        &mut self,
        p: &P,
        rec: &SceneRecord,
        stride: usize,
    ) -> Result<(), LearnError> {
        // One boundary per record, shared by the step errors and the rollout.
        let boundary = Boundary::of_record(rec, p.architecture());
        self.sums = self.sums + record_errors(p, rec, &boundary, stride)?;
        let m = rollout_metrics(p, rec, &boundary, stride)?;
        let r = &mut self.r;
        r.scenes += 1;
        r.whole_seq += m.whole_seq;
        r.mse_t += m.mse_t;
        let pf = rec.particles * m.steps;
        self.dens_weighted += m.density_error_avg_pct * pf as f64;
        r.particle_frames += pf;
        r.density_error_max_pct = r.density_error_max_pct.max(m.density_error_max_pct);
        r.penetrations += m.penetrations;
        r.diverged_scenes += usize::from(m.stop.is_some());
        r.unconverged_solves += m.unconverged_solves;
        r.rollout_steps += m.steps;
        r.solves += m.solves;
        self.iterations += m.solve_iterations;
        self.seconds += m.step_seconds;
        if self.curve.len() < m.curve.len() {
            self.curve.resize(m.curve.len(), Default::default());
        }
        for (k, (q, (c, n))) in m.curve.iter().zip(self.curve.iter_mut()).enumerate() {
            c.frame = k;
            c.rollouts += 1;
            c.density_error_pct += q.density_error_pct;
            c.penetrations_pct += q.penetrations_pct;
            if let (Some(d), Some(e)) = (q.nearest, q.mse) {
                c.nearest = Some(c.nearest.unwrap_or(0.0) + d);
                c.mse = Some(c.mse.unwrap_or(0.0) + e);
                *n += 1;
            }
        }
        Ok(())
    }

    /// The means.
    pub fn finish(self) -> EvalReport {
        let mut r = self.r;
        let scenes = r.scenes.max(1) as f64;
        r.whole_seq /= scenes;
        r.mse_t /= scenes;
        let steps = self.sums.mean();
        r.err_n1 = steps.err_n1;
        r.err_n2 = steps.err_n2;
        r.step_samples = steps.samples;
        r.density_error_avg_pct = self.dens_weighted / r.particle_frames.max(1) as f64;
        let n = r.rollout_steps.max(1) as f64;
        r.ms_per_step = 1000.0 * self.seconds / n;
        r.solve_iterations_per_step = self.iterations as f64 / n;
        r.curves = self
            .curve
            .into_iter()
            .map(|(mut c, n)| {
                let k = c.rollouts.max(1) as f64;
                c.density_error_pct /= k;
                c.penetrations_pct /= k;
                c.nearest = c.nearest.map(|d| d / n.max(1) as f64);
                c.mse = c.mse.map(|e| e / n.max(1) as f64);
                c
            })
            .collect();
        r
    }
}

/// Evaluates a predictor on `records`; `report(k)` is called after each scene.
pub fn evaluate<P: Predictor + ?Sized>(
    p: &P,
    records: &[SceneRecord],
    stride: usize,
    mut report: impl FnMut(usize),
) -> Result<EvalReport, LearnError> {
    let mut e = Evaluation::default();
    for (k, rec) in records.iter().enumerate() {
        e.add(p, rec, stride)?;
        report(k);
    }
    Ok(e.finish())
}

/// What `rivulet eval` evaluates.
pub struct EvalJob {
    /// A model file, or `default` for the shipped model.
    pub model: String,
    pub data: PathBuf,
    pub stride: usize,
    /// Only the first N validation scenes.
    pub scenes: Option<usize>,
    /// Also the network with the boundary projection.
    pub project_boundary: bool,
    /// Also the network followed by the constraint solve, once per method.
    pub constrain: Vec<Method>,
    /// The constraint solver's configuration (TOML; default: rivulet-energy's).
    pub constraint_config: Option<PathBuf>,
}

/// One evaluated predictor.
#[derive(Clone, Debug, Serialize)]
pub struct Column {
    pub name: String,
    #[serde(flatten)]
    pub report: EvalReport,
}

/// The results of `rivulet eval`.
pub struct EvalOutcome {
    pub model: String,
    pub model_iterations: usize,
    pub data: PathBuf,
    pub dataset_hash: String,
    /// The network first, then its variants.
    pub columns: Vec<Column>,
    pub inertial: EvalReport,
    pub notes: Vec<String>,
}

/// Progress of [`run_eval`]: scene rollouts done, of `total`, and the predictor's name.
pub struct EvalProgress<'a> {
    pub done: usize,
    pub total: usize,
    pub name: &'a str,
}

/// `--constrain` on an energy model would run a second solve after the model's own: refused.
pub(crate) fn refuse_second_solve(
    m: &models::LoadedModel,
    constrain: bool,
) -> Result<(), LearnError> {
    match m.solver() {
        Some(c) if constrain => Err(LearnError::Invalid(format!(
            "--constrain: {} is an energy model, whose own constraint solve ({}, configured in the file) already follows every network step; use --constrain with a CConv model (e.g. --model {})",
            m.spec,
            method_name(c.method),
            models::DEFAULT_CCONV
        ))),
        _ => Ok(()),
    }
}

/// The validation scenes of the dataset in `data` (its first `scenes` only, if given),
/// checked against the particle radius of `arch`.
pub fn load_validation(
    data: &Path,
    scenes: Option<usize>,
    arch: &Architecture,
) -> Result<Scenes, LearnError> {
    let mut val = load_split(data, Split::Validation)?;
    if let Some(k) = scenes {
        if k == 0 {
            return Err(LearnError::Invalid(
                "--scenes must be at least 1 (leave it out to evaluate every scene)".into(),
            ));
        }
        val.records.truncate(k);
        val.sources.truncate(k);
    }
    check_radius(&val, arch)?;
    Ok(val)
}

/// Refuses scenes whose particle radius is not the one `arch` was trained for.
pub fn check_radius(val: &Scenes, arch: &Architecture) -> Result<(), LearnError> {
    for (r, src) in val.records.iter().zip(&val.sources) {
        if (r.particle_radius - arch.particle_radius).abs() > 1e-6 {
            return Err(LearnError::Radius {
                what: src.display().to_string(),
                found: r.particle_radius,
                expected: arch.particle_radius,
            });
        }
    }
    Ok(())
}

/// Loads the model and the validation scenes and evaluates the network, its variants and
/// the inertial guess.
pub fn run_eval(
    job: &EvalJob,
    mut progress: impl FnMut(EvalProgress),
) -> Result<EvalOutcome, LearnError> {
    let m = models::load(&job.model)?;
    refuse_second_solve(&m, !job.constrain.is_empty())?;
    let val = load_validation(&job.data, job.scenes, m.architecture())?;
    let mut notes = Vec::new();
    if let Some(note) = &val.note {
        notes.push(note.clone());
    }
    let arch = m.architecture();
    let mut predictors: Vec<Box<dyn Predictor + '_>> = vec![Box::new(&m)];
    if job.project_boundary {
        predictors.push(Box::new(Projected(&m)));
    }
    for &method in &job.constrain {
        let config = constraint_config(job.constraint_config.as_deref(), Some(method))?;
        predictors.push(Box::new(Constrained::new(m.net(), config)?));
    }
    let inertial = Inertial(arch.clone());
    let n = val.records.len();
    let total = (predictors.len() + 1) * n;
    let mut done = 0;
    let mut columns = Vec::new();
    for p in predictors
        .iter()
        .map(|p| p as &dyn Predictor)
        .chain([&inertial as &dyn Predictor])
    {
        let name = p.name();
        progress(EvalProgress {
            done,
            total,
            name: &name,
        });
        let report = evaluate(p, &val.records, job.stride, |_| {
            done += 1;
            progress(EvalProgress {
                done,
                total,
                name: &name,
            });
        })?;
        columns.push(Column { name, report });
    }
    let inertial = columns.pop().expect("the inertial column").report;
    Ok(EvalOutcome {
        model: job.model.clone(),
        model_iterations: m.info.iterations,
        data: job.data.clone(),
        dataset_hash: val.dataset_hash.clone(),
        columns,
        inertial,
        notes,
    })
}

#[derive(Serialize)]
struct EvalJson<'a> {
    #[serde(flatten)]
    model: &'a EvalReport,
    model_file: &'a str,
    dataset_hash: &'a str,
    /// The same metrics for x' = x* (integration only, no network).
    inertial: &'a EvalReport,
    #[serde(skip_serializing_if = "Option::is_none")]
    projected: Option<&'a EvalReport>,
    /// The network followed by the constraint solve, by method.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    constrained: Vec<&'a Column>,
}

impl EvalOutcome {
    /// The Markdown table of `rivulet eval`, with a heading line.
    pub fn table(&self) -> String {
        let mut out = format!(
            "{} validation scenes of {}, model {} ({} iterations)\n\n",
            self.inertial.scenes,
            self.data.display(),
            self.model,
            self.model_iterations
        );
        let mut columns: Vec<(String, &EvalReport)> = self
            .columns
            .iter()
            .enumerate()
            // The plain network's column keeps its name of DLF's tables.
            .map(|(k, c)| match k {
                0 => (format!("{} (rivulet)", c.name), &c.report),
                _ => (c.name.clone(), &c.report),
            })
            .collect();
        columns.push(("inertial, no network".into(), &self.inertial));
        let head: Vec<&str> = columns.iter().map(|c| c.0.as_str()).collect();
        out += &format!("| metric | {} | DLF published |\n", head.join(" | "));
        out += &format!("|---|{}---|\n", "---|".repeat(columns.len()));
        let mut row = |name: &str, f: &dyn Fn(&EvalReport) -> String, published: &str| {
            let cells: Vec<String> = columns.iter().map(|c| f(c.1)).collect();
            out += &format!("| {name} | {} | {published} |\n", cells.join(" | "));
        };
        row("err_n1 (m)", &|r| format!("{:.4e}", r.err_n1), "0.859e-3");
        row("err_n2 (m)", &|r| format!("{:.4e}", r.err_n2), "2.42e-3");
        row(
            "whole_seq (m)",
            &|r| format!("{:.4e}", r.whole_seq),
            "30.3e-3",
        );
        row("mse_T (m², eq. 15)", &|r| format!("{:.4e}", r.mse_t), "–");
        row(
            "density error avg (%)",
            &|r| format!("{:.3}", r.density_error_avg_pct),
            "–",
        );
        row(
            "density error max (%)",
            &|r| format!("{:.1}", r.density_error_max_pct),
            "–",
        );
        row(
            "penetrations (particle-frames)",
            &|r| r.penetrations.to_string(),
            "–",
        );
        row("ms per step", &|r| format!("{:.1}", r.ms_per_step), "–");
        if self
            .columns
            .iter()
            .any(|c| c.report.solve_iterations_per_step > 0.0)
        {
            row(
                "solver iterations per step",
                &|r| format!("{:.1}", r.solve_iterations_per_step),
                "–",
            );
        }
        if columns.iter().any(|c| c.1.diverged_scenes > 0) {
            row(
                "diverged rollouts (non-finite)",
                &|r| r.diverged_scenes.to_string(),
                "–",
            );
        }
        out
    }

    /// Writes the figures as JSON: the network's at the top level, then `inertial`,
    /// `projected` and `constrained`.
    pub fn write_json(&self, path: &Path) -> Result<(), LearnError> {
        let (first, rest) = self
            .columns
            .split_first()
            .ok_or_else(|| LearnError::Invalid("no evaluated predictor".into()))?;
        let j = EvalJson {
            model: &first.report,
            model_file: &self.model,
            dataset_hash: &self.dataset_hash,
            inertial: &self.inertial,
            projected: rest
                .iter()
                .find(|c| c.name.ends_with("boundary projection"))
                .map(|c| &c.report),
            constrained: rest
                .iter()
                .filter(|c| {
                    c.name.contains("constraint") && !c.name.ends_with("boundary projection")
                })
                .collect(),
        };
        let text = serde_json::to_string_pretty(&j)
            .map_err(|e| file_error(path, format!("cannot encode: {e}")))?;
        rivulet_particles::atomic_write(path, |w| w.write_all(text.as_bytes()))
            .map_err(|e| file_error(path, format!("cannot write: {e}")))
    }
}

/// The compression max(ρ/ρ0 − 1, 0) of predicted frames, in percent: its mean over every
/// particle of every frame added, and its maximum.
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct DensityErrors {
    sum_pct: f64,
    count: usize,
    pub max_pct: f64,
}

impl DensityErrors {
    pub fn add_frame(&mut self, probe: &DensityProbe, positions: &[[f32; 3]]) {
        for r in probe.ratios(positions) {
            let e = (r - 1.0).max(0.0) as f64 * 100.0;
            self.sum_pct += e;
            self.count += 1;
            self.max_pct = self.max_pct.max(e);
        }
    }

    pub fn avg_pct(&self) -> f64 {
        self.sum_pct / self.count.max(1) as f64
    }
}

impl std::ops::Add for DensityErrors {
    type Output = DensityErrors;

    fn add(self, o: DensityErrors) -> DensityErrors {
        DensityErrors {
            sum_pct: self.sum_pct + o.sum_pct,
            count: self.count + o.count,
            max_pct: self.max_pct.max(o.max_pct),
        }
    }
}
