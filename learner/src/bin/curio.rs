//! `curio`: run contextual policy search experiments; see `curio --help`.

fn main() -> std::process::ExitCode {
    curio_learner::cli::main()
}
