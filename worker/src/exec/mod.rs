//! External environments: any program that speaks the exec protocol on its
//! stdin and stdout runs a worker's episodes (`curio-worker --env-exec CMD
//! ARGS…`). worker/PROTOCOL.md is the reference a program is written from.
//!
//! - [`protocol`]: the messages, their limits and their checks; [`json`]:
//!   the reader and writer that carry floats bit for bit.
//! - [`ExecEnv`]: an [`Env`] whose episodes a child program runs. It starts
//!   the program, reads its hello (the task's id, boxes, hardware flag,
//!   longest episode, diagnostics and facts) and pipelines episode requests
//!   ([`Env::rollout_batch`]): up to [`ExecConfig::window`] requests are
//!   written before the first answer is read, exactly one at a time when
//!   the program says `hardware: true`.
//! - [`Control`]: the pause state the operator (SIGUSR1/SIGUSR2, a pause
//!   file) and the program (`needs_operator`) set and the session reports in
//!   its heartbeats; and the word that the program is gone for good.
//!
//! **Safety envelope.** Before a request leaves the worker: a non-finite or
//! misshapen context or action is refused; an action outside the declared
//! bounds is clipped or refused ([`OutOfBounds`], the worker's own setting,
//! refusal by default on hardware); on hardware the worker waits
//! [`ExecConfig::hardware_pause`] between the end of one episode and the
//! start of the next; while paused no new episode starts.
//!
//! **Failures.** An `error` answer fails its episode. A line that breaks
//! the protocol, a crash, or no answer within the episode deadline fails the
//! episode at the head of the pipeline with the reason and the program's
//! last stderr lines ([`EnvError::Program`], reported as
//! `EpisodeFailure::Environment`), kills the program and starts it again
//! after a backoff; the other episodes in flight are sent again to the new
//! program (it never answered them). After [`MAX_FAILURES`] failures within
//! [`FAILURE_WINDOW`], or when a restarted program's hello differs from the
//! first one, the worker gives up ([`Control::failure`]); the session then
//! ends with exit code 5, and episodes that never ran are not reported (the
//! learner leases them again).
//!
//! This module reads the clock, for deadlines and pauses only.

#![allow(clippy::disallowed_methods)] // the clock, for deadlines only (module docs)

pub mod json;
pub mod protocol;

use std::collections::VecDeque;
use std::io::{BufRead, BufReader, Read, Write};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread;
use std::time::{Duration, Instant};

use curio_proto::codec::limits::MAX_TEXT_LEN;

use crate::env::{BoxBounds, Env, EnvError, EpisodeInput, Outcome};
use protocol::{FromProgram, MAX_LINE, ProgramHello, ToProgram};

/// Failures (crashes, hangs, broken lines) within [`FAILURE_WINDOW`] after
/// which the worker gives up on its program.
pub const MAX_FAILURES: usize = 5;
/// See [`MAX_FAILURES`].
pub const FAILURE_WINDOW: Duration = Duration::from_secs(60);
/// How long a program may take to say hello after it starts.
pub const HELLO_TIMEOUT: Duration = Duration::from_secs(60);
/// The episode deadline when neither the program nor the command line sets
/// one.
pub const DEFAULT_EPISODE_TIMEOUT: Duration = Duration::from_secs(60);
/// Lines of the program's stderr kept for failure messages.
pub const STDERR_LINES: usize = 10;
/// First wait before a restart; it doubles with each recent failure.
const FIRST_BACKOFF: Duration = Duration::from_millis(100);
/// Longest wait before a restart.
const MAX_BACKOFF: Duration = Duration::from_secs(5);
/// How often waits look at the pause state and the stop flag.
const POLL: Duration = Duration::from_millis(50);

/// What the worker does with an action outside the declared bounds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OutOfBounds {
    /// Clip it into the box and run the clipped action (reported as the
    /// episode's action).
    Clip,
    /// Fail the episode without sending it.
    Refuse,
}

/// How an external program is run.
#[derive(Clone, Debug)]
pub struct ExecConfig {
    /// The program and its arguments.
    pub command: Vec<String>,
    /// The out-of-bounds policy; `None`: refuse on hardware, clip otherwise.
    pub out_of_bounds: Option<OutOfBounds>,
    /// The episode deadline; `None`: twice the program's declared
    /// `episode_ms` plus one second, or [`DEFAULT_EPISODE_TIMEOUT`] if it
    /// declares none.
    pub episode_timeout: Option<Duration>,
    /// Least time between the end of one episode and the start of the next
    /// (for robots that need to settle).
    pub hardware_pause: Duration,
    /// Requests in flight at once when the program is not hardware.
    pub window: usize,
    /// How long [`ExecHandle::stop`] waits for the program to exit before it
    /// kills it.
    pub stop_grace: Duration,
    /// Forward the program's stderr and log restarts on the worker's
    /// stderr.
    pub log: bool,
}

