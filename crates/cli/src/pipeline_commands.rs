//! `rivulet run` (the paper's Algorithm 1, over `rivulet-pipeline`) and `rivulet demo`.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Result};
use indicatif::ProgressBar;
use rivulet_particles::output::{prepare_output_dir, resume_output_dir};
use rivulet_particles::FrameFormat;
use rivulet_pipeline::demo::{run_demo, DemoParams};
use rivulet_pipeline::{
    run_pipeline, FinetuneParams, Parameters, PredictParams, Progress, ReportParams, RunSummary,
    VelocityParams, ViscosityFitMethod,
};
use rivulet_scene::Scene;
use rivulet_vision::outlier::OutlierOptions;
use rivulet_vision::request::{MlsOverrides, ReconstructRequest};
use rivulet_vision::segment::SegmentMethod;
use rivulet_vision::sequence::FrameSource;
use rivulet_vision::Camera;

use crate::commands::bar;
use crate::vision_commands::ReconMethod;

#[derive(clap::Args, Clone)]
pub struct RunArgs {
    /// A folder of colour frames (PNG/JPEG, sorted by name), at the model's 50 fps.
    #[arg(long, conflicts_with = "video", required_unless_present = "video")]
    pub frames: Option<PathBuf>,
    /// A video file, decoded with the system ffmpeg.
    #[arg(long)]
    pub video: Option<PathBuf>,
    /// A camera TOML file, or `front` for the built-in frontal camera.
    #[arg(long)]
    pub camera: String,
    /// The scene's solids (TOML file or built-in name); fluid bodies and `duration` are
    /// not needed: the fluid comes from the video.
    #[arg(long)]
    pub scene: String,
    /// Frames to predict after the last observed one.
    #[arg(long)]
    pub predict: usize,
    #[arg(long)]
    pub out: PathBuf,
    /// A model file or training checkpoint, or `default` for the shipped model.
    #[arg(long, default_value = "default")]
    pub model: String,
    /// Continue an interrupted run in --out from its last finished stage.
    #[arg(long, conflicts_with = "force")]
    pub resume: bool,
    /// Replace an earlier rivulet run in --out.
    #[arg(long)]
    pub force: bool,
    /// A simulation folder with the true frames (frame k of the video is its frame k):
    /// error against frame in the report.
    #[arg(long)]
    pub truth: Option<PathBuf>,
    /// Particles per frame (default: frame 0's at the disc-exact inflation).
    #[arg(long)]
    pub count: Option<usize>,
    /// A clean plate (the scene without fluid); default: the median of the frames.
    #[arg(long)]
    pub background: Option<PathBuf>,
    /// Segmentation: `colour` (opaque liquid), `structure` or `learned` (clear or tinted
    /// water), as `reconstruct --segment`.
    #[arg(long, default_value = "colour")]
    pub segment: SegmentMethod,
    /// The learned segmenter: `default` (shipped: a convolutional and a per-pixel network,
    /// averaged), a file from `train-segment`, or several of these (`default` too),
    /// comma-separated, averaged.
    #[arg(long, default_value = "default")]
    pub segment_model: String,
    /// Without --depth: `inflation` or `learned`, as `reconstruct --recon`.
    #[arg(long, default_value = "inflation")]
    pub recon: ReconMethod,
    /// The learned reconstruction's model: `default` (shipped) or a file.
    #[arg(long, default_value = "default")]
    pub recon_model: String,
    /// Fluid masks, one per frame, instead of segmenting.
    #[arg(long)]
    pub masks: Option<PathBuf>,
    /// 16-bit depth PNGs (mm), one per frame.
    #[arg(long)]
    pub depth: Option<PathBuf>,
    /// Planar depth of the fluid's mid-plane without depth frames (default: the look-at
    /// point's).
    #[arg(long)]
    pub mid_depth: Option<f32>,
    /// The largest silhouette inflation tried before a frame is flagged.
    #[arg(long, default_value_t = 3.0)]
    pub max_inflation: f32,
    /// Skip MLS refinement.
    #[arg(long)]
    pub no_mls: bool,
    /// Skip statistical outlier removal.
    #[arg(long)]
    pub no_outlier: bool,
    /// Velocity smoothing radius in metres (0: none).
    #[arg(long, default_value_t = 0.15)]
    pub smooth: f32,
    /// Give every particle the mean velocity (free fall).
    #[arg(long)]
    pub mean_velocity: bool,
    /// Half-width in frames of the per-particle quadratic fit over the matched
    /// trajectories that gives each frame's velocity (0: the next-frame difference, eq. 2).
    #[arg(long, default_value_t = 3)]
    pub velocity_window: usize,
    /// Relax every observed frame to the liquid's density and the walls (positions only)
    /// before fine-tuning and prediction: a monocular reconstruction is denser than the
    /// liquid where the silhouette hides its depth.
    #[arg(long)]
    pub relax: bool,
    /// Fine-tuning iterations on the observed sequence (0: none).
    #[arg(long, default_value_t = 30)]
    pub finetune_iterations: usize,
    /// Fit the viscosity to the observed sequence (summary.json: viscosity_estimate,
    /// viscosity_interval); the estimate replaces --viscosity. `solver` (the default):
    /// the reference solver simulates from observed frames at each candidate viscosity;
    /// `network`: the model's viscosity input by its two-step error.
    #[arg(long, num_args = 0..=1, default_missing_value = "solver", value_name = "FIT")]
    pub fit_viscosity: Option<ViscosityFitMethod>,
    /// Fine-tuning learning rate.
    #[arg(long, default_value_t = 1e-4)]
    pub finetune_lr: f32,
    /// Prediction frames as ply, vtu (with a .pvd series) or bgeo.
    #[arg(long, default_value = "ply")]
    pub format: String,
    /// Also write a surface mesh of every predicted frame (`prediction/surface_NNNNN.obj`,
    /// splashsurf's marching cubes).
    #[arg(long)]
    pub surface: bool,
    /// Surface meshes: the marching-cubes cell edge, in particle radii.
    #[arg(long, default_value_t = 0.75, requires = "surface")]
    pub surface_cube_size: f32,
    /// Surface meshes: the kernel's support radius, in particle radii (splashsurf's 2 ×
    /// smoothing length).
    #[arg(long, default_value_t = 4.0, requires = "surface")]
    pub surface_support: f32,
    /// Leave out the safeguard after each step's constraint solve that pushes particles
    /// that still crossed a solid back out (on by default in `run`: the solve alone let
    /// 0–2 of ~400,000 particle-frames into solids in bench/pipeline/results.md).
    #[arg(long)]
    pub no_project_boundary: bool,
    /// Leave out the PBD density and boundary constraint solve (Algorithm 2) that follows
    /// each network step by default (it keeps reconstructed fluid out of the solids); with
    /// an energy model, its own solve: the network alone predicts.
    #[arg(long)]
    pub no_constrain: bool,
    /// The fluid's kinematic viscosity (m²/s), the model's viscosity input.
    #[arg(long, default_value_t = 0.01)]
    pub viscosity: f32,
    /// Stop the prediction when a particle gets faster than this (m/s).
    #[arg(long, default_value_t = 200.0)]
    pub max_speed: f32,
    /// Preview images per row of the report.
    #[arg(long, default_value_t = 5)]
    pub previews: usize,
}

