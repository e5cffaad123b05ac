//! `rivulet render`, `rivulet reconstruct` and `rivulet eval-recon`: particles ↔ frames
//! (the paper's §3.1 and Table 1), over the `rivulet-vision` crate.

use std::path::PathBuf;

use anyhow::{bail, Result};
use rivulet_particles::output::{prepare_output_dir, refuse_existing_file, resume_output_dir};
use rivulet_particles::write_json;
use rivulet_pipeline::recon_eval::{EvalReconParams, EvalRow};
use rivulet_scene::Scene;
use rivulet_vision::learned::{DepthNet, TrainOptions};
use rivulet_vision::outlier::OutlierOptions;
use rivulet_vision::render::{render_simulation, SimulationRender};
use rivulet_vision::request::{MlsOverrides, ReconstructRequest};
use rivulet_vision::segment::{SegmentMethod, SegmentOptions};
use rivulet_vision::sequence::{reconstruct_sequence, Event, FrameSource};
use rivulet_vision::Camera;
use rivulet_vision::{segment_net, segment_unet};

use crate::commands::bar;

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
    #[arg(long, default_value_t = rivulet_vision::render::SPLAT_SCALE)]
    pub splat_scale: f32,
    #[arg(long)]
    pub force: bool,
}

/// `rivulet render`.
pub fn render(args: &RenderArgs) -> Result<()> {
    let camera = Camera::load_or_builtin(&args.camera)?;
    let scene_name = args.scene.clone().or_else(|| {
        let p = args.simdir.join("scene.toml");
        p.exists().then(|| p.to_string_lossy().into_owned())
    });
    let scene = scene_name
        .as_deref()
        .map(Scene::load_or_builtin)
        .transpose()?;
    let pb = bar(
        0,
        "{spinner} [{elapsed_precise}] {bar:40} {pos}/{len} frames rendered ({eta} left)",
    );
    let summary = render_simulation(
        &SimulationRender {
            simdir: &args.simdir,
            camera,
            scene: scene.as_ref(),
            out: &args.out,
            radius: args.radius,
            splat_scale: args.splat_scale,
            depth: args.depth,
            masks: args.masks,
            video: args.video.as_deref().map(|v| (v, args.fps)),
            force: args.force,
        },
        |frames| pb.set_length(frames as u64),
        &|| pb.inc(1),
    );
    pb.finish_and_clear();
    let summary = summary?;
    if let (Some(asked), None) = (&args.video, &summary.video) {
        eprintln!(
            "note: ffmpeg is not installed, so no {} was written; the PNG frames are in {} (install ffmpeg, e.g. `apt-get install ffmpeg`, and rerun for an MP4)",
            asked.display(),
            args.out.display()
        );
    }
    eprintln!(
        "{} frames → {} ({:.1} ms per frame)",
        summary.frames,
        args.out.display(),
        summary.ms_per_frame
    );
    Ok(())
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
    #[arg(long, default_value_t = OutlierOptions::default().mean_k)]
    pub outlier_k: usize,
    /// Outlier removal: standard deviations above the mean (PCL's StddevMulThresh).
    #[arg(long, default_value_t = OutlierOptions::default().std_mul)]
    pub outlier_std: f32,
    /// Segmentation: `colour` (the colour difference to the background; opaque liquid),
    /// `structure` (also the change of local structure that refraction causes, shadows
    /// excepted, holes and fragment hulls filled; clear or tinted water) or `learned`
    /// (networks trained on path-traced footage; clear water; see --segment-model).
    #[arg(long, default_value = "colour")]
    pub segment: SegmentMethod,
    /// The learned segmenter: `default` (shipped: a convolutional and a per-pixel network,
    /// averaged), a file from `train-segment`, or several of these (`default` too),
    /// comma-separated, averaged.
    #[arg(long, default_value = "default")]
    pub segment_model: String,
    /// Without --depth: `inflation` (silhouette inflation about the mid-plane) or `learned`
    /// (the learned reconstruction predicts each frame's depth; see --recon-model).
    #[arg(long, default_value = "inflation")]
    pub recon: ReconMethod,
    /// The learned reconstruction's model: `default` (shipped) or a file from `train-recon`.
    #[arg(long, default_value = "default")]
    pub recon_model: String,
    /// Segmentation: closing radius (3 = 7×7; default 3 for colour, 5 for structure).
    #[arg(long)]
    pub close_radius: Option<u8>,
    /// Segmentation: opening radius (1 = 3×3).
    #[arg(long, default_value_t = SegmentOptions::default().open_radius)]
    pub open_radius: u8,
    /// Segmentation: differences below this (0–255) are never fluid (default 20 for colour,
    /// 14 for structure).
    #[arg(long)]
    pub min_difference: Option<u8>,
    /// Skip frames where no fluid is found (default: give them the particles of the previous
    /// frame, or of the first that shows fluid, and flag them).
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
    /// The request these arguments make.
    pub fn request(&self) -> Result<ReconstructRequest> {
        let frames = match (&self.frames, &self.video) {
            (Some(d), _) => FrameSource::Dir(d.clone()),
            (None, Some(v)) => FrameSource::Video(v.clone()),
            (None, None) => bail!("give --frames DIR or --video FILE"),
        };
        Ok(ReconstructRequest {
            frames,
            camera: self.camera.clone(),
            scene: self.scene.clone(),
            depth: self.depth.clone(),
            masks: self.masks.clone(),
            background: self.background.clone(),
            radius: self.radius,
            count: self.count,
            mid_depth: self.mid_depth,
            max_inflation: self.max_inflation,
            mls: (!self.no_mls).then_some(MlsOverrides {
                search_radius: self.mls_radius,
                sqr_gauss_param: self.mls_sqr_gauss,
                surface_only: self.mls_surface_only,
            }),
            outlier: (!self.no_outlier).then_some(OutlierOptions {
                mean_k: self.outlier_k,
                std_mul: self.outlier_std,
            }),
            segment: self.segment,
            segment_model: self.segment_model.clone(),
            close_radius: self.close_radius,
            open_radius: self.open_radius,
            min_difference: self.min_difference,
            learned_depth: (self.recon == ReconMethod::Learned).then(|| self.recon_model.clone()),
            skip_empty: self.skip_empty,
            resume: self.resume,
        })
    }
}