impl ExecConfig {
    /// Defaults for `command`.
    #[must_use]
    pub fn new(command: Vec<String>) -> Self {
        Self {
            command,
            out_of_bounds: None,
            episode_timeout: None,
            hardware_pause: Duration::ZERO,
            window: 8,
            stop_grace: Duration::from_secs(10),
            log: true,
        }
    }
}

/// Why an external program could not be used.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ExecError {
    /// No command was given.
    #[error("--env-exec needs a program to run, e.g. --env-exec python3 my_env.py")]
    NoCommand,
    /// The program did not start or did not say a valid hello.
    #[error("{0}")]
    Start(String),
}

/// Which source paused the worker.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PauseSource {
    /// SIGUSR1 (SIGUSR2 resumes).
    Signal,
    /// The pause file exists.
    File,
    /// The program asked for the operator.
    Program,
}

#[derive(Debug, Default)]
struct PauseState {
    signal: Option<String>,
    file: Option<String>,
    program: Option<String>,
    /// How often an operator's pause began, and how often a pause ended:
    /// the program is told of each even when it was short.
    operator_pauses: u64,
    resumes: u64,
}

impl PauseState {
    fn reason(&self) -> Option<String> {
        self.program.clone().or_else(|| self.signal.clone()).or_else(|| self.file.clone())
    }

    fn operator(&self) -> bool {
        self.signal.is_some() || self.file.is_some()
    }

    /// Counts the transitions from `before` (paused, by the operator).
    fn count(&mut self, before: (bool, bool)) {
        let after = (self.reason().is_some(), self.operator());
        if after.1 && !before.1 {
            self.operator_pauses += 1;
        }
        if before.0 && !after.0 {
            self.resumes += 1;
        }
    }
}

/// The worker's pause state and the word that its program is gone, shared
/// by the session (heartbeats), the episode threads and the operator's
/// controls.
#[derive(Debug, Default)]
pub struct Control {
    state: Mutex<PauseState>,
    changed: Condvar,
    version: AtomicU64,
    failure: Mutex<Option<String>>,
    stopping: AtomicBool,
}

impl Control {
    /// A running, unpaused control.
    #[must_use]
    pub fn new() -> Arc<Self> {
        Arc::default()
    }

    fn state(&self) -> MutexGuard<'_, PauseState> {
        self.state.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// Why the worker takes no new episode now, or `None`.
    #[must_use]
    pub fn paused(&self) -> Option<String> {
        self.state().reason()
    }

    /// Whether the operator (not only the program) paused the worker.
    #[must_use]
    pub fn paused_by_operator(&self) -> bool {
        self.state().operator()
    }

    /// Increases with every change of the pause state.
    #[must_use]
    pub fn version(&self) -> u64 {
        self.version.load(Ordering::SeqCst)
    }

    /// Sets (`Some`) or clears (`None`) the pause of one source.
    pub fn set(&self, source: PauseSource, reason: Option<String>) {
        let mut s = self.state();
        let before = (s.reason().is_some(), s.operator());
        let slot = match source {
            PauseSource::Signal => &mut s.signal,
            PauseSource::File => &mut s.file,
            PauseSource::Program => &mut s.program,
        };
        if *slot != reason {
            *slot = reason;
            s.count(before);
            self.version.fetch_add(1, Ordering::SeqCst);
            self.changed.notify_all();
        }
    }

    /// The operator's answer (SIGUSR2): ends a signal pause and a
    /// program's call for the operator; a pause file stays in force until
    /// it is removed.
    pub fn resume_operator(&self) {
        let mut s = self.state();
        if s.signal.is_some() || s.program.is_some() {
            let before = (s.reason().is_some(), s.operator());
            s.signal = None;
            s.program = None;
            s.count(before);
            self.version.fetch_add(1, Ordering::SeqCst);
            self.changed.notify_all();
        }
    }

    /// Waits up to `timeout` for the pause state to leave `version`.
    pub fn wait_change(&self, version: u64, timeout: Duration) {
        let s = self.state();
        if self.version() == version {
            let _ = self.changed.wait_timeout(s, timeout);
        }
    }

    /// Says that the program is gone for good: the session ends with exit
    /// code 5. The first message is kept.
    pub fn fail(&self, message: String) {
        let mut f = self.failure.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        if f.is_none() {
            *f = Some(message);
        }
        self.changed.notify_all();
    }

