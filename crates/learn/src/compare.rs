//! `rivulet compare`: the paper's Table 3 (err_n1, err_n2, whole_seq, mse_T, ms per step)
//! and its physical checks (density error, penetrations) for several models on the same
//! validation scenes, each figure also as a ratio against the first model, and the
//! error-against-frame curves of its Figure 3. The metrics are [`eval`](crate::eval)'s.

use std::path::{Path, PathBuf};

use plotters::prelude::*;
use serde::Serialize;

use crate::eval::{check_radius, load_validation, CurvePoint, EvalReport, Evaluation};
use crate::models::{self, LoadedModel};
use crate::{file_error, method_name, LearnError, Predictor};

/// What `rivulet compare` compares.
pub struct CompareJob {
    /// Model names (`default`, `default-cconv`, `default-energy`) or files; the first is
    /// the reference of the ratios.
    pub models: Vec<String>,
    pub data: PathBuf,
    /// Start frames for err_n1/err_n2 and scored frames of whole_seq: every N-th (DLF: 5).
    pub stride: usize,
    /// Only the first N validation scenes.
    pub scenes: Option<usize>,
}

/// One compared model.
#[derive(Clone, Debug)]
pub struct CompareRow {
    /// The name or file it was given as.
    pub model: String,
    /// What it is (e.g. `CConv + constraint (jacobi)`).
    pub predictor: String,
    pub report: EvalReport,
    /// The share of its constraint solves that reached c_threshold (none without a solve).
    pub converged_fraction: Option<f64>,
    /// Its solver method (none for a CConv model).
    pub solver_method: Option<String>,
    /// Each Table 3 figure divided by the first model's (none where that is 0).
    pub ratio_to_first: Ratios,
}

/// A row's figures over the first row's.
#[derive(Clone, Debug, Default, Serialize)]
pub struct Ratios {
    pub err_n1: Option<f64>,
    pub err_n2: Option<f64>,
    pub whole_seq: Option<f64>,
    #[serde(rename = "mse_T")]
    pub mse_t: Option<f64>,
    pub ms_per_step: Option<f64>,
    pub density_error_avg_pct: Option<f64>,
    pub density_error_max_pct: Option<f64>,
    pub penetrations: Option<f64>,
}

/// The figures of Table 3, in the table's order: (JSON key, row label, value).
fn figures(r: &EvalReport) -> [(&'static str, &'static str, f64); 8] {
    [
        ("err_n1", "err_n1 (m)", r.err_n1),
        ("err_n2", "err_n2 (m)", r.err_n2),
        ("whole_seq", "whole_seq (m)", r.whole_seq),
        ("mse_T", "mse_T (m², eq. 15)", r.mse_t),
        ("ms_per_step", "ms per step", r.ms_per_step),
        (
            "density_error_avg_pct",
            "density error avg (%)",
            r.density_error_avg_pct,
        ),
        (
            "density_error_max_pct",
            "density error max (%)",
            r.density_error_max_pct,
        ),
        (
            "penetrations",
            "penetrations (particle-frames)",
            r.penetrations as f64,
        ),
    ]
}

fn ratio(a: f64, b: f64) -> Option<f64> {
    (b != 0.0 && a.is_finite() && b.is_finite()).then(|| a / b)
}

impl Ratios {
    fn of(r: &EvalReport, first: &EvalReport) -> Ratios {
        let [a, b, c, d, e, f, g, h] = figures(r).map(|x| x.2);
        let [a0, b0, c0, d0, e0, f0, g0, h0] = figures(first).map(|x| x.2);
        Ratios {
            err_n1: ratio(a, a0),
            err_n2: ratio(b, b0),
            whole_seq: ratio(c, c0),
            mse_t: ratio(d, d0),
            ms_per_step: ratio(e, e0),
            density_error_avg_pct: ratio(f, f0),
            density_error_max_pct: ratio(g, g0),
            penetrations: ratio(h, h0),
        }
    }
}

/// The results of `rivulet compare`.
pub struct CompareOutcome {
    pub data: PathBuf,
    pub dataset_hash: String,
    pub scenes: usize,
    pub stride: usize,
    /// In the order given.
    pub rows: Vec<CompareRow>,
    pub notes: Vec<String>,
}

/// Progress of [`run_compare`]: scene `scene` of `scenes`, model `model`.
pub struct CompareProgress<'a> {
    pub done: usize,
    pub total: usize,
    pub model: &'a str,
}

