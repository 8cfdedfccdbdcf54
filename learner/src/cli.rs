//! The `curio` command line.

use std::ffi::OsString;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicI32, Ordering};

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand, ValueEnum};

use crate::experiment::ExperimentFile;
use crate::plot;
use crate::run::{self, RunOptions, Summary, Transport};

/// `println!` that does not panic: a closed or full stdout (`curio … |
/// head`) loses the line, nothing else; the results are in the run
/// directory.
macro_rules! say {
    ($($arg:tt)*) => {{
        let _ = writeln!(std::io::stdout().lock(), $($arg)*);
    }};
}

/// `eprintln!` that does not panic on a closed or full stderr.
macro_rules! tell {
    ($($arg:tt)*) => {{
        let _ = writeln!(std::io::stderr().lock(), $($arg)*);
    }};
}

/// Contextual policy search with artificial curiosity (REPS, LocalREPS,
/// ActiveREPS, SAGG-RIAC).
///
/// `curio run EXP.toml` runs an experiment with worker threads in this
/// process; `--transport shm --workers N` runs its episodes in N worker
/// processes on this host instead, with bit-identical results.
#[derive(Debug, Parser)]
#[command(name = "curio", version)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run an experiment file.
    ///
    /// Writes config.toml, metrics.csv, contexts.csv, checkpoint.bin (after
    /// every iteration), summary.json and plots/ into the run directory.
    /// The results do not depend on the transport, the number of workers or
    /// threads, or on workers that die along the way.
    Run {
        /// The experiment file (TOML), e.g. deploy/experiments/reaching-reps.toml.
        experiment: PathBuf,
        /// Run directory [default: runs/<file stem>, or runs/<file stem>-N
        /// with the first free N if that holds a run already]. A directory
        /// that holds run output is refused unless --overwrite.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Replace the run in --out: its outputs are removed first.
        #[arg(long)]
        overwrite: bool,
        /// Override the file's seed.
        #[arg(long)]
        seed: Option<u64>,
        /// Override the number of trials.
        #[arg(long)]
        trials: Option<u32>,
        /// Override the number of iterations.
        #[arg(long)]
        iterations: Option<u32>,
        #[command(flatten)]
        exec: ExecArgs,
    },
    /// Continue an interrupted run from its last checkpoint; the result is
    /// bit-identical to an uninterrupted run.
    ///
    /// config.toml must still hold the experiment the run started with;
    /// only the number of iterations can change, with --iterations.
    Resume {
        /// The run directory.
        dir: PathBuf,
        /// Set the number of iterations: more extends a finished or
        /// interrupted run (bit-identically to a run started with that many),
        /// fewer ends it sooner; recorded in config.toml.
        #[arg(long)]
        iterations: Option<u32>,
        #[command(flatten)]
        exec: ExecArgs,
    },
    /// Run episodes for a learner: the same program as `curio-worker`.
    #[cfg(feature = "shm")]
    Worker(curio_worker::cli::WorkerArgs),
    /// Show a running cluster: its workers (host, transport, capacity,
    /// episodes done, rejected results, last seen), open leases, the
    /// iteration of each trial and episodes/s over the last 10 s.
    #[cfg(feature = "zenoh")]
    Status {
        /// The learner's endpoint, e.g. tcp/learner-host:7447.
        #[arg(long, value_name = "ENDPOINT", required = true)]
        connect: Vec<String>,
        /// Only this run [default: every run of the learner].
        #[arg(long = "run", value_name = "RUN_ID")]
        run_id: Option<String>,
        /// A zenoh configuration file (JSON5), as the workers use.
        #[arg(long, value_name = "FILE")]
        zenoh_config: Option<PathBuf>,
        /// Print a JSON array with one status per run instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Overlay the eval learning curves of several runs in one PNG.
    Plot {
        /// Run directories.
        #[arg(required = true)]
        dirs: Vec<PathBuf>,
        /// The image to write.
        #[arg(long, default_value = "comparison.png")]
        out: PathBuf,
        /// Overlay the train curves instead (the reward on the contexts each
        /// run sampled).
        #[arg(long)]
        train: bool,
    },
    /// Draw what a run's policy does: the reward over the context box and,
    /// for table tennis and reaching, the episodes themselves.
    ///
    /// Plays the mean action of one trial's policy from the run's last
    /// checkpoint on the task (built-in tasks, REPS runs) and writes
    /// plots/reward_map.png, and plots/paths.png (table tennis: ball and
    /// racket seen from above and from the side) or plots/poses.png
    /// (reaching: the arm's final pose).
    Show {
        /// The run directory.
        dir: PathBuf,
        /// The trial whose policy is shown.
        #[arg(long, default_value_t = 0)]
        trial: u32,
        /// A context of an episode to draw, e.g. --context=-6.2,0.3 (repeat
        /// for several) [default: the box's centre and four points near its
        /// corners].
        #[arg(long = "context", value_name = "X,Y", allow_hyphen_values = true)]
        contexts: Vec<String>,
        /// Grid points per context dimension of the reward map.
        #[arg(long, default_value_t = 41, value_parser = clap::value_parser!(u32).range(2..=400))]
        grid: u32,
        /// Show the policy after this iteration [default: the last finished
        /// one]: the run is replayed from its seed to there (bit-identical)
        /// and the pictures go to plots/iteration-N/.
        #[arg(long, value_name = "N")]
        iteration: Option<u32>,
    },
}

