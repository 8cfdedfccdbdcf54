//! The worker process on another host: opens the network link to a
//! learner and runs the [`Session`] on it.
//!
//! A network worker is meant to outlive cuts and learner restarts (a
//! systemd service, a robot's controller): it waits for an unreachable
//! learner, and its session rejoins a learner that went and came back
//! (`Options::rejoin`). Without a run id it asks the learner which runs it
//! serves and joins the only one; with several it says which exist.

#![allow(clippy::disallowed_methods)] // the clock, for waits only

use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use curio_proto::RunId;
use curio_proto::net::{NetError, NetSettings, NetWorkerLink, list_runs, pause_unless_stopped};

use crate::session::{Exit, Options, ServeError, Session};

/// How long a query for the runs behind an endpoint waits for answers.
const LIST_TIMEOUT: Duration = Duration::from_secs(2);

/// Finds the run to join at `net`'s endpoints: waits (logging) while no
/// learner answers or it serves no run, up to `join_timeout`.
///
/// # Errors
/// [`ServeError::Net`] for an unusable configuration.
fn find_run(
    net: &NetSettings,
    options: &Options,
    stop: &AtomicBool,
) -> Result<Result<String, Exit>, ServeError> {
    let started = Instant::now();
    let mut pause = Duration::from_millis(250);
    let mut attempts = 0u32;
    loop {
        let why = match list_runs(net, LIST_TIMEOUT) {
            Ok(runs) if runs.len() == 1 => return Ok(Ok(runs[0].clone())),
            Ok(runs) if runs.len() > 1 => return Ok(Err(Exit::ChooseRun(runs))),
            Ok(_) => "the learner serves no run yet".to_owned(),
            Err(NetError::Open(_)) => "no learner answers yet".to_owned(),
            Err(e) => return Err(ServeError::Net(e)),
        };
        if let Some(limit) = options.join_timeout
            && started.elapsed() >= limit
        {
            return Ok(Err(Exit::NoLearner(limit)));
        }
        attempts += 1;
        if options.log && (attempts == 1 || attempts.is_power_of_two()) {
            crate::session::log_info(
                options,
                &format!("{why} at {}; trying again", net.endpoints.join(", ")),
            );
        }
        if !pause_unless_stopped(pause, stop) {
            return Ok(Err(Exit::Interrupted));
        }
        pause = (pause * 2).min(Duration::from_secs(5));
    }
}

/// Joins run `options.run_id` (or, when it is empty, the only run) of the
/// learner at `net`'s endpoints and runs its leases until the session ends
/// (see [`crate::session`]); `stop` ends it from outside.
///
/// # Errors
/// [`ServeError`] if the task is unknown, the options or the zenoh
/// configuration are unusable, or the link fails.
pub fn serve_net(options: &Options, net: &NetSettings, stop: &AtomicBool) -> Result<Exit, ServeError> {
    let mut options = options.clone();
    options.rejoin = true;
    // Check the task before anything touches the network.
    let mut session = Session::new(&options)?;
    if options.run_id.is_empty() {
        match find_run(net, &options, stop)? {
            Ok(run) => {
                crate::session::log_info(
                    &options,
                    &format!("joining run {run}, the only run of the learner"),
                );
                session.set_run_id(&run);
                options.run_id = run;
            }
            Err(exit) => return Ok(exit),
        }
    }
    let run = RunId::new(&options.run_id).map_err(|e| ServeError::Options(format!("--run: {e}")))?;
    let link = match NetWorkerLink::open_patiently(&run, net, options.join_timeout, stop) {
        Ok(Some(link)) => link,
        Ok(None) => return Ok(Exit::Interrupted),
        Err(NetError::Open(_)) if options.join_timeout.is_some() => {
            return Ok(Exit::NoLearner(options.join_timeout.unwrap_or_default()));
        }
        Err(e) => return Err(ServeError::Net(e)),
    };
    session.run(link, stop)
}
