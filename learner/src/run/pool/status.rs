//! The run's status as the pool driver sees it: what `curio status` shows.
//!
//! [`PoolDispatch`](super::PoolDispatch) builds a [`PoolStatus`] about once
//! a second and hands it, as JSON, to its link
//! ([`LearnerLink::publish_status`](curio_proto::LearnerLink::publish_status)),
//! which serves it to whoever asks; [`PoolStatus::render_text`] is the
//! plain-text view of the same document.

use std::fmt::Write as _;

use serde::{Deserialize, Serialize};

/// A snapshot of the run's workers and round.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PoolStatus {
    /// The run.
    pub run_id: String,
    /// The task every worker runs.
    pub task: String,
    /// The protocol version the learner speaks.
    pub protocol_version: u32,
    /// The welcomed workers, by id.
    pub workers: Vec<WorkerStatus>,
    /// Leases out with workers now.
    pub open_leases: usize,
    /// Episodes of the round waiting for a worker.
    pub queued_episodes: usize,
    /// The trials of the round and the iteration each is at.
    pub trials: Vec<TrialStatus>,
    /// Results accepted per second over the last 10 seconds.
    pub episodes_per_s_10s: f64,
}

/// One welcomed worker.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct WorkerStatus {
    /// Its id.
    pub id: u64,
    /// The name it announced.
    pub name: String,
    /// The host it announced.
    pub host: String,
    /// Who it is to the link, e.g. `"mailbox 3"`.
    pub peer: String,
    /// The capacity it was accepted with.
    pub capacity: u32,
    /// Its results the pool accepted.
    pub episodes_done: u64,
    /// Its results the pool rejected.
    pub results_rejected: u64,
    /// Milliseconds since anything arrived from it.
    pub last_seen_ms_ago: u64,
    /// Whether it is leased work.
    pub state: WorkerState,
    /// Why it is paused, while it is.
    #[serde(default)]
    pub paused: Option<String>,
    /// Whether its episodes run on hardware (its leases stay with it).
    #[serde(default)]
    pub hardware: bool,
}

/// Whether a worker is leased work.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum WorkerState {
    /// It is.
    Active,
    /// It let a lease pass its deadline and has not been heard from since.
    Suspect,
    /// It said it is paused (`paused` says why): it keeps its leases and
    /// gets no new work until it resumes.
    Paused,
}

/// A trial of the round.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct TrialStatus {
    /// The trial.
    pub trial: u32,
    /// Its iteration in the round.
    pub iteration: u32,
}

