//! The `curio-worker` command line (also `curio worker`).

use std::io::Write;
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use clap::Parser;

use crate::serve::{EpisodeCost, Options, serve_shm};

/// Runs episodes of a curio learner's run.
///
/// A worker simulates one task and runs the episodes the learner leases to
/// it; which worker runs an episode never changes its result. With --shm it
/// attaches to a learner on the same host (started with
/// `curio run EXP.toml --transport shm`, which prints the run id and the
/// command to start more workers). With --connect it joins a learner on
/// another host (started with `curio run EXP.toml --listen tcp/0.0.0.0:7447`)
/// and stays with it through network cuts and learner restarts. SIGINT or
/// SIGTERM end the worker cleanly: its unfinished episodes go back to the
/// learner.
///
/// Exit codes: 0 when the run finished, the learner stopped or a signal
/// arrived; 1 when the learner was lost or never came (see --join-timeout);
/// 2 for a usage error (also: several runs and no --run); 3 when the
/// learner refused the worker (wrong task, dimensions or protocol version);
/// 4 when the learner quarantined it.
#[derive(Debug, Clone, Parser)]
#[command(name = "curio-worker", version)]
pub struct WorkerArgs {
    /// Attach to a learner on this host over shared memory (iceoryx2).
    #[arg(long, requires = "run_id", conflicts_with = "connect")]
    pub shm: bool,
    /// Join a learner on another host over zenoh, e.g. tcp/learner-host:7447
    /// (repeat to list fallbacks, tried in order).
    #[arg(long, value_name = "ENDPOINT")]
    pub connect: Vec<String>,
    /// A zenoh configuration file (JSON5) for --connect: TLS, user and
    /// password, queue sizes; see deploy/zenoh/worker.json5.
    #[arg(long, value_name = "FILE", requires = "connect")]
    pub zenoh_config: Option<std::path::PathBuf>,
    /// The run to join, as the learner prints it; with --connect it may be
    /// left out when the learner serves one run.
    #[arg(long = "run", value_name = "RUN_ID")]
    pub run_id: Option<String>,
    /// The task this worker simulates: toy, reaching, reaching-1d or table-tennis.
    #[arg(long, value_name = "TASK")]
    pub task: String,
    /// Threads running episodes.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=1024))]
    pub threads: u32,
    /// Episodes each thread is leased at once (the worker asks for
    /// threads × this many).
    #[arg(long, default_value_t = 32, value_parser = clap::value_parser!(u32).range(1..=65536))]
    pub episodes_per_thread: u32,
    /// The name the learner logs for this worker [default: curio-worker-PID,
    /// with --connect HOST-PID].
    #[arg(long)]
    pub name: Option<String>,
    /// Give up when no learner has welcomed the worker after this many
    /// seconds [default: wait for ever].
    #[arg(long, value_name = "SECONDS")]
    pub join_timeout: Option<u64>,
    /// Busy-wait this many microseconds in every episode, as a heavier
    /// simulator would (benchmarks).
    #[arg(long, value_name = "MICROSECONDS", conflicts_with = "sleep_us")]
    pub spin_us: Option<u64>,
    /// Sleep this many microseconds in every episode, as a robot would
    /// (tests).
    #[arg(long, value_name = "MICROSECONDS")]
    pub sleep_us: Option<u64>,
    /// Declare this worker's episodes precious, as a robot's are: the
    /// learner journals every result it sends (episodes.jsonl in the run
    /// directory, which `curio resume` reads instead of running them again)
    /// and leases its episodes to no other worker while it lives. With a
    /// built-in task, a drill for a robot run (add --sleep-us).
    #[arg(long)]
    pub hardware: bool,
    /// Print nothing but errors.
    #[arg(long, short)]
    pub quiet: bool,
}

/// `eprintln!` that does not panic on a closed or full stderr.
macro_rules! tell {
    ($($arg:tt)*) => {{
        let _ = writeln!(std::io::stderr().lock(), $($arg)*);
    }};
}

/// Parses the process arguments and runs the worker.
#[must_use]
pub fn main() -> ExitCode {
    run(WorkerArgs::parse())
}

/// Runs a worker with parsed arguments until its session ends; SIGINT and
/// SIGTERM end it cleanly.
#[must_use]
pub fn run(args: WorkerArgs) -> ExitCode {
    let network = !args.connect.is_empty();
    let run_id = match (args.run_id.as_deref(), args.shm, network) {
        (Some(run), true, false) => run.to_owned(),
        (run, false, true) => run.unwrap_or_default().to_owned(),
        _ => {
            tell!(
                "curio-worker: choose how to reach the learner: --shm --run RUN_ID for a learner on this \
                 host, or --connect tcp/HOST:7447 for one on another host"
            );
            return ExitCode::from(2);
        }
    };
    let stop = Arc::new(AtomicBool::new(false));
    for signal in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        if let Err(e) = signal_hook::flag::register(signal, Arc::clone(&stop)) {
            tell!("curio-worker: cannot install the signal handler: {e}");
            return ExitCode::FAILURE;
        }
    }
    let mut options = Options::new(&run_id, &args.task);
    if network {
        options.name = format!("{}-{}", crate::runtime::host_name(), std::process::id());
    }
    options.threads = args.threads as usize;
    options.episodes_per_thread = args.episodes_per_thread;
    if let Some(name) = args.name.clone() {
        options.name = name;
    }
    options.join_timeout = args.join_timeout.map(Duration::from_secs);
    options.cost = match (args.spin_us, args.sleep_us) {
        (Some(us), _) => EpisodeCost::Spin(Duration::from_micros(us)),
        (None, Some(us)) => EpisodeCost::Sleep(Duration::from_micros(us)),
        (None, None) => EpisodeCost::None,
    };
    options.log = !args.quiet;
    options.hardware = args.hardware;
    // What an episode is made to take, rounded up to whole milliseconds.
    options.episode_ms = args.spin_us.or(args.sleep_us).map_or(0, |us| us.div_ceil(1000));
    let serve_network = |options: &Options, args: &WorkerArgs| -> Result<_, crate::serve::ServeError> {
        #[cfg(feature = "zenoh")]
        {
            let net = curio_proto::net::NetSettings {
                endpoints: args.connect.clone(),
                config_file: args.zenoh_config.clone(),
                ..curio_proto::net::NetSettings::default()
            };
            crate::connect::serve_net(options, &net, &stop)
        }
        #[cfg(not(feature = "zenoh"))]
        {
            let _ = (options, args);
            Err(crate::serve::ServeError::Options(
                "this curio-worker was built without the `zenoh` feature; rebuild with default features"
                    .into(),
            ))
        }
    };
    let served = if network { serve_network(&options, &args) } else { serve_shm(&options, &stop) };
    match served {
        Ok(exit) => {
            if exit.code() != 0 || !args.quiet {
                tell!("curio-worker: {exit}");
            }
            ExitCode::from(exit.code())
        }
        Err(e) => {
            tell!("curio-worker: {e}");
            ExitCode::FAILURE
        }
    }
}