impl RunArgs {
    fn parameters(&self) -> Result<Parameters> {
        let scene = Scene::load_or_builtin(&self.scene)?;
        let frames = match (&self.frames, &self.video) {
            (Some(d), _) => FrameSource::Dir(d.clone()),
            (None, Some(v)) => FrameSource::Video(v.clone()),
            (None, None) => bail!("give --frames DIR or --video FILE"),
        };
        // `reconstruct`'s defaults for what `run` has no flag for.
        let recon = ReconstructRequest {
            scene: Some(self.scene.clone()),
            depth: self.depth.clone(),
            masks: self.masks.clone(),
            background: self.background.clone(),
            count: self.count,
            mid_depth: self.mid_depth,
            max_inflation: self.max_inflation,
            mls: (!self.no_mls).then_some(MlsOverrides::default()),
            outlier: (!self.no_outlier).then_some(OutlierOptions::default()),
            segment: self.segment,
            segment_model: self.segment_model.clone(),
            learned_depth: (self.recon == ReconMethod::Learned).then(|| self.recon_model.clone()),
            resume: self.resume,
            ..ReconstructRequest::new(frames, self.camera.clone())
        };
        let format: FrameFormat = self.format.parse().map_err(anyhow::Error::msg)?;
        let mut p = Parameters::new(self.out.clone(), scene, recon.params()?);
        p.reconstruct.count = self.count;
        Ok(Parameters {
            velocity: VelocityParams {
                dt: 0.02,
                smooth: (self.smooth > 0.0).then_some(self.smooth),
                mean: self.mean_velocity,
                window: self.velocity_window,
                relax: self.relax,
            },
            finetune: FinetuneParams {
                iterations: self.finetune_iterations,
                learning_rate: self.finetune_lr,
                fit_viscosity: self.fit_viscosity,
                ..Default::default()
            },
            predict: PredictParams {
                model: self.model.clone(),
                frames: self.predict,
                format,
                project_boundary: !self.no_project_boundary,
                constrain: !self.no_constrain,
                max_speed: self.max_speed,
                viscosity: self.viscosity,
                surface: self.surface.then_some(rivulet_geometry::SurfaceOptions {
                    support_radius: self.surface_support,
                    cube_size: self.surface_cube_size,
                    ..Default::default()
                }),
            },
            report: ReportParams {
                truth: self.truth.clone(),
                previews: self.previews,
            },
            resume: self.resume,
            ..p
        })
    }
}