impl PoolStatus {
    /// The status as plain text: a summary line and a table of workers.
    #[must_use]
    pub fn render_text(&self) -> String {
        let mut out = String::new();
        let trials: Vec<String> =
            self.trials.iter().map(|t| format!("{}@{}", t.trial, t.iteration)).collect();
        let _ = writeln!(
            out,
            "run {} (task {}, protocol {}): {} worker(s), {} open lease(s), {} queued episode(s), {:.1} \
             episodes/s (10 s)",
            self.run_id,
            self.task,
            self.protocol_version,
            self.workers.len(),
            self.open_leases,
            self.queued_episodes,
            self.episodes_per_s_10s
        );
        let _ = writeln!(
            out,
            "trials (trial@iteration): {}",
            if trials.is_empty() { "none".to_owned() } else { trials.join(" ") }
        );
        let header = ["id", "name", "host", "peer", "capacity", "done", "rejected", "seen", "state"];
        let rows: Vec<[String; 9]> = self
            .workers
            .iter()
            .map(|w| {
                [
                    w.id.to_string(),
                    w.name.clone(),
                    w.host.clone(),
                    w.peer.clone(),
                    w.capacity.to_string(),
                    w.episodes_done.to_string(),
                    w.results_rejected.to_string(),
                    format!("{:.1} s ago", w.last_seen_ms_ago as f64 / 1000.0),
                    {
                        let state = match w.state {
                            WorkerState::Active => "active",
                            WorkerState::Suspect => "suspect",
                            WorkerState::Paused => "paused",
                        };
                        let state = if w.hardware { format!("{state}, hardware") } else { state.to_owned() };
                        match &w.paused {
                            Some(why) => format!("{state}: {why}"),
                            None => state,
                        }
                    },
                ]
            })
            .collect();
        let mut width = header.map(|h| h.chars().count());
        for row in &rows {
            for (w, cell) in width.iter_mut().zip(row) {
                *w = (*w).max(cell.chars().count());
            }
        }
        let mut line = |cells: &[&str]| {
            let padded: Vec<String> = cells.iter().zip(width).map(|(c, w)| format!("{c:<w$}")).collect();
            let _ = writeln!(out, "{}", padded.join("  ").trim_end());
        };
        line(&header);
        for row in &rows {
            line(&row.iter().map(String::as_str).collect::<Vec<_>>());
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn example() -> PoolStatus {
        PoolStatus {
            run_id: "r1".into(),
            task: "toy".into(),
            protocol_version: 3,
            workers: vec![
                WorkerStatus {
                    id: 1,
                    name: "sim-a".into(),
                    host: "lab-1".into(),
                    peer: "mailbox 7".into(),
                    capacity: 4,
                    episodes_done: 120,
                    results_rejected: 0,
                    last_seen_ms_ago: 250,
                    state: WorkerState::Active,
                    paused: None,
                    hardware: false,
                },
                WorkerStatus {
                    id: 2,
                    name: "a-much-longer-worker-name".into(),
                    host: "lab-2".into(),
                    peer: "zenoh peer 1f".into(),
                    capacity: 64,
                    episodes_done: 3,
                    results_rejected: 2,
                    last_seen_ms_ago: 12_000,
                    state: WorkerState::Suspect,
                    paused: None,
                    hardware: false,
                },
                WorkerStatus {
                    id: 3,
                    name: "arm".into(),
                    host: "lab-3".into(),
                    peer: "mailbox 9".into(),
                    capacity: 1,
                    episodes_done: 7,
                    results_rejected: 0,
                    last_seen_ms_ago: 900,
                    state: WorkerState::Paused,
                    paused: Some("needs the operator: reset the ball".into()),
                    hardware: true,
                },
            ],
            open_leases: 2,
            queued_episodes: 10,
            trials: vec![TrialStatus { trial: 0, iteration: 4 }, TrialStatus { trial: 1, iteration: 5 }],
            episodes_per_s_10s: 12.5,
        }
    }

    #[test]
    fn the_status_round_trips_through_json_with_lower_case_states() {
        let s = example();
        let json = serde_json::to_string(&s).unwrap();
        assert!(json.contains("\"state\":\"suspect\"") && json.contains("\"state\":\"active\""), "{json}");
        assert!(
            json.contains(
                "\"state\":\"paused\",\"paused\":\"needs the operator: reset the ball\",\"hardware\":true"
            ),
            "{json}"
        );
        assert!(json.contains("\"episodes_per_s_10s\":12.5"), "{json}");
        assert_eq!(serde_json::from_str::<PoolStatus>(&json).unwrap(), s);
    }

    #[test]
    fn the_text_view_is_a_table_with_a_row_per_worker() {
        let text = example().render_text();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines.len(), 6, "{text}");
        assert!(lines[0].contains("run r1") && lines[0].contains("3 worker(s)"), "{text}");
        assert!(lines[1].ends_with("0@4 1@5"), "{text}");
        assert!(lines[2].starts_with("id  name "), "{text}");
        // Columns line up: every row has its host where the header has it.
        let at = lines[2].find("host").unwrap();
        assert_eq!(&lines[3][at..at + 5], "lab-1", "{text}");
        assert_eq!(&lines[4][at..at + 5], "lab-2", "{text}");
        assert!(lines[4].contains("suspect") && lines[4].contains("12.0 s ago"), "{text}");
        assert!(lines[5].ends_with("paused, hardware: needs the operator: reset the ball"), "{text}");
    }
}