/// Where episodes run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum TransportKind {
    /// Worker threads in this process.
    Inproc,
    /// Worker processes on this host over shared memory (iceoryx2).
    Shm,
}

/// How a run executes: the same for `run` and `resume`, none of it changes
/// the results.
#[derive(Debug, Args)]
struct ExecArgs {
    /// Worker threads (also used for the trials' learner steps).
    #[arg(long, default_value_t = default_threads())]
    threads: usize,
    #[command(flatten)]
    transport: TransportArgs,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
    /// Time every iteration's stages (dual, mixture fit, snapshot,
    /// sampling, episodes, outputs); print them at the end and add them to
    /// summary.json as `profile`.
    #[arg(long)]
    profile: bool,
    /// Checkpoint at most this often, in seconds of wall time; the first
    /// and last iteration, and the one a signal stops, are always
    /// checkpointed, and every iteration's rows reach the tables as it
    /// ends. After a crash `curio resume` computes the iterations since the
    /// last checkpoint again, bit for bit. 0 checkpoints every iteration.
    #[arg(long, value_name = "SECONDS", default_value_t = run::DEFAULT_CHECKPOINT_EVERY.as_secs_f64())]
    checkpoint_every: f64,
}

/// A day: a longer --checkpoint-every is surely a typo.
const MAX_CHECKPOINT_EVERY_S: f64 = 86_400.0;

impl ExecArgs {
    fn options(self, dir: &Path, task_id: &str) -> Result<RunOptions> {
        check_threads(self.threads)?;
        let checkpoint_every = checkpoint_interval(self.checkpoint_every)?;
        let transport = self.transport.resolve(dir, task_id, self.quiet)?;
        Ok(RunOptions {
            transport,
            threads: self.threads,
            progress: !self.quiet,
            profile: self.profile,
            checkpoint_every,
            ..RunOptions::default()
        })
    }
}

/// `--checkpoint-every` as a duration: a number of seconds from 0 to a day.
fn checkpoint_interval(seconds: f64) -> Result<std::time::Duration> {
    if !(0.0..=MAX_CHECKPOINT_EVERY_S).contains(&seconds) {
        bail!("--checkpoint-every must be between 0 and {MAX_CHECKPOINT_EVERY_S} seconds, got {seconds}");
    }
    Ok(std::time::Duration::from_secs_f64(seconds))
}