    /// Why the worker gave up on its program, if it did.
    #[must_use]
    pub fn failure(&self) -> Option<String> {
        self.failure.lock().unwrap_or_else(std::sync::PoisonError::into_inner).clone()
    }

    /// Says that the worker is leaving: episodes still running are not
    /// reported.
    pub fn set_stopping(&self) {
        self.stopping.store(true, Ordering::SeqCst);
        self.changed.notify_all();
    }

    /// Whether the worker gave up on its program or is leaving: results of
    /// episodes cut short by it are not sent (the learner leases them
    /// again).
    #[must_use]
    pub fn halted(&self) -> bool {
        self.stopping.load(Ordering::SeqCst) || self.failure().is_some()
    }

    /// Waits until the worker is not paused (or is halted).
    pub fn wait_running(&self) {
        loop {
            let v = self.version();
            if self.paused().is_none() || self.halted() {
                return;
            }
            self.wait_change(v, POLL);
        }
    }
}

/// What the reader threads tell the episode driver.
enum Event {
    Line(Result<FromProgram, String>),
    Eof,
}

/// A started program.
struct Live {
    child: Child,
    stdin: Option<ChildStdin>,
}

/// What an [`ExecEnv`], its pause forwarder and its [`ExecHandle`] share.
struct Shared {
    config: ExecConfig,
    control: Arc<Control>,
    live: Mutex<Option<Live>>,
    stderr: Arc<Mutex<VecDeque<String>>>,
    /// False once the current program's stderr reached its end.
    stderr_open: Mutex<Arc<AtomicBool>>,
    /// How many operator pauses and resumes the program has been told of.
    told: Mutex<(u64, u64)>,
}

impl Shared {
    fn live(&self) -> MutexGuard<'_, Option<Live>> {
        self.live.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// An event of the worker's log (`tracing`), unless logging is off.
    fn say(&self, line: &str) {
        if self.config.log {
            tracing::info!(target: "curio_worker", "{line}");
        }
    }

    /// A warning in the worker's log.
    fn warn(&self, line: &str) {
        if self.config.log {
            tracing::warn!(target: "curio_worker", "{line}");
        }
    }

    /// Tells the program of the pauses and resumes it has not heard of
    /// yet. Called before every episode request as well as by the
    /// forwarding thread, so a resume always reaches the program before
    /// the episode that follows it: a late resume must never answer a
    /// later call for the operator.
    fn tell_pauses(&self) {
        let mut told = self.told.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        let (pauses, resumes, reason) = {
            let s = self.control.state();
            (s.operator_pauses, s.resumes, s.reason())
        };
        if pauses > told.0 {
            let reason = reason.unwrap_or_else(|| "paused by the operator".into());
            self.write(&ToProgram::Pause { reason: &reason });
        }
        if resumes > told.1 {
            self.write(&ToProgram::Resume);
        }
        *told = (pauses, resumes);
    }

    /// Writes one line to the program; false if it cannot take it.
    fn write(&self, msg: &ToProgram<'_>) -> bool {
        let mut line = msg.encode();
        line.push('\n');
        let mut live = self.live();
        let Some(stdin) = live.as_mut().and_then(|l| l.stdin.as_mut()) else { return false };
        stdin.write_all(line.as_bytes()).and_then(|()| stdin.flush()).is_ok()
    }

    /// Waits (briefly) until the stderr of a program that has ended is read
    /// to its end: stdout and stderr are separate pipes, so what the
    /// program wrote on stderr before it failed may still be in flight.
    fn drain_stderr(&self) {
        let open = Arc::clone(&self.stderr_open.lock().unwrap_or_else(std::sync::PoisonError::into_inner));
        let deadline = Instant::now() + Duration::from_millis(500);
        while open.load(Ordering::SeqCst) && Instant::now() < deadline {
            thread::sleep(Duration::from_millis(2));
        }
    }

    /// The program's last stderr lines, for a failure message.
    fn tail(&self) -> String {
        let lines = self.stderr.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        if lines.is_empty() {
            "it wrote nothing on stderr".to_owned()
        } else {
            let all: Vec<&str> = lines.iter().map(String::as_str).collect();
            format!("its last stderr lines: {}", all.join(" | "))
        }
    }

    /// Kills the program (if it runs) and says how it ended.
    fn kill(&self) -> String {
        let Some(mut live) = self.live().take() else { return "it was not running".into() };
        drop(live.stdin.take());
        if let Ok(Some(status)) = live.child.try_wait() {
            return format!("it exited ({status})");
        }
        let _ = live.child.kill();
        match live.child.wait() {
            Ok(status) => format!("it was killed ({status})"),
            Err(e) => format!("it could not be waited for: {e}"),
        }
    }

