//! The log of curio's processes: `tracing` events on stderr, filtered by
//! `CURIO_LOG` (an `EnvFilter` directive such as `info` or
//! `curio_worker=debug`).
//!
//! zenoh's own lines are cut to errors unless `CURIO_LOG` names zenoh: its
//! info lines (its id, its locators) are noise next to curio's, and its
//! warnings while a peer is away ("unable to connect") say again what
//! curio's own lines say in curio's terms.

/// Installs the process's subscriber: `default` is the filter without
/// `CURIO_LOG` (`warn` for the learner, whose progress line says what
/// happens; `info` for a worker, whose log is its operator's view). Does
/// nothing if a subscriber is installed already.
pub fn init(default: &str) {
    let filter = match std::env::var("CURIO_LOG") {
        Ok(f) if f.contains("zenoh") => tracing_subscriber::EnvFilter::new(f),
        Ok(f) => tracing_subscriber::EnvFilter::new(format!("{f},zenoh=error")),
        Err(_) => tracing_subscriber::EnvFilter::new(format!("{default},zenoh=error")),
    };
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .try_init();
}