/// `rivulet reconstruct`.
pub fn reconstruct(args: &ReconstructArgs) -> Result<()> {
    let params = args.request()?.params()?;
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

/// How `reconstruct` gets depth without depth frames.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum ReconMethod {
    Inflation,
    Learned,
}

// ─────────────────────────── eval-recon ───────────────────────────

#[derive(clap::Args)]
pub struct EvalReconArgs {
    /// Built-in scenes or scene files to evaluate (default: the four falling shapes, unless
    /// --clips is given).
    #[arg(long = "shape")]
    pub shapes: Vec<String>,
    /// Clip folders to score as they are: frames, `background/background.png`, `masks/`,
    /// `depth/`, `truth/`, `camera.toml` and `scene.toml` (e.g. `bench/pathtraced/clips/*`).
    #[arg(long, num_args = 1..)]
    pub clips: Vec<PathBuf>,
    /// Segmentation: `colour`, `structure` or `learned` (see `rivulet reconstruct
    /// --segment`).
    #[arg(long, default_value = "colour")]
    pub segment: SegmentMethod,
    /// The learned segmenter: `default` (shipped: a convolutional and a per-pixel network,
    /// averaged), a file from `train-segment`, or several of these (`default` too),
    /// comma-separated, averaged.
    #[arg(long, default_value = "default")]
    pub segment_model: String,
    /// The learned reconstruction's model for the `learned` rows: `default` (shipped) or a
    /// file.
    #[arg(long, default_value = "default")]
    pub recon_model: String,
    /// Leave out the learned reconstruction's rows.
    #[arg(long)]
    pub no_learned: bool,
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
    /// Write side-by-side pictures (input frame | mask | the refined inflation reconstruction
    /// | the learned one, rendered from the same camera), one per shape or clip, into this
    /// folder.
    #[arg(long)]
    pub pictures: Option<PathBuf>,
    /// MLS search radius in metres (default 3r).
    #[arg(long)]
    pub mls_radius: Option<f32>,
    /// MLS: move only surface points (see `rivulet reconstruct --mls-surface-only`).
    #[arg(long)]
    pub mls_surface_only: Option<f32>,
    /// Outlier removal: neighbours per point.
    #[arg(long, default_value_t = OutlierOptions::default().mean_k)]
    pub outlier_k: usize,
    /// Outlier removal: standard deviations above the mean.
    #[arg(long, default_value_t = OutlierOptions::default().std_mul)]
    pub outlier_std: f32,
    /// Skip the EMD column (the exact assignment dominates the run time for large clouds).
    #[arg(long)]
    pub no_emd: bool,
    /// Replace an earlier --work folder, --json file and pictures.
    #[arg(long)]
    pub force: bool,
}