    /// How the program ended, waiting for it up to a second after its
    /// stdout closed; killed if it still runs.
    fn ended(&self) -> String {
        let deadline = Instant::now() + Duration::from_secs(1);
        loop {
            {
                let mut live = self.live();
                match live.as_mut().map(|l| l.child.try_wait()) {
                    Some(Ok(Some(status))) => {
                        *live = None;
                        return format!("the program exited ({status})");
                    }
                    None => return "the program is gone".into(),
                    _ => {}
                }
            }
            if Instant::now() >= deadline {
                return format!("the program closed its stdout; {}", self.kill());
            }
            thread::sleep(Duration::from_millis(10));
        }
    }
}

/// Cuts `s` to the wire's text limit at a character boundary.
fn cut(mut s: String) -> String {
    let max = MAX_TEXT_LEN - 16;
    if s.len() > max {
        let mut end = max;
        while !s.is_char_boundary(end) {
            end -= 1;
        }
        s.truncate(end);
        s.push_str(" …");
    }
    s
}

/// Starts the program and reads its hello.
fn spawn(shared: &Arc<Shared>) -> Result<(Receiver<Event>, ProgramHello), String> {
    use std::os::unix::process::CommandExt as _;
    let cmd = &shared.config.command;
    let mut child = Command::new(&cmd[0])
        .args(&cmd[1..])
        .env("CURIO_EXEC_PROTOCOL", protocol::EXEC_PROTOCOL_VERSION.to_string())
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        // Its own process group: a Ctrl-C at the terminal reaches the
        // worker, which then stops the program cleanly.
        .process_group(0)
        .spawn()
        .map_err(|e| format!("cannot start {:?}: {e}", cmd.join(" ")))?;
    let stdout = child.stdout.take().expect("piped stdout");
    let stderr = child.stderr.take().expect("piped stderr");
    let stdin = child.stdin.take();
    shared.stderr.lock().unwrap_or_else(std::sync::PoisonError::into_inner).clear();
    *shared.live() = Some(Live { child, stdin });

    let (tx, rx) = mpsc::channel();
    let control = Arc::clone(&shared.control);
    let log = shared.config.log;
    thread::Builder::new()
        .name("program-stdout".into())
        .spawn(move || read_stdout(stdout, &tx, &control, log))
        .map_err(|e| format!("cannot start a thread: {e}"))?;
    let ring = Arc::clone(&shared.stderr);
    let open = Arc::new(AtomicBool::new(true));
    *shared.stderr_open.lock().unwrap_or_else(std::sync::PoisonError::into_inner) = Arc::clone(&open);
    thread::Builder::new()
        .name("program-stderr".into())
        .spawn(move || {
            read_stderr(stderr, &ring, log);
            open.store(false, Ordering::SeqCst);
        })
        .map_err(|e| format!("cannot start a thread: {e}"))?;

    match rx.recv_timeout(HELLO_TIMEOUT) {
        Ok(Event::Line(Ok(FromProgram::Hello(h)))) => Ok((rx, h)),
        Ok(Event::Line(Ok(_))) => {
            let how = shared.kill();
            shared.drain_stderr();
            Err(format!("the program's first line was not its hello; {how}; {}", shared.tail()))
        }
        Ok(Event::Line(Err(e))) => {
            let how = shared.kill();
            shared.drain_stderr();
            Err(format!("the program's hello is invalid: {e}; {how}; {}", shared.tail()))
        }
        Ok(Event::Eof) | Err(RecvTimeoutError::Disconnected) => {
            let how = shared.ended();
            shared.drain_stderr();
            Err(format!("the program ended before its hello: {how}; {}", shared.tail()))
        }
        Err(RecvTimeoutError::Timeout) => {
            let how = shared.kill();
            shared.drain_stderr();
            Err(format!(
                "the program said no hello within {} s; {how}; {}",
                HELLO_TIMEOUT.as_secs(),
                shared.tail()
            ))
        }
    }
}

