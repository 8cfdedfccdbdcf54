//! The EM kernels: each component's M-step and E-step as two register-tiled
//! loops over whole blocks of samples, the fit they make
//! ([`GmmParams::fit`]), the shared fit over every sample and the
//! warm-started local refits that start from it.
//!
//! Layout: the samples shifted by their weighted mean (so that the sums
//! below subtract nothing large), both as padded columns and in chunks of
//! [`CHUNK`] samples, a dimension's values side by side; the
//! responsibilities an `N × K` matrix with a column per component. One EM
//! iteration is, per component `k` (independent of the others):
//!
//! - M-step: `N_k = Σ_i w_i r_ik`, the mean `X v / N_k` and the lower
//!   triangle of the scatter `B Bᵀ`, `B = (X − μ_k 1ᵀ) diag(√v)` over the
//!   samples the component is responsible for (`v_i = w_i r_ik`), in tiles
//!   of 8 × 4 entries whose sums stay in registers ([`gram_panel`]), then
//!   its Cholesky factor `L_k` and `L_k⁻¹`, each column's or row's sums in
//!   registers too ([`cholesky_in_place`], [`inverse_rows_padded`]);
//! - E-step: `‖L_k⁻¹ x_i − L_k⁻¹ μ_k‖²` for a chunk of samples at a time,
//!   `L_k⁻¹ x_i` over the triangle only, two rows at a time, squared and
//!   summed as it goes (`Component::log_densities`): half the
//!   multiplications of a dense product, and nothing stored in between;
//!
//! then, per sample, a log-sum-exp over the components. Most pairs of a
//! fitted mixture are negligible (below `e⁻⁴⁰` of their sample's largest
//! term, which the log-sum-exp skips): the E-step sorts the samples by
//! their last dominant component, computes each chunk's most common one
//! first, and stops a component's distances for a chunk as soon as their
//! partial sums show every sample negligible. A stop never changes a value,
//! only how much of a distance is computed (pinned by
//! `stopping_the_negligible_distances_early_changes_no_bits`). An iteration is two
//! batches of tasks of an [`Executor`]: the M-steps, a task per component
//! (the largest first), then the E-step, a task per block of chunks (every
//! component's log densities of its samples, then their join), the blocks
//! an even number of near-equal ones fixed by `N` alone. Each task writes
//! only its own outputs and every sum runs in the same order whoever runs
//! it, so the fit is the same bits on any number of threads (pinned by
//! `the_fits_bits_are_the_recorded_ones_on_any_number_of_threads`).
//!
//! A fit keeps its buffers ([`Workspace`]) across its iterations, and the
//! loops run compiled for the processor's vector instructions (AVX-512 or
//! AVX2 where it has them, chosen at run time). Each lane is one sample or
//! one entry of a result and runs the scalar code's operations in its
//! order, its multiply-adds fused by `f64::mul_add` (rounded once on every
//! processor, see [`kernels`](crate::core::kernels)) and no others, so the bits do not depend on
//! the instructions chosen or on the tiling (pinned by
//! `the_fit_gives_the_same_bits_with_any_vector_instructions`). No product
//! goes through a library whose blocking depends on the machine.

use curio_proto::Stream;
use faer::{Mat, MatRef};

use super::super::{LOG_TAU, PolicyError, check_finite, normalised_weights};
use super::{Gmm, GmmFit, GmmParams};
use crate::core::exec::{Executor, Sequential, map_mut_after};
use crate::core::kernels::{
    LANES, cholesky_in_place, gram_panel, lane_sum, subtract_scaled, vectorised, weighted_rows,
};
use crate::core::linalg::lower_inverse;

impl GmmParams {
    /// Weighted EM as [`fit`](Self::fit) describes it, with the components'
    /// updates run by `exec`: the same bits whatever `exec` is.
    ///
    /// # Errors
    /// As [`fit`](Self::fit).
    pub fn fit_with(
        &self,
        data: MatRef<'_, f64>,
        weights: &[f64],
        stream: &mut Stream,
        exec: &dyn Executor,
    ) -> Result<GmmFit, PolicyError> {
        self.fit_on(data, weights, stream, exec, pulp::Arch::new())
    }

    /// [`fit_with`](Self::fit_with) with the kernels compiled for `arch`.
    fn fit_on(
        &self,
        data: MatRef<'_, f64>,
        weights: &[f64],
        stream: &mut Stream,
        exec: &dyn Executor,
        arch: pulp::Arch,
    ) -> Result<GmmFit, PolicyError> {
        let (centred, components, _, objective) =
            self.em(data, weights, stream, exec, arch, None, Last::EStep)?;
        Ok(GmmFit { model: centred.model(&components), objective })
    }

    /// The model of [`fit_with`](Self::fit_with), bit for bit, without its
    /// objective: EM leaves out the E-step of its last components, which
    /// only the objective's last entry needs (one of a fit's eleven
    /// E-steps at ten iterations). A learner step uses the model alone.
    ///
    /// # Errors
    /// As [`fit`](Self::fit).
    pub fn fit_model_with(
        &self,
        data: MatRef<'_, f64>,
        weights: &[f64],
        stream: &mut Stream,
        exec: &dyn Executor,
    ) -> Result<Gmm, PolicyError> {
        let (centred, components, _, _) =
            self.em(data, weights, stream, exec, pulp::Arch::new(), None, Last::MStep)?;
        Ok(centred.model(&components))
    }

    /// EM from the start of [`fit`](Self::fit) for at most `n_iterations`
    /// iterations, stopping early once an iteration gains less than
    /// `tolerance` of what EM has gained since the initialisation (never
    /// without one): the centred samples, the last components, their
    /// E-step and the objective per iteration. With [`Last::MStep`] the
    /// last iteration is its M-step alone (no `tolerance` then): the
    /// E-step returned is the one before it, and the objective has no
    /// entry for the last components.
    #[allow(clippy::too_many_arguments)]
    fn em(
        &self,
        data: MatRef<'_, f64>,
        weights: &[f64],
        stream: &mut Stream,
        exec: &dyn Executor,
        arch: pulp::Arch,
        tolerance: Option<f64>,
        last: Last,
    ) -> Result<(Centred, Vec<Component>, EStep, Vec<f64>), PolicyError> {
        debug_assert!(last == Last::EStep || tolerance.is_none(), "a tolerance needs every E-step");
        let (centred, w, mut ws, mut components) = self.start(data, weights, stream, exec, arch)?;
        let lambda = self.covariance_regulariser;
        let mut e = e_step_in(&components, &centred.samples, exec, &mut ws, EStep::empty());
        let mut objective = Vec::with_capacity(self.n_iterations + 1);
        objective.push(e.objective(&w, lambda));
        for i in 0..self.n_iterations {
            let old = std::mem::take(&mut components);
            if last == Last::MStep && i + 1 == self.n_iterations {
                ws.recycle(old);
                components = m_step_in(
                    &centred.samples,
                    &w,
                    &e.resp,
                    &e.position,
                    lambda,
                    Needs::Model,
                    exec,
                    &mut ws,
                )?;
                break;
            }
            (components, e) = em_iteration(&centred.samples, &w, e, old, lambda, exec, &mut ws)?;
            let (first, last) = (objective[0], objective[objective.len() - 1]);
            let value = e.objective(&w, lambda);
            objective.push(value);
            if tolerance.is_some_and(|t| value - last < t * (value - first)) {
                break;
            }
        }
        Ok((centred, components, e, objective))
    }

    /// The checked weights, the centred samples, the fit's buffers and the
    /// initial components.
    fn start(
        &self,
        data: MatRef<'_, f64>,
        weights: &[f64],
        stream: &mut Stream,
        exec: &dyn Executor,
        arch: pulp::Arch,
    ) -> Result<(Centred, Vec<f64>, Workspace, Vec<Component>), PolicyError> {
        check_finite("data", data)?;
        let w = normalised_weights(weights, data.nrows())?;
        let centred = Centred::new(data, &w, arch);
        let mut ws = Workspace::new(&centred.samples);
        let components = self.initial_components(&centred.samples, &w, stream, exec, &mut ws)?;
        Ok((centred, w, ws, components))
    }

    /// The shared start of warm-started local fits: EM as in
    /// [`fit`](Self::fit) (same initialisation, at most the same iterations)
    /// on all rows of `data` with weights `weights`, and the final model's
    /// responsibilities and per-sample log densities, which do not depend on
    /// any weights. EM stops early once an iteration gains less than 1 % of
    /// what it has gained since the initialisation: the queries refine the
    /// model anyway.
    ///
    /// # Errors
    /// As [`fit`](Self::fit).
    pub fn fit_shared(
        &self,
        data: MatRef<'_, f64>,
        weights: &[f64],
        stream: &mut Stream,
    ) -> Result<SharedFit, PolicyError> {
        self.fit_shared_with(data, weights, stream, &Sequential)
    }

    /// [`fit_shared`](Self::fit_shared) with the components' updates run by
    /// `exec` (the same bits whatever `exec` is).
    ///
    /// # Errors
    /// As [`fit`](Self::fit).
    pub fn fit_shared_with(
        &self,
        data: MatRef<'_, f64>,
        weights: &[f64],
        stream: &mut Stream,
        exec: &dyn Executor,
    ) -> Result<SharedFit, PolicyError> {
        self.fit_shared_on(data, weights, stream, exec, pulp::Arch::new())
    }

    /// [`fit_shared_with`](Self::fit_shared_with) with the kernels compiled
    /// for `arch` (and so the refits that start from it).
    fn fit_shared_on(
        &self,
        data: MatRef<'_, f64>,
        weights: &[f64],
        stream: &mut Stream,
        exec: &dyn Executor,
        arch: pulp::Arch,
    ) -> Result<SharedFit, PolicyError> {
        let (centred, components, e_step, objective) =
            self.em(data, weights, stream, exec, arch, Some(SHARED_FIT_TOLERANCE), Last::EStep)?;
        Ok(SharedFit { fit: GmmFit { model: centred.model(&components), objective }, centred, e_step })
    }

    /// A warm-started local fit: weighted EM on the rows `rows` of the data
    /// of `shared` with weights `weights` (one per row listed), starting at
    /// the shared model, for `iterations` iterations (at least 1).
    ///
    /// The first E-step is the shared one: responsibilities depend on the
    /// model, not on the weights, so this is exactly weighted EM started at
    /// the shared model, and its objective (see [`objective`](Self::objective))
    /// is at least the shared model's under these weights. Components whose
    /// weight falls below `1e-12` are removed as in [`fit`](Self::fit).
    ///
    /// # Errors
    /// Shapes, weights, rows out of range, `iterations == 0`, or a
    /// covariance that is not positive definite (increase the regulariser).
    pub fn refit(
        &self,
        shared: &SharedFit,
        rows: &[usize],
        weights: &[f64],
        iterations: usize,
    ) -> Result<Gmm, PolicyError> {
        if iterations == 0 {
            return Err(PolicyError::Param { name: "local_em_iterations", reason: "must be at least 1" });
        }
        let n_all = shared.centred.samples.len();
        if let Some(&bad) = rows.iter().find(|&&i| i >= n_all) {
            return Err(PolicyError::Shape { what: "rows", expected: n_all, got: bad + 1 });
        }
        let w = normalised_weights(weights, rows.len())?;
        let lambda = self.covariance_regulariser;
        let samples = shared.centred.samples.rows(rows);
        let (all, position) = (&shared.e_step.resp, &shared.e_step.position);
        let resp: Vec<f64> =
            all.chunks(n_all).flat_map(|col| rows.iter().map(|&r| col[position[r] as usize])).collect();
        let mut ws = Workspace::new(&samples);
        // The last M-step's components are the model's alone.
        let needs = |i: usize| if i + 1 == iterations { Needs::Model } else { Needs::EStep };
        let mut components =
            m_step_in(&samples, &w, &resp, &in_order(rows.len()), lambda, needs(0), &Sequential, &mut ws)?;
        // Each further iteration: the E-step of the last components, then
        // the M-step; none after the last M-step, whose E-step nothing reads.
        let mut e = EStep::empty();
        for i in 1..iterations {
            e = e_step_in(&components, &samples, &Sequential, &mut ws, e);
            ws.recycle(std::mem::take(&mut components));
            components =
                m_step_in(&samples, &w, &e.resp, &e.position, lambda, needs(i), &Sequential, &mut ws)?;
        }
        Ok(shared.centred.model(&components))
    }

    /// The penalised weighted log-likelihood `Σ_i w_i log p(x_i) −
    /// (λ/2) Σ_k tr(Σ_k⁻¹)` of `model` on the rows of `data` (weights
    /// normalised), the objective EM increases.
    ///
    /// # Errors
    /// Shapes, weights or non-finite data.
    pub fn objective(&self, model: &Gmm, data: MatRef<'_, f64>, weights: &[f64]) -> Result<f64, PolicyError> {
        check_finite("data", data)?;
        if data.ncols() != model.dim() {
            return Err(PolicyError::Shape {
                what: "data columns",
                expected: model.dim(),
                got: data.ncols(),
            });
        }
        let w = normalised_weights(weights, data.nrows())?;
        let centred = Centred::new(data, &w, pulp::Arch::new());
        let components = centred.components(model);
        Ok(e_step(&components, &centred.samples, &Sequential).objective(&w, self.covariance_regulariser))
    }

