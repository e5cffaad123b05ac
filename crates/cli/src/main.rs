//! The `rivulet` command line: a thin layer over the library crates.

mod cconv_commands;
mod commands;
mod matching_commands;
mod pipeline_commands;
mod vision_commands;

use std::path::PathBuf;

use clap::{Parser, Subcommand};

/// mimalloc keeps freed multi-MiB buffers for reuse; glibc returns them to the OS, and the
/// page faults of re-mapping them were 10–15 % of a training step.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Parser)]
#[command(
    name = "rivulet",
    version,
    about = "A neural fluid simulator: video → particles → prediction"
)]
struct Cli {
    /// Worker threads (default: all cores).
    #[arg(long, global = true)]
    threads: Option<usize>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// The whole pipeline on the paper's §4.4 scene: the reference solver simulates a cube
    /// of liquid falling into a container with obstacles, `render` films its first second,
    /// `run` reconstructs, fine-tunes and predicts the next seconds, compared with the truth.
    Demo {
        #[arg(long, default_value = "out/demo")]
        out: PathBuf,
        /// Observed seconds (the video).
        #[arg(long, default_value_t = 1.0)]
        observed: f64,
        /// Predicted seconds after the video.
        #[arg(long, default_value_t = 3.0)]
        predicted: f64,
        /// Fine-tuning iterations.
        #[arg(long, default_value_t = 20)]
        finetune_iterations: usize,
    },
    /// The paper's Algorithm 1: a video and the scene's solids → reconstructed particles,
    /// velocities, fine-tuning, a prediction, report.html and summary.json.
    Run(Box<pipeline_commands::RunArgs>),
    /// Simulates a scene with the reference DFSPH solver and writes its frames.
    Simulate(commands::SimulateArgs),
    /// Lists the built-in scenes, or prints one (`rivulet scenes dam_break`); with `--obj DIR`,
    /// writes the scene's solids (a built-in scene or a scene file) as OBJ meshes.
    Scenes {
        name: Option<String>,
        /// Write `container.obj` and `obstacle_K.obj` (world coordinates) into this folder.
        #[arg(long, requires = "name")]
        obj: Option<PathBuf>,
    },
    /// Generates a Liquid3D-style dataset of random scenes (resumable), and prints each
    /// scene's fast-particle statistics.
    Dataset(commands::DatasetArgs),
    /// Checks the shard folders of a `dataset --shard K/N` job (hashes, coverage) and
    /// merges them into one dataset.
    DatasetMerge {
        /// The merged dataset's folder (absent or empty).
        #[arg(long)]
        out: PathBuf,
        /// The shards' --out folders.
        #[arg(required = true)]
        shards: Vec<PathBuf>,
    },
    /// Prints the container, obstacle and fast-particle statistics of an existing dataset
    /// folder, computed from its records.
    DatasetStats {
        dir: PathBuf,
        /// Also write them as JSON.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Converts a particle file between formats (by extension: .ply, .vtu, .vtk, .bgeo,
    /// .bgeo.gz), e.g. a SPlisHSPlasH export to PLY; particles come out sorted by id.
    Convert {
        input: PathBuf,
        output: PathBuf,
        #[arg(long)]
        force: bool,
    },
    /// Benchmarks (`rivulet bench cconv`).
    Bench {
        #[command(subcommand)]
        what: cconv_commands::BenchWhat,
    },
    /// Evaluates a CConv model on a dataset's validation scenes (DLF's metrics and more).
    Eval(cconv_commands::EvalArgs),
    /// Predicts frames with a CConv model from initial particles in a scene.
    Predict(cconv_commands::PredictArgs),
    /// Table 3 and Figure 3 for several models on a dataset's validation scenes, as ratios
    /// against the first.
    Compare(cconv_commands::CompareArgs),
    /// Trains the CConv network on a dataset (checkpoints; --resume continues bit for bit).
    Train(cconv_commands::TrainArgs),
    /// Turns a SPlisHSPlasH output folder (BGEO or VTK frames) into a dataset scene file.
    ImportSplishsplash(commands::ImportArgs),
    /// Renders particle frames to PNG (and depth, masks, MP4) from a pinhole camera.
    Render(vision_commands::RenderArgs),
    /// Frames or a video → fluid masks and a particle cloud per frame (§3.1).
    Reconstruct(vision_commands::ReconstructArgs),
    /// Table 1 for our data: the four falling shapes simulated, rendered, reconstructed.
    EvalRecon(vision_commands::EvalReconArgs),
    /// Trains the learned monocular reconstruction (eq. 12–14) on clip folders with true
    /// masks and depth.
    TrainRecon(vision_commands::TrainReconArgs),
    /// Trains the learned segmenter on clip folders with true masks and a clean plate.
    TrainSegment(vision_commands::TrainSegmentArgs),
    /// Infers particle velocities from two frames (or a folder of frames) by matching (§3.1).
    Velocity(matching_commands::VelocityArgs),
    /// Writes the optimal one-to-one assignment between two clouds, with its certificate.
    Match(matching_commands::MatchArgs),
    /// Reproduces Table 2: velocity MSE of nearest, optimal and mean matching on falling shapes.
    EvalVelocity(matching_commands::EvalVelocityArgs),
}

fn main() {
    let cli = Cli::parse();
    if let Some(n) = cli.threads {
        if let Err(e) = rayon::ThreadPoolBuilder::new()
            .num_threads(n.max(1))
            .build_global()
        {
            eprintln!("error: cannot set up {n} threads: {e}");
            std::process::exit(2);
        }
    }
    let result = match cli.command {
        Command::Demo {
            out,
            observed,
            predicted,
            finetune_iterations,
        } => pipeline_commands::demo(
            &out,
            &pipeline_commands::DemoOptions {
                observed_s: observed,
                predicted_s: predicted,
                finetune_iterations,
            },
        ),
        Command::Run(args) => pipeline_commands::run(&args).map(|_| ()),
        Command::Simulate(args) => commands::simulate(&args).map(|_| ()),
        Command::Scenes { name, obj } => commands::scenes(name.as_deref(), obj.as_deref()),
        Command::Convert {
            input,
            output,
            force,
        } => commands::convert(&input, &output, force),
        Command::Dataset(args) => commands::dataset(args),
        Command::DatasetMerge { out, shards } => commands::dataset_merge(&out, &shards),
        Command::DatasetStats { dir, json } => commands::dataset_stats(&dir, json.as_deref()),
        Command::Train(args) => cconv_commands::train(args),
        Command::Bench { what } => cconv_commands::bench(what),
        Command::Eval(args) => cconv_commands::eval(args),
        Command::Predict(args) => cconv_commands::predict(args),
        Command::Compare(args) => cconv_commands::compare(args),
        Command::ImportSplishsplash(args) => commands::import_splishsplash(&args),
        Command::Render(a) => vision_commands::render(&a),
        Command::Reconstruct(a) => vision_commands::reconstruct(&a),
        Command::EvalRecon(a) => vision_commands::eval_recon(&a).map(|_| ()),
        Command::TrainRecon(a) => vision_commands::train_recon(&a),
        Command::TrainSegment(a) => vision_commands::train_segment(&a),
        Command::Velocity(args) => matching_commands::velocity(&args),
        Command::Match(args) => matching_commands::match_clouds(&args),
        Command::EvalVelocity(args) => matching_commands::eval_velocity(&args),
    };
    if let Err(e) = result {
        eprintln!("error: {}", error_chain(&e));
        std::process::exit(1);
    }
}

/// The error and its causes, as `{e:#}` joins them, except that a cause already spelled out
/// in the message before it is left out: the libraries' errors name the file and put their
/// source in their own message (`{path}: {source}`), and anyhow would print it twice.
fn error_chain(e: &anyhow::Error) -> String {
    let mut text = e.to_string();
    for cause in e.chain().skip(1) {
        let cause = cause.to_string();
        if !text.contains(&cause) {
            text.push_str(": ");
            text.push_str(&cause);
        }
    }
    text
}

#[cfg(test)]
mod tests {
    use super::error_chain;

    #[test]
    fn a_source_in_the_message_is_printed_once() {
        let io = std::io::Error::new(std::io::ErrorKind::NotFound, "No such file or directory");
        let e = anyhow::Error::from(rivulet_particles::FormatError::io("/nowhere/a.ply", io));
        assert_eq!(error_chain(&e), "/nowhere/a.ply: No such file or directory");
        // A cause that the message does not spell out is still shown.
        let e = anyhow::anyhow!("disk full").context("writing /tmp/x.ply");
        assert_eq!(error_chain(&e), "writing /tmp/x.ply: disk full");
    }
}