/// Loads the models and the validation scenes of `job.data` and evaluates every model on
/// every scene. The models take turns scene by scene, so that their times per step are
/// measured under the same load.
pub fn run_compare(
    job: &CompareJob,
    mut progress: impl FnMut(CompareProgress),
) -> Result<CompareOutcome, LearnError> {
    if job.models.is_empty() {
        return Err(LearnError::Invalid(
            "--models needs at least one model".into(),
        ));
    }
    let loaded: Vec<LoadedModel> = job
        .models
        .iter()
        .map(|m| models::load(m))
        .collect::<Result<_, _>>()?;
    let val = load_validation(&job.data, job.scenes, loaded[0].architecture())?;
    for m in &loaded[1..] {
        check_radius(&val, m.architecture())?;
    }
    let mut notes = Vec::new();
    if let Some(note) = &val.note {
        notes.push(note.clone());
    }
    let mut evals = vec![Evaluation::default(); loaded.len()];
    let total = val.records.len() * loaded.len();
    for (k, rec) in val.records.iter().enumerate() {
        for (j, (m, e)) in loaded.iter().zip(&mut evals).enumerate() {
            progress(CompareProgress {
                done: k * loaded.len() + j,
                total,
                model: &m.spec,
            });
            e.add(m, rec, job.stride)?;
        }
    }
    progress(CompareProgress {
        done: total,
        total,
        model: "",
    });
    let reports: Vec<EvalReport> = evals.into_iter().map(Evaluation::finish).collect();
    let rows = loaded
        .iter()
        .zip(&reports)
        .map(|(m, r)| CompareRow {
            model: m.spec.clone(),
            predictor: m.name(),
            report: r.clone(),
            converged_fraction: (r.solves > 0)
                .then(|| 1.0 - r.unconverged_solves as f64 / r.solves as f64),
            solver_method: m.solver().map(|c| method_name(c.method).to_string()),
            ratio_to_first: Ratios::of(r, &reports[0]),
        })
        .collect();
    Ok(CompareOutcome {
        data: job.data.clone(),
        dataset_hash: val.dataset_hash,
        scenes: val.records.len(),
        stride: job.stride,
        rows,
        notes,
    })
}

/// A row of the JSON: the quoted keys first, in the quoted order, then the rest.
#[derive(Serialize)]
struct RowJson<'a> {
    model: &'a str,
    err_n1: f64,
    err_n2: f64,
    whole_seq: f64,
    #[serde(rename = "mse_T")]
    mse_t: f64,
    ms_per_step: f64,
    density_error_avg_pct: f64,
    density_error_max_pct: f64,
    penetrations: usize,
    predictor: &'a str,
    solver_method: Option<&'a str>,
    solver_iterations_per_step: f64,
    converged_fraction: Option<f64>,
    unconverged_solves: usize,
    solves: usize,
    diverged_scenes: usize,
    rollout_steps: usize,
    step_samples: usize,
    particle_frames: usize,
    ratio_to_first: &'a Ratios,
}

impl<'a> RowJson<'a> {
    fn of(r: &'a CompareRow) -> Self {
        let e = &r.report;
        RowJson {
            model: &r.model,
            err_n1: e.err_n1,
            err_n2: e.err_n2,
            whole_seq: e.whole_seq,
            mse_t: e.mse_t,
            ms_per_step: e.ms_per_step,
            density_error_avg_pct: e.density_error_avg_pct,
            density_error_max_pct: e.density_error_max_pct,
            penetrations: e.penetrations,
            predictor: &r.predictor,
            solver_method: r.solver_method.as_deref(),
            solver_iterations_per_step: e.solve_iterations_per_step,
            converged_fraction: r.converged_fraction,
            unconverged_solves: e.unconverged_solves,
            solves: e.solves,
            diverged_scenes: e.diverged_scenes,
            rollout_steps: e.rollout_steps,
            step_samples: e.step_samples,
            particle_frames: e.particle_frames,
            ratio_to_first: &r.ratio_to_first,
        }
    }
}

#[derive(Serialize)]
struct CompareJson<'a> {
    models: Vec<RowJson<'a>>,
    data: String,
    dataset_hash: &'a str,
    scenes: usize,
    stride: usize,
}

/// One SVG of [`CompareOutcome::write_svgs`]: its file, title, axis label, and the value
/// of a curve point.
struct Plot {
    file: &'static str,
    title: &'static str,
    y_label: &'static str,
    log: bool,
    value: fn(&CurvePoint) -> Option<f64>,
}

