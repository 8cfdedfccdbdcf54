//! PNG plots of runs: learning curves (mean ± std over trials, as the
//! thesis' Figs. 5.1 and 5.5), sampled contexts coloured by iteration (Figs.
//! 5.3 and 5.6), and overlays of several runs.
//!
//! Text needs a TrueType font; the first of `$CURIO_FONT` and the usual
//! system locations that exists is used (`fonts-dejavu-core` on Debian).
//! Without one, plots are drawn without labels and a warning says so.
//!
//! Any table draws and returns: values that are not finite are left out,
//! values beyond ±1e300 are drawn at ±1e300, and an axis is never narrower
//! than its values' magnitude allows ticks on (one row, all values equal).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use plotters::prelude::*;

use crate::core::stats::mean_std;

/// Why a plot could not be drawn.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum PlotError {
    /// A table could not be read.
    #[error("{path}: {message}")]
    Table {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// Drawing failed.
    #[error("drawing {path}: {message}")]
    Draw {
        /// The image.
        path: PathBuf,
        /// Cause.
        message: String,
    },
}

const FONT_CANDIDATES: &[&str] = &[
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
    "/System/Library/Fonts/Supplemental/Arial.ttf",
];

/// Registers a font once; `true` if text can be drawn.
pub(crate) fn font_available() -> bool {
    static LOADED: OnceLock<bool> = OnceLock::new();
    *LOADED.get_or_init(|| {
        let from_env = std::env::var_os("CURIO_FONT").map(PathBuf::from);
        let candidates = from_env.into_iter().chain(FONT_CANDIDATES.iter().map(PathBuf::from));
        for path in candidates {
            if let Ok(bytes) = std::fs::read(&path) {
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                    return true;
                }
            }
        }
        tracing::warn!(
            "no TrueType font found (set CURIO_FONT or install fonts-dejavu-core): plots have no labels"
        );
        false
    })
}

/// A CSV table with a header, as columns of numbers.
struct Table {
    columns: Vec<String>,
    rows: Vec<Vec<f64>>,
}

impl Table {
    fn read(path: &Path) -> Result<Self, PlotError> {
        let err = |message: String| PlotError::Table { path: path.to_owned(), message };
        let text = std::fs::read_to_string(path).map_err(|e| err(e.to_string()))?;
        let mut lines = text.lines();
        let columns: Vec<String> =
            lines.next().ok_or_else(|| err("empty".into()))?.split(',').map(str::to_owned).collect();
        let mut rows = Vec::new();
        for (n, line) in lines.enumerate() {
            let row: Vec<f64> = line
                .split(',')
                .map(|x| x.parse::<f64>())
                .collect::<Result<_, _>>()
                .map_err(|e| err(format!("line {}: {e}", n + 2)))?;
            if row.len() != columns.len() {
                return Err(err(format!(
                    "line {} has {} fields, the header {}",
                    n + 2,
                    row.len(),
                    columns.len()
                )));
            }
            rows.push(row);
        }
        Ok(Self { columns, rows })
    }

    fn col(&self, name: &str) -> Option<usize> {
        self.columns.iter().position(|c| c == name)
    }
}

/// Values beyond this magnitude are drawn at it: the chart's axis and tick
/// arithmetic must stay finite (the range's width, its padding, tick
/// steps), which it does with a margin for values up to 1e300.
const PLOT_LIMIT: f64 = 1e300;

/// `v` clamped into `±PLOT_LIMIT`; `None` if it is NaN or infinite.
fn plottable(v: f64) -> Option<f64> {
    v.is_finite().then(|| v.clamp(-PLOT_LIMIT, PLOT_LIMIT))
}

/// An axis range holding `values` (the finite ones, clamped into
/// `±PLOT_LIMIT`) with `pad` of its width on both sides, or `None` if none
/// is finite. The width is at least 1e-9 and at least 1e-9 of the largest
/// magnitude, so that the axis has room for ticks however close the values
/// are (one value, all equal, or equal but for the last bits).
fn axis_range(values: impl IntoIterator<Item = f64>, pad: f64) -> Option<std::ops::Range<f64>> {
    let (lo, hi) = values.into_iter().filter_map(plottable).fold(None, |acc: Option<(f64, f64)>, v| {
        Some(acc.map_or((v, v), |(lo, hi)| (lo.min(v), hi.max(v))))
    })?;
    let width = (hi - lo).max(1e-9).max(1e-9 * lo.abs().max(hi.abs()));
    Some((lo - pad * width)..(hi + pad * width))
}

