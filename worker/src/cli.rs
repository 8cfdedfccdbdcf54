//! The `curio-worker` command line (also `curio worker`).

use std::io::Write;
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use clap::Parser;

use crate::exec::{Control, ExecConfig, ExecEnv, ExecHandle, OutOfBounds, PauseSource};
use crate::serve::{EpisodeCost, Options, serve_shm};
use crate::session::PrebuiltEnvs;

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
/// With --env-exec CMD ARGS... (last on the line) a program of your own
/// runs the episodes: the worker starts it and talks to it in JSON lines on
/// its stdin and stdout (worker/PROTOCOL.md); its stderr goes to the
/// worker's log. The program's hello says the task, its boxes and whether
/// it drives hardware. Actions outside its bounds never reach it (see
/// --out-of-bounds); a failed, crashed or hung episode is reported as
/// failed and the program is restarted with backoff. SIGUSR1 pauses the
/// worker (no new episode starts; the learner is told at once), SIGUSR2
/// resumes it and answers a program's call for the operator; so does
/// --pause-file. The program is sent `stop` when the worker ends, whatever
/// the reason, and killed if it does not exit within 10 s.
///
/// Exit codes: 0 when the run finished, the learner stopped or a signal
/// arrived; 1 when the learner was lost or never came (see --join-timeout);
/// 2 for a usage error (also: several runs and no --run); 3 when the
/// learner refused the worker (wrong task, dimensions or protocol version);
/// 4 when the learner quarantined it; 5 when the environment program could
/// not be started, said an invalid hello, or failed 5 times within 60 s.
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
    /// The task this worker simulates: toy, reaching, reaching-1d or
    /// table-tennis. With --env-exec the program's hello names it; if given,
    /// it must be the same.
    #[arg(long, value_name = "TASK", required_unless_present = "env_exec")]
    pub task: Option<String>,
    /// Threads running episodes.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=1024))]
    pub threads: u32,
    /// Episodes each thread is leased at once (the worker asks for
    /// threads × this many); a hardware worker takes one per thread, so
    /// that every result leaves as soon as its episode ends.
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
    /// What to do with an action outside the program's declared bounds:
    /// clip it into them, or refuse it (the episode fails and never
    /// reaches the program) [default: refuse when the program says
    /// hardware, clip otherwise]. A worker setting: the learner cannot
    /// loosen it.
    #[arg(long, value_enum, value_name = "POLICY", requires = "env_exec")]
    pub out_of_bounds: Option<OutOfBoundsArg>,
    /// The deadline of one episode; a program that has not answered by then
    /// is killed and restarted, the episode fails [default: twice the
    /// program's declared episode time plus 1 s, or 60 s].
    #[arg(long, value_name = "SECONDS", requires = "env_exec")]
    pub episode_timeout: Option<f64>,
    /// Wait at least this long between the end of one episode and the start
    /// of the next (a robot settling).
    #[arg(long, value_name = "MILLISECONDS", requires = "env_exec")]
    pub hardware_pause_ms: Option<u64>,
    /// Episodes written to a (non-hardware) program before its first answer
    /// is read; a hardware program always gets one at a time.
    #[arg(long, value_name = "N", default_value_t = 8, value_parser = clap::value_parser!(u32).range(1..=1024))]
    pub pipeline: u32,
    /// Pause while this file exists: no new episode starts.
    #[arg(long, value_name = "PATH")]
    pub pause_file: Option<std::path::PathBuf>,
    /// Print nothing but errors. Without it the worker logs what it does
    /// (joins, pauses, its program's stderr) through `CURIO_LOG`'s filter,
    /// `info` by default.
    #[arg(long, short)]
    pub quiet: bool,
    /// Run the episodes in this program (and its arguments: everything after
    /// --env-exec belongs to it, so put it last), speaking the exec protocol
    /// of worker/PROTOCOL.md; with --threads N, N copies run.
    #[arg(long, value_name = "CMD", num_args = 1.., allow_hyphen_values = true, conflicts_with_all = ["spin_us", "sleep_us"])]
    pub env_exec: Vec<String>,
}

/// `--out-of-bounds`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum OutOfBoundsArg {
    /// Clip into the bounds.
    Clip,
    /// Refuse: fail the episode without sending it.
    Refuse,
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
    crate::logging::init(if args.quiet { "error" } else { "info" });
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
    let (usr1, usr2) = (Arc::new(AtomicBool::new(false)), Arc::new(AtomicBool::new(false)));
    for (signal, flag) in [
        (signal_hook::consts::SIGINT, &stop),
        (signal_hook::consts::SIGTERM, &stop),
        (signal_hook::consts::SIGUSR1, &usr1),
        (signal_hook::consts::SIGUSR2, &usr2),
    ] {
        if let Err(e) = signal_hook::flag::register(signal, Arc::clone(flag)) {
            tell!("curio-worker: cannot install the signal handler: {e}");
            return ExitCode::FAILURE;
        }
    }
    let control = Control::new();
    {
        let (control, pause_file) = (Arc::clone(&control), args.pause_file.clone());
        let spawned = std::thread::Builder::new()
            .name("operator".into())
            .spawn(move || watch_operator(&control, &usr1, &usr2, pause_file.as_deref()));
        if let Err(e) = spawned {
            tell!("curio-worker: cannot start a thread: {e}");
            return ExitCode::FAILURE;
        }
    }
    let mut options = Options::new(&run_id, args.task.as_deref().unwrap_or(""));
    options.control = Some(Arc::clone(&control));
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
    let mut programs: Vec<ExecHandle> = Vec::new();
    if !args.env_exec.is_empty() {
        match start_programs(&args, &control, &mut options) {
            Ok(handles) => programs = handles,
            Err(e) => {
                tell!("curio-worker: {e}");
                return ExitCode::from(5);
            }
        }
    }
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
    let why = match &served {
        Ok(exit) => exit.to_string(),
        Err(e) => e.to_string(),
    };
    for program in &programs {
        program.stop(&why);
    }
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