#[derive(Debug, Args)]
struct TransportArgs {
    /// Where episodes run.
    #[arg(long, value_enum, default_value_t = TransportKind::Inproc)]
    transport: TransportKind,
    /// Worker processes to start with --transport shm; 0 starts none and
    /// waits for workers started by hand (the run id is printed).
    #[arg(long, default_value_t = default_threads())]
    workers: usize,
    /// Threads of each started worker process.
    #[arg(long, default_value_t = 1)]
    worker_threads: u32,
    /// The run id workers join with [default: the run directory's name and
    /// this process's id; with --listen the run directory's name, so that a
    /// resumed run keeps it].
    #[arg(long)]
    run_id: Option<String>,
    /// The worker program to start [default: this program's `worker`
    /// command].
    #[arg(long, value_name = "PATH")]
    worker_bin: Option<PathBuf>,
    /// An extra argument for every started worker, e.g.
    /// `--worker-arg=--sleep-us=500`; repeat for several.
    #[arg(long, value_name = "ARG", allow_hyphen_values = true)]
    worker_arg: Vec<OsString>,
    /// Serve workers on other hosts too: listen on this zenoh endpoint, e.g.
    /// tcp/0.0.0.0:7447 (repeat for several). Local worker processes
    /// (--workers) join the same pool; --workers 0 runs remote workers only.
    #[arg(long, value_name = "ENDPOINT")]
    listen: Vec<String>,
    /// Workers that must have joined before the first iteration
    /// [default: 1 with --listen, none otherwise].
    #[arg(long, value_name = "K")]
    min_workers: Option<u32>,
    /// A zenoh configuration file (JSON5) for --listen: TLS, user and
    /// password, access control; see deploy/zenoh/learner.json5.
    #[arg(long, value_name = "FILE", requires = "listen")]
    zenoh_config: Option<PathBuf>,
    /// The longest a worker has to report a lease, in milliseconds, before
    /// its episodes go to another worker (deadlines adapt to observed lease
    /// times below this); raise it for slow simulators. A hardware worker's
    /// leases follow the episode time it declares instead and stay with it
    /// while it lives.
    #[arg(long, default_value_t = 30_000)]
    lease_deadline_ms: u64,
}

/// More threads or workers than this are surely a typo.
const MAX_THREADS: usize = 1024;

/// `name` reduced to the characters a run id may hold, with this process's
/// id appended.
#[cfg(feature = "shm")]
fn default_run_id(dir: &Path) -> String {
    let name = dir.file_name().map_or_else(|| "run".into(), |n| n.to_string_lossy().into_owned());
    let mut id: String = name
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '_' { c } else { '_' })
        .collect();
    id.truncate(48);
    format!("{id}-{}", std::process::id())
}

/// `dir`'s name reduced to the characters a run id may hold: the same for
/// every invocation on the directory, so a resumed network run keeps its id.
#[cfg(feature = "zenoh")]
fn stable_run_id(dir: &Path) -> String {
    let name = std::fs::canonicalize(dir)
        .ok()
        .and_then(|d| d.file_name().map(|n| n.to_string_lossy().into_owned()))
        .or_else(|| dir.file_name().map(|n| n.to_string_lossy().into_owned()))
        .unwrap_or_else(|| "run".into());
    let mut id: String = name
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '_' { c } else { '_' })
        .collect();
    id.truncate(64);
    id
}

/// What a worker on another host connects to, for a learner listening on
/// `listen`: an unspecified address becomes this host's name.
#[cfg(feature = "zenoh")]
fn join_endpoint(listen: &str) -> String {
    let host = curio_worker::runtime::host_name();
    listen.replacen("0.0.0.0", &host, 1).replacen("[::]", &host, 1)
}

impl TransportArgs {
    /// The transport, printing how to add workers for shm.
    fn resolve(self, dir: &Path, task_id: &str, quiet: bool) -> Result<Transport> {
        if !self.listen.is_empty() {
            return self.net(dir, task_id, quiet);
        }
        if let Some(k) = self.min_workers
            && k > u32::from(u16::MAX)
        {
            bail!("--min-workers must be at most {}, got {k}", u16::MAX);
        }
        match self.transport {
            TransportKind::Inproc if self.min_workers.is_some() => {
                bail!("--min-workers needs worker processes: add --transport shm or --listen ENDPOINT")
            }
            TransportKind::Inproc => Ok(Transport::InProcess),
            TransportKind::Shm => self.shm(dir, task_id, quiet),
        }
    }

