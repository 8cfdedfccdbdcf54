//! What runs on workers must give the same bits on every host, so neither
//! the worker's sources nor proto's (feature maps, random streams and
//! snapshots are evaluated on workers) may call the platform-libm-backed
//! `f64` methods (see the worker crate docs). This test scans both `src/`
//! folders for them; each crate's `clippy.toml` enforces the same rule at
//! lint time.

use std::path::Path;

/// `f64` methods whose results may differ between hosts (or, for `mul_add`,
/// between targets with and without fused multiply-add).
const FORBIDDEN: &[&str] = &[
    "exp", "exp2", "exp_m1", "ln", "ln_1p", "log", "log2", "log10", "powf", "powi", "sin", "cos", "tan",
    "sin_cos", "asin", "acos", "atan", "atan2", "sinh", "cosh", "tanh", "asinh", "acosh", "atanh", "hypot",
    "cbrt", "mul_add",
];

/// Forbidden calls in `source` as `(line number, call)`; line comments are
/// skipped, so docs may name the methods.
fn violations(source: &str) -> Vec<(usize, String)> {
    let mut found = Vec::new();
    for (n, line) in source.lines().enumerate() {
        let code = line.split("//").next().unwrap_or("");
        for name in FORBIDDEN {
            for pattern in [format!(".{name}("), format!("f64::{name}(")] {
                if code.contains(&pattern) {
                    found.push((n + 1, pattern));
                }
            }
        }
    }
    found
}

fn rust_files(dir: &Path, out: &mut Vec<std::path::PathBuf>) {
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
    assert_eq!(violations("let y = x.exp();").len(), 1);
    assert_eq!(violations("let y = f64::sin(x) + x.powi(2);").len(), 2);
    assert_eq!(violations("let y = a.mul_add(b, c);").len(), 1);
    assert!(violations("let y = libm::exp(x) + libm::sin(x) + x.sqrt();").is_empty());
    assert!(violations("// x.exp() in a comment is fine").is_empty());
    assert!(violations("let e = x.exponent(); let s = v.sinh_like;").is_empty());
}

/// Every source file of `crate_dir/src`, at least `min` of them.
fn sources(crate_dir: &Path, min: usize) -> Vec<std::path::PathBuf> {
    let mut files = Vec::new();
    rust_files(&crate_dir.join("src"), &mut files);
    assert!(files.len() >= min, "found only {files:?}");
    files
}

#[test]
fn worker_and_proto_sources_use_libm_for_transcendentals() {
    let worker = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut files = sources(worker, 5);
    files.extend(sources(&worker.join("../proto"), 5));
    assert!(files.iter().any(|f| f.ends_with("proto/src/features.rs")), "proto is scanned");
    let mut report = Vec::new();
    for f in &files {
        let text = std::fs::read_to_string(f).expect("readable source");
        for (line, call) in violations(&text) {
            report.push(format!("{}:{line}: {call} (use libm)", f.display()));
        }
    }
    assert!(report.is_empty(), "platform libm calls:\n{}", report.join("\n"));
}
