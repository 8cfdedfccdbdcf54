//! `curio`: run contextual policy search experiments; see `curio --help`.

fn main() -> std::process::ExitCode {
    keep_freed_memory();
    curio_learner::cli::main()
}

/// Keeps the memory a learner step frees for the next one.
///
/// glibc gives the memory above the top of its heap back to the kernel
/// once 128 KiB of it are free, and serves large blocks by their own
/// mappings. A learner step frees its fits' and duals' buffers and
/// allocates them again in the next iteration, so every iteration took its
/// pages from the kernel again: about 120 page faults an iteration on the
/// README preset, 12 400 a 100-iteration one-trial run against 1 300 with
/// these thresholds (BENCHMARKS.md). Up to 256 MiB free at the top of the
/// heap are kept, and blocks below 32 MiB come from the heap; the
/// allocator still returns memory to the kernel beyond that.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn keep_freed_memory() {
    #[allow(unsafe_code)]
    // SAFETY: `mallopt` only sets two of the allocator's thresholds, here
    // before any other thread exists; a refused value (it returns 0)
    // leaves glibc's default.
    unsafe {
        libc::mallopt(libc::M_TRIM_THRESHOLD, 256 << 20);
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
    }
}

/// Other allocators keep their defaults.
#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
fn keep_freed_memory() {}