    #[cfg(feature = "zenoh")]
    fn net(self, dir: &Path, task_id: &str, quiet: bool) -> Result<Transport> {
        use crate::run::net::NetTransportSettings;
        let min_workers = self.min_workers.unwrap_or(1);
        if min_workers > u32::from(u16::MAX) {
            bail!("--min-workers must be at most {}, got {min_workers}", u16::MAX);
        }
        let listen = self.listen.clone();
        let config = self.zenoh_config.clone();
        let run_id = match &self.run_id {
            Some(id) => id.clone(),
            None => stable_run_id(dir),
        };
        curio_proto::RunId::new(&run_id).context("--run-id")?;
        let endpoints: Vec<&str> = listen.iter().map(String::as_str).collect();
        let mut settings = NetTransportSettings::new(&run_id, task_id, &endpoints);
        settings.net.config_file = config;
        settings.min_workers = min_workers;
        settings.lease.lease_deadline_ms = self.lease_deadline_ms;
        #[cfg(feature = "shm")]
        {
            let workers = self.workers;
            let mut me = self;
            me.run_id = Some(run_id.clone());
            me.min_workers = None;
            if let Transport::Shm(local) = me.shm(dir, task_id, true)? {
                settings.local = local;
            }
            settings.local.workers = workers;
        }
        if !quiet {
            let join = join_endpoint(&listen[0]);
            tell!(
                "run id {run_id}: listening on {}; waiting for {min_workers} worker(s); join with `curio-worker --connect {join} --task {task_id}`",
                listen.join(", ")
            );
        }
        Ok(Transport::Net(settings))
    }

    #[cfg(not(feature = "zenoh"))]
    fn net(self, _: &Path, _: &str, _: bool) -> Result<Transport> {
        bail!("this curio was built without the `zenoh` feature; rebuild with default features")
    }

    #[cfg(feature = "shm")]
    fn shm(self, dir: &Path, task_id: &str, quiet: bool) -> Result<Transport> {
        use crate::run::shm::{ShmSettings, WorkerCommand};
        if self.workers > MAX_THREADS {
            bail!("--workers must be at most {MAX_THREADS}, got {}", self.workers);
        }
        if !(1..=MAX_THREADS as u32).contains(&self.worker_threads) {
            bail!("--worker-threads must be between 1 and {MAX_THREADS}, got {}", self.worker_threads);
        }
        if self.lease_deadline_ms == 0 {
            bail!("--lease-deadline-ms must be at least 1");
        }
        let run_id = self.run_id.unwrap_or_else(|| default_run_id(dir));
        curio_proto::shm::RunId::new(&run_id).context("--run-id")?;
        let mut settings = ShmSettings::new(&run_id, task_id);
        settings.workers = self.workers;
        settings.worker_threads = self.worker_threads;
        settings.command = self.worker_bin.map(|program| WorkerCommand { program, args: Vec::new() });
        settings.worker_args = self.worker_arg;
        settings.lease.lease_deadline_ms = self.lease_deadline_ms;
        settings.lease.min_workers = u16::try_from(self.min_workers.unwrap_or(0)).unwrap_or(u16::MAX);
        if !quiet {
            tell!(
                "run id {run_id}: {} worker process(es); add more with `curio-worker --shm --run {run_id} --task {task_id}`",
                self.workers
            );
        }
        Ok(Transport::Shm(settings))
    }

    #[cfg(not(feature = "shm"))]
    fn shm(self, _: &Path, _: &str, _: bool) -> Result<Transport> {
        bail!("this curio was built without the `shm` feature; rebuild with default features")
    }
}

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