const PLOTS: [Plot; 4] = [
    Plot {
        file: "whole_seq.svg",
        title: "Distance to the nearest predicted particle (whole_seq's term)",
        y_label: "mean distance (m)",
        log: false,
        value: |c| c.nearest,
    },
    Plot {
        file: "mse.svg",
        title: "Squared error against the ground truth (eq. 15 at each frame)",
        y_label: "mean squared distance (m²)",
        log: true,
        value: |c| c.mse,
    },
    Plot {
        file: "density_error.svg",
        title: "Compression max(ρ/ρ0 − 1, 0)",
        y_label: "mean density error (%)",
        log: false,
        value: |c| (c.frame > 0).then_some(c.density_error_pct),
    },
    Plot {
        file: "penetrations.svg",
        title: "Particles inside a solid",
        y_label: "particles in a solid (%)",
        log: false,
        value: |c| (c.frame > 0).then_some(c.penetrations_pct),
    },
];

impl CompareOutcome {
    /// The Markdown table: one column per model, each figure of a later model followed by
    /// its ratio against the first.
    pub fn table(&self) -> String {
        let mut out = format!(
            "{} validation scenes of {} (stride {}); ratios against {}\n\n",
            self.scenes,
            self.data.display(),
            self.stride,
            self.rows[0].model
        );
        let head: Vec<String> = self
            .rows
            .iter()
            .map(|r| format!("{} ({})", r.model, r.predictor))
            .collect();
        out += &format!("| metric | {} |\n", head.join(" | "));
        out += &format!("|---|{}\n", "---|".repeat(self.rows.len()));
        let first = figures(&self.rows[0].report);
        for (i, &(_, label, _)) in first.iter().enumerate() {
            let cells: Vec<String> = self
                .rows
                .iter()
                .enumerate()
                .map(|(k, r)| {
                    let v = figures(&r.report)[i].2;
                    let text = match i {
                        0..=3 => format!("{v:.4e}"),
                        7 => format!("{v:.0}"),
                        _ => format!("{v:.2}"),
                    };
                    match (k, ratio(v, first[i].2)) {
                        (0, _) => text,
                        (_, Some(q)) => format!("{text} (×{q:.3})"),
                        (_, None) => text,
                    }
                })
                .collect();
            out += &format!("| {label} | {} |\n", cells.join(" | "));
        }
        let mut row = |label: &str, f: &dyn Fn(&CompareRow) -> String| {
            let cells: Vec<String> = self.rows.iter().map(f).collect();
            out += &format!("| {label} | {} |\n", cells.join(" | "));
        };
        row(
            "solver iterations per step",
            &|r| match r.converged_fraction {
                Some(_) => format!("{:.1}", r.report.solve_iterations_per_step),
                None => "–".into(),
            },
        );
        row(
            "solves that reached c_threshold",
            &|r| match r.converged_fraction {
                Some(f) => format!("{:.1} % ({} not)", 100.0 * f, r.report.unconverged_solves),
                None => "–".into(),
            },
        );
        row("diverged rollouts (non-finite)", &|r| {
            r.report.diverged_scenes.to_string()
        });
        out
    }

    /// One line per model whose solves did not all converge.
    pub fn warnings(&self) -> Vec<String> {
        self.rows
            .iter()
            .filter(|r| r.report.unconverged_solves > 0)
            .map(|r| {
                format!(
                    "{}: {} of {} constraint solves stopped at N_max above c_threshold; each took its best iterate",
                    r.model, r.report.unconverged_solves, r.report.solves
                )
            })
            .collect()
    }

    /// `{"models": [{"model": NAME, "err_n1", …}, …], …}` in the order given.
    pub fn write_json(&self, path: &Path) -> Result<(), LearnError> {
        let j = CompareJson {
            models: self.rows.iter().map(RowJson::of).collect(),
            data: self.data.display().to_string(),
            dataset_hash: &self.dataset_hash,
            scenes: self.scenes,
            stride: self.stride,
        };
        let text = serde_json::to_string_pretty(&j)
            .map_err(|e| file_error(path, format!("cannot encode: {e}")))?;
        rivulet_particles::atomic_write(path, |w| w.write_all(text.as_bytes()))
            .map_err(|e| file_error(path, format!("cannot write: {e}")))
    }