/// A tick label: plain for moderate magnitudes, scientific beyond them (an
/// axis near 1e300 would otherwise be labelled with 300 digits).
pub(crate) fn tick_label(v: &f64) -> String {
    let a = v.abs();
    if a != 0.0 && !(1e-3..1e6).contains(&a) {
        format!("{v:.3e}")
    } else {
        let s = format!("{v:.4}");
        s.trim_end_matches('0').trim_end_matches('.').to_owned()
    }
}

/// `(iteration, mean, std)` over trials of a metrics column. Rows whose
/// value is not finite are left out; mean and std are finite for any finite
/// values ([`mean_std`]).
fn curve(metrics: &Table, column: &str) -> Curve {
    let (Some(it), Some(c)) = (metrics.col("iteration"), metrics.col(column)) else { return Vec::new() };
    let mut by_iteration: BTreeMap<u64, Vec<f64>> = BTreeMap::new();
    for row in &metrics.rows {
        if row[c].is_finite() && row[it].is_finite() && row[it] >= 0.0 {
            by_iteration.entry(row[it] as u64).or_default().push(row[c]);
        }
    }
    by_iteration
        .into_iter()
        .map(|(i, v)| {
            let (m, s) = mean_std(&v);
            (i as f64, m, s)
        })
        .collect()
}

/// `(iteration, mean + std, mean − std)` points of a curve's band.
type Band = Vec<(f64, f64, f64)>;

/// `(iteration, mean)` points of a curve's line.
type Line = Vec<(f64, f64)>;

/// The band and line of a curve, every value clamped into `±PLOT_LIMIT`.
fn band_and_line(points: &Curve) -> (Band, Line) {
    let clamp = |v: f64| v.clamp(-PLOT_LIMIT, PLOT_LIMIT);
    let band = points.iter().map(|&(i, m, s)| (i, clamp(m + s), clamp(m - s))).collect();
    let line = points.iter().map(|&(i, m, _)| (i, clamp(m))).collect();
    (band, line)
}

const PALETTE: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(227, 119, 194),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
];

/// `(iteration, mean, std)` points of one curve.
type Curve = Vec<(f64, f64, f64)>;

/// Draws curves `(label, points)` with ±std bands into `path`.
fn draw_curves(path: &Path, title: &str, curves: &[(String, Curve)]) -> Result<(), PlotError> {
    let draw_err =
        |e: &dyn std::fmt::Display| PlotError::Draw { path: path.to_owned(), message: e.to_string() };
    let labels = font_available();
    let drawn: Vec<(&String, Band, Line)> = curves
        .iter()
        .map(|(label, pts)| {
            let pts: Curve = pts.iter().copied().filter(|p| p.0.is_finite() && p.1.is_finite()).collect();
            let (band, line) = band_and_line(&pts);
            (label, band, line)
        })
        .collect();
    let bands = || drawn.iter().flat_map(|d| &d.1);
    let y_range = axis_range(bands().flat_map(|p| [p.1, p.2]), 0.05).ok_or_else(|| PlotError::Draw {
        path: path.to_owned(),
        message: "no finite values to plot".into(),
    })?;
    let x_max = bands().map(|p| p.0).fold(1.0, f64::max);
    let root = BitMapBackend::new(path, (960, 600)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| draw_err(&e))?;
    let mut builder = ChartBuilder::on(&root);
    builder.margin(20).x_label_area_size(if labels { 40 } else { 5 }).y_label_area_size(if labels {
        70
    } else {
        5
    });
    if labels {
        builder.caption(title, ("sans-serif", 24));
    }
    let mut chart = builder.build_cartesian_2d(0.0..x_max, y_range).map_err(|e| draw_err(&e))?;
    let mut mesh = chart.configure_mesh();
    if labels {
        mesh.x_desc("iteration").y_desc("reward").y_label_formatter(&tick_label);
    } else {
        mesh.disable_x_axis().disable_y_axis();
    }
    mesh.draw().map_err(|e| draw_err(&e))?;
    for (k, (label, band, line)) in drawn.into_iter().enumerate() {
        let colour = PALETTE[k % PALETTE.len()];
        let outline: Vec<(f64, f64)> =
            band.iter().map(|p| (p.0, p.1)).chain(band.iter().rev().map(|p| (p.0, p.2))).collect();
        chart
            .draw_series(std::iter::once(Polygon::new(outline, colour.mix(0.15))))
            .map_err(|e| draw_err(&e))?;
        if line.len() == 1 {
            // A single iteration has no line to draw: mark it.
            chart
                .draw_series(line.iter().map(|&p| Circle::new(p, 4, colour.filled())))
                .map_err(|e| draw_err(&e))?;
        }
        let series =
            chart.draw_series(LineSeries::new(line, colour.stroke_width(2))).map_err(|e| draw_err(&e))?;
        if labels {
            series
                .label(label.clone())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(2)));
        }
    }
    if labels {
        legend(&mut chart, SeriesLabelPosition::LowerRight, 16).map_err(|e| draw_err(&e))?;
    }
    root.present().map_err(|e| draw_err(&e))?;
    Ok(())
}

