//! `curio`: run contextual policy search experiments.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use curio_learner::experiment::ExperimentFile;
use curio_learner::plot;
use curio_learner::run::{self, RunOptions, Summary};

/// Contextual policy search with artificial curiosity (REPS, LocalREPS,
/// ActiveREPS, SAGG-RIAC).
#[derive(Debug, Parser)]
#[command(name = "curio", version)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run an experiment file with in-process worker threads.
    ///
    /// Writes config.toml, metrics.csv, contexts.csv, checkpoint.bin (after
    /// every iteration), summary.json and plots/ into the run directory.
    Run {
        /// The experiment file (TOML), e.g. deploy/experiments/reaching-reps.toml.
        experiment: PathBuf,
        /// Run directory [default: runs/<file stem>, or runs/<file stem>-N
        /// with the first free N if that holds a run already].
        #[arg(long)]
        out: Option<PathBuf>,
        /// Override the file's seed.
        #[arg(long)]
        seed: Option<u64>,
        /// Override the number of trials.
        #[arg(long)]
        trials: Option<u32>,
        /// Override the number of iterations.
        #[arg(long)]
        iterations: Option<u32>,
        /// Worker threads (also used for the trials' learner steps).
        #[arg(long, default_value_t = default_threads())]
        threads: usize,
        /// No progress bar.
        #[arg(long)]
        quiet: bool,
    },
    /// Continue an interrupted run from its last checkpoint; the result is
    /// bit-identical to an uninterrupted run.
    Resume {
        /// The run directory.
        dir: PathBuf,
        /// Worker threads.
        #[arg(long, default_value_t = default_threads())]
        threads: usize,
        /// No progress bar.
        #[arg(long)]
        quiet: bool,
    },
    /// Overlay the eval learning curves of several runs in one PNG.
    Plot {
        /// Run directories.
        #[arg(required = true)]
        dirs: Vec<PathBuf>,
        /// The image to write.
        #[arg(long, default_value = "comparison.png")]
        out: PathBuf,
    },
}

/// More threads than this are surely a typo.
const MAX_THREADS: usize = 1024;

fn check_threads(threads: usize) -> Result<()> {
    if threads == 0 || threads > MAX_THREADS {
        bail!("--threads must be between 1 and {MAX_THREADS}, got {threads}");
    }
    Ok(())
}

fn default_threads() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// `base/stem`, or `base/stem-N` for the first `N ≥ 2` that is not taken.
fn free_run_dir(base: &Path, stem: &str) -> PathBuf {
    let first = base.join(stem);
    if !first.exists() {
        return first;
    }
    (2..).map(|n| base.join(format!("{stem}-{n}"))).find(|p| !p.exists()).expect("some name is free")
}

fn print_summary(dir: &Path, s: &Summary) {
    println!(
        "final eval reward {:.4} ± {:.4} over {} trial(s); {} episodes in {:.1} s ({:.0} episodes/s)",
        s.final_eval_reward_mean,
        s.final_eval_reward_std,
        s.final_eval_reward.len(),
        s.episodes,
        s.wall_s,
        s.episodes_per_s
    );
    println!(
        "results in {}: metrics.csv, contexts.csv, summary.json, plots/learning_curve.png, plots/contexts.png",
        dir.display()
    );
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Run { experiment, out, seed, trials, iterations, threads, quiet } => {
            let text = std::fs::read_to_string(&experiment)
                .with_context(|| format!("cannot read experiment file {}", experiment.display()))?;
            let mut file =
                ExperimentFile::from_toml(&text).with_context(|| format!("in {}", experiment.display()))?;
            let stem =
                experiment.file_stem().map_or_else(|| "run".to_owned(), |s| s.to_string_lossy().into_owned());
            if file.name.is_empty() {
                file.name = stem.clone();
            }
            file.seed = seed.unwrap_or(file.seed);
            file.trials = trials.unwrap_or(file.trials);
            file.iterations = iterations.unwrap_or(file.iterations);
            check_threads(threads)?;
            let dir = out.unwrap_or_else(|| free_run_dir(&PathBuf::from("runs"), &stem));
            let summary = run::start(&file, &dir, RunOptions { threads, progress: !quiet, stop_after: None })
                .with_context(|| format!("run of {}", experiment.display()))?;
            print_summary(&dir, &summary);
        }
        Command::Resume { dir, threads, quiet } => {
            check_threads(threads)?;
            let summary = run::resume(&dir, RunOptions { threads, progress: !quiet, stop_after: None })
                .with_context(|| format!("resume of {}", dir.display()))?;
            print_summary(&dir, &summary);
        }
        Command::Plot { dirs, out } => {
            plot::overlay(&dirs, &out)?;
            println!("wrote {}", out.display());
        }
    }
    Ok(())
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_env("CURIO_LOG").unwrap_or_else(|_| "warn".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
