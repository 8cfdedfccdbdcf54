//! The math core (`src/core/`) is pure and synchronous: no I/O, no clock, no
//! threads, no global state, no logging (ARCHITECTURE.md). This test scans
//! its sources for the names that would break that, so the rule does not
//! rest on review alone.

use std::path::{Path, PathBuf};

/// What the core may not name, and why.
const FORBIDDEN: &[(&str, &str)] = &[
    ("std::fs", "file I/O"),
    ("std::io", "I/O"),
    ("std::net", "network I/O"),
    ("std::process", "processes"),
    ("std::env", "the environment"),
    ("std::time", "the clock"),
    ("Instant::", "the clock"),
    ("SystemTime", "the clock"),
    ("std::thread", "threads"),
    ("thread::spawn", "threads"),
    ("thread::scope", "threads"),
    ("std::sync", "shared state between threads"),
    ("static mut", "global state"),
    ("thread_local!", "global state"),
    ("OnceLock", "global state"),
    ("LazyLock", "global state"),
    ("OnceCell", "global state"),
    ("println!", "output"),
    ("eprintln!", "output"),
    ("print!", "output"),
    ("eprint!", "output"),
    ("dbg!", "output"),
    ("tracing::", "logging"),
    ("curio_proto::shm", "a transport"),
    ("iceoryx2", "a transport"),
    ("zenoh", "a transport"),
    ("tokio", "an async runtime"),
    ("Par::rayon", "threads"),
];

/// Forbidden names in `source` as `(line number, name, why)`; line comments
/// (and so doc comments) are skipped.
fn violations(source: &str) -> Vec<(usize, &'static str, &'static str)> {
    let mut found = Vec::new();
    for (n, line) in source.lines().enumerate() {
        let code = line.split("//").next().unwrap_or("");
        for &(name, why) in FORBIDDEN {
            if code.contains(name) {
                found.push((n + 1, name, why));
            }
        }
    }
    found
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).expect("readable source dir") {
        let path = entry.expect("dir entry").path();
        if path.is_dir() {
            rust_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

#[test]
fn the_scanner_catches_what_it_should() {
    assert_eq!(violations("let t = std::time::Instant::now();").len(), 2);
    assert_eq!(violations("use std::fs::File;").len(), 1);
    assert_eq!(violations("std::thread::scope(|s| {});").len(), 2);
    assert_eq!(violations("static mut COUNT: u32 = 0;").len(), 1);
    assert_eq!(violations("tracing::warn!(\"x\");").len(), 1);
    assert_eq!(violations("eprintln!(\"x\");").len(), 2, "eprintln! also contains println!");
    assert!(violations("// std::fs in a comment is fine").is_empty());
    assert!(violations("let x = faer::Par::Seq; let c = std::cell::Cell::new(0);").is_empty());
}

#[test]
fn the_math_core_does_no_io_and_reads_no_clock() {
    let core = Path::new(env!("CARGO_MANIFEST_DIR")).join("src/core");
    let mut files = Vec::new();
    rust_files(&core, &mut files);
    assert!(files.len() >= 15, "found only {files:?}");
    let mut report = Vec::new();
    for f in &files {
        let text = std::fs::read_to_string(f).expect("readable source");
        for (line, name, why) in violations(&text) {
            report.push(format!("{}:{line}: {name} ({why})", f.display()));
        }
    }
    assert!(report.is_empty(), "the math core must stay pure:\n{}", report.join("\n"));
}
