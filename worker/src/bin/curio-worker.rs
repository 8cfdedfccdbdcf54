//! `curio-worker`: runs episodes for a curio learner; see `curio-worker --help`.

fn main() -> std::process::ExitCode {
    curio_worker::cli::main()
}
