//! `curio`, built inside this package so that its tests can start it.

fn main() -> std::process::ExitCode {
    curio_learner::cli::main()
}