/// Exit status after a stop by signal `n` (130 for SIGINT, 143 for
/// SIGTERM), the shell's convention.
fn signal_status(n: i32) -> ExitCode {
    ExitCode::from(u8::try_from(128 + n).unwrap_or(1))
}

/// On the first SIGINT or SIGTERM, sets the run's stop flag (the current
/// iteration finishes and is checkpointed) and says so; on a second one,
/// exits at once with the signal's status. Returns the flag and the number
/// of the first signal (0 while none came).
fn stop_on_signals(dir: &Path) -> Result<(Arc<AtomicBool>, Arc<AtomicI32>)> {
    use signal_hook::consts::{SIGINT, SIGTERM};
    let stop = Arc::new(AtomicBool::new(false));
    let first = Arc::new(AtomicI32::new(0));
    let mut signals = signal_hook::iterator::Signals::new([SIGINT, SIGTERM])
        .context("cannot install the signal handler")?;
    let (flag, which) = (Arc::clone(&stop), Arc::clone(&first));
    let dir = dir.display().to_string();
    std::thread::Builder::new()
        .name("signals".into())
        .spawn(move || {
            for signal in signals.forever() {
                if flag.load(Ordering::SeqCst) {
                    tell!("second signal: stopping now; continue with `curio resume {dir}`");
                    std::process::exit(128 + signal);
                }
                which.store(signal, Ordering::SeqCst);
                flag.store(true, Ordering::SeqCst);
                let newline = if std::io::IsTerminal::is_terminal(&std::io::stderr()) { "\n" } else { "" };
                tell!(
                    "{newline}stopping after this iteration; continue with `curio resume {dir}` (a second signal stops at once)"
                );
            }
        })
        .context("cannot start the signal thread")?;
    Ok((stop, first))
}

fn print_summary(dir: &Path, s: &Summary) {
    say!(
        "final eval reward {:.4} ± {:.4} over {} trial(s); {} episodes in {:.1} s ({:.0} episodes/s)",
        s.final_eval_reward_mean,
        s.final_eval_reward_std,
        s.final_eval_reward.len(),
        s.episodes,
        s.wall_s,
        s.episodes_per_s
    );
    if let Some(profile) = &s.profile {
        say!("{}", profile.to_text().trim_end());
    }
    let mut files = vec!["metrics.csv", "contexts.csv", "summary.json"];
    files.extend(s.plots.iter().map(String::as_str));
    say!("results in {}: {}", dir.display(), files.join(", "));
}

/// What the command line reports at the end of `run` or `resume`.
fn finish(dir: &Path, s: &Summary, signal: &AtomicI32) -> ExitCode {
    if s.finished {
        print_summary(dir, s);
        return ExitCode::SUCCESS;
    }
    tell!(
        "stopped after {} iteration(s) of {} trial(s): {} episodes in {:.1} s, checkpointed in {}; continue with `curio resume {}`",
        s.iterations,
        s.final_eval_reward.len(),
        s.episodes,
        s.wall_s,
        dir.display(),
        dir.display()
    );
    match signal.load(Ordering::SeqCst) {
        0 => ExitCode::FAILURE,
        n => signal_status(n),
    }
}