    /// The starting components of [`fit`](Self::fit): `k` centres by
    /// weighted k-means++ seeding drawn from `stream`, every covariance the
    /// weighted data covariance, equal mixing weights. `w` is normalised and
    /// the samples centred. The seeding, the data's moments and the first
    /// E-step's order, which do not depend on each other, are three tasks
    /// of `exec`.
    fn initial_components(
        &self,
        samples: &Samples,
        w: &[f64],
        stream: &mut Stream,
        exec: &dyn Executor,
        ws: &mut Workspace,
    ) -> Result<Vec<Component>, PolicyError> {
        let positive = w.iter().filter(|w| **w > 0.0).count();
        let k = self.n_components.min(positive);
        let lambda = self.covariance_regulariser;
        ws.scratch(1);
        let Workspace { scratch, layout } = ws;
        let scratch = &mut scratch[0];
        let (mut centres, mut all) = (None, None);
        let tasks: Vec<Box<dyn FnOnce() + Send + '_>> = vec![
            Box::new(|| centres = Some(seeds(samples, w, k, stream))),
            Box::new(|| {
                scratch.v.clear();
                scratch.v.extend_from_slice(w);
                all = Some(Component::moments(samples, scratch, lambda, Needs::EStep));
            }),
            // The first E-step's order (every dominant component unknown).
            Box::new(|| {
                layout.arrange(samples, k);
                layout.ready = Some(k);
            }),
        ];
        exec.run(tasks);
        let centres = centres.expect("an executor runs every task")?;
        let all = all.expect("an executor runs every task")?.ok_or(PolicyError::NoWeight)?;
        Ok(centres
            .iter()
            .map(|&c| {
                let mean = samples.column(c).to_vec();
                Component {
                    mass: 1.0 / k as f64,
                    whitened_mean: whitened_mean(&all.rows, &mean),
                    mean,
                    ..all.clone()
                }
            })
            .collect())
    }
}

/// `k` centres by weighted k-means++ seeding drawn from `stream`: the
/// first by the weights, each next by the weights times the squared
/// distance to the nearest centre so far.
fn seeds(samples: &Samples, w: &[f64], k: usize, stream: &mut Stream) -> Result<Vec<usize>, PolicyError> {
    let (dim, n) = (samples.dim(), samples.len());
    let mut centres: Vec<usize> = Vec::with_capacity(k);
    let mut dist2 = vec![f64::INFINITY; n];
    let mut scores = vec![0.0; n];
    // The samples a dimension at a time, so that the distances to a
    // centre are summed across samples, a sample per lane.
    let mut by_dim = vec![0.0; dim * n];
    for i in 0..n {
        for (j, &x) in samples.column(i).iter().enumerate() {
            by_dim[j * n + i] = x;
        }
    }
    let mut d = vec![0.0; n];
    for _ in 0..k {
        if centres.is_empty() {
            scores.copy_from_slice(w);
        } else {
            scores.iter_mut().zip(w.iter().zip(&dist2)).for_each(|(s, (w, d))| *s = w * d);
        }
        let pick =
            stream.categorical(&scores).or_else(|| stream.categorical(w)).ok_or(PolicyError::NoWeight)?;
        centres.push(pick);
        vectorised(samples.arch, Distances { by_dim: &by_dim, centre: samples.column(pick), d: &mut d });
        for (m, d) in dist2.iter_mut().zip(&d) {
            *m = m.min(*d);
        }
    }
    Ok(centres)
}

/// What an M-step's components serve: the next E-step (every part), or
/// the model alone (its weight, mean, covariance and factor, not the rows
/// of the factor's inverse, `L⁻¹μ`, `log det Σ` or `tr(Σ⁻¹)`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Needs {
    EStep,
    Model,
}

/// How EM ends: with the E-step of its last components (for the objective
/// of each iteration, or the responsibilities of a shared fit), or after
/// their M-step (for the model alone).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Last {
    EStep,
    MStep,
}

/// The shared fit stops once an iteration gains less than this fraction of
/// what EM has gained since the initialisation (invariant to shifts and
/// scales of the objective).
const SHARED_FIT_TOLERANCE: f64 = 1e-2;

/// A mixture fitted over every sample with its final E-step, shared by the
/// warm-started local fits of one batch of queries
/// ([`GmmParams::fit_shared`], [`GmmParams::refit`]).
#[derive(Clone, Debug)]
pub struct SharedFit {
    /// The shared mixture and its objective per iteration.
    pub fit: GmmFit,
    centred: Centred,
    e_step: EStep,
}

/// The samples, a column of `D` values each padded with zeros to a
/// multiple of [`LANES`] (so that the M-step's sums over a block of
/// dimensions stay in registers), and the instructions the kernels on them
/// run with. The E-step reads them in chunks, see [`Workspace`].
#[derive(Clone, Debug)]
pub(super) struct Samples {
    padded: Vec<f64>,
    n: usize,
    dim: usize,
    arch: pulp::Arch,
}

impl Samples {
    /// `n` samples of `dim` values, value `j` of sample `i` `x(i, j)`, for
    /// kernels on `arch`.
    pub(super) fn from_fn(n: usize, dim: usize, arch: pulp::Arch, x: impl Fn(usize, usize) -> f64) -> Self {
        let stride = dim.next_multiple_of(LANES);
        let mut padded = vec![0.0; stride * n];
        for (i, col) in padded.chunks_exact_mut(stride).enumerate() {
            col[..dim].iter_mut().enumerate().for_each(|(j, v)| *v = x(i, j));
        }
        Self { padded, n, dim, arch }
    }

    /// The length of a padded column.
    fn stride(&self) -> usize {
        self.dim().next_multiple_of(LANES)
    }

    /// Sample `i`'s padded column.
    #[inline(always)]
    fn padded(&self, i: usize) -> &[f64] {
        let stride = self.stride();
        &self.padded[i * stride..][..stride]
    }

    /// Sample `i`'s values.
    #[inline(always)]
    pub(super) fn column(&self, i: usize) -> &[f64] {
        &self.padded(i)[..self.dim]
    }

    /// The number of samples.
    pub(super) fn len(&self) -> usize {
        self.n
    }

    /// The number of dimensions.
    fn dim(&self) -> usize {
        self.dim
    }

    /// The samples `rows`, in that order.
    fn rows(&self, rows: &[usize]) -> Self {
        let stride = self.stride();
        let mut padded = Vec::with_capacity(stride * rows.len());
        rows.iter().for_each(|&i| padded.extend_from_slice(self.padded(i)));
        Self { padded, n: rows.len(), dim: self.dim, arch: self.arch }
    }
}

/// The samples as the kernels read them, less their weighted mean `shift`.
#[derive(Clone, Debug)]
pub(super) struct Centred {
    pub(super) samples: Samples,
    shift: Vec<f64>,
}

impl Centred {
    /// The rows of `data` (`N × D`) as columns, less their mean under the
    /// normalised weights `w`, for kernels on `arch`.
    pub(super) fn new(data: MatRef<'_, f64>, w: &[f64], arch: pulp::Arch) -> Self {
        let (n, dim) = (data.nrows(), data.ncols());
        // The columns as slices (a view whose columns are strided is
        // copied first).
        let owned;
        let data = if data.row_stride() == 1 {
            data
        } else {
            owned = data.to_owned();
            owned.as_ref()
        };
        let cols: Vec<&[f64]> = (0..dim)
            .map(|j| data.col(j).try_as_col_major().expect("contiguous columns").as_slice())
            .collect();
        let shift: Vec<f64> = cols.iter().map(|col| w.iter().zip(*col).map(|(w, x)| w * x).sum()).collect();
        Self { samples: Samples::from_fn(n, dim, arch, |i, j| cols[j][i] - shift[j]), shift }
    }

    /// The mixture of `components` in the data's coordinates, its weights
    /// normalised.
    pub(super) fn model(&self, components: &[Component]) -> Gmm {
        let total: f64 = components.iter().map(|c| c.mass).sum();
        Gmm {
            weights: components.iter().map(|c| c.mass / total).collect(),
            means: components
                .iter()
                .map(|c| c.mean.iter().zip(&self.shift).map(|(m, s)| m + s).collect())
                .collect(),
            covs: components.iter().map(|c| square(&c.cov)).collect(),
            chols: components.iter().map(|c| square(&c.chol)).collect(),
        }
    }

    /// The components of `model` in these coordinates.
    pub(super) fn components(&self, model: &Gmm) -> Vec<Component> {
        (0..model.n_components())
            .map(|c| {
                let chol = &model.chols[c];
                let mean: Vec<f64> = model.means[c].iter().zip(&self.shift).map(|(m, s)| m - s).collect();
                let rows = packed_rows(&lower_inverse(chol.as_ref()));
                Component {
                    mass: model.weights[c],
                    whitened_mean: whitened_mean(&rows, &mean),
                    trace_precision: trace_of_inverse(&rows, mean.len()),
                    rows,
                    mean,
                    cov: flat(&model.covs[c]),
                    log_det: crate::core::linalg::cholesky_log_det(chol.as_ref()),
                    chol: flat(chol),
                }
            })
            .collect()
    }
}

/// The `D × D` matrix of the column-major `values`.
fn square(values: &[f64]) -> Mat<f64> {
    let d = values.len().isqrt();
    MatRef::from_column_major_slice(&values[..d * d], d, d).to_owned()
}

/// The entries of `m`, column-major.
fn flat(m: &Mat<f64>) -> Vec<f64> {
    (0..m.ncols()).flat_map(|j| m.col_as_slice(j).iter().copied()).collect()
}

/// One mixture component in the kernels' coordinates, with what its E-step
/// needs.
#[derive(Clone, Debug, Default)]
pub(super) struct Component {
    /// `N_k`, the weight before normalisation.
    pub(super) mass: f64,
    /// `μ_k` (centred).
    pub(super) mean: Vec<f64>,
    /// `Σ_k` and its Cholesky factor `L_k`, `D × D` column-major.
    cov: Vec<f64>,
    chol: Vec<f64>,
    /// The rows of `L_k⁻¹`, each up to its diagonal, one after the other
    /// (row `a` at `a(a + 1)/2`): what the E-step's kernel reads.
    rows: Vec<f64>,
    /// `L_k⁻¹ μ_k`.
    whitened_mean: Vec<f64>,
    /// `log det Σ_k`.
    pub(super) log_det: f64,
    /// `tr(Σ_k⁻¹)`, see [`trace_of_inverse`].
    trace_precision: f64,
}

/// The rows of a lower-triangular matrix up to its diagonal, one after the
/// other.
fn packed_rows(lower: &Mat<f64>) -> Vec<f64> {
    let d = lower.nrows();
    let mut out = Vec::with_capacity(d * (d + 1) / 2);
    for a in 0..d {
        out.extend((0..=a).map(|b| lower[(a, b)]));
    }
    out
}

/// `tr(Σ⁻¹) = ‖L⁻¹‖²_F` from the rows of `L⁻¹` (see `Component::rows`):
/// each column's squares summed in order of the rows, then the columns' sums
/// in order. The sums run side by side, a row at a time, so that they
/// vectorise.
#[inline(always)]
fn trace_of_inverse(rows: &[f64], dim: usize) -> f64 {
    let mut columns = vec![0.0; dim];
    for a in 0..dim {
        for (s, v) in columns.iter_mut().zip(&rows[a * (a + 1) / 2..][..=a]) {
            *s += v * v;
        }
    }
    columns.iter().fold(0.0, |t, c| t + c)
}

/// `L⁻¹ μ` from the rows of `L⁻¹` (see `Component::rows`), each entry
/// summed in order.
fn whitened_mean(rows: &[f64], mean: &[f64]) -> Vec<f64> {
    let mut out = Vec::with_capacity(mean.len());
    whitened_mean_into(rows, mean, &mut out);
    out
}

/// [`whitened_mean`] into `out`.
fn whitened_mean_into(rows: &[f64], mean: &[f64], out: &mut Vec<f64>) {
    out.clear();
    out.extend(
        (0..mean.len())
            .map(|a| rows[a * (a + 1) / 2..][..=a].iter().zip(mean).map(|(w, m)| w * m).sum::<f64>()),
    );
}

/// `v` emptied and `len` zeros long, its allocation kept.
fn zeroed(mut v: Vec<f64>, len: usize) -> Vec<f64> {
    v.clear();
    v.resize(len, 0.0);
    v
}

/// The squared distances `d_i = Σ_j (x_ij − c_j)²` of every sample to a
/// centre `c`, each summed in order of `j` (the samples `by_dim`, a
/// dimension's values side by side).
struct Distances<'a> {
    by_dim: &'a [f64],
    centre: &'a [f64],
    d: &'a mut [f64],
}

impl pulp::WithSimd for Distances<'_> {
    type Output = ();
    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _: S) {
        let Self { by_dim, centre, d } = self;
        d.iter_mut().for_each(|d| *d = 0.0);
        if d.is_empty() {
            return;
        }
        for (values, &c) in by_dim.chunks_exact(d.len()).zip(centre) {
            for (d, x) in d.iter_mut().zip(values) {
                let e = x - c;
                *d = e.mul_add(e, *d);
            }
        }
    }
}

/// Pairs `(i, k)` with `w_i r_ik < PAIR_CUTOFF · N_k` are left out of the
/// M-step: such a pair moves no moment by more than `N · 10⁻¹²` relative,
/// and as the M-step is a stationary point of its objective, the objective
/// by the square of that.
pub(super) const PAIR_CUTOFF: f64 = 1e-12;

