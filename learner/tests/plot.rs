//! Plots of odd tables always return: huge, infinite and NaN values, one
//! row, all values equal. Every plot runs with a deadline, so a plot that
//! loops fails its test instead of hanging the suite.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::sync::mpsc;
use std::time::Duration;

/// Far above the second a plot takes in a debug build.
const DEADLINE: Duration = Duration::from_secs(60);

const HEADER: &str =
    "trial,iteration,episodes,train_reward_mean,eval_reward_mean,eval_reward_std,eta,kl,samples,wall_s";

fn scratch(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("plot-tests").join(name);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// A `metrics.csv` row: `(trial, iteration, train reward, eval reward)`.
type Row = (u32, u32, &'static str, &'static str);

/// A run directory holding `metrics.csv` with these rows.
fn run_dir(root: &Path, name: &str, rows: &[Row]) -> PathBuf {
    let dir = root.join(name);
    std::fs::create_dir_all(&dir).unwrap();
    let mut text = format!("{HEADER}\n");
    for (trial, iteration, train, eval) in rows {
        text += &format!("{trial},{iteration},20,{train},{eval},0,1,0.5,20,0.1\n");
    }
    std::fs::write(dir.join("metrics.csv"), text).unwrap();
    dir
}

/// Runs `curio plot DIRS --out OUT` and returns its output, killing it and
/// failing if it does not end within [`DEADLINE`].
fn curio_plot(dirs: &[&Path], out: &Path) -> Output {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_curio"));
    cmd.arg("plot").args(dirs).arg("--out").arg(out);
    let child = cmd.stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    let pid = child.id();
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        let _ = tx.send(child.wait_with_output());
    });
    match rx.recv_timeout(DEADLINE) {
        Ok(output) => output.unwrap(),
        Err(_) => {
            let _ = Command::new("kill").args(["-9", &pid.to_string()]).status();
            panic!("`curio plot` on {dirs:?} did not return within {DEADLINE:?}");
        }
    }
}

fn assert_png(path: &Path) {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert!(bytes.starts_with(b"\x89PNG"), "{} is not a PNG", path.display());
}

#[test]
fn curio_plot_overlays_train_curves_on_request() {
    let root = scratch("train");
    let a = run_dir(&root, "a", &[(0, 0, "1", "2"), (0, 1, "3", "4")]);
    let out = root.join("train.png");
    let output = Command::new(env!("CARGO_BIN_EXE_curio"))
        .args(["plot", "--train", a.to_str().unwrap(), "--out", out.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    assert_png(&out);
    // A train column of nothing but NaN has nothing to draw, and says so.
    let b = run_dir(&root, "b", &[(0, 0, "nan", "2")]);
    let output = curio_plot(&[&b], &root.join("eval.png"));
    assert!(output.status.success(), "eval is drawn: {}", String::from_utf8_lossy(&output.stderr));
    let output = Command::new(env!("CARGO_BIN_EXE_curio"))
        .args(["plot", "--train", b.to_str().unwrap(), "--out", root.join("none.png").to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!output.status.success());
    assert!(String::from_utf8_lossy(&output.stderr).contains("no finite values"));
}

#[test]
fn curio_plot_returns_and_draws_for_huge_infinite_nan_single_and_equal_values() {
    let root = scratch("odd-values");
    let cases: Vec<(&str, Vec<Row>)> = vec![
        // mean ± std of ±1e308 overflows to infinity unless computed with care.
        ("huge", vec![(0, 0, "1e308", "1e308"), (1, 0, "-1e308", "-1e308"), (0, 1, "1e308", "1e308")]),
        ("huge-band", vec![(0, 0, "1e300", "1e300"), (1, 0, "-1e300", "-1e300")]),
        ("max", vec![(0, 0, "1.7976931348623157e308", "1.7976931348623157e308"), (1, 0, "-1.7e308", "0")]),
        (
            "non-finite",
            vec![(0, 0, "inf", "nan"), (0, 1, "-inf", "2.5"), (0, 2, "nan", "inf"), (0, 3, "1", "3")],
        ),
        ("single-row", vec![(0, 0, "-3.5", "-3.25")]),
        ("all-equal", vec![(0, 0, "2", "2"), (0, 1, "2", "2"), (1, 0, "2", "2"), (1, 1, "2", "2")]),
        ("all-equal-huge", vec![(0, 0, "1e300", "1e300"), (0, 1, "1e300", "1e300")]),
        // Equal but for the last bit at a large magnitude.
        ("last-bit", vec![(0, 0, "1e20", "1e20"), (0, 1, "100000000000000016384", "100000000000000016384")]),
        ("tiny", vec![(0, 0, "1e-300", "-1e-300"), (0, 1, "5e-324", "0")]),
    ];
    for (name, rows) in &cases {
        let dir = run_dir(&root, name, rows);
        let out = root.join(format!("{name}.png"));
        let output = curio_plot(&[&dir], &out);
        assert!(output.status.success(), "{name}: {}", String::from_utf8_lossy(&output.stderr));
        assert_png(&out);
    }
    // All of them overlaid in one image.
    let dirs: Vec<PathBuf> = cases.iter().map(|(name, _)| root.join(name)).collect();
    let refs: Vec<&Path> = dirs.iter().map(PathBuf::as_path).collect();
    let out = root.join("all.png");
    let output = curio_plot(&refs, &out);
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    assert_png(&out);
}

#[test]
fn curio_plot_of_nothing_finite_is_an_error_not_a_hang() {
    let root = scratch("nothing-finite");
    let dir = run_dir(&root, "none", &[(0, 0, "nan", "inf"), (0, 1, "-inf", "nan")]);
    let output = curio_plot(&[&dir], &root.join("none.png"));
    assert!(!output.status.success());
    let err = String::from_utf8_lossy(&output.stderr);
    assert!(err.contains("no finite values"), "{err}");
}

#[test]
fn run_plots_return_for_odd_contexts() {
    let root = scratch("contexts");
    for (name, columns, rows) in [
        (
            "2d",
            "context_0,context_1",
            vec!["1e308,-1e308,1", "inf,0,2", "nan,nan,nan", "0.5,0.5,-1", "1e-300,2,3"],
        ),
        ("1d", "context_0", vec!["1e308,1", "-inf,1", "nan,2", "7,3"]),
        ("1d-equal", "context_0", vec!["7,1"]),
    ] {
        let dir = run_dir(&root, name, &[(0, 0, "1e308", "-1e308"), (1, 0, "-1e308", "1e308")]);
        let mut text = format!("trial,iteration,episode,{columns},reward\n");
        for (k, row) in rows.iter().enumerate() {
            // `row` is the contexts and the reward; the iteration is its index.
            text += &format!("0,{k},{k},{row}\n");
        }
        std::fs::write(dir.join("contexts.csv"), text).unwrap();
        let (tx, rx) = mpsc::channel();
        let plotted = dir.clone();
        std::thread::spawn(move || {
            let _ = tx.send(curio_learner::plot::run_plots(&plotted).map_err(|e| e.to_string()));
        });
        let result = rx
            .recv_timeout(DEADLINE)
            .unwrap_or_else(|_| panic!("plots of {name} did not return within {DEADLINE:?}"));
        result.unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_png(&dir.join("plots/learning_curve.png"));
        assert_png(&dir.join("plots/contexts.png"));
    }
}