fn read_stdout(stdout: impl Read, tx: &mpsc::Sender<Event>, control: &Control, log: bool) {
    let mut reader = BufReader::with_capacity(1 << 16, stdout);
    let mut buf = Vec::with_capacity(1 << 12);
    loop {
        buf.clear();
        match (&mut reader).take(MAX_LINE as u64).read_until(b'\n', &mut buf) {
            Ok(0) | Err(_) => {
                let _ = tx.send(Event::Eof);
                return;
            }
            Ok(_) => {}
        }
        if buf.last() != Some(&b'\n') {
            let event = if buf.len() >= MAX_LINE {
                Err(format!("the program wrote a line longer than {MAX_LINE} bytes"))
            } else {
                Err("the program's last line has no newline".to_owned())
            };
            let _ = tx.send(Event::Line(event));
            // The driver kills the program; read nothing more.
            return;
        }
        let parsed = match std::str::from_utf8(&buf[..buf.len() - 1]) {
            Ok(line) if line.trim().is_empty() => continue,
            Ok(line) => protocol::parse_line(line),
            Err(_) => Err("the program wrote a line that is not UTF-8".to_owned()),
        };
        match parsed {
            Ok(FromProgram::NeedsOperator { reason }) => {
                let reason = format!("needs the operator: {reason}");
                if log {
                    tracing::warn!(target: "curio_worker", "the program {reason}");
                }
                control.set(PauseSource::Program, Some(reason));
            }
            Ok(FromProgram::OperatorDone) => {
                if log {
                    tracing::info!(target: "curio_worker", "the program says the operator is done");
                }
                control.set(PauseSource::Program, None);
            }
            other => {
                if tx.send(Event::Line(other)).is_err() {
                    return;
                }
            }
        }
    }
}

fn read_stderr(stderr: impl Read, ring: &Mutex<VecDeque<String>>, log: bool) {
    let mut reader = BufReader::new(stderr);
    let mut buf = Vec::new();
    loop {
        buf.clear();
        match (&mut reader).take(1 << 16).read_until(b'\n', &mut buf) {
            Ok(0) | Err(_) => return,
            Ok(_) => {}
        }
        let text = String::from_utf8_lossy(&buf);
        let mut line = text.trim_end().to_owned();
        if log {
            tracing::info!(target: "curio_worker::program", "{line}");
        }
        let mut end = line.len().min(300);
        while !line.is_char_boundary(end) {
            end -= 1;
        }
        line.truncate(end);
        let mut ring = ring.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        if ring.len() == STDERR_LINES {
            ring.pop_front();
        }
        ring.push_back(line);
    }
}

/// The episode driver's own state, held while a batch runs.
struct Driver {
    events: Option<Receiver<Event>>,
    next_id: u64,
    failures: VecDeque<Instant>,
    last_end: Option<Instant>,
}

/// An environment whose episodes an external program runs (see the module
/// docs).
pub struct ExecEnv {
    hello: ProgramHello,
    names: &'static [&'static str],
    policy: OutOfBounds,
    timeout: Duration,
    window: usize,
    shared: Arc<Shared>,
    driver: Mutex<Driver>,
}

impl std::fmt::Debug for ExecEnv {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ExecEnv")
            .field("command", &self.shared.config.command)
            .field("hello", &self.hello)
            .finish()
    }
}

/// Stops an [`ExecEnv`]'s program from outside the thread that runs its
/// episodes.
#[derive(Clone)]
pub struct ExecHandle {
    shared: Arc<Shared>,
}

impl std::fmt::Debug for ExecHandle {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ExecHandle").field("command", &self.shared.config.command).finish()
    }
}

impl ExecHandle {
    /// Sends `stop` with `reason`, closes the program's stdin and waits up
    /// to [`ExecConfig::stop_grace`] for it to exit; kills it after that.
    /// Episodes running now are not reported ([`Control::halted`]).
    pub fn stop(&self, reason: &str) {
        let shared = &self.shared;
        shared.control.set_stopping();
        if shared.live().is_none() {
            return;
        }
        shared.write(&ToProgram::Stop { reason });
        if let Some(live) = shared.live().as_mut() {
            drop(live.stdin.take());
        }
        let deadline = Instant::now() + shared.config.stop_grace;
        loop {
            {
                let mut live = shared.live();
                let Some(l) = live.as_mut() else { return };
                if let Ok(Some(status)) = l.child.try_wait() {
                    *live = None;
                    shared.say(&format!("the program stopped ({status})"));
                    return;
                }
            }
            if Instant::now() >= deadline {
                let how = shared.kill();
                shared.warn(&format!(
                    "the program did not stop within {} s of being told to; {how}",
                    shared.config.stop_grace.as_secs_f64()
                ));
                return;
            }
            thread::sleep(Duration::from_millis(10));
        }
    }
}

/// Leaks the diagnostic names once per started environment: an
/// [`Outcome`] carries `'static` names, and the program's hello fixes them
/// for the worker's life (a restarted program must say the same hello).
fn leak_names(names: &[String]) -> &'static [&'static str] {
    let leaked: Vec<&'static str> = names.iter().map(|n| &*Box::leak(n.clone().into_boxed_str())).collect();
    Box::leak(leaked.into_boxed_slice())
}