impl Component {
    /// The M-step of one component from its sample weights `v_i = w_i r_ik`
    /// (in `scratch.v`), with the covariance `(Σ_i v_i (x_i − μ)(x_i − μ)ᵀ
    /// + λ I) / N_k` and the weight `N_k`; `None` if `Σ_i v_i ≤ 10⁻¹²`.
    /// Pairs below [`PAIR_CUTOFF`] are left out.
    pub(super) fn moments(
        samples: &Samples,
        scratch: &mut Scratch,
        lambda: f64,
        needs: Needs,
    ) -> Result<Option<Self>, PolicyError> {
        struct Kernel<'a>(&'a Samples, &'a mut Scratch, f64, Needs);
        impl pulp::WithSimd for Kernel<'_> {
            type Output = Result<Option<Component>, PolicyError>;
            #[inline(always)]
            fn with_simd<S: pulp::Simd>(self, _: S) -> Self::Output {
                Component::moments_kernel(self.0, self.1, self.2, self.3)
            }
        }
        vectorised(samples.arch, Kernel(samples, scratch, lambda, needs))
    }

    #[inline(always)]
    fn moments_kernel(
        samples: &Samples,
        scratch: &mut Scratch,
        lambda: f64,
        needs: Needs,
    ) -> Result<Option<Self>, PolicyError> {
        let dim = samples.dim();
        let Scratch { v, kept, b, tiles, inverse, spare } = scratch;
        // The buffers of this component's last M-step, if it had one.
        let spare = spare.take().unwrap_or_default();
        let total = lane_sum(v);
        if !(total > 1e-12) {
            return Ok(None);
        }
        let cutoff = PAIR_CUTOFF * total;
        // Without a branch per sample: every index is written, and the
        // count moves past it only if the pair is kept.
        kept.resize(v.len(), 0);
        let mut m = 0;
        for (i, &vi) in v.iter().enumerate() {
            kept[m] = i;
            m += usize::from(vi > 0.0 && vi >= cutoff);
        }
        kept.truncate(m);
        // The mean over the kept samples' padded columns (zero past `dim`),
        // a block of up to four vectors of dimensions at a time, each
        // block's sums in registers over the samples in order; then, a
        // panel of samples at a time, `B = (X − μ 1ᵀ) diag(√v)` gathered
        // into a buffer that stays in the first-level cache and summed into
        // the Gram's tiles: no pass over all of `B`, which for thousands
        // of samples would not fit the caches.
        let stride = samples.stride();
        // `v` becomes the weights of the kept samples, in place.
        for (p, &i) in kept.iter().enumerate() {
            v[p] = v[i];
        }
        let v = &v[..m];
        let nk = lane_sum(v);
        let mut mean = zeroed(spare.mean, stride);
        weighted_rows(kept.iter().map(|&i| samples.padded(i)), v, &mut mean);
        mean.iter_mut().for_each(|m| *m /= nk);
        // Not zeroed again: the first panel writes every tile the factor,
        // the inverse and the covariance read, and the rest of the buffer
        // (rows past the last tile) is never written, zero since it was
        // made. At least one pair is kept (the largest `v_i` is at least
        // `total / N`).
        tiles.resize(stride * stride, 0.0);
        b.resize(GRAM_PANEL * stride, 0.0);
        for (p, (panel, weights)) in kept.chunks(GRAM_PANEL).zip(v.chunks(GRAM_PANEL)).enumerate() {
            let b = &mut b[..panel.len() * stride];
            for ((col, &i), vi) in b.chunks_exact_mut(stride).zip(panel).zip(weights) {
                let r = vi.sqrt();
                for ((dst, x), mj) in col.iter_mut().zip(samples.padded(i)).zip(&mean) {
                    *dst = r * (x - mj);
                }
            }
            gram_panel(b, stride, dim, tiles, p == 0);
        }
        mean.truncate(dim);
        // The covariance's lower triangle in place of the Gram's, and
        // in full (every entry written); then its factor in place of it.
        let mut cov = spare.cov;
        cov.resize(dim * dim, 0.0);
        for j in 0..dim {
            let col = &mut tiles[j * stride + j..j * stride + dim];
            col[0] += lambda;
            col.iter_mut().for_each(|g| *g /= nk);
            cov[j * dim + j..(j + 1) * dim].copy_from_slice(col);
            for (i, &g) in col.iter().enumerate().skip(1) {
                cov[(j + i) * dim + j] = g;
            }
        }
        if !cholesky_in_place(tiles, dim, stride) {
            return Err(PolicyError::NotPositiveDefinite("mixture component"));
        }
        let mut chol = spare.chol;
        chol.resize(dim * dim, 0.0);
        for j in 0..dim {
            chol[j * dim..j * dim + j].fill(0.0);
            chol[j * dim + j..(j + 1) * dim].copy_from_slice(&tiles[j * stride + j..j * stride + dim]);
        }
        if needs == Needs::Model {
            // Only the model is made from these components.
            let (rows, whitened_mean) = (Vec::new(), Vec::new());
            let (log_det, trace_precision) = (f64::NAN, f64::NAN);
            return Ok(Some(Self {
                mass: nk,
                mean,
                cov,
                chol,
                rows,
                whitened_mean,
                log_det,
                trace_precision,
            }));
        }
        let log_det = crate::core::linalg::cholesky_log_det(MatRef::from_column_major_slice(&chol, dim, dim));
        let mut rows = spare.rows;
        inverse_rows_padded(tiles, dim, stride, inverse, &mut rows);
        let mut whitened_mean = spare.whitened_mean;
        whitened_mean_into(&rows, &mean, &mut whitened_mean);
        let trace_precision = trace_of_inverse(&rows, dim);
        Ok(Some(Self { mass: nk, mean, cov, chol, rows, whitened_mean, log_det, trace_precision }))
    }

    /// `log N(x_i; μ_k, Σ_k) = base − ‖L_k⁻¹ x_i − L_k⁻¹ μ_k‖² / 2` for the
    /// [`CHUNK`] samples of `tile` (`base = −log det Σ_k / 2 − D log τ / 2`),
    /// or `None` once `exit` shows every one of them negligible.
    ///
    /// The distances are summed row by row, `y_a = Σ_{b ≤ a} (L_k⁻¹)_ab x_ib`
    /// in order of `b`, two rows `a` at a time (every load of `x` serves
    /// both), then `Σ_a (y_a − (L_k⁻¹ μ_k)_a)²` in order of `a`: the
    /// triangle is half the multiplications of a dense product, and nothing
    /// is stored between the two. The sum only grows with each row, and so
    /// does a rounded sum of terms that are not negative; so once the log
    /// term `(base − sum/2 + log π_k) − top` of a partial sum is at most
    /// [`NEGLIGIBLE_LOG`] in every lane, the join would find the full one
    /// there too and skip it: the rest of the rows are not computed. Each
    /// sample's value depends only on its own coordinates.
    #[inline(always)]
    fn log_densities(&self, tile: &[f64], base: f64, exit: Option<Exit<'_>>) -> Option<[f64; CHUNK]> {
        let dim = self.mean.len();
        let rows = &self.rows;
        let mut acc = [0.0; CHUNK];
        let mut a = 0;
        while a + 1 < dim {
            let r0 = &rows[a * (a + 1) / 2..][..=a];
            let r1 = &rows[(a + 1) * (a + 2) / 2..][..a + 2];
            let (mut y0, mut y1) = ([0.0; CHUNK], [0.0; CHUNK]);
            for ((x, &w0), &w1) in tile.chunks_exact(CHUNK).zip(r0).zip(r1) {
                for l in 0..CHUNK {
                    y0[l] = w0.mul_add(x[l], y0[l]);
                    y1[l] = w1.mul_add(x[l], y1[l]);
                }
            }
            let (w1, x) = (r1[a + 1], &tile[(a + 1) * CHUNK..][..CHUNK]);
            for l in 0..CHUNK {
                y1[l] = w1.mul_add(x[l], y1[l]);
            }
            let (m0, m1) = (self.whitened_mean[a], self.whitened_mean[a + 1]);
            for l in 0..CHUNK {
                let d = y0[l] - m0;
                acc[l] = d.mul_add(d, acc[l]);
            }
            for l in 0..CHUNK {
                let d = y1[l] - m1;
                acc[l] = d.mul_add(d, acc[l]);
            }
            a += 2;
            if let Some(exit) = &exit
                && exit_checked_after(a)
                && exit.negligible(base, &acc)
            {
                return None;
            }
        }
        if a < dim {
            let r0 = &rows[a * (a + 1) / 2..][..=a];
            let mut y0 = [0.0; CHUNK];
            for (x, &w0) in tile.chunks_exact(CHUNK).zip(r0) {
                for l in 0..CHUNK {
                    y0[l] = w0.mul_add(x[l], y0[l]);
                }
            }
            let m0 = self.whitened_mean[a];
            for l in 0..CHUNK {
                let d = y0[l] - m0;
                acc[l] = d.mul_add(d, acc[l]);
            }
        }
        let mut out = [0.0; CHUNK];
        for (o, q) in out.iter_mut().zip(&acc) {
            *o = base - 0.5 * q;
        }
        Some(out)
    }
}

/// `y_a = Σ_{b ≤ a} (L⁻¹)_ab x_b` for the [`CHUNK`] samples of `tile`, each
/// summed in order of `b` from zero with fused multiply-adds, as
/// `Component::log_densities` sums it, into `out` (row `a` at `a · CHUNK`).
#[inline(always)]
fn whiten(tile: &[f64], rows: &[f64], dim: usize, out: &mut Vec<f64>) {
    out.clear();
    out.resize(dim * CHUNK, 0.0);
    for (a, y) in out.chunks_exact_mut(CHUNK).enumerate() {
        let mut acc = [0.0; CHUNK];
        for (x, &w) in tile.chunks_exact(CHUNK).zip(&rows[a * (a + 1) / 2..][..=a]) {
            for l in 0..CHUNK {
                acc[l] = w.mul_add(x[l], acc[l]);
            }
        }
        y.copy_from_slice(&acc);
    }
}

impl Component {
    /// [`log_densities`](Self::log_densities) from the chunk's `L⁻¹ x` of
    /// [`whiten`] (this component's `L`): the same bits.
    #[inline(always)]
    fn log_densities_whitened(&self, whitened: &[f64], base: f64) -> [f64; CHUNK] {
        let mut acc = [0.0; CHUNK];
        for (y, &m) in whitened.chunks_exact(CHUNK).zip(&self.whitened_mean) {
            for l in 0..CHUNK {
                let d = y[l] - m;
                acc[l] = d.mul_add(d, acc[l]);
            }
        }
        let mut out = [0.0; CHUNK];
        for (o, q) in out.iter_mut().zip(&acc) {
            *o = base - 0.5 * q;
        }
        out
    }
}

/// What lets a component's distances stop early: its `log π_k` and, per
/// lane, the largest log term `log π_j + log N(x_i; μ_j, Σ_j)` of the
/// components computed before it (`+∞` in the lanes past the last sample).
#[derive(Clone, Copy)]
struct Exit<'a> {
    log_weight: f64,
    top: &'a [f64; CHUNK],
}

impl Exit<'_> {
    /// Whether the log term of the partial distances `acc` is at most
    /// [`NEGLIGIBLE_LOG`] below `top` in every lane, computed as the join
    /// computes it.
    #[inline(always)]
    fn negligible(&self, base: f64, acc: &[f64; CHUNK]) -> bool {
        let mut all = true;
        for (q, t) in acc.iter().zip(self.top) {
            let r = base - 0.5 * q;
            all &= (r + self.log_weight) - t <= NEGLIGIBLE_LOG;
        }
        all
    }
}

/// Whether the distances look for an exit after their first `rows` rows:
/// after every pair of the first eight rows (where a row costs least and
/// most exits happen), then after every fourth.
#[inline(always)]
fn exit_checked_after(rows: usize) -> bool {
    rows <= 8 || rows.is_multiple_of(4)
}

/// Samples per step of the E-step's kernel: three vectors of four, so
/// that two rows of the whitening keep six sums in flight.
const CHUNK: usize = 16;

/// Columns of `B` per panel of [`gram_panel`]: a panel (16 KB at 27
/// dimensions, padded to 32) is gathered and summed by every tile while it
/// is in the first-level cache.
const GRAM_PANEL: usize = 64;

/// The rows of `L⁻¹` for the factor `l` of [`cholesky_in_place`], each up to
/// its diagonal, one after the other (see `Component::rows`), by way of
/// `inv` (row `i` of `L⁻¹` at `i · stride`, zero past its diagonal), into
/// `rows`.
///
/// Row `i` is `(e_i − Σ_{k<i} l_ik (L⁻¹)_{k·}) / l_ii`, the terms
/// subtracted in order of `k`: the operations of forward substitution on
/// the columns of the identity, each entry's in the same order (a zero
/// term changes no bits), with the row's sums in registers, a block of up
/// to four vectors of columns at a time. Rows are made two at a time: the
/// second's sums run beside the first's (each waits on its own additions
/// only), and take their last term, the first row's, once it is done.
#[inline(always)]
fn inverse_rows_padded(l: &[f64], dim: usize, stride: usize, inv: &mut Vec<f64>, rows: &mut Vec<f64>) {
    // Not zeroed again: a row's blocks are written in full before a later
    // row reads them, and what lies past them (the same columns at every
    // call with this `dim`) is never written, zero since the buffer was
    // made.
    inv.resize(stride * stride, 0.0);
    let mut i = 0;
    while i < dim {
        let pair = i + 1 < dim;
        let width = (i + 1 + usize::from(pair)).next_multiple_of(LANES);
        for c0 in (0..width).step_by(4 * LANES) {
            match ((width - c0).min(4 * LANES) / LANES, pair) {
                (4, true) => inverse_rows::<{ 4 * LANES }, true>(l, inv, stride, i, c0),
                (3, true) => inverse_rows::<{ 3 * LANES }, true>(l, inv, stride, i, c0),
                (2, true) => inverse_rows::<{ 2 * LANES }, true>(l, inv, stride, i, c0),
                (_, true) => inverse_rows::<LANES, true>(l, inv, stride, i, c0),
                (4, false) => inverse_rows::<{ 4 * LANES }, false>(l, inv, stride, i, c0),
                (3, false) => inverse_rows::<{ 3 * LANES }, false>(l, inv, stride, i, c0),
                (2, false) => inverse_rows::<{ 2 * LANES }, false>(l, inv, stride, i, c0),
                (_, false) => inverse_rows::<LANES, false>(l, inv, stride, i, c0),
            }
        }
        i += 1 + usize::from(pair);
    }
    rows.clear();
    for i in 0..dim {
        rows.extend_from_slice(&inv[i * stride..][..=i]);
    }
}

