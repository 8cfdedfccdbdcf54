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

/// What the core's code outside its tests may not call: a library's
/// products, solves and factorisations, whose blocking and fused
/// multiply-adds follow the processor (and its caches), so that a seeded
/// run would give other bits on another machine. The core's own kernels
/// (`core/kernels.rs`, `core/linalg.rs`) give the same bits on any.
const PROCESSOR_DEPENDENT: &[(&str, &str)] = &[
    ("matmul", "a library product"),
    ("triangular_solve", "a library solve"),
    (".llt(", "a library factorisation"),
    (".ldlt(", "a library factorisation"),
    (".lblt(", "a library factorisation"),
    (".partial_piv_lu(", "a library factorisation"),
    (".qr(", "a library factorisation"),
    (".svd(", "a library factorisation"),
    ("self_adjoint_eigen", "a library factorisation"),
    ("eigendecomposition(", "a library factorisation"),
    (".inverse(", "a library inverse"),
    (".determinant(", "a library determinant"),
    ("&* ", "a library product"),
    ("* &", "a library product"),
];

/// Forbidden names in `source` as `(line number, name, why)`; line comments
/// (and so doc comments) are skipped.
fn violations(source: &str) -> Vec<(usize, &'static str, &'static str)> {
    scan(source, FORBIDDEN)
}

/// The names of `list` in the code of `source` as `(line number, name,
/// why)`, line comments (and so doc comments) skipped.
fn scan(source: &str, list: &[(&'static str, &'static str)]) -> Vec<(usize, &'static str, &'static str)> {
    let mut found = Vec::new();
    for (n, line) in source.lines().enumerate() {
        let code = line.split("//").next().unwrap_or("");
        for &(name, why) in list {
            if code.contains(name) {
                found.push((n + 1, name, why));
            }
        }
    }
    found
}

/// `source` without its tests: an item after `#[cfg(test)]` (the next line,
/// or a whole block that opens there, up to the line that closes it at the
/// same indentation), kept as blank lines so that line numbers stay.
fn without_tests(source: &str) -> String {
    let lines: Vec<&str> = source.lines().collect();
    let mut out = Vec::with_capacity(lines.len());
    let mut i = 0;
    while i < lines.len() {
        if lines[i].trim() == "#[cfg(test)]" {
            let indent = lines[i].len() - lines[i].trim_start().len();
            out.push("");
            i += 1;
            // Further attributes of the same item.
            while i < lines.len() && lines[i].trim_start().starts_with("#[") {
                out.push("");
                i += 1;
            }
            if i < lines.len() {
                let opens = lines[i].trim_end().ends_with('{');
                out.push("");
                i += 1;
                if opens {
                    let close = format!("{}}}", " ".repeat(indent));
                    while i < lines.len() && !lines[i].starts_with(&close) {
                        out.push("");
                        i += 1;
                    }
                    if i < lines.len() {
                        out.push("");
                        i += 1;
                    }
                }
            }
            continue;
        }
        out.push(lines[i]);
        i += 1;
    }
    out.join("\n")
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
fn the_test_filter_drops_tests_only() {
    let source = "fn a() {}\n#[cfg(test)]\nuse faer::linalg::matmul::matmul;\n#[cfg(test)]\nmod tests {\n    fn b() { x.llt(y) }\n}\nfn c() { m.llt(s) }\n";
    let kept = without_tests(source);
    assert_eq!(kept.lines().count(), source.lines().count());
    assert_eq!(scan(&kept, PROCESSOR_DEPENDENT), [(8, ".llt(", "a library factorisation")]);
    assert_eq!(scan(source, PROCESSOR_DEPENDENT).len(), 3);
}

#[test]
fn the_math_core_computes_nothing_through_a_library_kernel_that_follows_the_processor() {
    let core = Path::new(env!("CARGO_MANIFEST_DIR")).join("src/core");
    let mut files = Vec::new();
    rust_files(&core, &mut files);
    let mut report = Vec::new();
    for f in files.iter().filter(|f| f.file_name().is_some_and(|n| n != "tests.rs")) {
        let text = without_tests(&std::fs::read_to_string(f).expect("readable source"));
        for (line, name, why) in scan(&text, PROCESSOR_DEPENDENT) {
            report.push(format!("{}:{line}: {name} ({why})", f.display()));
        }
    }
    assert!(
        report.is_empty(),
        "the math core must give the same bits on any processor:\n{}",
        report.join("\n")
    );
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