/// A vertical colour bar over `range` in `area`, `colour` mapping `[0, 1]`
/// to the bar's colours, labelled on its right with `format` and `desc`.
pub(crate) fn colour_bar<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    range: std::ops::Range<f64>,
    desc: &str,
    format: &dyn Fn(&f64) -> String,
    colour: &dyn Fn(f64) -> RGBColor,
) -> Result<(), String> {
    let labels = font_available();
    let (lo, hi) = (range.start, range.end);
    let mut chart = ChartBuilder::on(area)
        .margin_top(60)
        .margin_bottom(60)
        .margin_right(10)
        .right_y_label_area_size(if labels { 60 } else { 5 })
        .build_cartesian_2d(0.0..1.0, range)
        .map_err(|e| e.to_string())?;
    let mut mesh = chart.configure_mesh();
    mesh.disable_x_axis().disable_mesh().y_label_style(("sans-serif", 14)).y_label_formatter(format);
    if labels {
        mesh.y_desc(desc).axis_desc_style(("sans-serif", 14));
    } else {
        mesh.disable_y_axis();
    }
    mesh.draw().map_err(|e| e.to_string())?;
    let steps = 100;
    chart
        .draw_series((0..steps).map(|k| {
            let (a, z) = (k as f64 / steps as f64, (k + 1) as f64 / steps as f64);
            Rectangle::new([(0.0, lo + a * (hi - lo)), (1.0, lo + z * (hi - lo))], colour(a).filled())
        }))
        .map_err(|e| e.to_string())?;
    Ok(())
}

/// Draws the series labels of `chart` in a white box at `position`.
pub(crate) fn legend<'a, DB: DrawingBackend + 'a>(
    chart: &mut ChartContext<
        'a,
        DB,
        Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
    >,
    position: SeriesLabelPosition,
    size: u32,
) -> Result<(), String> {
    chart
        .configure_series_labels()
        .position(position)
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", size))
        .draw()
        .map_err(|e| e.to_string())
}

/// Names of a task's context axes, for the pictures.
pub(crate) fn context_names(task: &str, dim: usize) -> Vec<String> {
    match task {
        "reaching" => vec!["goal x".into(), "goal y".into()],
        "reaching-1d" => vec!["goal y".into()],
        "table-tennis" | "table-tennis-arm" => vec!["ball vx (m/s)".into(), "ball vy (m/s)".into()],
        _ => (0..dim).map(|d| format!("context {d}")).collect(),
    }
}

/// The colour of iteration fraction `t ∈ [0, 1]` in the context scatter
/// (dark purple early, yellow late).
fn iteration_colour(t: f64) -> RGBColor {
    let t = t.clamp(0.0, 1.0);
    RGBColor((68.0 + 185.0 * t) as u8, (1.0 + 230.0 * t) as u8, (84.0 - 48.0 * t) as u8)
}