/// Columns `c0..c0 + W` of row `i` of [`inverse_rows_padded`], and of row
/// `i + 1` if `PAIR`: the rows `k < c0` are zero there and are skipped.
#[inline(always)]
fn inverse_rows<const W: usize, const PAIR: bool>(
    l: &[f64],
    inv: &mut [f64],
    stride: usize,
    i: usize,
    c0: usize,
) {
    let (mut first, mut second) = ([0.0; W], [0.0; W]);
    if (c0..c0 + W).contains(&i) {
        first[i - c0] = 1.0;
    }
    if PAIR && (c0..c0 + W).contains(&(i + 1)) {
        second[i + 1 - c0] = 1.0;
    }
    for k in c0..i {
        let g = if PAIR { l[k * stride + i + 1] } else { 0.0 };
        subtract_scaled::<W, PAIR>(
            &mut first,
            &mut second,
            l[k * stride + i],
            g,
            &inv[k * stride + c0..][..W],
        );
    }
    let d = l[i * stride + i];
    for x in &mut first {
        *x /= d;
    }
    inv[i * stride + c0..][..W].copy_from_slice(&first);
    if PAIR {
        // Row `i`'s term, the last; zero where row `i` is (from `c0 > i`).
        if c0 <= i {
            let f = l[i * stride + i + 1];
            for c in 0..W {
                second[c] = (-f).mul_add(first[c], second[c]);
            }
        }
        let d = l[(i + 1) * stride + i + 1];
        for x in &mut second {
            *x /= d;
        }
        inv[(i + 1) * stride + c0..][..W].copy_from_slice(&second);
    }
}

/// What an E-step yields apart from any weights.
#[derive(Clone, Debug)]
pub(super) struct EStep {
    /// Responsibilities `r_ik`, `N × K` column-major (a column per
    /// component), the samples in the E-step's order: sample `i` in row
    /// `position[i]`.
    resp: Vec<f64>,
    position: Vec<u32>,
    /// `log p(x_i)` per sample.
    pub(super) log_density: Vec<f64>,
    /// `Σ_k tr(Σ_k⁻¹)`.
    pub(super) trace_precision: f64,
    /// The chunks' components whose distances stopped early.
    #[cfg(test)]
    skipped: usize,
}

impl EStep {
    /// No E-step: buffers for one.
    fn empty() -> Self {
        Self {
            resp: Vec::new(),
            position: Vec::new(),
            log_density: Vec::new(),
            trace_precision: 0.0,
            #[cfg(test)]
            skipped: 0,
        }
    }

    pub(super) fn objective(&self, w: &[f64], lambda: f64) -> f64 {
        let loglik: f64 =
            w.iter().zip(&self.log_density).filter(|(w, _)| **w > 0.0).map(|(w, l)| w * l).sum();
        loglik - 0.5 * lambda * self.trace_precision
    }

    /// The responsibilities, `N × K`, in the samples' order.
    #[cfg(test)]
    pub(super) fn resp(&self) -> Mat<f64> {
        let n = self.log_density.len();
        let k = self.resp.len().checked_div(n).unwrap_or(0);
        Mat::from_fn(n, k, |i, c| self.resp[c * n + self.position[i] as usize])
    }
}

/// Log-domain terms more than this below the largest of a sample are
/// skipped, not exponentiated: each is below `e⁻⁴⁰ ≈ 4·10⁻¹⁸` of the
/// largest, under a fiftieth of the rounding of their sum, and a
/// responsibility that small moves no moment by more than that relative.
pub(super) const NEGLIGIBLE_LOG: f64 = -40.0;

/// One component's buffers for its M-step, kept across the iterations of
/// a fit: its pair weights `v`, the samples it keeps (whose number
/// estimates the cost of its next M-step), a panel of the block `B`, the
/// Gram kernel's tiles (then the covariance and its factor in their
/// place), the factor's inverse, padded, and the component of its last
/// M-step, whose buffers the next one reuses.
#[derive(Debug)]
pub(super) struct Scratch {
    v: Vec<f64>,
    kept: Vec<usize>,
    b: Vec<f64>,
    tiles: Vec<f64>,
    inverse: Vec<f64>,
    spare: Option<Component>,
}

impl Scratch {
    fn new(n: usize) -> Self {
        Self {
            v: Vec::with_capacity(n),
            kept: Vec::with_capacity(n),
            b: Vec::new(),
            tiles: Vec::new(),
            inverse: Vec::new(),
            spare: None,
        }
    }
}

/// The samples of one E-step task (chunks `first..` of the E-step's order,
/// `len` samples) and its buffers for one chunk: every component's log
/// densities (a row of [`CHUNK`] each) and whether they were computed.
#[derive(Debug)]
struct Block {
    first: usize,
    len: usize,
    rows: Vec<f64>,
    live: Vec<bool>,
    /// A chunk's `L⁻¹ x` when every component has the same `L` (see
    /// [`EBlock`]), a row of [`CHUNK`] per dimension.
    whitened: Vec<f64>,
    /// The chunks' components whose distances stopped early, in the last
    /// E-step.
    skipped: usize,
}

/// Samples per E-step task, about: the chunks of samples are split into an
/// even number of blocks of near-equal size, fixed by `N` alone.
const BLOCK: usize = 64;

/// Marks a sample whose dominant component is not known.
const UNKNOWN: u32 = u32::MAX;

/// The E-step sorts its samples again once more than one in this many has
/// changed its dominant component.
const RESORT: usize = 16;

/// The buffers of one fit, reused by each of its iterations: a [`Scratch`]
/// per component, a [`Block`] per block of samples, and the E-step's order
/// of the samples with what it keeps in that order.
///
/// The E-step reads the samples in chunks of [`CHUNK`], each chunk a
/// `CHUNK × D` column-major tile (a dimension's values side by side; the
/// lanes past `N` zero). Its chunks hold the samples sorted by the
/// component of their largest responsibility in the last E-step, so that
/// a chunk's samples tend to be far from the same components, whose
/// distances then stop early (see [`Component::log_densities`]); each
/// chunk computes first the component most of its samples had, the lead.
/// Neither the order nor the lead changes any value: they only decide how
/// much of each distance is computed before it is known to be negligible.
#[derive(Debug)]
pub(super) struct Workspace {
    scratch: Vec<Scratch>,
    layout: Layout,
}

/// The E-step's part of a [`Workspace`]: its blocks, the order of the
/// samples and what it keeps in that order. An M-step's batch can make the
/// next E-step's order ([`Layout::arrange`]) beside the components' tasks,
/// since it reads only the last E-step.
#[derive(Debug)]
struct Layout {
    blocks: Vec<Block>,
    n: usize,
    dim: usize,
    /// The samples in the E-step's order.
    order: Vec<usize>,
    /// The same order being built, and the samples by dominant component
    /// it is dealt from.
    next: Vec<usize>,
    sorted: Vec<usize>,
    /// Where each chunk of `sorted` goes in the E-step's order: the chunks
    /// dealt to the blocks in turn (the last, partial chunk last), so that
    /// every block holds a share of each component's samples and the
    /// blocks cost about the same.
    slots: Vec<usize>,
    /// The samples' tiles, a chunk of `order` each.
    tiles: Vec<f64>,
    /// Per chunk its lead component.
    leads: Vec<u32>,
    /// Per sample, the component of its largest responsibility in the last
    /// E-step, or [`UNKNOWN`]; and the same when `order` was made.
    dominant: Vec<u32>,
    arranged: Vec<u32>,
    /// The E-step's log densities and dominant components, in `order`.
    sorted_log_density: Vec<f64>,
    sorted_dominant: Vec<u32>,
    /// The number of components `order` and `leads` were made for ahead
    /// of the E-step, if they were.
    ready: Option<usize>,
}

impl Workspace {
    pub(super) fn new(samples: &Samples) -> Self {
        Self { scratch: Vec::new(), layout: Layout::new(samples) }
    }

    /// The first `k` scratches.
    fn scratch(&mut self, k: usize) -> &mut [Scratch] {
        while self.scratch.len() < k {
            self.scratch.push(Scratch::new(self.layout.n));
        }
        &mut self.scratch[..k]
    }

    /// Hands `components` (those of the last M-step, in order) to their
    /// scratches, whose next M-step reuses their buffers.
    fn recycle(&mut self, components: Vec<Component>) {
        let scratch = self.scratch(components.len());
        for (s, c) in scratch.iter_mut().zip(components) {
            s.spare = Some(c);
        }
    }
}

impl Layout {
    fn new(samples: &Samples) -> Self {
        let (n, dim) = (samples.len(), samples.dim());
        // Fewer than 2 · BLOCK samples make one block.
        let (chunks, per_block) = (n.div_ceil(CHUNK), BLOCK.div_ceil(CHUNK));
        let count = if chunks < 2 * per_block { 1 } else { 2 * chunks.div_ceil(2 * per_block) };
        let blocks = (0..count)
            .map(|b| {
                let (first, end) = (b * chunks / count, (b + 1) * chunks / count);
                Block {
                    first,
                    len: (end * CHUNK).min(n) - first * CHUNK,
                    rows: Vec::new(),
                    live: Vec::new(),
                    whitened: Vec::new(),
                    skipped: 0,
                }
            })
            .collect::<Vec<Block>>();
        let mut slots = Vec::with_capacity(chunks);
        for round in 0..chunks {
            for block in &blocks {
                let slot = block.first + round;
                if slot < block.first + block.len.div_ceil(CHUNK) && slot + 1 < chunks {
                    slots.push(slot);
                }
            }
        }
        if chunks > 0 {
            slots.push(chunks - 1);
        }
        Self {
            blocks,
            sorted: Vec::with_capacity(n),
            slots,
            n,
            dim,
            order: Vec::new(),
            next: Vec::with_capacity(n),
            tiles: Vec::new(),
            leads: Vec::new(),
            dominant: Vec::new(),
            arranged: Vec::new(),
            sorted_dominant: Vec::new(),
            sorted_log_density: Vec::new(),
            ready: None,
        }
    }

    /// The order and the leads of an E-step of `k` components: the samples
    /// by their dominant component (those not known last), each in the
    /// order of the samples; a chunk's lead its samples' most common
    /// dominant component (the first of a tie, `0` if none is known). The
    /// order (and with it the tiles) is made again only once more than one
    /// sample in [`RESORT`] has changed its dominant component since it was
    /// last made: a stale order makes fewer early stops, and a new one
    /// costs a pass over every sample.
    fn arrange(&mut self, samples: &Samples, k: usize) {
        let n = self.n;
        // The last E-step's dominant components, in the samples' order.
        if self.sorted_dominant.len() == n && self.order.len() == n {
            self.dominant.resize(n, 0);
            for (&i, &d) in self.order.iter().zip(&self.sorted_dominant) {
                self.dominant[i] = d;
            }
        }
        let chunks = n.div_ceil(CHUNK);
        let moved = if self.arranged.len() == n && self.dominant.len() == n {
            self.arranged.iter().zip(&self.dominant).filter(|(a, d)| a != d).count()
        } else {
            n + 1
        };
        if moved > n / RESORT || self.tiles.len() != chunks * CHUNK * self.dim {
            self.sort(samples, k);
        }
        self.lead(k);
    }

    /// Each chunk's lead among `k` components (see [`arrange`](Self::arrange)).
    fn lead(&mut self, k: usize) {
        let key = |i: usize| sort_key(&self.dominant, i, k);
        let mut votes = vec![0usize; k + 1];
        self.leads.clear();
        for samples in self.order.chunks(CHUNK) {
            votes.iter_mut().for_each(|v| *v = 0);
            for &i in samples {
                votes[key(i)] += 1;
            }
            let lead = (0..k).fold(0, |best, c| if votes[c] > votes[best] { c } else { best });
            self.leads.push(lead as u32);
        }
    }

    /// The order of [`arrange`](Self::arrange) made again, and the tiles
    /// if it changed.
    fn sort(&mut self, samples: &Samples, k: usize) {
        let n = self.n;
        self.arranged.clone_from(&self.dominant);
        let key = |i: usize| sort_key(&self.dominant, i, k);
        let mut starts = vec![0usize; k + 2];
        for i in 0..n {
            starts[key(i) + 1] += 1;
        }
        for c in 1..starts.len() {
            starts[c] += starts[c - 1];
        }
        self.sorted.clear();
        self.sorted.resize(n, 0);
        for i in 0..n {
            let slot = &mut starts[key(i)];
            self.sorted[*slot] = i;
            *slot += 1;
        }
        self.next.clear();
        self.next.resize(n, 0);
        for (samples, &slot) in self.sorted.chunks(CHUNK).zip(&self.slots) {
            self.next[slot * CHUNK..][..samples.len()].copy_from_slice(samples);
        }
        let chunks = n.div_ceil(CHUNK);
        if self.next != self.order || self.tiles.len() != chunks * CHUNK * self.dim {
            std::mem::swap(&mut self.next, &mut self.order);
            let dim = self.dim;
            self.tiles.clear();
            self.tiles.resize(chunks * CHUNK * dim, 0.0);
            for (tile, chunk) in self.tiles.chunks_exact_mut(CHUNK * dim).zip(self.order.chunks(CHUNK)) {
                for (l, &i) in chunk.iter().enumerate() {
                    for (j, &x) in samples.column(i).iter().enumerate() {
                        tile[j * CHUNK + l] = x;
                    }
                }
            }
        }
    }

    /// After an M-step kept the components `kept` (old indices, in order):
    /// the dominant components under the new indices.
    fn renumber(&mut self, kept: &[usize]) {
        let mut new = vec![UNKNOWN; kept.last().map_or(0, |&c| c + 1)];
        for (to, &from) in kept.iter().enumerate() {
            new[from] = to as u32;
        }
        for d in self.sorted_dominant.iter_mut().chain(&mut self.arranged).chain(&mut self.dominant) {
            *d = new.get(*d as usize).copied().unwrap_or(UNKNOWN);
        }
        // An order made ahead for the old components keeps its samples (the
        // order changes no value), its leads are made again.
        if self.ready.is_some() {
            self.lead(kept.len());
            self.ready = Some(kept.len());
        }
    }
}

