//! The curio side of `bench/python/side_by_side.py`: writes the problems
//! of the comparison to a directory (the same ones as the criterion benches
//! `reps_dual_rbf26/newton/420` and `gmm_em_k10_it10_n420_d27`, and the EM
//! data at N = 10 000) and times curio on them, printing one JSON object.
//!
//! `cargo run --release -p curio-learner --no-default-features --example side_by_side -- DIR`

use std::io::Write;
use std::path::Path;
use std::time::Instant;

use curio_learner::core::features::{FeatureMap, feature_matrix};
use curio_learner::core::policy::GmmParams;
use curio_learner::core::reps::newton::NewtonSettings;
use curio_learner::core::reps::{DualSolver, RepsProblem};
use curio_learner::run::threads::Threads;
use curio_proto::{Purpose, StreamKey};
use faer::{Mat, MatRef};

const EPSILON: f64 = 0.5;

fn write_csv(path: &Path, m: MatRef<'_, f64>) {
    let mut out = std::io::BufWriter::new(std::fs::File::create(path).expect("writable directory"));
    for i in 0..m.nrows() {
        let row: Vec<String> = (0..m.ncols()).map(|j| format!("{:e}", m[(i, j)])).collect();
        writeln!(out, "{}", row.join(",")).expect("writable file");
    }
}

/// The median of `runs` timings of `f`, in seconds.
fn median(runs: usize, mut f: impl FnMut()) -> f64 {
    let mut times: Vec<f64> = (0..runs)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        })
        .collect();
    times.sort_by(f64::total_cmp);
    times[runs / 2]
}

fn main() {
    let dir = std::env::args().nth(1).expect("usage: side_by_side DIR");
    let dir = Path::new(&dir);
    std::fs::create_dir_all(dir).expect("a directory for the problems");

    // The dual of the criterion bench at N = 420.
    let n = 420;
    let mut s = StreamKey::new(1, 0, 0, Purpose::TEST, n as u64).stream();
    let contexts =
        Mat::from_fn(n, 2, |_, j| if j == 0 { s.uniform_in(0.0, 3.0) } else { s.uniform_in(-3.0, 3.0) });
    let map = FeatureMap::rbf_grid(&[0.0, -3.0], &[3.0, 3.0], &[5, 5], 1.0).expect("valid grid");
    let phi = feature_matrix(&map, contexts.as_ref()).expect("features");
    let returns: Vec<f64> = (0..n)
        .map(|i| -(contexts[(i, 0)] - 1.5).powi(2) - 0.5 * contexts[(i, 1)].abs() + 0.3 * s.standard_normal())
        .collect();
    write_csv(&dir.join("dual_features.csv"), phi.as_ref());
    write_csv(&dir.join("dual_returns.csv"), Mat::from_fn(n, 1, |i, _| returns[i]).as_ref());
    let problem = RepsProblem::builder(&returns, phi.as_ref()).epsilon(EPSILON).build().expect("problem");
    let newton = NewtonSettings::default();
    let sol = newton.solve(&problem).expect("solved");
    let dual_s = median(201, || {
        std::hint::black_box(newton.solve(&problem).expect("solved"));
    });

    // The EM of the criterion bench, and the same generator at N = 10 000.
    let params = GmmParams::new(10).and_then(|p| p.iterations(10)).expect("params");
    let two = Threads::new(2);
    let mut em = Vec::new();
    for (n, runs) in [(420, 101), (10_000, 7)] {
        let mut s = StreamKey::new(2, 0, 0, Purpose::TEST, 0).stream();
        let data = Mat::from_fn(n, 27, |i, j| (i % 7) as f64 * 0.1 * (j as f64).sin() + s.standard_normal());
        let weights: Vec<f64> = (0..n).map(|_| s.uniform()).collect();
        write_csv(&dir.join(format!("em_data_{n}.csv")), data.as_ref());
        write_csv(&dir.join(format!("em_weights_{n}.csv")), Mat::from_fn(n, 1, |i, _| weights[i]).as_ref());
        let fit = |exec: &dyn curio_learner::core::exec::Executor| {
            let mut stream = StreamKey::new(3, 0, 0, Purpose::GMM_INIT, 0).stream();
            params.fit_with(data.as_ref(), &weights, &mut stream, exec).expect("fit")
        };
        let objective = *fit(&curio_learner::core::exec::Sequential).objective.last().expect("objective");
        let one_s = median(runs, || {
            std::hint::black_box(fit(&curio_learner::core::exec::Sequential));
        });
        let two_s = median(runs, || {
            std::hint::black_box(fit(&two));
        });
        em.push(format!(
            "{{\"n\": {n}, \"fit_s\": {one_s:e}, \"fit_2_threads_s\": {two_s:e}, \"objective\": {objective:e}}}"
        ));
    }
    println!(
        "{{\"dual\": {{\"n\": 420, \"epsilon\": {EPSILON}, \"solve_s\": {dual_s:e}, \"kl_error\": {:e}, \"feature_error\": {:e}, \"iterations\": {}}}, \"em\": [{}]}}",
        (sol.kl - EPSILON).abs(),
        sol.feature_error,
        sol.iterations,
        em.join(", ")
    );
}