/// `rivulet eval-recon`: Table 1 for our data.
pub fn eval_recon(args: &EvalReconArgs) -> Result<Vec<EvalRow>> {
    let names: Vec<String> = if args.shapes.is_empty() && args.clips.is_empty() {
        rivulet_scene::FALLING_SHAPES.map(String::from).to_vec()
    } else {
        args.shapes.clone()
    };
    let scenes = names
        .iter()
        .map(|n| Scene::load_or_builtin(n))
        .collect::<Result<Vec<_>, _>>()?;
    let clip_names = args
        .clips
        .iter()
        .map(|c| c.file_name().map(|n| n.to_string_lossy().into_owned()));
    let pictures = scenes
        .iter()
        .map(|s| Some(s.name.clone()))
        .chain(clip_names)
        .filter_map(|n| Some(args.pictures.as_ref()?.join(format!("{}.png", n?))));
    for p in args.json.iter().cloned().chain(pictures) {
        refuse_existing_file(&p, args.force)?;
    }
    let _lock = prepare_output_dir(&args.work, args.force, false)?;
    let rows = rivulet_pipeline::recon_eval::eval_recon(&EvalReconParams {
        scenes,
        seconds: args.seconds,
        fps: args.fps,
        camera: Camera::load_or_builtin(&args.camera)?,
        work: args.work.clone(),
        pictures: args.pictures.clone(),
        mls_radius: args.mls_radius,
        mls_surface_only: args.mls_surface_only,
        outlier: OutlierOptions {
            mean_k: args.outlier_k,
            std_mul: args.outlier_std,
        },
        emd: !args.no_emd,
        clips: args.clips.clone(),
        segment: SegmentOptions::for_method_with_model(args.segment, &args.segment_model)?,
        learned: (!args.no_learned)
            .then(|| DepthNet::by_name(&args.recon_model))
            .transpose()?,
    })?;
    println!("{}", rivulet_pipeline::recon_eval::markdown(&rows));
    write_json(&args.work.join("summary.json"), &rows)?;
    if let Some(j) = &args.json {
        write_json(j, &rows)?;
    }
    Ok(rows)
}

// ─────────────────────────── train-recon ───────────────────────────

#[derive(clap::Args)]
pub struct TrainReconArgs {
    /// Clip folders with true masks and depth (e.g. `bench/pathtraced/clips/*`).
    #[arg(long, num_args = 1.., required = true)]
    pub clips: Vec<PathBuf>,
    /// The model file to write (safetensors).
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, default_value_t = TrainOptions::default().iterations)]
    pub iterations: usize,
    #[arg(long, default_value_t = TrainOptions::default().learning_rate)]
    pub lr: f32,
    /// eq. 14's α.
    #[arg(long, default_value_t = TrainOptions::default().orth_weight)]
    pub orth_weight: f32,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Replace an existing model file.
    #[arg(long)]
    pub force: bool,
}

/// `rivulet train-recon`: the learned reconstruction trained on clip folders.
pub fn train_recon(args: &TrainReconArgs) -> Result<()> {
    refuse_existing_file(&args.out, args.force)?;
    let opts = TrainOptions {
        iterations: args.iterations,
        learning_rate: args.lr,
        seed: args.seed,
        orth_weight: args.orth_weight,
    };
    let pb = bar(
        opts.iterations as u64,
        "{bar:40} {pos}/{len} {msg} [{elapsed_precise} < {eta_precise}]",
    );
    let (net, log) = rivulet_pipeline::recon_train::train_recon(&args.clips, &opts, |it, line| {
        pb.set_position(it as u64);
        if let Some(l) = line {
            pb.set_message(format!("CD {:.4} (2r)², orth {:.4}", l.chamfer, l.orth));
        }
    })?;
    pb.finish_and_clear();
    net.save(&args.out)?;
    let last = log.last().expect("iterations");
    println!(
        "{} iterations on {} frames in {} s: CD {:.4} (2r)², orth {:.4} → {}",
        opts.iterations,
        net.metadata.get("frames").map_or("?", String::as_str),
        net.metadata.get("wall_s").map_or("?", String::as_str),
        last.chamfer,
        last.orth,
        args.out.display()
    );
    Ok(())
}

// ─────────────────────────── train-segment ───────────────────────────

/// Which network `train-segment` trains.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum SegmenterNetwork {
    /// The convolutional U-Net (`rivulet_vision::segment_unet`).
    Unet,
    /// The per-pixel network over hand-made cues (`rivulet_vision::segment_net`).
    Pixel,
}