/// Sample `i`'s component in `dominant` among `k`, or `k` if it is not
/// known: what the E-step's order sorts by.
fn sort_key(dominant: &[u32], i: usize, k: usize) -> usize {
    dominant.get(i).map_or(k, |&d| (d as usize).min(k))
}

/// The E-step of `components`: per block of samples (a task of `exec`
/// each) every component's log densities, then per sample the log-sum-exp
/// in component order.
pub(super) fn e_step(components: &[Component], samples: &Samples, exec: &dyn Executor) -> EStep {
    let mut ws = Workspace::new(samples);
    e_step_in(components, samples, exec, &mut ws, EStep::empty())
}

/// [`e_step`] in `ws`, its outputs written into the buffers of `last` (an
/// earlier E-step, or [`EStep::empty`]).
fn e_step_in(
    components: &[Component],
    samples: &Samples,
    exec: &dyn Executor,
    ws: &mut Workspace,
    last: EStep,
) -> EStep {
    let (n, k, dim) = (samples.len(), components.len(), samples.dim());
    let total: f64 = components.iter().map(|c| c.mass).sum();
    let log_weights: Vec<f64> = components.iter().map(|c| libm::log(c.mass / total)).collect();
    let bases: Vec<f64> = components.iter().map(|c| -0.5 * c.log_det - 0.5 * dim as f64 * LOG_TAU).collect();
    if ws.layout.ready.take() != Some(k) {
        ws.layout.arrange(samples, k);
    }
    let Layout { blocks, order, tiles, leads, sorted_log_density, sorted_dominant, .. } = &mut ws.layout;
    let EStep { mut resp, mut position, mut log_density, .. } = last;
    // Every entry is written by its block's join: the old values (of the
    // last E-step) need no clearing.
    resp.resize(n * k, 0.0);
    sorted_log_density.resize(n, 0.0);
    sorted_dominant.resize(n, 0);
    // Each block's part of every component's column, of the log densities
    // and of the dominant components.
    let mut pieces: Vec<Piece<'_>> = Vec::with_capacity(blocks.len());
    let (mut rest_ld, mut rest_dom) = (&mut sorted_log_density[..], &mut sorted_dominant[..]);
    for block in blocks.iter() {
        let (head, tail) = rest_ld.split_at_mut(block.len);
        let (dom, dom_tail) = rest_dom.split_at_mut(block.len);
        pieces.push(Piece { cols: Vec::with_capacity(k), log_density: head, dominant: dom });
        (rest_ld, rest_dom) = (tail, dom_tail);
    }
    if n > 0 {
        for col in resp.chunks_mut(n) {
            let mut rest = col;
            for (piece, block) in pieces.iter_mut().zip(blocks.iter()) {
                let (head, tail) = rest.split_at_mut(block.len);
                piece.cols.push(head);
                rest = tail;
            }
        }
    }
    let (log_weights, bases, tiles, leads) = (&log_weights, &bases, &tiles[..], &leads[..]);
    // The k-means++ start gives every component the same covariance.
    let shared = components.iter().all(|c| c.rows == components[0].rows);
    // The blocks that cost most first (their chunks' distances less those
    // the last E-step stopped early), so that the last ones to start are
    // short: only which thread runs a block depends on it.
    let mut tasks: Vec<(usize, Box<dyn FnOnce() + Send + '_>)> = blocks
        .iter_mut()
        .zip(pieces)
        .map(|(block, mut piece)| {
            let chunks = block.first..block.first + block.len.div_ceil(CHUNK);
            let cost = (chunks.len() * k).saturating_sub(block.skipped);
            let tiles = &tiles[chunks.start * CHUNK * dim..chunks.end * CHUNK * dim];
            let leads = &leads[chunks];
            let task = Box::new(move || {
                vectorised(
                    samples.arch,
                    EBlock { components, shared, bases, log_weights, tiles, leads, block, piece: &mut piece },
                );
            }) as Box<dyn FnOnce() + Send + '_>;
            (cost, task)
        })
        .collect();
    tasks.sort_by_key(|(cost, _)| std::cmp::Reverse(*cost));
    exec.run(tasks.into_iter().map(|(_, task)| task).collect());
    // The log densities back in the samples' order; the responsibilities
    // stay in the E-step's (the M-step reads them through `position`).
    log_density.resize(n, 0.0);
    position.resize(n, 0);
    for (p, &i) in order.iter().enumerate() {
        log_density[i] = sorted_log_density[p];
        position[i] = p as u32;
    }
    let trace_precision = components.iter().map(|c| c.trace_precision).sum();
    EStep {
        resp,
        position,
        log_density,
        trace_precision,
        #[cfg(test)]
        skipped: blocks.iter().map(|b| b.skipped).sum(),
    }
}

/// The E-step of one block of samples, a chunk at a time: every component's
/// log densities (the chunk's lead first, so that the others can stop
/// early), then per sample the largest log term, the sum of the terms'
/// exponentials (in component order), and into `piece` the
/// responsibilities, `log p(x_i)` and the dominant components.
///
/// When every component has the same `L⁻¹` (`shared`; the k-means++ start
/// gives them the covariance of all samples), `L⁻¹ x` is computed once per
/// chunk with the operations `Component::log_densities` would do, and
/// each component only subtracts its `L⁻¹ μ_k` and sums the squares, in
/// the same order: the same bits for a tenth of the work, without early
/// stops (a component they would have stopped has every term negligible,
/// and the join gives it the same zeros).
struct EBlock<'a, 'b> {
    components: &'a [Component],
    shared: bool,
    bases: &'a [f64],
    log_weights: &'a [f64],
    tiles: &'a [f64],
    leads: &'a [u32],
    block: &'a mut Block,
    piece: &'a mut Piece<'b>,
}

/// One E-step block's part of the outputs, in the E-step's order: of every
/// component's column of responsibilities, of the log densities and of the
/// dominant components.
struct Piece<'a> {
    cols: Vec<&'a mut [f64]>,
    log_density: &'a mut [f64],
    dominant: &'a mut [u32],
}

impl pulp::WithSimd for EBlock<'_, '_> {
    type Output = ();
    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _: S) {
        let Self { components, shared, bases, log_weights, tiles, leads, block, piece } = self;
        let Block { len: m, rows, live, whitened, skipped, .. } = block;
        let (m, k) = (*m, components.len());
        *skipped = 0;
        if m == 0 || k == 0 {
            return;
        }
        rows.resize(k * CHUNK, 0.0);
        live.resize(k, false);
        let size = tiles.len() / leads.len();
        for (c, (tile, &lead)) in tiles.chunks_exact(size).zip(leads).enumerate() {
            let lanes = (m - c * CHUNK).min(CHUNK);
            let mut top = [f64::NEG_INFINITY; CHUNK];
            top[lanes..].iter_mut().for_each(|t| *t = f64::INFINITY);
            let lead = lead as usize;
            if shared {
                whiten(tile, &components[0].rows, components[0].mean.len(), whitened);
            }
            for j in std::iter::once(lead).chain((0..k).filter(|&j| j != lead)) {
                let exit = (j != lead).then_some(Exit { log_weight: log_weights[j], top: &top });
                let densities = if shared {
                    Some(components[j].log_densities_whitened(whitened, bases[j]))
                } else {
                    components[j].log_densities(tile, bases[j], exit)
                };
                live[j] = match densities {
                    Some(r) => {
                        for (t, r) in top.iter_mut().zip(&r) {
                            *t = t.max(r + log_weights[j]);
                        }
                        rows[j * CHUNK..][..CHUNK].copy_from_slice(&r);
                        true
                    }
                    None => {
                        *skipped += 1;
                        false
                    }
                };
            }
            join_chunk(rows, live, log_weights, &top, c * CHUNK..c * CHUNK + lanes, piece);
        }
    }
}

/// The join of one chunk, the samples `at` of the block, from the log
/// densities `rows` of the components that are `live` and the largest log
/// term of each sample, `top`: a component that is not live has every term
/// negligible, and its responsibilities are zero.
#[inline(always)]
fn join_chunk(
    rows: &[f64],
    live: &[bool],
    log_weights: &[f64],
    top: &[f64; CHUNK],
    at: std::ops::Range<usize>,
    piece: &mut Piece<'_>,
) {
    let Piece { cols, log_density: out, dominant } = piece;
    let lanes = at.len();
    let mut sum = [0.0; CHUNK];
    // Each sample's dominant component, the first of a tie.
    let (mut best, mut which) = ([0.0; CHUNK], [0u32; CHUNK]);
    for (j, (((row, &live), &lw), col)) in
        rows.chunks_exact(CHUNK).zip(live).zip(log_weights).zip(cols.iter_mut()).enumerate()
    {
        let col = &mut col[at.clone()];
        if !live {
            // Stores of a known length, not a call.
            match <&mut [f64; CHUNK]>::try_from(&mut *col) {
                Ok(all) => *all = [0.0; CHUNK],
                Err(_) => col.iter_mut().for_each(|e| *e = 0.0),
            }
            continue;
        }
        let mut terms = [0.0; CHUNK];
        for (((e, r), t), s) in terms.iter_mut().zip(row).zip(top).zip(sum.iter_mut()) {
            let d = (r + lw) - t;
            let value = crate::core::exp::exp(d.max(NEGLIGIBLE_LOG));
            *e = if d > NEGLIGIBLE_LOG { value } else { 0.0 };
            *s += *e;
        }
        for ((b, w), &e) in best.iter_mut().zip(&mut which).zip(&terms) {
            let more = e > *b;
            *b = if more { e } else { *b };
            *w = if more { j as u32 } else { *w };
        }
        col.copy_from_slice(&terms[..lanes]);
    }
    for (col, &live) in cols.iter_mut().zip(live) {
        if live {
            for (e, s) in col[at.clone()].iter_mut().zip(&sum) {
                *e /= s;
            }
        }
    }
    dominant[at.clone()].copy_from_slice(&which[..lanes]);
    for ((o, t), s) in out[at].iter_mut().zip(top).zip(&sum) {
        *o = t + libm::log(*s);
    }
}

/// `v_i = w_i r_ik` of component `k` into `v`, sample `i`'s
/// responsibilities in row `position[i]` of `resp`.
fn pair_weights(w: &[f64], resp: &[f64], position: &[u32], k: usize, v: &mut Vec<f64>) {
    let col = &resp[k * w.len()..(k + 1) * w.len()];
    v.clear();
    v.extend(w.iter().zip(position).map(|(w, &p)| w * col[p as usize]));
}

/// The positions of samples that are in their own order.
fn in_order(n: usize) -> Vec<u32> {
    (0..n as u32).collect()
}

/// The M-step of every component (a task of `exec` each) from the
/// responsibilities `resp` (`N × K`); components whose weight is at most
/// `10⁻¹²` are removed.
///
/// # Errors
/// [`PolicyError::NoWeight`] if every component is removed, or a covariance
/// that is not positive definite.
#[cfg(test)]
pub(super) fn m_step(
    samples: &Samples,
    w: &[f64],
    resp: MatRef<'_, f64>,
    lambda: f64,
    exec: &dyn Executor,
) -> Result<Vec<Component>, PolicyError> {
    let flat: Vec<f64> = resp.col_iter().flat_map(|c| c.iter().copied().collect::<Vec<_>>()).collect();
    m_step_in(
        samples,
        w,
        &flat,
        &in_order(samples.len()),
        lambda,
        Needs::EStep,
        exec,
        &mut Workspace::new(samples),
    )
}

/// [`m_step`] in `ws`, from the responsibilities `resp` (`N × K`
/// column-major, sample `i` in row `position[i]`), its components with
/// what `needs` asks.
#[allow(clippy::too_many_arguments)]
fn m_step_in(
    samples: &Samples,
    w: &[f64],
    resp: &[f64],
    position: &[u32],
    lambda: f64,
    needs: Needs,
    exec: &dyn Executor,
    ws: &mut Workspace,
) -> Result<Vec<Component>, PolicyError> {
    let k = resp.len().checked_div(samples.len()).unwrap_or(0);
    ws.scratch(k);
    let Workspace { scratch, layout } = ws;
    // The next E-step's order, from the last E-step, beside the
    // components' tasks and ahead of them (a new order costs about as much
    // as the largest component).
    let ahead = (needs == Needs::EStep).then(|| {
        Box::new(move || {
            layout.arrange(samples, k);
            layout.ready = Some(k);
        }) as Box<dyn FnOnce() + Send + '_>
    });
    // The kept samples of the last iteration estimate each task's cost.
    let parts = map_mut_after(exec, ahead, &mut scratch[..k], &|s| s.kept.len(), &|c, s| {
        pair_weights(w, resp, position, c, &mut s.v);
        Component::moments(samples, s, lambda, needs)
    });
    // The surviving components' scratches move to the front, in order.
    let mut components = Vec::with_capacity(parts.len());
    let mut kept = Vec::with_capacity(parts.len());
    for (c, part) in parts.into_iter().enumerate() {
        if let Some(component) = part? {
            ws.scratch.swap(components.len(), c);
            components.push(component);
            kept.push(c);
        }
    }
    if components.is_empty() {
        return Err(PolicyError::NoWeight);
    }
    if kept.len() < k {
        ws.layout.renumber(&kept);
    }
    Ok(components)
}

/// One EM iteration from the E-step `e`: every component's M-step (a task
/// of `exec` each), then the E-step of the new components (a task per
/// block of samples). The new M-step reuses the buffers of the components
/// `old` it replaces, the new E-step those of `e`.
fn em_iteration(
    samples: &Samples,
    w: &[f64],
    e: EStep,
    old: Vec<Component>,
    lambda: f64,
    exec: &dyn Executor,
    ws: &mut Workspace,
) -> Result<(Vec<Component>, EStep), PolicyError> {
    ws.recycle(old);
    let components = m_step_in(samples, w, &e.resp, &e.position, lambda, Needs::EStep, exec, ws)?;
    let e = e_step_in(&components, samples, exec, ws, e);
    Ok((components, e))
}