fn run(cli: Cli) -> Result<ExitCode> {
    match cli.command {
        Command::Run { experiment, out, overwrite, seed, trials, iterations, exec } => {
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
            // The task's program is found from the experiment file's
            // directory, and from anywhere once in config.toml.
            let base = match experiment.parent() {
                Some(p) if !p.as_os_str().is_empty() => p.to_owned(),
                _ => PathBuf::from("."),
            };
            let base = std::path::absolute(&base)
                .with_context(|| format!("cannot resolve the directory of {}", experiment.display()))?;
            file.task.exec = file.task.exec_resolved(&base);
            let dir = out.unwrap_or_else(|| free_run_dir(&PathBuf::from("runs"), &stem));
            let mut options = exec.options(&dir, &file.task.id)?;
            options.overwrite = overwrite;
            let signal;
            (options.stop, signal) = stop_on_signals(&dir)?;
            let summary = run::start(&file, &dir, options)
                .with_context(|| format!("run of {}", experiment.display()))?;
            Ok(finish(&dir, &summary, &signal))
        }
        Command::Resume { dir, iterations, exec } => {
            let config = dir.join("config.toml");
            let text = std::fs::read_to_string(&config).with_context(|| {
                format!("cannot read {}; is {} a run directory?", config.display(), dir.display())
            })?;
            let file =
                ExperimentFile::from_toml(&text).with_context(|| format!("in {}", config.display()))?;
            let mut options = exec.options(&dir, &file.task.id)?;
            let signal;
            (options.stop, signal) = stop_on_signals(&dir)?;
            let summary = run::resume_to(&dir, iterations, options)
                .with_context(|| format!("resume of {}", dir.display()))?;
            Ok(finish(&dir, &summary, &signal))
        }
        #[cfg(feature = "shm")]
        Command::Worker(_) => unreachable!("handled in main"),
        #[cfg(feature = "zenoh")]
        Command::Status { connect, run_id, zenoh_config, json } => {
            status(connect, run_id, zenoh_config, json)
        }
        Command::Plot { dirs, out, train } => {
            plot::overlay_column(&dirs, &out, train)?;
            say!("wrote {}", out.display());
            Ok(ExitCode::SUCCESS)
        }
        Command::Show { dir, trial, contexts, grid, iteration } => {
            let contexts = contexts
                .iter()
                .map(|c| {
                    c.split(',')
                        .map(|x| x.trim().parse::<f64>().ok().filter(|v| v.is_finite()))
                        .collect::<Option<Vec<f64>>>()
                        .with_context(|| format!("--context {c:?}: give finite numbers separated by commas"))
                })
                .collect::<Result<Vec<_>>>()?;
            let options = crate::show::ShowOptions { trial, contexts, grid: grid as usize, iteration };
            for path in crate::show::show(&dir, &options)? {
                say!("wrote {}", path.display());
            }
            Ok(ExitCode::SUCCESS)
        }
    }
}

/// `curio status`.
#[cfg(feature = "zenoh")]
fn status(
    connect: Vec<String>,
    run_id: Option<String>,
    config: Option<PathBuf>,
    json: bool,
) -> Result<ExitCode> {
    use crate::run::pool::status::PoolStatus;
    let run = run_id.as_deref().map(curio_proto::RunId::new).transpose().context("--run")?;
    let endpoints = connect.join(", ");
    let net = curio_proto::net::NetSettings { endpoints: connect, config_file: config, ..Default::default() };
    let answers = curio_proto::net::query_status(&net, run.as_ref(), std::time::Duration::from_secs(3))
        .with_context(|| format!("asking {endpoints}"))?;
    if answers.is_empty() {
        let which = run_id.map_or_else(|| "no run".to_owned(), |r| format!("run {r:?} does not"));
        bail!("{which} answers at {endpoints}; is the learner running with --listen there?");
    }
    let mut statuses = Vec::new();
    for (run, bytes) in answers {
        let status: PoolStatus = serde_json::from_slice(&bytes).with_context(|| {
            format!("the status of run {run} is not what this curio reads; are both the same version?")
        })?;
        statuses.push(status);
    }
    if json {
        say!("{}", serde_json::to_string_pretty(&statuses).context("encoding the status")?);
    } else {
        for (i, s) in statuses.iter().enumerate() {
            if i > 0 {
                say!("");
            }
            say!("{}", s.render_text());
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// Parses the process arguments and runs `curio`.
#[must_use]
pub fn main() -> ExitCode {
    let cli = Cli::parse();
    #[cfg(feature = "shm")]
    if let Command::Worker(args) = cli.command {
        return curio_worker::cli::run(args);
    }
    curio_worker::logging::init("warn");
    match run(cli) {
        Ok(code) => code,
        Err(e) => {
            tell!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