#[derive(clap::Args)]
pub struct TrainSegmentArgs {
    /// Clip folders with true masks and a clean plate (e.g. `bench/pathtraced/clips/*`).
    #[arg(long, num_args = 1.., required = true)]
    pub clips: Vec<PathBuf>,
    /// The model file to write (safetensors).
    #[arg(long)]
    pub out: PathBuf,
    /// The network to train.
    #[arg(long, value_enum, default_value_t = SegmenterNetwork::Unet)]
    pub network: SegmenterNetwork,
    /// Steps (default: 4000 for unet, the shipped model's, and 8000 for pixel).
    #[arg(long)]
    pub iterations: Option<usize>,
    /// The learning rate (default: 0.002 for unet, decayed by a cosine; 0.003 for pixel).
    #[arg(long)]
    pub lr: Option<f32>,
    /// Crops per step (unet, default 8) or pixels per step (pixel, default 1024).
    #[arg(long)]
    pub batch: Option<usize>,
    /// The side of the square training crops, a multiple of 8 (unet only).
    #[arg(long, default_value_t = segment_unet::TrainOptions::default().crop)]
    pub crop: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Continue a killed run from its checkpoint (unet: `OUT.checkpoint`, written every 100
    /// steps); the result is the same as an uninterrupted run's.
    #[arg(long)]
    pub resume: bool,
    /// Replace an existing model file (and start afresh over an existing checkpoint).
    #[arg(long)]
    pub force: bool,
}

/// `rivulet train-segment`: the learned segmenter trained on clip folders.
pub fn train_segment(args: &TrainSegmentArgs) -> Result<()> {
    refuse_existing_file(&args.out, args.force)?;
    if args.iterations == Some(0) || args.batch == Some(0) {
        bail!("--iterations and --batch must be positive");
    }
    let progress = |iterations: usize| {
        bar(
            iterations as u64,
            "{bar:40} {pos}/{len} {msg} [{elapsed_precise} < {eta_precise}]",
        )
    };
    // Both networks log the same lines (`segment_unet::TrainLog` is `segment_net`'s).
    let tick = |pb: &indicatif::ProgressBar, it: usize, line: Option<&segment_net::TrainLog>| {
        pb.set_position(it as u64);
        if let Some(l) = line {
            pb.set_message(format!("loss {:.4}", l.loss));
        }
    };
    match args.network {
        SegmenterNetwork::Unet => {
            let d = segment_unet::TrainOptions::default();
            let opts = segment_unet::TrainOptions {
                iterations: args.iterations.unwrap_or(d.iterations),
                learning_rate: args.lr.unwrap_or(d.learning_rate),
                batch: args.batch.unwrap_or(d.batch),
                crop: args.crop,
                seed: args.seed,
            };
            let checkpoint = segment_unet::Checkpoint::beside(&args.out, args.resume, args.force);
            let pb = progress(opts.iterations);
            let (net, log) = rivulet_pipeline::recon_train::train_unet_segmenter(
                &args.clips,
                &opts,
                Some(checkpoint),
                |it, line| tick(&pb, it, line),
            )?;
            pb.finish_and_clear();
            net.save(&args.out)?;
            println!(
                "{} iterations of {} crops of {} frames in {} s: loss {:.4} → {}",
                opts.iterations,
                opts.batch,
                net.metadata.get("frames").map_or("?", String::as_str),
                net.metadata.get("wall_s").map_or("?", String::as_str),
                log.last().expect("iterations").loss,
                args.out.display()
            );
        }
        SegmenterNetwork::Pixel => {
            if args.resume {
                bail!("--resume: the per-pixel network trains in seconds and keeps no checkpoint");
            }
            let d = segment_net::TrainOptions::default();
            let opts = segment_net::TrainOptions {
                iterations: args.iterations.unwrap_or(d.iterations),
                learning_rate: args.lr.unwrap_or(d.learning_rate),
                batch: args.batch.unwrap_or(d.batch),
                seed: args.seed,
            };
            let pb = progress(opts.iterations);
            let (net, log) =
                rivulet_pipeline::recon_train::train_segmenter(&args.clips, &opts, |it, line| {
                    tick(&pb, it, line)
                })?;
            pb.finish_and_clear();
            net.save(&args.out)?;
            println!(
                "{} iterations on {} pixels of {} frames in {} s: cross-entropy {:.4} → {}",
                opts.iterations,
                net.metadata.get("pixels").map_or("?", String::as_str),
                net.metadata.get("frames").map_or("?", String::as_str),
                net.metadata.get("wall_s").map_or("?", String::as_str),
                log.last().expect("iterations").loss,
                args.out.display()
            );
        }
    }
    Ok(())
}