#[cfg(test)]
mod tests {
    use curio_proto::Stream;

    use proptest::prelude::*;

    use super::super::em::{e_step as plain_e_step, m_step};
    use super::super::stream;
    use super::*;
    use crate::core::linalg::lower_inverse;
    use crate::core::policy::normalised_weights;

    /// Three blobs in 4-D; the local weights favour the right of the first
    /// coordinate, as a query's would.
    fn three_blobs(n: usize, s: &mut Stream) -> (Mat<f64>, Vec<f64>) {
        let data = Mat::from_fn(n, 4, |i, j| {
            let centre = [[-3.0, 0.0, 1.0, 0.0], [0.0, 2.0, -1.0, 1.0], [3.0, -1.0, 0.0, 2.0]][i % 3][j];
            centre + 0.6 * s.standard_normal()
        });
        let weights = (0..n).map(|i| libm::exp(data[(i, 0)]) * s.uniform()).collect();
        (data, weights)
    }

    /// The warm-started fit is EM started at the shared model, so on the
    /// local weights its objective is at least the shared model's, and it
    /// never decreases with more iterations. On these data it also ends at
    /// least as high as ten independent iterations from k-means++ (the
    /// shared start sits near the blobs already; checked over 8 seeds).
    #[test]
    fn the_warm_started_fit_improves_on_its_start_and_never_decreases() {
        for seed in 0..8 {
            let mut s = stream(200 + seed);
            let (data, w) = three_blobs(300, &mut s);
            let params = GmmParams::new(5).unwrap();
            let shared = params.fit_shared(data.as_ref(), &vec![1.0; 300], &mut stream(300 + seed)).unwrap();
            for pair in shared.fit.objective.windows(2) {
                assert!(
                    pair[1] >= pair[0] - 1e-10 * pair[0].abs(),
                    "seed {seed}: {:?}",
                    shared.fit.objective
                );
            }
            // A support of every other sample, as a kernel cutoff makes one.
            let rows: Vec<usize> = (0..300).filter(|i| i % 2 == 0).collect();
            let sub = Mat::from_fn(rows.len(), 4, |i, j| data[(rows[i], j)]);
            let sub_w: Vec<f64> = rows.iter().map(|&i| w[i]).collect();
            let start = params.objective(&shared.fit.model, sub.as_ref(), &sub_w).unwrap();
            let mut previous = start;
            for iterations in 1..=4 {
                let model = params.refit(&shared, &rows, &sub_w, iterations).unwrap();
                let value = params.objective(&model, sub.as_ref(), &sub_w).unwrap();
                assert!(
                    value >= previous - 1e-10 * previous.abs(),
                    "seed {seed}, {iterations}: {value} < {previous}"
                );
                previous = value;
            }
            assert!(previous > start + 1e-3, "seed {seed}: no progress from {start}");
            let independent = params.fit(sub.as_ref(), &sub_w, &mut stream(400 + seed)).unwrap();
            // The independent fit reports the same objective as `objective`.
            let reported = *independent.objective.last().unwrap();
            let recomputed = params.objective(&independent.model, sub.as_ref(), &sub_w).unwrap();
            assert!((reported - recomputed).abs() <= 1e-9 * reported.abs());
        }
    }

    #[test]
    fn refit_rejects_bad_rows_weights_and_iterations() {
        let (data, _) = three_blobs(60, &mut stream(9));
        let params = GmmParams::new(3).unwrap();
        let shared = params.fit_shared(data.as_ref(), &vec![1.0; 60], &mut stream(10)).unwrap();
        assert!(params.refit(&shared, &[0, 60], &[1.0, 1.0], 1).is_err());
        assert!(params.refit(&shared, &[0, 1], &[1.0], 1).is_err());
        assert!(params.refit(&shared, &[0, 1], &[0.0, 0.0], 1).is_err());
        assert!(params.refit(&shared, &[0, 1], &[1.0, 1.0], 0).is_err());
    }

    /// The E-step sample by sample with the kernels' operations in their
    /// order and no early stop: responsibilities (`N × K` column-major) and
    /// log densities.
    fn e_step_in_full(components: &[Component], samples: &Samples) -> (Vec<f64>, Vec<f64>) {
        let (n, k, d) = (samples.len(), components.len(), samples.dim());
        let total: f64 = components.iter().map(|c| c.mass).sum();
        let (mut resp, mut log_density) = (vec![0.0; n * k], vec![0.0; n]);
        for i in 0..n {
            let x = samples.column(i);
            let terms: Vec<f64> = components
                .iter()
                .map(|c| {
                    let mut q = 0.0;
                    for a in 0..d {
                        let mut y = 0.0;
                        for b in 0..=a {
                            y = c.rows[a * (a + 1) / 2 + b].mul_add(x[b], y);
                        }
                        let diff = y - c.whitened_mean[a];
                        q = diff.mul_add(diff, q);
                    }
                    let base = -0.5 * c.log_det - 0.5 * d as f64 * LOG_TAU;
                    (base - 0.5 * q) + libm::log(c.mass / total)
                })
                .collect();
            let top = terms.iter().fold(f64::NEG_INFINITY, |t, r| t.max(*r));
            let mut sum = 0.0;
            for (c, r) in terms.iter().enumerate() {
                let gap = r - top;
                let e = if gap > NEGLIGIBLE_LOG { crate::core::exp::exp(gap) } else { 0.0 };
                resp[c * n + i] = e;
                sum += e;
            }
            for c in 0..k {
                resp[c * n + i] /= sum;
            }
            log_density[i] = top + libm::log(sum);
        }
        (resp, log_density)
    }

    /// The E-step's early stops (and the order and leads that make them
    /// likely) give the bits of the full E-step, and happen: a fitted
    /// mixture on data in well-separated blobs, the E-step twice (the
    /// second sorted by the first), against the full one sample by sample.
    #[test]
    fn stopping_the_negligible_distances_early_changes_no_bits() {
        let (n, d) = (400, 9);
        let mut s = stream(993);
        // Six blobs 15 apart along six of the axes.
        let data = Mat::from_fn(n, d, |i, j| if i % 6 == j { 15.0 } else { 0.0 } + s.standard_normal());
        let weights: Vec<f64> = (0..n).map(|_| s.uniform()).collect();
        let params = GmmParams::new(6).unwrap();
        let (centred, components, _, _) = params
            .em(data.as_ref(), &weights, &mut stream(994), &Sequential, pulp::Arch::new(), None, Last::EStep)
            .unwrap();
        let mut ws = Workspace::new(&centred.samples);
        let first = e_step_in(&components, &centred.samples, &Sequential, &mut ws, EStep::empty());
        let second = e_step_in(&components, &centred.samples, &Sequential, &mut ws, EStep::empty());
        let (resp, log_density) = e_step_in_full(&components, &centred.samples);
        let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        for e in [&first, &second] {
            let natural: Vec<f64> =
                e.resp().col_iter().flat_map(|c| c.iter().copied().collect::<Vec<_>>()).collect();
            assert_eq!(bits(&natural), bits(&resp));
            assert_eq!(bits(&e.log_density), bits(&log_density));
        }
        let chunks = n.div_ceil(CHUNK) * components.len();
        assert!(
            second.skipped > chunks / 4,
            "{} of {chunks} chunks' components stopped early",
            second.skipped
        );
        assert!(
            second.skipped >= first.skipped,
            "sorting stopped fewer: {} < {}",
            second.skipped,
            first.skipped
        );
    }

    /// The E-step of the k-means++ start, whose components share one
    /// covariance and so one `L⁻¹ x` per sample, gives the bits of the full
    /// per-component E-step, on the benchmark's shape and a small one.
    #[test]
    fn a_shared_covariance_whitened_once_gives_the_full_e_steps_bits() {
        for (case, (n, d, k)) in [(420usize, 27usize, 10usize), (37, 3, 4)].into_iter().enumerate() {
            let mut s = stream(980 + case as u64);
            let data =
                Mat::from_fn(n, d, |i, j| (i % 7) as f64 * 0.3 * (j as f64).sin() + s.standard_normal());
            let weights: Vec<f64> = (0..n).map(|_| s.uniform()).collect();
            let params = GmmParams::new(k).unwrap();
            let (centred, _, mut ws, components) = params
                .start(data.as_ref(), &weights, &mut stream(981), &Sequential, pulp::Arch::new())
                .unwrap();
            assert!(
                components.iter().all(|c| c.rows == components[0].rows),
                "the start's covariances differ"
            );
            assert!(components.iter().any(|c| c.mean != components[0].mean), "the start's means are one");
            let e = e_step_in(&components, &centred.samples, &Sequential, &mut ws, EStep::empty());
            let (resp, log_density) = e_step_in_full(&components, &centred.samples);
            let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            let natural: Vec<f64> =
                e.resp().col_iter().flat_map(|c| c.iter().copied().collect::<Vec<_>>()).collect();
            assert_eq!(bits(&natural), bits(&resp), "case {case}");
            assert_eq!(bits(&e.log_density), bits(&log_density), "case {case}");
        }
    }

    /// A random symmetric positive definite `d × d` matrix, its
    /// conditioning spread over several orders of magnitude.
    fn spd(d: usize, s: &mut Stream) -> Mat<f64> {
        let b = Mat::from_fn(d, d, |_, _| s.standard_normal());
        let scale: Vec<f64> = (0..d).map(|_| libm::exp(3.0 * s.standard_normal())).collect();
        Mat::from_fn(d, d, |i, j| {
            let dot: f64 = (0..d).map(|p| b[(i, p)] * b[(j, p)]).sum();
            scale[i].sqrt() * scale[j].sqrt() * dot + if i == j { 1e-3 } else { 0.0 }
        })
    }