/// Starts `--threads` copies of the `--env-exec` program, checks that they
/// agree and that they run the `--task` asked for, and puts them and what
/// their hello says into `options`.
fn start_programs(
    args: &WorkerArgs,
    control: &Arc<Control>,
    options: &mut Options,
) -> Result<Vec<ExecHandle>, String> {
    let mut config = ExecConfig::new(args.env_exec.clone());
    config.out_of_bounds = args.out_of_bounds.map(|p| match p {
        OutOfBoundsArg::Clip => OutOfBounds::Clip,
        OutOfBoundsArg::Refuse => OutOfBounds::Refuse,
    });
    if let Some(s) = args.episode_timeout {
        if !(s.is_finite() && s > 0.0 && s < 1e9) {
            return Err(format!("--episode-timeout {s}: give a positive number of seconds"));
        }
        config.episode_timeout = Some(Duration::from_secs_f64(s));
    }
    config.hardware_pause = Duration::from_millis(args.hardware_pause_ms.unwrap_or(0));
    config.window = args.pipeline as usize;
    config.log = !args.quiet;
    let mut envs: Vec<Box<dyn crate::Env>> = Vec::new();
    let mut handles: Vec<ExecHandle> = Vec::new();
    let fail = |handles: &[ExecHandle], e: String| {
        for h in handles {
            h.stop("the worker could not start");
        }
        e
    };
    let mut first: Option<(crate::exec::protocol::ProgramHello, OutOfBounds, Duration)> = None;
    for _ in 0..args.threads {
        let env = match ExecEnv::start(config.clone(), Arc::clone(control)) {
            Ok(env) => env,
            Err(e) => return Err(fail(&handles, e.to_string())),
        };
        handles.push(env.handle());
        match &first {
            Some((hello, ..)) if hello != env.program_hello() => {
                return Err(fail(
                    &handles,
                    "two copies of the environment program said different hellos".into(),
                ));
            }
            Some(_) => {}
            None => first = Some((env.program_hello().clone(), env.out_of_bounds(), env.episode_timeout())),
        }
        envs.push(Box::new(env));
    }
    let Some((hello, policy, timeout)) = first else { return Err("--threads must be at least 1".into()) };
    if let Some(task) = &args.task
        && *task != hello.task
    {
        return Err(fail(
            &handles,
            format!(
                "--task {task} was asked for, but the environment program runs task {:?}; drop --task or start the right program",
                hello.task
            ),
        ));
    }
    options.task_id.clone_from(&hello.task);
    options.hardware |= hello.hardware;
    options.episode_ms = hello.episode_ms;
    options.facts.clone_from(&hello.facts);
    if !args.quiet {
        tracing::info!(
            target: "curio_worker",
            "the environment program runs task {} ({}; episodes up to {}); actions outside its bounds are {}; episode deadline {} s",
            hello.task,
            if hello.hardware { "hardware: one episode at a time" } else { "simulated" },
            if hello.episode_ms == 0 {
                "an undeclared time".to_owned()
            } else {
                format!("{} ms", hello.episode_ms)
            },
            match policy {
                OutOfBounds::Clip => "clipped",
                OutOfBounds::Refuse => "refused",
            },
            timeout.as_secs_f64()
        );
    }
    options.envs = Some(PrebuiltEnvs(Arc::new(std::sync::Mutex::new(envs))));
    Ok(handles)
}

/// Turns SIGUSR1, SIGUSR2 and the pause file into the pause state, for the
/// life of the process.
fn watch_operator(
    control: &Control,
    usr1: &AtomicBool,
    usr2: &AtomicBool,
    pause_file: Option<&std::path::Path>,
) {
    use std::sync::atomic::Ordering;
    loop {
        if usr1.swap(false, Ordering::SeqCst) {
            control
                .set(PauseSource::Signal, Some("paused by the operator (SIGUSR1; SIGUSR2 resumes)".into()));
        }
        if usr2.swap(false, Ordering::SeqCst) {
            control.resume_operator();
        }
        if let Some(path) = pause_file {
            let reason =
                path.exists().then(|| format!("paused by the operator (while {} exists)", path.display()));
            control.set(PauseSource::File, reason);
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}