impl ExecEnv {
    /// Starts the program and reads its hello.
    ///
    /// # Errors
    /// [`ExecError`] if there is no command, the program does not start or
    /// its hello is missing or invalid.
    pub fn start(config: ExecConfig, control: Arc<Control>) -> Result<Self, ExecError> {
        if config.command.is_empty() {
            return Err(ExecError::NoCommand);
        }
        let shared = Arc::new(Shared {
            config,
            control,
            live: Mutex::new(None),
            stderr: Arc::new(Mutex::new(VecDeque::with_capacity(STDERR_LINES))),
            stderr_open: Mutex::new(Arc::new(AtomicBool::new(false))),
            told: Mutex::new((0, 0)),
        });
        let (events, hello) = spawn(&shared).map_err(ExecError::Start)?;
        let config = &shared.config;
        let policy = config.out_of_bounds.unwrap_or(if hello.hardware {
            OutOfBounds::Refuse
        } else {
            OutOfBounds::Clip
        });
        let timeout = config.episode_timeout.unwrap_or(if hello.episode_ms > 0 {
            Duration::from_millis(hello.episode_ms.saturating_mul(2)) + Duration::from_secs(1)
        } else {
            DEFAULT_EPISODE_TIMEOUT
        });
        let window = if hello.hardware { 1 } else { config.window.max(1) };
        let names = leak_names(&hello.diagnostics);
        let forwarder = Arc::clone(&shared);
        thread::Builder::new()
            .name("program-pause".into())
            .spawn(move || forward_pauses(&forwarder))
            .map_err(|e| ExecError::Start(format!("cannot start a thread: {e}")))?;
        Ok(Self {
            hello,
            names,
            policy,
            timeout,
            window,
            shared,
            driver: Mutex::new(Driver {
                events: Some(events),
                next_id: 1,
                failures: VecDeque::new(),
                last_end: None,
            }),
        })
    }

    /// The program's hello.
    #[must_use]
    pub fn program_hello(&self) -> &ProgramHello {
        &self.hello
    }

    /// The episode deadline in force.
    #[must_use]
    pub fn episode_timeout(&self) -> Duration {
        self.timeout
    }

    /// The out-of-bounds policy in force.
    #[must_use]
    pub fn out_of_bounds(&self) -> OutOfBounds {
        self.policy
    }

    /// A handle that stops the program from another thread.
    #[must_use]
    pub fn handle(&self) -> ExecHandle {
        ExecHandle { shared: Arc::clone(&self.shared) }
    }

    /// The envelope: checks (and with [`OutOfBounds::Clip`] clips) one
    /// episode's inputs before they may leave the worker.
    fn admit(&self, input: &mut EpisodeInput<'_>) -> Result<(), EnvError> {
        let check = |name: &'static str, x: &[f64], dim: usize| -> Result<(), EnvError> {
            if x.len() != dim {
                return Err(if name == "context" {
                    EnvError::ContextDim { expected: dim, got: x.len() }
                } else {
                    EnvError::ActionDim { expected: dim, got: x.len() }
                });
            }
            match x.iter().position(|v| !v.is_finite()) {
                Some(index) => Err(EnvError::NonFinite { input: name, index, value: x[index] }),
                None => Ok(()),
            }
        };
        let b = &self.hello.context_box;
        check("context", input.context, b.dim())?;
        if let Some(index) =
            input.context.iter().zip(b.low()).zip(b.high()).position(|((v, l), h)| !(l <= v && v <= h))
        {
            return Err(EnvError::OutOfBounds {
                input: "context",
                index,
                value: input.context[index],
                low: b.low()[index],
                high: b.high()[index],
            });
        }
        check("action", input.action, self.hello.action_dim)?;
        if let Some(b) = &self.hello.action_bounds
            && let Some(index) =
                input.action.iter().zip(b.low()).zip(b.high()).position(|((v, l), h)| !(l <= v && v <= h))
        {
            match self.policy {
                OutOfBounds::Clip => b.clip(input.action),
                OutOfBounds::Refuse => {
                    return Err(EnvError::OutOfBounds {
                        input: "action",
                        index,
                        value: input.action[index],
                        low: b.low()[index],
                        high: b.high()[index],
                    });
                }
            }
        }
        Ok(())
    }

    /// Records a failure of the program, and either restarts it after a
    /// backoff (true) or gives up for good (false, [`Control::fail`]).
    fn restart(&self, driver: &mut Driver, what: &str) -> bool {
        let shared = &self.shared;
        driver.events = None;
        shared.kill();
        loop {
            if shared.control.halted() {
                return false;
            }
            let now = Instant::now();
            driver.failures.push_back(now);
            while driver.failures.front().is_some_and(|t| now.duration_since(*t) > FAILURE_WINDOW) {
                driver.failures.pop_front();
            }
            let recent = driver.failures.len();
            if recent >= MAX_FAILURES {
                let msg = format!(
                    "the environment program failed {recent} times within {} s, giving up; the last failure: {what}",
                    FAILURE_WINDOW.as_secs()
                );
                shared.warn(&msg);
                shared.control.fail(msg);
                return false;
            }
            let backoff = FIRST_BACKOFF.saturating_mul(1 << (recent - 1).min(10)).min(MAX_BACKOFF);
            shared.warn(&format!(
                "restarting the environment program in {} ms (failure {recent} within {} s; the worker gives up at {MAX_FAILURES})",
                backoff.as_millis(),
                FAILURE_WINDOW.as_secs()
            ));
            let until = Instant::now() + backoff;
            while Instant::now() < until {
                if shared.control.halted() {
                    return false;
                }
                thread::sleep(POLL.min(until.saturating_duration_since(Instant::now())));
            }
            match spawn(shared) {
                Ok((events, hello)) if hello == self.hello => {
                    driver.events = Some(events);
                    shared.say("the environment program is running again");
                    return true;
                }
                Ok((_, hello)) => {
                    shared.kill();
                    let msg = format!(
                        "the restarted environment program said a different hello ({hello:?}) than at start ({:?}); \
                         a worker keeps one task for its life, restart the worker",
                        self.hello
                    );
                    shared.warn(&msg);
                    shared.control.fail(msg);
                    return false;
                }
                Err(e) => {
                    shared.warn(&e);
                }
            }
        }
    }

    fn program_error(&self, what: &str) -> EnvError {
        EnvError::Program(cut(format!("{what}; {}", self.shared.tail())))
    }
}