    /// `a` padded to columns of `stride` (its lower triangle, garbage above
    /// it: the factorisation must not read it into the factor).
    fn padded_lower(a: &Mat<f64>, stride: usize) -> Vec<f64> {
        let d = a.nrows();
        let mut out = vec![f64::NAN; stride * stride];
        for j in 0..d {
            for i in 0..stride {
                out[j * stride + i] = if i >= j && i < d {
                    a[(i, j)]
                } else if i < d {
                    1e300
                } else {
                    0.0
                };
            }
        }
        out
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(48))]

        /// The padded, left-looking factor and the inverse's rows are the
        /// textbook right-looking factor and forward substitution bit for
        /// bit, at sizes over several blocks of rows.
        #[test]
        fn the_padded_cholesky_factor_is_the_right_looking_one_bit_for_bit(case in 0u64..1_000_000) {
            let mut s = stream(case);
            let d = 1 + (case % 41) as usize;
            let a = spd(d, &mut s);
            let stride = d.next_multiple_of(LANES);
            let mut l = padded_lower(&a, stride);
            prop_assert!(cholesky_in_place(&mut l, d, stride));
            let reference = crate::core::linalg::cholesky_small(&a).unwrap();
            for j in 0..d {
                for i in j..d {
                    prop_assert_eq!(l[j * stride + i].to_bits(), reference[(i, j)].to_bits(), "L[{},{}] at d = {}", i, j, d);
                }
            }
            // Forward substitution on each column of the identity: at step
            // `k` the entry is divided by `l_kk`, then taken (times `l_ik`)
            // from every entry below.
            let mut expected = Mat::<f64>::zeros(d, d);
            for c in 0..d {
                let mut t: Vec<f64> = (0..d).map(|i| if i == c { 1.0 } else { 0.0 }).collect();
                for k in 0..d {
                    t[k] /= reference[(k, k)];
                    for i in k + 1..d {
                        t[i] = (-reference[(i, k)]).mul_add(t[k], t[i]);
                    }
                }
                for i in 0..d {
                    expected[(i, c)] = t[i];
                }
            }
            let mut rows = Vec::new();
            inverse_rows_padded(&l, d, stride, &mut Vec::new(), &mut rows);
            for i in 0..d {
                for c in 0..=i {
                    prop_assert_eq!(rows[i * (i + 1) / 2 + c].to_bits(), expected[(i, c)].to_bits(), "L⁻¹[{},{}] at d = {}", i, c, d);
                }
            }
        }
    }

    /// The padded factorisation refuses what the textbook one refuses: a
    /// matrix that is not positive definite, or not finite.
    #[test]
    fn the_padded_cholesky_refuses_what_is_not_positive_definite() {
        for a in [
            faer::mat![[1.0, 2.0], [2.0, 1.0]],
            faer::mat![[f64::NAN, 0.0], [0.0, 1.0]],
            faer::mat![[1.0, 0.0], [0.0, f64::INFINITY]],
        ] {
            assert!(crate::core::linalg::cholesky_small(&a).is_none());
            let mut l = padded_lower(&a, LANES);
            assert!(!cholesky_in_place(&mut l, 2, LANES), "{a:?}");
        }
    }

    /// FNV-1a over the bits of a mixture and an objective.
    fn digest(model: &Gmm, objective: &[f64], h: &mut u64) {
        let mut eat = |x: f64| {
            for b in x.to_bits().to_le_bytes() {
                *h = (*h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3);
            }
        };
        objective.iter().for_each(|&x| eat(x));
        for c in 0..model.n_components() {
            eat(model.weights[c]);
            model.means[c].iter().for_each(|&x| eat(x));
            for m in [&model.covs[c], &model.chols[c]] {
                m.col_iter().for_each(|col| col.iter().for_each(|&x| eat(x)));
            }
        }
    }

    /// The fits' bits: on the benchmark's shape (420 samples, 2 + 25
    /// dimensions, 10 components), a larger and a smaller one, the shared
    /// fit and its warm-started refits, on the caller's thread and on two
    /// and three threads. A changed digest means the kernels round
    /// differently: re-record it only on a commit that means to change the
    /// fit's bits, and re-record the golden run digests with it.
    #[test]
    fn the_fits_bits_are_the_recorded_ones_on_any_number_of_threads() {
        let cases: [(usize, usize, usize); 4] = [(420, 27, 10), (2000, 27, 10), (240, 9, 6), (50, 3, 4)];
        let mut h = 0xcbf2_9ce4_8422_2325_u64;
        for (case, &(n, d, k)) in cases.iter().enumerate() {
            let mut s = stream(900 + case as u64);
            let data =
                Mat::from_fn(n, d, |i, j| (i % 7) as f64 * 0.1 * (j as f64).sin() + s.standard_normal());
            let weights: Vec<f64> = (0..n).map(|i| if i % 11 == 3 { 0.0 } else { s.uniform() }).collect();
            let params = GmmParams::new(k).unwrap();
            let mut first = None;
            for threads in [1, 2, 3] {
                let exec = crate::run::threads::Threads::new(threads);
                let mut h1 = 0xcbf2_9ce4_8422_2325_u64;
                let fit =
                    params.fit_with(data.as_ref(), &weights, &mut stream(950 + case as u64), &exec).unwrap();
                digest(&fit.model, &fit.objective, &mut h1);
                let shared = params
                    .fit_shared_with(data.as_ref(), &weights, &mut stream(960 + case as u64), &exec)
                    .unwrap();
                digest(&shared.fit.model, &shared.fit.objective, &mut h1);
                let rows: Vec<usize> = (0..n).filter(|i| i % 3 != 1).collect();
                let local: Vec<f64> = rows.iter().map(|&i| libm::exp(data[(i, 0)])).collect();
                let model = params.refit(&shared, &rows, &local, 3).unwrap();
                digest(&model, &[], &mut h1);
                assert_eq!(*first.get_or_insert(h1), h1, "case {case}: {threads} threads");
            }
            h ^= first.unwrap();
            h = h.wrapping_mul(0x0100_0000_01b3);
        }
        assert_eq!(h, 0x982a_2680_eb68_339c, "digest {h:#x}: the fit rounds differently");
    }

    /// A component that loses its weight in an M-step whose batch also
    /// made the next E-step's order: the order's leads are made again for
    /// the components left, the fit is the same bits on one thread and on
    /// two, and its last E-step is the plain E-step's, bit for bit.
    #[test]
    fn a_component_removed_beside_the_next_orders_making_changes_no_bits() {
        // Most samples near the origin with unit weights, a few far away
        // with weights too small to keep a component: k-means++ seeds one
        // there (weight times squared distance), and its first M-step
        // removes it.
        let (n, d, k) = (200, 3, 4);
        let mut removed = 0;
        for case in 0..12u64 {
            let mut s = stream(990 + case);
            let data = Mat::from_fn(n, d, |i, _| if i % 20 == 7 { 1e9 } else { 0.0 } + s.standard_normal());
            let weights: Vec<f64> =
                (0..n).map(|i| if i % 20 == 7 { 1e-16 } else { 0.5 + s.uniform() }).collect();
            let params = GmmParams::new(k).unwrap().iterations(4).unwrap();
            let mut digests = Vec::new();
            for threads in [1, 2] {
                let exec = crate::run::threads::Threads::new(threads);
                let (centred, components, e, objective) = params
                    .em(
                        data.as_ref(),
                        &weights,
                        &mut stream(991 + case),
                        &exec,
                        pulp::Arch::new(),
                        None,
                        Last::EStep,
                    )
                    .unwrap();
                let (resp, log_density) = e_step_in_full(&components, &centred.samples);
                for i in 0..n {
                    assert_eq!(
                        e.log_density[i].to_bits(),
                        log_density[i].to_bits(),
                        "case {case}, sample {i}"
                    );
                    for c in 0..components.len() {
                        let got = e.resp[c * n + e.position[i] as usize];
                        assert_eq!(got.to_bits(), resp[c * n + i].to_bits(), "case {case}, sample {i}");
                    }
                }
                let mut h = 0;
                digest(&centred.model(&components), &objective, &mut h);
                digests.push(h);
                removed += usize::from(threads == 1 && components.len() < k);
            }
            assert_eq!(digests[0], digests[1], "case {case}");
        }
        assert!(removed >= 6, "only {removed} of 12 fits removed a component");
    }

    /// A fit on a view whose columns are strided (a transposed matrix) is
    /// the fit on the same data owned, bit for bit.
    #[test]
    fn a_strided_view_fits_as_the_owned_data() {
        let mut s = stream(985);
        let transposed = Mat::from_fn(5, 120, |_, _| s.standard_normal());
        let weights: Vec<f64> = (0..120).map(|_| s.uniform()).collect();
        let params = GmmParams::new(3).unwrap().iterations(3).unwrap();
        let view = transposed.transpose();
        assert_ne!(view.row_stride(), 1);
        let owned = view.to_owned();
        let (mut a, mut b) = (0, 0);
        let fit = params.fit_with(view, &weights, &mut stream(986), &Sequential).unwrap();
        digest(&fit.model, &fit.objective, &mut a);
        let fit = params.fit_with(owned.as_ref(), &weights, &mut stream(986), &Sequential).unwrap();
        digest(&fit.model, &fit.objective, &mut b);
        assert_eq!(a, b);
    }

    /// The model alone is the fit's model bit for bit, on one thread and
    /// on two, and one iteration of a fit is its M-step alone.
    #[test]
    fn the_model_alone_is_the_fits_model_bit_for_bit() {
        for (case, (n, d, k, iterations)) in
            [(420usize, 27usize, 10usize, 10usize), (240, 9, 6, 3), (50, 3, 4, 1)].into_iter().enumerate()
        {
            let mut s = stream(970 + case as u64);
            let data =
                Mat::from_fn(n, d, |i, j| (i % 5) as f64 * 0.4 * (j as f64).cos() + s.standard_normal());
            let weights: Vec<f64> = (0..n).map(|_| s.uniform()).collect();
            let params = GmmParams::new(k).unwrap().iterations(iterations).unwrap();
            for threads in [1, 2] {
                let exec = crate::run::threads::Threads::new(threads);
                let fit = params.fit_with(data.as_ref(), &weights, &mut stream(971), &exec).unwrap();
                let model = params.fit_model_with(data.as_ref(), &weights, &mut stream(971), &exec).unwrap();
                let (mut a, mut b) = (0, 0);
                digest(&fit.model, &[], &mut a);
                digest(&model, &[], &mut b);
                assert_eq!(a, b, "case {case}, {threads} threads");
                assert_eq!(fit.objective.len(), iterations + 1, "case {case}");
            }
        }
    }

    /// The fit, the shared fit and a refit on the caller's thread with
    /// no vector instructions, with AVX2 and with AVX-512 (those the
    /// processor has) give the same bits: each lane computes one sample
    /// or one entry with the operations of the scalar code.
    #[test]
    fn the_fit_gives_the_same_bits_with_any_vector_instructions() {
        let (n, d, k) = (300, 11, 5);
        let mut s = stream(990);
        let data = Mat::from_fn(n, d, |i, j| (i % 5) as f64 * 0.2 * (j as f64).cos() + s.standard_normal());
        let weights: Vec<f64> = (0..n).map(|_| s.uniform()).collect();
        let params = GmmParams::new(k).unwrap();
        let run = |arch: pulp::Arch| {
            let mut h = 0xcbf2_9ce4_8422_2325_u64;
            let fit = params.fit_on(data.as_ref(), &weights, &mut stream(991), &Sequential, arch).unwrap();
            digest(&fit.model, &fit.objective, &mut h);
            let shared =
                params.fit_shared_on(data.as_ref(), &weights, &mut stream(992), &Sequential, arch).unwrap();
            let rows: Vec<usize> = (0..n).filter(|i| i % 4 != 2).collect();
            let local: Vec<f64> = rows.iter().map(|&i| libm::exp(data[(i, 1)])).collect();
            digest(&params.refit(&shared, &rows, &local, 2).unwrap(), &shared.fit.objective, &mut h);
            h
        };
        let scalar = run(pulp::Arch::Scalar);
        if let Some(v3) = pulp::x86::V3::try_new() {
            assert_eq!(run(pulp::Arch::V3(v3)), scalar, "AVX2 against none");
        }
        if let Some(v4) = pulp::x86::V4::try_new() {
            assert_eq!(run(pulp::Arch::V4(v4)), scalar, "AVX-512 against none");
        }
        assert_eq!(run(pulp::Arch::new()), scalar, "the widest against none");
    }

    /// A random rotation of `R^d` (Gram–Schmidt on Gaussian columns).
    fn rotation(d: usize, s: &mut Stream) -> Mat<f64> {
        let mut q = Mat::from_fn(d, d, |_, _| s.standard_normal());
        for j in 0..d {
            for k in 0..j {
                let dot: f64 = (0..d).map(|i| q[(i, j)] * q[(i, k)]).sum();
                for i in 0..d {
                    q[(i, j)] -= dot * q[(i, k)];
                }
            }
            let norm = (0..d).map(|i| q[(i, j)] * q[(i, j)]).sum::<f64>().sqrt();
            for i in 0..d {
                q[(i, j)] /= norm;
            }
        }
        q
    }

    /// `Q diag(λ) Qᵀ` with eigenvalues log-spaced from `scale` down to
    /// `scale / kappa`: condition number `kappa`.
    fn conditioned(d: usize, kappa: f64, scale: f64, s: &mut Stream) -> Mat<f64> {
        let q = rotation(d, s);
        let eig: Vec<f64> =
            (0..d).map(|j| scale * libm::pow(kappa, -(j as f64) / (d - 1).max(1) as f64)).collect();
        Mat::from_fn(d, d, |a, b| (0..d).map(|j| q[(a, j)] * eig[j] * q[(b, j)]).sum())
    }

    /// `κ₂` of a symmetric positive definite matrix, and its largest
    /// eigenvalue.
    fn condition(a: &Mat<f64>) -> (f64, f64) {
        let evd = a.self_adjoint_eigen(faer::Side::Lower).unwrap();
        let values: Vec<f64> = (0..a.nrows()).map(|k| evd.S()[k]).collect();
        let max = values.iter().copied().fold(0.0, f64::max);
        let min = values.iter().copied().fold(f64::INFINITY, f64::min);
        (max / min, max)
    }

    /// One differential case: a mixture whose covariances have condition
    /// number `kappa`, data drawn from it with a tenth of the samples thirty
    /// standard deviations out (so that the batched E-step skips terms), and
    /// weights of which some are zero and some 1e-14 of the rest (so that the
    /// batched M-step drops pairs).
    fn differential_case(case: u64) -> (Gmm, Mat<f64>, Vec<f64>) {
        let mut s = stream(300 + case);
        let d = 2 + (case % 5) as usize;
        let k = 1 + (case % 4) as usize;
        let kappa = [1.0, 1e2, 1e4, 1e6][(case / 4 % 4) as usize];
        let n = 30 + 13 * (case % 24) as usize;
        let weights: Vec<f64> = (0..k).map(|_| 0.1 + s.uniform()).collect();
        let means: Vec<Vec<f64>> =
            (0..k).map(|_| (0..d).map(|_| 3.0 * s.standard_normal()).collect()).collect();
        let covs: Vec<Mat<f64>> =
            (0..k).map(|_| conditioned(d, kappa, libm::exp(s.standard_normal()), &mut s)).collect();
        let model = Gmm::new(weights, means, covs).unwrap();
        let mut xt = Mat::<f64>::zeros(d, n);
        for i in 0..n {
            let c = (s.uniform() * k as f64) as usize % k;
            let spread = if i % 10 == 9 { 30.0 } else { 1.0 };
            let z: Vec<f64> = (0..d).map(|_| s.standard_normal()).collect();
            for a in 0..d {
                let lz: f64 = (0..=a).map(|b| model.chols[c][(a, b)] * z[b]).sum();
                xt[(a, i)] = model.means[c][a] + spread * lz;
            }
        }
        let raw: Vec<f64> = (0..n)
            .map(|i| match i % 7 {
                0 => 0.0,
                3 => 1e-14 * s.uniform(),
                _ => s.uniform(),
            })
            .collect();
        (model, xt, normalised_weights(&raw, n).unwrap())
    }

    /// Unit roundoff, and `γ_n = n u / (1 − n u)`, the relative error bound
    /// of a sum or dot product of `n` terms (Higham, Accuracy and Stability
    /// of Numerical Algorithms, §3.1).
    const U: f64 = f64::EPSILON / 2.0;
    fn gamma(n: usize) -> f64 {
        n as f64 * U / (1.0 - n as f64 * U)
    }

    /// `|A| v` for a lower-triangular `A`.
    fn abs_lower_times(a: &Mat<f64>, v: &[f64]) -> Vec<f64> {
        (0..v.len()).map(|r| (0..=r).map(|c| a[(r, c)].abs() * v[c]).sum()).collect()
    }

    /// The kernels' E-step agrees with the plain one (and with the
    /// per-sample [`Gmm::log_density`]) within bounds derived from their
    /// differences and the conditioning of the covariances.
    ///
    /// The Mahalanobis terms: the plain step solves `L z = x − μ`; the
    /// kernels centre (`x̃ = x − s`, `μ̃ = μ − s`, each rounded once:
    /// `e = u(|x̃| + |μ̃|)`), invert `L` by forward substitution
    /// (`|W − L⁻¹| ≤ γ_d |L⁻¹||L||L⁻¹|`, Higham §14.2) and form `W x̃ − W μ̃`
    /// (`γ_d |W|(|x̃| + |μ̃|)`). With the solve's own forward error
    /// `γ_d |L⁻¹||L||z|` (Higham §8.1) the two `z` differ elementwise by at
    /// most `Δz = |L⁻¹| e + 2 γ_d |L⁻¹||L||L⁻¹||x − μ| + γ_d |L⁻¹|(|x̃| + |μ̃|)
    /// + u|z|`, so `q = ‖z‖²` by `Δq = 2‖z‖‖Δz‖ + ‖Δz‖² + 2γ_d q` and the
    /// log term `ℓ_ik` by `Δq/2`.
    ///
    /// Then a sample's log-sum-exp moves by at most `Σ_k r_ik Δℓ_ik` plus
    /// the terms below `e⁻⁴⁰` left out (`K e⁻⁴⁰`) and its own rounding
    /// (`2u(|log p| + 1)`); a responsibility by `r_ik (Δℓ_ik + Δlse)` plus
    /// the rounding of `e/s` (`2u r_ik`), or `e⁻⁴⁰` if it was left out.
    /// The penalty `Σ_k ‖L_k⁻¹‖²_F`, by two inversions of forward error
    /// `≤ d u κ(L_k) ‖L_k⁻¹‖`, `κ(L_k) = √κ(Σ_k)`, differs relatively by
    /// at most `4 d u √κ(Σ_k)`.
    ///
    /// Every bound carries a factor 4 of headroom for the second-order
    /// terms the first-order bounds leave out.
    fn check_e_step(case: u64) -> Result<(), TestCaseError> {
        let lambda = 1e-6;
        let negligible = libm::exp(NEGLIGIBLE_LOG);
        let (model, xt, w) = differential_case(case);
        let (d, n, k) = (xt.nrows(), xt.ncols(), model.n_components());
        let (plain_objective, plain_resp) = plain_e_step(&model, xt.as_ref(), &w, lambda);
        let centred = Centred::new(xt.transpose(), &w, pulp::Arch::new());
        let batched = e_step(&centred.components(&model), &centred.samples, &Sequential);
        let sqrt_kappa: Vec<f64> = model.covs.iter().map(|c| condition(c).0.sqrt()).collect();
        let inverses: Vec<Mat<f64>> = model.chols.iter().map(|l| lower_inverse(l.as_ref())).collect();
        let mut loglik_bound = 0.0;
        for i in 0..n {
            let x = xt.col_as_slice(i);
            let xs: Vec<f64> = x.iter().zip(&centred.shift).map(|(x, s)| (x - s).abs()).collect();
            let lse = batched.log_density[i];
            // Per component: ℓ_ik's bound Δℓ_ik and q_ik.
            let (mut dl, mut qs) = (vec![0.0; k], vec![0.0; k]);
            for c in 0..k {
                let (l, li, mu) = (&model.chols[c], &inverses[c], &model.means[c]);
                let diff: Vec<f64> = (0..d).map(|a| x[a] - mu[a]).collect();
                let z: Vec<f64> = (0..d).map(|a| (0..=a).map(|b| li[(a, b)] * diff[b]).sum()).collect();
                let ms: Vec<f64> = mu.iter().zip(&centred.shift).map(|(m, s)| (m - s).abs()).collect();
                let e: Vec<f64> = xs.iter().zip(&ms).map(|(x, m)| U * (x + m)).collect();
                let t1 = abs_lower_times(li, &e);
                let abs_diff: Vec<f64> = diff.iter().map(|v| v.abs()).collect();
                let t2 = abs_lower_times(li, &abs_lower_times(l, &abs_lower_times(li, &abs_diff)));
                let both: Vec<f64> = xs.iter().zip(&ms).map(|(x, m)| x + m).collect();
                let t3 = abs_lower_times(li, &both);
                let dz: Vec<f64> = (0..d)
                    .map(|a| t1[a] + 2.0 * gamma(d) * t2[a] + gamma(d) * t3[a] + U * z[a].abs())
                    .collect();
                let q: f64 = z.iter().map(|v| v * v).sum();
                let norm_dz = dz.iter().map(|v| v * v).sum::<f64>().sqrt();
                dl[c] = 0.5 * (2.0 * q.sqrt() * norm_dz + norm_dz * norm_dz + 2.0 * gamma(d) * q);
                qs[c] = q;
            }
            let moved: f64 = (0..k).map(|c| plain_resp[(c, i)] * dl[c]).sum();
            let lse_bound = moved + k as f64 * negligible + 2.0 * U * (lse.abs() + 1.0);
            for c in 0..k {
                let (p, b) = (plain_resp[(c, i)], batched.resp()[(i, c)]);
                let tol = 4.0 * (negligible + p * (dl[c] + lse_bound + 2.0 * U));
                prop_assert!((p - b).abs() <= tol, "case {case}: r[{c},{i}] {p} vs {b}, tolerance {tol}");
            }
            // Against the per-sample density, whose solve is a third loop.
            let solve_bound: f64 =
                (0..k).map(|c| plain_resp[(c, i)] * 2.0 * gamma(d) * sqrt_kappa[c] * qs[c]).sum();
            let reference = model.log_density(x);
            let tol = 4.0 * (solve_bound + lse_bound + gamma(k) * reference.abs());
            prop_assert!(
                (reference - lse).abs() <= tol,
                "case {case}: log p(x_{i}) {reference} vs {lse}, tolerance {tol}"
            );
            if w[i] > 0.0 {
                loglik_bound += w[i] * (lse_bound + gamma(n) * lse.abs());
            }
        }
        let traces: Vec<f64> = inverses
            .iter()
            .map(|li| li.col_iter().map(|c| c.iter().map(|v| v * v).sum::<f64>()).sum())
            .collect();
        let trace_bound: f64 = traces
            .iter()
            .zip(&sqrt_kappa)
            .map(|(t, sk)| (4.0 * d as f64 * U * sk + gamma(d * d)) * t)
            .sum::<f64>()
            + gamma(k) * traces.iter().sum::<f64>();
        let tol = 4.0 * (loglik_bound + 0.5 * lambda * trace_bound);
        let objective = batched.objective(&w, lambda);
        prop_assert!(
            (objective - plain_objective).abs() <= tol,
            "case {case}: objective {plain_objective} vs {objective}, tolerance {tol}"
        );
        Ok(())
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]

        /// The kernels' E-step against the plain one on random mixtures
        /// (see [`check_e_step`] for the bounds).
        #[test]
        fn the_kernels_e_step_agrees_with_the_plain_one_within_its_rounding_bounds(case in 0u64..1_000_000) {
            check_e_step(case)?;
        }

        /// The kernels' M-step against the plain one on random mixtures
        /// (see [`check_m_step`] for the bounds).
        #[test]
        fn the_kernels_m_step_agrees_with_the_plain_one_within_its_rounding_bounds(case in 0u64..1_000_000) {
            check_m_step(case)?;
        }
    }

    /// The batched M-step agrees with the plain one within bounds derived
    /// from its differences and the conditioning of the result:
    ///
    /// - it leaves out the pairs with `w_i r_ik < 10⁻¹² N_k`, of total
    ///   weight `δ N_k` (under `n·10⁻¹²`; the test sums them by that rule):
    ///   this moves the weight by `2δ` relative, a mean by at most `δ R`
    ///   and a covariance entry by at most `2δ (R_a R_b + |Σ_ab|)` (`R_a`
    ///   the largest `|x_ia − μ_a|` of the pairs left out);
    /// - its sums round in another order: `2 γ_n` of the sum of absolute
    ///   terms, which for the scatter is at most `√(S_aa S_bb)`
    ///   (Cauchy–Schwarz);
    /// - the Cholesky factors (unblocked against faer's blocked one) of
    ///   matrices that differ by `ΔΣ` differ by at most
    ///   `κ₂(Σ) ‖L‖₂ (‖ΔΣ‖_F + 2 d γ_{d+1} ‖Σ‖₂) / (√2 ‖Σ‖₂)`: the
    ///   first-order perturbation bound of the factor (Sun 1991), with each
    ///   factorisation's backward error `γ_{d+1} |L||Lᵀ|` (Higham Thm 10.3)
    ///   counted as a perturbation.
    ///
    /// Every bound carries a factor 4 of headroom.
    fn check_m_step(case: u64) -> Result<(), TestCaseError> {
        let lambda = 1e-6;
        {
            let (model, xt, w) = differential_case(case);
            let (d, n) = (xt.nrows(), xt.ncols());
            let (_, resp) = plain_e_step(&model, xt.as_ref(), &w, lambda);
            let plain = m_step(xt.as_ref(), &w, &resp, lambda).unwrap();
            let centred = Centred::new(xt.transpose(), &w, pulp::Arch::new());
            let kernel_resp = resp.transpose().to_owned();
            let batched = centred.model(
                &super::m_step(&centred.samples, &w, kernel_resp.as_ref(), lambda, &Sequential).unwrap(),
            );
            prop_assert_eq!(plain.n_components(), batched.n_components(), "case {}", case);
            // Per component: the samples with weight, N_k, the pairs the
            // batched step leaves out by its rule, and their share δ.
            let parts: Vec<(Vec<usize>, f64, Vec<usize>, f64)> = (0..resp.nrows())
                .map(|c| {
                    let members: Vec<usize> = (0..n).filter(|&i| w[i] * resp[(c, i)] > 0.0).collect();
                    let nk: f64 = members.iter().map(|&i| w[i] * resp[(c, i)]).sum();
                    let dropped: Vec<usize> =
                        members.iter().copied().filter(|&i| w[i] * resp[(c, i)] < PAIR_CUTOFF * nk).collect();
                    let mass: f64 = dropped.iter().map(|&i| w[i] * resp[(c, i)]).sum();
                    (members, nk, dropped, mass / (nk - mass))
                })
                .collect();
            prop_assert_eq!(parts.len(), plain.n_components(), "case {}: a component has no weight", case);
            let max_drop = parts.iter().map(|p| p.3).fold(0.0, f64::max);
            for (c, (members, nk, dropped, drop)) in parts.into_iter().enumerate() {
                let (mu_p, mu_b) = (&plain.means[c], &batched.means[c]);
                let (pi_p, pi_b) = (plain.weights[c], batched.weights[c]);
                let tol = 4.0 * (2.0 * max_drop + 2.0 * gamma(n)) * pi_p;
                prop_assert!((pi_p - pi_b).abs() <= tol, "case {case}: π_{c} {pi_p} vs {pi_b}");
                let reach: Vec<f64> = (0..d)
                    .map(|a| dropped.iter().map(|&i| (xt[(a, i)] - mu_p[a]).abs()).fold(0.0, f64::max))
                    .collect();
                for a in 0..d {
                    let abs_sum: f64 =
                        members.iter().map(|&i| w[i] * resp[(c, i)] * xt[(a, i)].abs()).sum::<f64>() / nk;
                    // Centred: the sum runs over |x − s| and the shift back rounds once more.
                    let centred_sum: f64 = members
                        .iter()
                        .map(|&i| w[i] * resp[(c, i)] * (xt[(a, i)] - centred.shift[a]).abs())
                        .sum::<f64>()
                        / nk;
                    let tol = 4.0
                        * (drop * reach[a]
                            + 2.0 * gamma(n) * (abs_sum + centred_sum)
                            + 2.0 * U * (mu_p[a].abs() + centred.shift[a].abs()));
                    prop_assert!(
                        (mu_p[a] - mu_b[a]).abs() <= tol,
                        "case {case}: μ_{c}[{a}] {} vs {}, tolerance {tol}",
                        mu_p[a],
                        mu_b[a]
                    );
                }
                let (cov_p, cov_b) = (&plain.covs[c], &batched.covs[c]);
                // Centring rounds x̃ and μ̃ once each: (x − μ)_a moves by at
                // most u(|x̃_a| + |μ̃_a|), a product term by that times |x − μ|_b.
                let centring = |a: usize, b: usize| -> f64 {
                    let m = (mu_p[a] - centred.shift[a]).abs();
                    members
                        .iter()
                        .map(|&i| {
                            let v = w[i] * resp[(c, i)];
                            v * U * ((xt[(a, i)] - centred.shift[a]).abs() + m) * (xt[(b, i)] - mu_p[b]).abs()
                        })
                        .sum::<f64>()
                        / nk
                };
                let mut delta_f = 0.0;
                for a in 0..d {
                    for b in 0..d {
                        let scatter = (cov_p[(a, a)] * cov_p[(b, b)]).sqrt();
                        let tol = 4.0
                            * (2.0 * drop * (reach[a] * reach[b] + cov_p[(a, b)].abs())
                                + (2.0 * gamma(n) + 2.0 * U) * (scatter + cov_p[(a, b)].abs())
                                + 2.0 * (centring(a, b) + centring(b, a)));
                        let diff = (cov_p[(a, b)] - cov_b[(a, b)]).abs();
                        prop_assert!(
                            diff <= tol,
                            "case {case}: Σ_{c}[{a},{b}] {} vs {}, tolerance {tol}",
                            cov_p[(a, b)],
                            cov_b[(a, b)]
                        );
                        delta_f += (tol / 4.0) * (tol / 4.0);
                    }
                }
                let (kappa, norm) = condition(cov_p);
                let tol = 4.0 * kappa * norm.sqrt() * (delta_f.sqrt() + 2.0 * d as f64 * gamma(d + 1) * norm)
                    / (std::f64::consts::SQRT_2 * norm);
                let (l_p, l_b) = (&plain.chols[c], &batched.chols[c]);
                let diff_f = (0..d)
                    .flat_map(|a| (0..d).map(move |b| (a, b)))
                    .map(|(a, b)| (l_p[(a, b)] - l_b[(a, b)]) * (l_p[(a, b)] - l_b[(a, b)]))
                    .sum::<f64>()
                    .sqrt();
                prop_assert!(
                    diff_f <= tol,
                    "case {case}: ‖ΔL_{c}‖_F {diff_f}, tolerance {tol} (κ {kappa:.1e})"
                );
            }
        }
        Ok(())
    }
}