    /// One SVG per metric in `dir` (created if absent): its mean over the validation
    /// rollouts against the frame, one line per model. Returns the files written.
    pub fn write_svgs(&self, dir: &Path) -> Result<Vec<PathBuf>, LearnError> {
        std::fs::create_dir_all(dir).map_err(|e| file_error(dir, format!("cannot create: {e}")))?;
        let mut written = Vec::new();
        for plot in &PLOTS {
            let path = dir.join(plot.file);
            self.plot(plot, &path)
                .map_err(|e| file_error(&path, format!("cannot draw: {e}")))?;
            written.push(path);
        }
        Ok(written)
    }

    fn plot(&self, plot: &Plot, path: &Path) -> Result<(), Box<dyn std::error::Error>> {
        let series: Vec<Vec<(i64, f64)>> = self
            .rows
            .iter()
            .map(|r| {
                r.report
                    .curves
                    .iter()
                    .filter_map(|c| (plot.value)(c).map(|v| (c.frame as i64, v)))
                    // A log axis cannot show 0 (frame 0 of the distance errors).
                    .filter(|(_, v)| v.is_finite() && (!plot.log || *v > 0.0))
                    .collect()
            })
            .collect();
        let x_max = series.iter().flatten().map(|p| p.0).fold(1, i64::max);
        let values = || series.iter().flatten().map(|p| p.1);
        let (y_lo, y_hi) = (
            values().fold(f64::INFINITY, f64::min),
            values().fold(f64::NEG_INFINITY, f64::max),
        );
        // Drawn into memory, then written atomically: a failed or interrupted run never
        // leaves a half-written SVG under its name.
        let mut text = String::new();
        self.draw(plot, &series, x_max, (y_lo, y_hi), &mut text)?;
        rivulet_particles::atomic_write(path, |w| w.write_all(text.as_bytes()))?;
        Ok(())
    }

    fn draw(
        &self,
        plot: &Plot,
        series: &[Vec<(i64, f64)>],
        x_max: i64,
        (y_lo, y_hi): (f64, f64),
        text: &mut String,
    ) -> Result<(), Box<dyn std::error::Error>> {
        let svg = SVGBackend::with_string(text, (900, 540)).into_drawing_area();
        svg.fill(&WHITE)?;
        let caption = format!(
            "{} — mean over {} validation rollouts",
            plot.title, self.scenes
        );
        let mut chart = ChartBuilder::on(&svg);
        chart
            .caption(caption, ("sans-serif", 18))
            .margin(16)
            .x_label_area_size(48)
            .y_label_area_size(84);
        let colors = [
            RGBColor(31, 119, 180),
            RGBColor(214, 39, 40),
            RGBColor(44, 160, 44),
            RGBColor(148, 103, 189),
            RGBColor(255, 127, 14),
            RGBColor(23, 190, 207),
        ];
        // Draws the lines and the legend on either kind of y axis.
        macro_rules! draw {
            ($chart:expr) => {{
                let mut c = $chart;
                c.configure_mesh()
                    .x_desc("frame (1/50 s)")
                    .y_desc(plot.y_label)
                    .label_style(("sans-serif", 14))
                    .light_line_style(RGBColor(238, 238, 238))
                    .axis_desc_style(("sans-serif", 15))
                    .draw()?;
                for (k, (row, pts)) in self.rows.iter().zip(series).enumerate() {
                    let color = colors[k % colors.len()];
                    c.draw_series(LineSeries::new(pts.iter().copied(), color.stroke_width(2)))?
                        .label(format!("{} ({})", row.model, row.predictor))
                        .legend(move |(x, y)| {
                            PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
                        });
                }
                c.configure_series_labels()
                    .position(SeriesLabelPosition::UpperRight)
                    .background_style(WHITE.mix(0.85))
                    .border_style(BLACK)
                    .label_font(("sans-serif", 14))
                    .draw()?;
            }};
        }
        if plot.log {
            // Whole decades, so that the axis always carries labelled powers of ten.
            let (lo, hi) = if y_lo.is_finite() && y_hi > 0.0 {
                // A decade of headroom above the curves for the legend.
                (
                    10f64.powf(y_lo.log10().floor()),
                    10f64.powf((y_hi.log10() + 1.0).ceil()),
                )
            } else {
                (1e-6, 1.0)
            };
            draw!(chart.build_cartesian_2d(0..x_max, (lo..hi).log_scale())?);
        } else {
            // Headroom above the curves for the legend.
            let hi = if y_hi.is_finite() && y_hi > 0.0 {
                y_hi * 1.35
            } else {
                1.0
            };
            draw!(chart.build_cartesian_2d(0..x_max, 0f64..hi)?);
        }
        svg.present()?;
        Ok(())
    }
}