/// Draws the pipeline's progress: one line per stage, a bar within it.
fn progress_printer() -> impl FnMut(Progress) {
    let mut pb: Option<ProgressBar> = None;
    let mut stage = String::new();
    move |e| match e {
        Progress::Stage(s) => {
            if let Some(p) = pb.take() {
                p.finish_and_clear();
            }
            stage = s.to_string();
            eprintln!("stage: {s}");
        }
        Progress::Resumed(s) => eprintln!("stage: {s} (done by the earlier run; kept)"),
        Progress::Step {
            done,
            total,
            message,
        } => {
            let p = pb.get_or_insert_with(|| {
                bar(
                    total as u64,
                    &format!("  {stage:>14} [{{elapsed_precise}}] {{bar:30}} {{pos}}/{{len}} ({{eta}} left) {{msg}}"),
                )
            });
            p.set_position(done as u64);
            p.set_message(message);
        }
        Progress::Warning(w) => match &pb {
            Some(p) => p.suspend(|| eprintln!("warning: {w}")),
            None => eprintln!("warning: {w}"),
        },
    }
}

fn print_summary(s: &RunSummary) {
    let t = &s.stage_times_s;
    eprintln!(
        "{} observed frames of {} particles → {} predicted frames in {} ({:.0} s: reconstruction {:.1}, velocity {:.1}, fine-tuning {:.1}, prediction {:.1}, report {:.1})",
        s.frames_observed,
        s.particles,
        s.prediction.frames,
        s.out.display(),
        s.wall_s,
        t.reconstruct_s,
        t.velocity_s,
        t.finetune_s,
        t.predict_s,
        t.report_s
    );
    eprintln!(
        "fine-tuning err_n1 {:.3e} → {:.3e} m; prediction: {} penetrations, density error avg {:.3} %{}",
        s.finetune.err_n1_before,
        s.finetune.err_n1_after,
        s.prediction.penetrations,
        s.prediction.density_error_avg_pct,
        s.truth
            .as_ref()
            .map(|t| format!("; Chamfer distance to the truth {:.3e} m² (mean over predicted frames)", t.chamfer_mean))
            .unwrap_or_default()
    );
    if !s.flagged_frames.is_empty() {
        eprintln!(
            "warning: {} frame(s) could not be reconstructed as asked (flagged in summary.json and the report): {:?}",
            s.flagged_frames.len(),
            s.flagged_frames.iter().map(|f| f.frame).collect::<Vec<_>>()
        );
    }
}

/// `rivulet run`.
pub fn run(args: &RunArgs) -> Result<RunSummary> {
    let params = args.parameters()?;
    // Held until the run ends: a second job into the same folder is refused.
    let _lock = if args.resume {
        resume_output_dir(&args.out)?
    } else {
        prepare_output_dir(&args.out, args.force, false)?
    };
    let mut progress = progress_printer();
    let summary = run_pipeline(&params, &mut progress)?;
    print_summary(&summary);
    eprintln!("report: {}", args.out.join("report.html").display());
    Ok(summary)
}

/// The demo's sizes.
pub struct DemoOptions {
    /// Observed seconds (the video).
    pub observed_s: f64,
    /// Predicted seconds after it.
    pub predicted_s: f64,
    pub finetune_iterations: usize,
}

/// `rivulet demo`: the whole pipeline on the paper's §4.4 scene.
pub fn demo(out: &Path, opts: &DemoOptions) -> Result<()> {
    let started = Instant::now();
    let params = DemoParams {
        out: out.to_path_buf(),
        scene: Scene::builtin("cube_obstacles").expect("the demo's scene is built in")?,
        camera: Camera::builtin("cube_obstacles").expect("the demo's camera is built in")?,
        observed_s: opts.observed_s,
        predicted_s: opts.predicted_s,
        finetune_iterations: opts.finetune_iterations,
    };
    params.validate()?;
    let _lock = prepare_output_dir(out, false, true)?;
    let summary = run_demo(&params, &mut progress_printer())?;
    print_summary(&summary);
    eprintln!(
        "demo: done in {:.0} s. Open {} (the report); the frames are in {}",
        started.elapsed().as_secs_f64(),
        out.join("run/report.html").display(),
        out.display()
    );
    Ok(())
}