/// Tells the program when an operator's pause begins and when a pause
/// ends, until the worker stops.
fn forward_pauses(shared: &Shared) {
    let control = &shared.control;
    loop {
        if control.halted() {
            return;
        }
        let v = control.version();
        shared.tell_pauses();
        control.wait_change(v, Duration::from_millis(500));
    }
}

/// An episode written to the program and not answered yet.
struct InFlight {
    index: usize,
    id: u64,
}

impl Env for ExecEnv {
    fn task_id(&self) -> &str {
        &self.hello.task
    }

    fn context_bounds(&self) -> &BoxBounds {
        &self.hello.context_box
    }

    fn action_dim(&self) -> usize {
        self.hello.action_dim
    }

    fn action_bounds(&self) -> Option<&BoxBounds> {
        self.hello.action_bounds.as_ref()
    }

    fn diagnostic_names(&self) -> &'static [&'static str] {
        self.names
    }

    /// Not known to the program: the experiment file sets where
    /// exploration starts. Zero mean and unit width.
    fn initial_exploration(&self) -> (Vec<f64>, Vec<f64>) {
        (vec![0.0; self.hello.action_dim], vec![1.0; self.hello.action_dim])
    }

    fn rollout(&self, context: &[f64], action: &[f64]) -> Result<Outcome, EnvError> {
        let mut action = action.to_vec();
        let mut inputs =
            [EpisodeInput { run_id: "", trial: 0, iteration: 0, episode: 0, context, action: &mut action }];
        self.rollout_batch(&mut inputs).pop().expect("one outcome per input")
    }

    #[allow(clippy::too_many_lines)] // one state machine, read top to bottom
    fn rollout_batch(&self, inputs: &mut [EpisodeInput<'_>]) -> Vec<Result<Outcome, EnvError>> {
        let shared = &self.shared;
        let control = &shared.control;
        let mut driver = self.driver.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        let gone = || {
            EnvError::Program(
                control.failure().unwrap_or_else(|| "the worker is stopping; the episode did not run".into()),
            )
        };
        let mut out: Vec<Option<Result<Outcome, EnvError>>> = (0..inputs.len()).map(|_| None).collect();
        let mut pending: VecDeque<usize> = VecDeque::new();
        for (i, input) in inputs.iter_mut().enumerate() {
            match self.admit(input) {
                Ok(()) => pending.push_back(i),
                Err(e) => out[i] = Some(Err(e)),
            }
        }
        let mut flight: VecDeque<InFlight> = VecDeque::new();
        // When the episode at the head of the pipeline began to count
        // against its deadline.
        let mut head_since = Instant::now();
        'run: while !pending.is_empty() || !flight.is_empty() {
            if control.halted() {
                break;
            }
            // Fill the window, unless paused.
            while flight.len() < self.window && !pending.is_empty() {
                let v = control.version();
                if control.paused().is_some() {
                    if flight.is_empty() {
                        control.wait_change(v, POLL);
                        continue 'run;
                    }
                    break;
                }
                if flight.is_empty()
                    && !shared.config.hardware_pause.is_zero()
                    && let Some(end) = driver.last_end
                {
                    let ready = end + shared.config.hardware_pause;
                    if Instant::now() < ready {
                        thread::sleep(POLL.min(ready - Instant::now()));
                        continue 'run;
                    }
                }
                let i = pending[0];
                let input = &inputs[i];
                let id = driver.next_id;
                let msg = ToProgram::Episode {
                    id,
                    run: input.run_id,
                    trial: input.trial,
                    iteration: input.iteration,
                    episode: input.episode,
                    context: input.context,
                    action: input.action,
                };
                shared.tell_pauses();
                if driver.events.is_none() || !shared.write(&msg) {
                    // It died between episodes: start it again and retry.
                    let how = shared.ended();
                    if !self.restart(&mut driver, &format!("the program could not take an episode: {how}")) {
                        break 'run;
                    }
                    continue 'run;
                }
                driver.next_id += 1;
                pending.pop_front();
                if flight.is_empty() {
                    head_since = Instant::now();
                }
                flight.push_back(InFlight { index: i, id });
            }
            let Some(head) = flight.front() else { continue };
            if control.paused().is_some() {
                // An episode in progress is not timed while the program
                // waits for its operator.
                head_since = Instant::now();
            }
            let deadline = head_since + self.timeout;
            let wait = deadline.saturating_duration_since(Instant::now()).min(POLL);
            let event = match driver.events.as_ref().map(|rx| rx.recv_timeout(wait)) {
                Some(Ok(e)) => Some(e),
                Some(Err(RecvTimeoutError::Timeout)) => {
                    if Instant::now() < deadline || control.paused().is_some() {
                        continue;
                    }
                    None
                }
                Some(Err(RecvTimeoutError::Disconnected)) | None => Some(Event::Eof),
            };
            let failure = match event {
                Some(Event::Line(Ok(FromProgram::Result { id, reward, diagnostics })))
                    if id == head.id && diagnostics.len() == self.names.len() =>
                {
                    out[head.index] = Some(Ok(Outcome::new(reward, self.names, &diagnostics)));
                    None
                }
                Some(Event::Line(Ok(FromProgram::Result { id, diagnostics, .. }))) if id == head.id => {
                    Some(format!(
                        "the program answered episode request {id} with {} diagnostics, its hello declared {}",
                        diagnostics.len(),
                        self.names.len()
                    ))
                }
                Some(Event::Line(Ok(FromProgram::Error { id, reason }))) if id == head.id => {
                    out[head.index] = Some(Err(EnvError::Program(cut(format!(
                        "the program failed the episode: {reason}"
                    )))));
                    None
                }
                Some(Event::Line(Ok(FromProgram::Result { id, .. } | FromProgram::Error { id, .. }))) => {
                    Some(format!(
                        "the program answered request {id} while request {} was the oldest unanswered one (answer in order)",
                        head.id
                    ))
                }
                Some(Event::Line(Ok(FromProgram::Hello(_)))) => {
                    Some("the program said hello a second time".into())
                }
                Some(Event::Line(Ok(FromProgram::NeedsOperator { .. } | FromProgram::OperatorDone))) => {
                    continue;
                }
                Some(Event::Line(Err(e))) => Some(format!("the program broke the protocol: {e}")),
                Some(Event::Eof) => {
                    if control.halted() {
                        break;
                    }
                    Some(shared.ended())
                }
                None => Some(format!(
                    "the program gave no answer within the episode deadline of {} s",
                    self.timeout.as_secs_f64()
                )),
            };
            let head = flight.pop_front().expect("a head");
            head_since = Instant::now();
            driver.last_end = Some(head_since);
            if let Some(what) = failure {
                if control.halted() {
                    break;
                }
                shared.warn(&format!("episode failed: {what}"));
                shared.kill();
                shared.drain_stderr();
                let error = self.program_error(&what);
                let what = error.to_string();
                out[head.index] = Some(Err(error));
                // The others in flight were never answered: send them again
                // to the restarted program.
                for f in flight.drain(..).rev() {
                    pending.push_front(f.index);
                }
                if !self.restart(&mut driver, &what) {
                    break;
                }
            }
        }
        out.into_iter().map(|o| o.unwrap_or_else(|| Err(gone()))).collect()
    }
}