/// Contexts coloured by iteration (dark purple early, yellow late, with a
/// colour bar), axes named after the task's context; 1-D contexts are drawn
/// against the iteration.
fn draw_contexts(path: &Path, contexts: &Table, task: &str) -> Result<(), PlotError> {
    let draw_err =
        |e: &dyn std::fmt::Display| PlotError::Draw { path: path.to_owned(), message: e.to_string() };
    let labels = font_available();
    let it = contexts.col("iteration").unwrap_or(1);
    let c0 = contexts
        .col("context_0")
        .ok_or_else(|| PlotError::Table { path: path.to_owned(), message: "no context_0 column".into() })?;
    let c1 = contexts.col("context_1");
    // Rows with a coordinate that is not finite cannot be placed and are
    // left out; huge ones are drawn at the edge of the plottable range.
    let pts: Vec<(f64, f64, f64)> = contexts
        .rows
        .iter()
        .filter_map(|r| {
            let (x, y) = match c1 {
                Some(c1) => (r[c0], r[c1]),
                None => (r[it], r[c0]),
            };
            Some((plottable(x)?, plottable(y)?, if r[it].is_finite() { r[it].max(0.0) } else { 0.0 }))
        })
        .collect();
    let no_contexts =
        || PlotError::Draw { path: path.to_owned(), message: "no finite contexts to plot".into() };
    let x_range = axis_range(pts.iter().map(|p| p.0), 0.03).ok_or_else(no_contexts)?;
    let y_range = axis_range(pts.iter().map(|p| p.1), 0.03).ok_or_else(no_contexts)?;
    let it_max = pts.iter().map(|p| p.2).fold(1.0, f64::max);
    let names = context_names(task, if c1.is_some() { 2 } else { 1 });
    let root = BitMapBackend::new(path, (900, 720)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| draw_err(&e))?;
    let (main, bar) = root.split_horizontally(780);
    let mut builder = ChartBuilder::on(&main);
    builder.margin(20).x_label_area_size(if labels { 40 } else { 5 }).y_label_area_size(if labels {
        60
    } else {
        5
    });
    if labels {
        builder.caption("sampled contexts (colour: iteration)", ("sans-serif", 22));
    }
    let mut chart = builder.build_cartesian_2d(x_range, y_range).map_err(|e| draw_err(&e))?;
    let mut mesh = chart.configure_mesh();
    if labels {
        let (x_desc, y_desc) = if c1.is_some() {
            (names[0].clone(), names.get(1).cloned().unwrap_or_else(|| "context 1".into()))
        } else {
            ("iteration".to_owned(), names[0].clone())
        };
        mesh.x_desc(x_desc).y_desc(y_desc).x_label_formatter(&tick_label).y_label_formatter(&tick_label);
    } else {
        mesh.disable_x_axis().disable_y_axis();
    }
    mesh.draw().map_err(|e| draw_err(&e))?;
    chart
        .draw_series(
            pts.iter().map(|&(x, y, i)| Circle::new((x, y), 2, iteration_colour(i / it_max).filled())),
        )
        .map_err(|e| draw_err(&e))?;
    // The colour bar: iterations from 0 (bottom) to the last.
    colour_bar(&bar, 0.0..it_max, "iteration", &|v| format!("{v:.0}"), &iteration_colour)
        .map_err(|e| draw_err(&e))?;
    root.present().map_err(|e| draw_err(&e))?;
    Ok(())
}

fn run_file(dir: &Path) -> Option<crate::experiment::ExperimentFile> {
    std::fs::read_to_string(dir.join("config.toml"))
        .ok()
        .and_then(|t| crate::experiment::ExperimentFile::from_toml(&t).ok())
}

fn run_name(dir: &Path) -> String {
    run_file(dir).map(|f| f.name).filter(|n| !n.is_empty()).unwrap_or_else(|| {
        dir.file_name().map_or_else(|| dir.display().to_string(), |n| n.to_string_lossy().into_owned())
    })
}

/// Writes `plots/learning_curve.png` and `plots/contexts.png` of a run.
///
/// # Errors
/// [`PlotError`] if a table is missing or malformed, or drawing fails.
pub fn run_plots(dir: &Path) -> Result<(), PlotError> {
    let plots = dir.join("plots");
    std::fs::create_dir_all(&plots)
        .map_err(|e| PlotError::Draw { path: plots.clone(), message: e.to_string() })?;
    let metrics = Table::read(&dir.join("metrics.csv"))?;
    let curves = vec![
        ("eval (fixed uniform contexts)".to_owned(), curve(&metrics, "eval_reward_mean")),
        ("train (sampled contexts)".to_owned(), curve(&metrics, "train_reward_mean")),
    ];
    draw_curves(&plots.join("learning_curve.png"), &run_name(dir), &curves)?;
    let task = run_file(dir).map(|f| f.task.id).unwrap_or_default();
    draw_contexts(&plots.join("contexts.png"), &Table::read(&dir.join("contexts.csv"))?, &task)
}

/// Overlays the eval learning curves of several runs in `out`.
///
/// # Errors
/// [`PlotError`].
pub fn overlay(dirs: &[PathBuf], out: &Path) -> Result<(), PlotError> {
    overlay_column(dirs, out, false)
}

/// Overlays the eval learning curves of several runs in `out`, or with
/// `train` their train curves (the reward on the contexts each run
/// sampled: the thesis' Fig. 5.1c).
///
/// # Errors
/// [`PlotError`].
pub fn overlay_column(dirs: &[PathBuf], out: &Path, train: bool) -> Result<(), PlotError> {
    let (column, title) = if train {
        ("train_reward_mean", "train reward on the sampled contexts (mean ± std over trials)")
    } else {
        ("eval_reward_mean", "eval reward (mean ± std over trials)")
    };
    let mut curves = Vec::new();
    for dir in dirs {
        let metrics = Table::read(&dir.join("metrics.csv"))?;
        curves.push((run_name(dir), curve(&metrics, column)));
    }
    draw_curves(out, title, &curves)
}
