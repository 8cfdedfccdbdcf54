use curio_proto::{FeatureMap, Purpose, Stream, StreamKey};
use faer::Mat;
use proptest::prelude::*;

#[cfg(feature = "conic")]
use super::conic::{ConicFormulation, ConicSettings};
use super::newton::NewtonSettings;
use super::*;
use crate::core::exec::Sequential;

fn stream(index: u64) -> Stream {
    StreamKey::new(2014, 0, 0, Purpose::TEST, index).stream()
}

/// Contexts in [0,3]×[−3,3] (the reaching box), `kind` features, and
/// returns `scale · (smooth function + noise)`.
fn problem_data(index: u64, n: usize, features: &FeatureMap, scale: f64) -> (Vec<f64>, Mat<f64>) {
    let mut s = stream(index);
    let contexts: Vec<[f64; 2]> = (0..n).map(|_| [s.uniform_in(0.0, 3.0), s.uniform_in(-3.0, 3.0)]).collect();
    let nf = features.n_features(2);
    let mut phi = Mat::zeros(n, nf);
    let mut row = vec![0.0; nf];
    for (i, c) in contexts.iter().enumerate() {
        features.eval_into(c, &mut row).unwrap();
        for j in 0..nf {
            phi[(i, j)] = row[j];
        }
    }
    let returns = contexts
        .iter()
        .map(|c| scale * (-(c[0] - 1.0).powi(2) - 0.3 * c[1].abs() + 0.5 * s.standard_normal()))
        .collect();
    (returns, phi)
}

fn rbf26() -> FeatureMap {
    FeatureMap::rbf_grid(&[0.0, -3.0], &[3.0, 3.0], &[5, 5], 1.0).unwrap()
}

fn newton() -> NewtonSettings {
    NewtonSettings::default()
}

/// The dual's evaluation at `x` with its gradient and Hessian, checked
/// against central finite differences of its value and of its gradient.
fn derivatives_match_finite_differences(dual: &RepsDual, x: &[f64]) -> Result<DualEvaluation, TestCaseError> {
    let eval = dual.evaluate(x, 2);
    let h = 1e-5;
    for k in 0..x.len() {
        let mut xp = x.to_vec();
        let mut xm = x.to_vec();
        xp[k] += h;
        xm[k] -= h;
        let fd = (dual.evaluate(&xp, 0).value - dual.evaluate(&xm, 0).value) / (2.0 * h);
        let g = eval.gradient[k];
        prop_assert!((fd - g).abs() <= 1e-6 * (1.0 + g.abs()), "grad[{k}]: fd {fd} vs {g}");
        let gp = dual.evaluate(&xp, 1).gradient;
        let gm = dual.evaluate(&xm, 1).gradient;
        for l in 0..x.len() {
            let fd = (gp[l] - gm[l]) / (2.0 * h);
            let hv = eval.hessian[(l, k)];
            prop_assert!((fd - hv).abs() <= 1e-5 * (1.0 + hv.abs()), "hess[{l},{k}]: fd {fd} vs {hv}");
        }
    }
    Ok(eval)
}

/// The Newton solution of `problem` if it solved it, checked against the
/// tolerances (weights a distribution, KL within ε and on it when the
/// bound is active, features matched); `None` if it reported that it did
/// not converge. Any other error, or a solution that breaks a constraint,
/// fails the property.
fn solved_or_reported(problem: &RepsProblem, epsilon: f64) -> Result<Option<RepsSolution>, TestCaseError> {
    let sol = match newton().solve(problem) {
        Ok(sol) => sol,
        Err(RepsError::NotConverged { .. }) => return Ok(None),
        Err(e) => return Err(TestCaseError::fail(format!("{e}"))),
    };
    prop_assert!(sol.weights.iter().all(|w| w.is_finite() && *w >= 0.0));
    prop_assert!((sol.weights.iter().sum::<f64>() - 1.0).abs() < 1e-12);
    prop_assert!(sol.kl <= epsilon + 1e-8, "KL {}", sol.kl);
    prop_assert!(!sol.kl_bound_active || (sol.kl - epsilon).abs() <= 1e-8, "KL {}", sol.kl);
    prop_assert!(sol.feature_error <= 1e-8, "feature error {}", sol.feature_error);
    Ok(Some(sol))
}

#[test]
fn optimum_meets_kl_and_feature_constraints_on_hard_problems() {
    for (index, features) in [FeatureMap::Linear, FeatureMap::Quadratic, rbf26()].iter().enumerate() {
        for &scale in &[1e-6, 1.0, 1e6] {
            for &n in &[50, 420, 2000] {
                let (r, phi) = problem_data(index as u64 * 10 + n as u64, n, features, scale);
                let problem = RepsProblem::builder(&r, phi.as_ref()).epsilon(0.5).build().unwrap();
                let sol = newton().solve(&problem).unwrap();
                assert!(sol.kl_bound_active);
                assert!((sol.kl - 0.5).abs() <= 1e-6, "{features:?} scale {scale} n {n}: kl {}", sol.kl);
                assert!(sol.feature_error <= 1e-8, "{features:?} scale {scale} n {n}: {}", sol.feature_error);
                assert!(sol.iterations < 40, "{} iterations", sol.iterations);
                assert!((sol.weights.iter().sum::<f64>() - 1.0).abs() < 1e-12);
                assert!(sol.weights.iter().all(|w| w.is_finite() && *w >= 0.0));
                // Strong duality: the dual value is the weighted return.
                let primal: f64 = sol.weights.iter().zip(&r).map(|(w, r)| w * r).sum();
                assert!((primal - sol.dual_value).abs() <= 1e-7 * scale, "{primal} vs {}", sol.dual_value);
            }
        }
    }
}

#[test]
fn solution_is_invariant_to_reward_shift_and_scale() {
    let (r, phi) = problem_data(7, 200, &FeatureMap::Quadratic, 1.0);
    let r2: Vec<f64> = r.iter().map(|x| 1e5 * x - 3e7).collect();
    let a = newton().solve(&RepsProblem::builder(&r, phi.as_ref()).epsilon(1.0).build().unwrap()).unwrap();
    let b = newton().solve(&RepsProblem::builder(&r2, phi.as_ref()).epsilon(1.0).build().unwrap()).unwrap();
    assert!((b.eta / a.eta - 1e5).abs() < 1e-4);
    for (x, y) in a.weights.iter().zip(&b.weights) {
        assert!((x - y).abs() <= 1e-9 * a.weights.iter().copied().fold(0.0, f64::max));
    }
}

/// Newton and clarabel solve the same problem independently.
#[cfg(feature = "conic")]
#[test]
fn newton_agrees_with_the_conic_reference() {
    let conic = ConicSettings::default();
    let primal = ConicSettings { formulation: ConicFormulation::Primal, ..ConicSettings::default() };
    for index in 0..12u64 {
        let features = match index % 3 {
            0 => FeatureMap::Linear,
            1 => FeatureMap::Quadratic,
            _ => FeatureMap::rbf_grid(&[0.0, -3.0], &[3.0, 3.0], &[3, 3], 1.0).unwrap(),
        };
        let n = 40 + 20 * index as usize;
        let epsilon = [0.1, 0.5, 1.0, 2.0][index as usize % 4];
        let (r, phi) = problem_data(100 + index, n, &features, 10f64.powi(index as i32 % 5 - 2));
        let problem = RepsProblem::builder(&r, phi.as_ref()).epsilon(epsilon).build().unwrap();
        let a = newton().solve(&problem).unwrap();
        let b = conic.solve(&problem).unwrap();
        assert!((a.eta - b.eta).abs() <= 1e-6 * a.eta, "problem {index}: eta {} vs {}", a.eta, b.eta);
        let wmax = a.weights.iter().copied().fold(0.0, f64::max);
        let werr = a.weights.iter().zip(&b.weights).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
        assert!(werr <= 1e-6 * wmax, "problem {index}: weights differ by {werr} (max weight {wmax})");
        // The primal program's own weights are close too (their accuracy is
        // that of the interior point's duality gap, hence the looser bound).
        let c = primal.solve_with_primal(&problem).unwrap();
        let perr = a.weights.iter().zip(&c.primal_weights).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
        assert!(perr <= 1e-4 * wmax, "problem {index}: primal weights differ by {perr}");
    }
}

#[test]
fn all_returns_equal_gives_the_base_distribution() {
    let phi = Mat::from_fn(5, 2, |i, j| if j == 0 { 1.0 } else { i as f64 });
    #[allow(unused_mut)]
    let mut solvers = vec![Solver::default()];
    #[cfg(feature = "conic")]
    solvers.push(Solver::Conic(ConicSettings::default()));
    for solver in solvers {
        let problem = RepsProblem::builder(&[3.0; 5], phi.as_ref()).epsilon(0.5).build().unwrap();
        let sol = solver.solve(&problem).unwrap();
        assert_eq!(sol.weights, vec![0.2; 5]);
        assert_eq!(sol.kl, 0.0);
        assert!(!sol.kl_bound_active);
        assert_eq!(sol.eta, 0.0);
        assert!((sol.dual_value - 3.0).abs() < 1e-15);
    }
}

#[test]
fn equal_returns_and_a_shifted_target_give_the_closest_matching_distribution() {
    // Five samples, features (1, i): the target mean 2.5 instead of 2.
    let phi = Mat::from_fn(5, 2, |i, j| if j == 0 { 1.0 } else { i as f64 });
    let problem =
        RepsProblem::builder(&[3.0; 5], phi.as_ref()).epsilon(0.5).target(&[1.0, 2.5]).build().unwrap();
    let sol = newton().solve(&problem).unwrap();
    let mean: f64 = sol.weights.iter().enumerate().map(|(i, w)| w * i as f64).sum();
    assert!((mean - 2.5).abs() <= 1e-9, "feature mean {mean}");
    assert!(sol.feature_error <= 1e-9);
    assert!(sol.kl <= 0.5 && !sol.kl_bound_active, "KL {} within the bound", sol.kl);
    // The closest matching p is an exponential family in the feature:
    // p_i ∝ exp(u i), so successive log-ratios are equal.
    let ratios: Vec<f64> = sol.weights.windows(2).map(|w| (w[1] / w[0]).ln()).collect();
    for r in &ratios {
        assert!((r - ratios[0]).abs() <= 1e-6, "log-ratios {ratios:?}");
    }
    // Every matching p is worth 3; with the bound inactive the dual is
    // taken at η's floor (1e-3 on unit scale), above 3 by at most η ε.
    assert!((3.0..=3.0 + 1e-3 * 0.5).contains(&sol.dual_value), "dual {}", sol.dual_value);
    // A target no p within ε meets: reported, not a silent wrong answer.
    let far =
        RepsProblem::builder(&[3.0; 5], phi.as_ref()).epsilon(0.01).target(&[1.0, 3.9]).build().unwrap();
    assert!(
        matches!(newton().solve(&far), Err(RepsError::NotConverged { .. })),
        "{:?}",
        newton().solve(&far)
    );
}

#[test]
fn a_single_sample_gets_all_the_weight() {
    let phi = Mat::from_fn(1, 3, |_, j| j as f64);
    let problem = RepsProblem::builder(&[-4.0], phi.as_ref()).build().unwrap();
    let sol = newton().solve(&problem).unwrap();
    assert_eq!(sol.weights, vec![1.0]);
    assert_eq!(sol.theta, vec![0.0; 3]);
}

#[test]
fn constant_feature_columns_are_harmless_or_reported() {
    let (r, phi) = problem_data(3, 100, &FeatureMap::Linear, 1.0);
    // Append a constant column 2.5 (a second bias).
    let phi2 = Mat::from_fn(100, 4, |i, j| if j < 3 { phi[(i, j)] } else { 2.5 });
    let a = newton().solve(&RepsProblem::builder(&r, phi.as_ref()).build().unwrap()).unwrap();
    let b = newton().solve(&RepsProblem::builder(&r, phi2.as_ref()).build().unwrap()).unwrap();
    // Constant columns get θ = 0 up to the rounding of the eigenvectors.
    let theta_scale = b.theta.iter().fold(0.0f64, |m, t| m.max(t.abs()));
    assert!(
        b.theta[3].abs() <= 1e-12 * theta_scale && b.theta[0].abs() <= 1e-12 * theta_scale,
        "{:?}",
        b.theta
    );
    for (x, y) in a.weights.iter().zip(&b.weights) {
        assert!((x - y).abs() < 1e-14);
    }
    let target = [1.0, 1.5, 0.0, 2.0];
    let problem = RepsProblem::builder(&r, phi2.as_ref()).target(&target).build().unwrap();
    let err = newton().solve(&problem).unwrap_err();
    assert!(
        matches!(
            err,
            RepsError::InfeasibleTarget { feature: 0, .. } | RepsError::InfeasibleTarget { feature: 3, .. }
        ),
        "{err}"
    );
}

#[test]
fn bad_inputs_are_typed_errors() {
    let phi = Mat::from_fn(3, 1, |i, _| i as f64);
    let build = |r: &[f64], eps: f64| RepsProblem::builder(r, phi.as_ref()).epsilon(eps).build();
    assert!(matches!(build(&[1.0, f64::NAN, 0.0], 1.0), Err(RepsError::NonFiniteReturn { index: 1, .. })));
    assert!(matches!(
        build(&[1.0, f64::INFINITY, 0.0], 1.0),
        Err(RepsError::NonFiniteReturn { index: 1, .. })
    ));
    assert!(matches!(build(&[1.0, 2.0, 0.0], 0.0), Err(RepsError::Epsilon(_))));
    assert!(matches!(build(&[1.0, 2.0, 0.0], -1.0), Err(RepsError::Epsilon(_))));
    assert!(matches!(build(&[1.0, 2.0, 0.0], f64::NAN), Err(RepsError::Epsilon(_))));
    assert!(matches!(build(&[1.0, 2.0], 1.0), Err(RepsError::Shape { .. })));
    let empty = Mat::<f64>::zeros(0, 1);
    assert!(matches!(RepsProblem::builder(&[], empty.as_ref()).build(), Err(RepsError::NoSamples)));
    let r = [1.0, 2.0, 0.0];
    assert!(matches!(
        RepsProblem::builder(&r, phi.as_ref()).base(&[0.0, 0.0, 0.0]).build(),
        Err(RepsError::Base(_))
    ));
    assert!(matches!(
        RepsProblem::builder(&r, phi.as_ref()).base(&[1.0, -1.0, 1.0]).build(),
        Err(RepsError::Base(_))
    ));
    let nan_phi = Mat::from_fn(3, 1, |i, _| if i == 2 { f64::NAN } else { 0.0 });
    assert!(matches!(
        RepsProblem::builder(&r, nan_phi.as_ref()).build(),
        Err(RepsError::NonFiniteFeature { index: 2, feature: 0 })
    ));
}

#[test]
fn an_unreachable_bound_is_reported_inactive() {
    // No features, 4 samples, ε = 10 > log 4: all mass goes to the best one.
    let phi = Mat::<f64>::zeros(4, 0);
    let problem = RepsProblem::builder(&[0.0, 1.0, 3.0, 2.0], phi.as_ref()).epsilon(10.0).build().unwrap();
    #[allow(unused_mut)]
    let mut solvers = vec![Solver::default()];
    #[cfg(feature = "conic")]
    {
        let primal = ConicSettings { formulation: ConicFormulation::Primal, ..ConicSettings::default() };
        solvers.extend([Solver::Conic(ConicSettings::default()), Solver::Conic(primal)]);
    }
    for solver in solvers {
        let sol = solver.solve(&problem).unwrap();
        assert!(!sol.kl_bound_active);
        assert_eq!(sol.eta, 0.0);
        assert!(sol.weights[2] > 1.0 - 1e-6, "{:?}", sol.weights);
        assert!(sol.kl < 10.0 && (sol.kl - 4f64.ln()).abs() < 1e-5);
    }
}

#[test]
fn zero_base_weight_samples_get_zero_weight() {
    let (r, phi) = problem_data(11, 30, &FeatureMap::Linear, 1.0);
    let q: Vec<f64> = (0..30).map(|i| if i % 3 == 0 { 0.0 } else { 1.0 }).collect();
    let problem = RepsProblem::builder(&r, phi.as_ref()).base(&q).epsilon(0.3).build().unwrap();
    let sol = newton().solve(&problem).unwrap();
    assert!(sol.weights.iter().step_by(3).all(|w| *w == 0.0));
    assert!((sol.kl - 0.3).abs() < 1e-8);
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    /// ∇g and ∇²g against central finite differences.
    #[test]
    fn gradient_and_hessian_match_finite_differences(
        index in 0u64..1000,
        eta in 0.2f64..5.0,
        theta in proptest::collection::vec(-1.0f64..1.0, 5),
        epsilon in 0.05f64..3.0,
    ) {
        let (r, phi) = problem_data(index, 30, &FeatureMap::Quadratic, 1.0);
        let q: Vec<f64> = (0..30).map(|i| 1.0 + (i % 4) as f64).collect();
        let qsum: f64 = q.iter().sum();
        let q: Vec<f64> = q.iter().map(|x| x / qsum).collect();
        let target: Vec<f64> = (0..5).map(|j| phi.col(j).iter().zip(&q).map(|(f, q)| f * q).sum()).collect();
        let dual = RepsDual::new(r, phi, &q, target, epsilon);
        let mut x = vec![eta];
        x.extend(&theta);
        let eval = derivatives_match_finite_differences(&dual, &x)?;
        // The Hessian is symmetric positive semi-definite.
        for l in 0..6 {
            for k in 0..6 {
                prop_assert!((eval.hessian[(l, k)] - eval.hessian[(k, l)]).abs() < 1e-12 * (1.0 + eval.hessian[(l, k)].abs()));
            }
        }
        prop_assert!((eval.gradient[0] - (epsilon - eval.kl)).abs() < 1e-10);
    }

    /// Weights are a distribution and the KL bound holds, for any problem
    /// the solver solves; one it cannot solve is reported as not converged,
    /// never answered with weights that break the constraints.
    #[test]
    fn weights_are_a_distribution_within_the_bound(
        index in 0u64..1000,
        n in 2usize..80,
        epsilon in 0.01f64..4.0,
        log_scale in -6.0f64..6.0,
    ) {
        let (r, phi) = problem_data(index, n, &FeatureMap::Linear, 10f64.powf(log_scale));
        let problem = RepsProblem::builder(&r, phi.as_ref()).epsilon(epsilon).build().unwrap();
        solved_or_reported(&problem, epsilon)?;
    }
}

/// With too few samples for the bound to bind, both solvers solve the
/// problem with η at its floor and agree on the weights.
#[cfg(feature = "conic")]
#[test]
fn newton_agrees_with_the_conic_reference_when_the_bound_is_inactive() {
    for index in 0..6u64 {
        let (r, phi) = problem_data(500 + index, 6 + index as usize, &FeatureMap::Linear, 1.0);
        let problem = RepsProblem::builder(&r, phi.as_ref()).epsilon(3.5).build().unwrap();
        let a = newton().solve(&problem).unwrap();
        let b = ConicSettings::default().solve(&problem).unwrap();
        assert!(!a.kl_bound_active && !b.kl_bound_active, "problem {index}");
        assert!(a.kl < 3.5 && a.feature_error < 1e-8);
        let werr = a.weights.iter().zip(&b.weights).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
        // At η = η_min = 1e-3 a θ error δ moves the weights by about δ/η:
        // the interior point's θ, accurate to some 1e-8, leaves its weights'
        // constraints off by up to 2e-5 (Newton's by 1e-12), and the last
        // bits of its input (the whitened features) move its θ within that.
        // The weights agree to within twice what the reference's own
        // constraints miss by.
        let tolerance = 1e-6 + 2.0 * b.feature_error;
        assert!(werr < tolerance, "problem {index}: weights differ by {werr} (tolerance {tolerance})");
    }
}

/// 14 samples, three linear features and a loose bound (ε = 2.2, near
/// log 14) put the optimum at η's floor with the bound inactive (KL 1.55):
/// the dual there is nearly a linear program in θ, whose kinks are η apart,
/// and the joint Newton method creeps from a θ far from the optimum for all
/// its iterations. The continuation on η then solves it.
#[test]
fn a_tiny_problem_with_a_loose_bound_is_solved_at_the_floor() {
    let (r, phi) = problem_data(451, 14, &FeatureMap::Linear, 1.0);
    let epsilon = 2.2192275749178876;
    let problem = RepsProblem::builder(&r, phi.as_ref()).epsilon(epsilon).build().unwrap();
    let sol = newton().solve(&problem).unwrap();
    assert!(!sol.kl_bound_active && sol.eta == 0.0);
    assert!(sol.kl <= epsilon + 1e-8 && (sol.kl - problem.kl(&sol.weights)).abs() < 1e-12, "KL {}", sol.kl);
    assert!(sol.feature_error <= 1e-8, "feature error {}", sol.feature_error);
    assert!((sol.weights.iter().sum::<f64>() - 1.0).abs() < 1e-12);
    assert!(sol.weights.iter().all(|w| w.is_finite() && *w >= 0.0));
    // The linear program's vertex: three samples carry the weight.
    assert_eq!(sol.weights.iter().filter(|w| **w > 1e-9).count(), 3, "{:?}", sol.weights);
    #[cfg(feature = "conic")]
    {
        let conic = ConicSettings::default().solve(&problem).unwrap();
        assert!(!conic.kl_bound_active);
        let werr = sol.weights.iter().zip(&conic.weights).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
        assert!(werr < 1e-5, "weights differ by {werr}");
        assert!(
            (sol.dual_value - conic.dual_value).abs() < 1e-9,
            "{} vs {}",
            sol.dual_value,
            conic.dual_value
        );
    }
}

/// `max_i |a_i − b_i|`.
fn max_difference(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max)
}

/// A fixed sweep of the regime where the joint Newton method can fail: 2 to
/// 20 samples, linear features, ε from log N − 0.6 to log N + 1, returns
/// from 1e-3 to 1e3. Every problem is solved to the tolerances.
#[test]
fn small_problems_with_loose_bounds_are_all_solved() {
    for index in 0..200u64 {
        let n = 2 + (index as usize * 7) % 19;
        let epsilon = ((n as f64).ln() - 0.6 + 1.6 * ((index * 37) % 101) as f64 / 100.0).max(0.05);
        let (r, phi) = problem_data(1000 + index, n, &FeatureMap::Linear, 10f64.powi(index as i32 % 7 - 3));
        let problem = RepsProblem::builder(&r, phi.as_ref()).epsilon(epsilon).build().unwrap();
        let sol =
            newton().solve(&problem).unwrap_or_else(|e| panic!("problem {index} (n {n}, ε {epsilon}): {e}"));
        assert!(sol.kl <= epsilon + 1e-8, "problem {index}: KL {}", sol.kl);
        assert!(!sol.kl_bound_active || (sol.kl - epsilon).abs() <= 1e-8, "problem {index}: KL {}", sol.kl);
        assert!(sol.feature_error <= 1e-8, "problem {index}: feature error {}", sol.feature_error);
        assert!((sol.weights.iter().sum::<f64>() - 1.0).abs() < 1e-12);
    }
}

/// Problem `index` of a family with 2 to 30 samples, linear (or, every
/// fifth, quadratic) features, ε from log N − 1 to log N + 1.5, returns
/// from 1e-4 to 1e4 and, for odd `index`, a non-uniform base distribution.
fn loose_problem(index: u64) -> RepsProblem {
    let mut s = stream(90_000 + index);
    let n = 2 + (index as usize * 7) % 29;
    let features = if index.is_multiple_of(5) { FeatureMap::Quadratic } else { FeatureMap::Linear };
    let epsilon = ((n as f64).ln() - 1.0 + 2.5 * s.uniform_in(0.0, 1.0)).max(0.02);
    let (r, phi) = problem_data(index % 1000, n, &features, 10f64.powf(s.uniform_in(-4.0, 4.0)));
    let q: Vec<f64> =
        (0..n).map(|_| if index.is_multiple_of(2) { 1.0 } else { s.uniform_in(0.05, 1.0) }).collect();
    RepsProblem::builder(&r, phi.as_ref()).base(&q).epsilon(epsilon).build().unwrap()
}

/// The problems among the first 20 000 of [`loose_problem`] on which the
/// joint Newton method alone ends without converging (4 to 26 samples, the
/// bound inactive or just active): solved, and with `conic` in agreement
/// with clarabel.
#[test]
fn the_loose_problems_the_joint_method_gives_up_on_are_solved() {
    for index in [1333, 5102, 6954, 9561, 13454, 14203, 15404, 19944] {
        let problem = loose_problem(index);
        let epsilon = problem.epsilon();
        let sol = newton().solve(&problem).unwrap_or_else(|e| panic!("problem {index}: {e}"));
        assert!(sol.kl <= epsilon + 1e-8, "problem {index}: KL {}", sol.kl);
        assert!(!sol.kl_bound_active || (sol.kl - epsilon).abs() <= 1e-8, "problem {index}: KL {}", sol.kl);
        assert!(sol.feature_error <= 1e-8, "problem {index}: feature error {}", sol.feature_error);
        assert!((sol.weights.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        assert!(sol.weights.iter().all(|w| w.is_finite() && *w >= 0.0));
        #[cfg(feature = "conic")]
        {
            let conic = ConicSettings::default().solve(&problem).unwrap();
            assert_eq!(sol.kl_bound_active, conic.kl_bound_active, "problem {index}");
            let werr = max_difference(&sol.weights, &conic.weights);
            assert!(werr < 1e-4, "problem {index}: weights differ by {werr}");
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    /// Small problems with ε near and above log N are solved to the
    /// tolerances or reported, never answered with weights that break the
    /// constraints; with `conic`, clarabel (same η floor) agrees on the
    /// weights and the dual value.
    #[test]
    fn small_problems_with_loose_bounds_are_solved_or_reported(
        index in 0u64..10_000,
        n in 2usize..20,
        offset in -0.6f64..1.0,
        log_scale in -3.0f64..3.0,
    ) {
        let scale = 10f64.powf(log_scale);
        let epsilon = ((n as f64).ln() + offset).max(0.05);
        let (r, phi) = problem_data(index, n, &FeatureMap::Linear, scale);
        let problem = RepsProblem::builder(&r, phi.as_ref()).epsilon(epsilon).build().unwrap();
        // Checked here; with `conic` compared with clarabel below.
        #[cfg_attr(not(feature = "conic"), expect(unused_variables))]
        let Some(sol) = solved_or_reported(&problem, epsilon)? else { return Ok(()) };
        #[cfg(feature = "conic")]
        {
            let conic = ConicSettings::default().solve(&problem).map_err(|e| TestCaseError::fail(format!("{e}")))?;
            // At η's floor a θ error δ moves the weights by about δ/η, so
            // the interior point's accuracy in θ allows a few 1e-6 there.
            let werr = max_difference(&sol.weights, &conic.weights);
            prop_assert!(werr < 1e-4, "weights differ by {werr}");
            let std = {
                let mean = r.iter().sum::<f64>() / n as f64;
                (r.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64).sqrt()
            };
            let gap = (sol.dual_value - conic.dual_value).abs();
            prop_assert!(gap <= 1e-8 * std, "dual values {} vs {}", sol.dual_value, conic.dual_value);
        }
    }

    /// The continuation on η, run alone, finds what the joint Newton method
    /// finds on the problems that one solves: the fallback is exercised
    /// well beyond the regime that needs it.
    #[test]
    fn the_continuation_agrees_with_the_joint_newton_method(
        index in 0u64..10_000,
        n in 2usize..80,
        epsilon in 0.01f64..4.0,
        log_scale in -6.0f64..6.0,
        quadratic in proptest::bool::ANY,
    ) {
        let features = if quadratic { FeatureMap::Quadratic } else { FeatureMap::Linear };
        let (r, phi) = problem_data(index, n, &features, 10f64.powf(log_scale));
        let problem = RepsProblem::builder(&r, phi.as_ref()).epsilon(epsilon).build().unwrap();
        let Ok(joint) = newton().solve(&problem) else { return Ok(()) };
        let alone = newton().solve_by_continuation(&problem).map_err(|e| TestCaseError::fail(format!("{e}")))?;
        prop_assert_eq!(joint.kl_bound_active, alone.kl_bound_active);
        prop_assert!(alone.feature_error <= 1e-8 && alone.kl <= epsilon + 1e-8);
        let wmax = joint.weights.iter().copied().fold(0.0, f64::max);
        let werr = max_difference(&joint.weights, &alone.weights);
        prop_assert!(werr <= 1e-6 * wmax, "weights differ by {werr} (max weight {wmax})");
    }
}

/// The split of the samples depends on the size alone: a few dozen samples
/// stay one block, the README preset's 400 samples on 25 features are two,
/// and the blocks cover the samples in order.
#[test]
fn the_sample_blocks_follow_the_problem_size() {
    assert_eq!(dual::sample_blocks(40, 5), vec![(0, 40)]);
    assert_eq!(dual::sample_blocks(1, 0), vec![(0, 1)]);
    assert_eq!(dual::sample_blocks(400, 25), vec![(0, 200), (200, 400)]);
    for (n, d) in [(2000, 25), (10_000, 5), (333, 40)] {
        let blocks = dual::sample_blocks(n, d);
        assert_eq!(blocks.first().map(|b| b.0), Some(0));
        assert_eq!(blocks.last().map(|b| b.1), Some(n));
        assert!(blocks.windows(2).all(|w| w[0].1 == w[1].0 && w[0].0 < w[0].1));
    }
}

/// `(g, ∇g, ∇²g)` by the definitions in one plain pass over the samples,
/// in the original order and with one max shift: the reference the blocked
/// evaluation is checked against.
fn naive_dual(dual: &RepsDual, base: &[f64], x: &[f64]) -> (f64, Vec<f64>, Mat<f64>) {
    let (phi, r) = (dual.features(), dual.returns());
    let (n, d) = (phi.nrows(), phi.ncols());
    let (eta, theta) = (x[0], &x[1..]);
    let delta: Vec<f64> =
        (0..n).map(|i| r[i] - (0..d).map(|j| theta[j] * phi[(i, j)]).sum::<f64>()).collect();
    let a: Vec<f64> = (0..n).map(|i| libm::log(base[i]) + delta[i] / eta).collect();
    let m = a.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let z: f64 = a.iter().map(|a| libm::exp(a - m)).sum();
    let log_z = m + libm::log(z);
    let p: Vec<f64> = a.iter().map(|a| libm::exp(a - log_z)).collect();
    let value =
        eta * dual.epsilon() + theta.iter().zip(dual.target()).map(|(t, f)| t * f).sum::<f64>() + eta * log_z;
    let cols: Vec<Vec<f64>> =
        std::iter::once(delta.clone()).chain((0..d).map(|j| (0..n).map(|i| phi[(i, j)]).collect())).collect();
    let means: Vec<f64> = cols.iter().map(|c| c.iter().zip(&p).map(|(c, p)| c * p).sum()).collect();
    let mut gradient = vec![dual.epsilon() + log_z - means[0] / eta];
    gradient.extend((0..d).map(|j| dual.target()[j] - means[1 + j]));
    let hessian = Mat::from_fn(1 + d, 1 + d, |k, l| {
        let cov: f64 = (0..n).map(|i| p[i] * (cols[k][i] - means[k]) * (cols[l][i] - means[l])).sum();
        cov / eta.powi(1 + i32::from(k == 0) + i32::from(l == 0))
    });
    (value, gradient, hessian)
}

/// The blocked evaluation (two blocks here, the second with `q = 0` on
/// some samples) agrees with the plain pass to rounding.
#[test]
fn the_blocked_evaluation_agrees_with_a_plain_pass() {
    let n = 400;
    let (r, phi) = problem_data(77, n, &rbf26(), 1.0);
    let q: Vec<f64> = (0..n).map(|i| if i % 7 == 3 { 0.0 } else { 1.0 + (i % 5) as f64 }).collect();
    let qsum: f64 = q.iter().sum();
    let q: Vec<f64> = q.iter().map(|x| x / qsum).collect();
    let d = phi.ncols();
    let target: Vec<f64> = (0..d).map(|j| phi.col(j).iter().zip(&q).map(|(f, q)| f * q).sum()).collect();
    let dual = RepsDual::new(r, phi, &q, target, 0.8);
    assert_eq!(dual::sample_blocks(n, d).len(), 2);
    let mut s = stream(78);
    for eta in [0.05, 0.7, 4.0] {
        let mut x = vec![eta];
        x.extend((0..d).map(|_| 0.5 * s.standard_normal()));
        let eval = dual.evaluate(&x, 2);
        let (value, gradient, hessian) = naive_dual(&dual, &q, &x);
        let close = |a: f64, b: f64| (a - b).abs() <= 1e-10 * (1.0 + b.abs());
        assert!(close(eval.value, value), "η = {eta}: {} vs {value}", eval.value);
        for k in 0..=d {
            assert!(close(eval.gradient[k], gradient[k]), "η = {eta}, ∇g[{k}]");
            for l in 0..=d {
                assert!(close(eval.hessian[(k, l)], hessian[(k, l)]), "η = {eta}, ∇²g[{k},{l}]");
            }
        }
        assert!((eval.weights.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        assert!(eval.weights.iter().zip(&q).all(|(p, q)| *q > 0.0 || *p == 0.0));
    }
}

/// A block whose samples all have `q = 0` adds nothing: the same value as
/// the dual on the other samples alone.
#[test]
fn a_block_without_base_weight_adds_nothing() {
    let n = 400;
    let (r, phi) = problem_data(79, n, &rbf26(), 1.0);
    let d = phi.ncols();
    let q: Vec<f64> = (0..n).map(|i| if i < 200 { 0.0 } else { 1.0 / 200.0 }).collect();
    let target: Vec<f64> = (0..d).map(|j| phi.col(j).iter().zip(&q).map(|(f, q)| f * q).sum()).collect();
    let dual = RepsDual::new(r.clone(), phi.clone(), &q, target.clone(), 0.8);
    let half = RepsDual::new(r[200..].to_vec(), phi.subrows(200, 200).to_owned(), &q[200..], target, 0.8);
    let mut x = vec![0.9];
    x.extend((0..d).map(|j| 0.1 * j as f64 - 1.0));
    let (a, b) = (dual.evaluate(&x, 1), half.evaluate(&x, 1));
    assert!((a.value - b.value).abs() <= 1e-12 * (1.0 + b.value.abs()));
    assert!(a.weights[..200].iter().all(|p| *p == 0.0));
    for k in 0..=d {
        assert!((a.gradient[k] - b.gradient[k]).abs() <= 1e-12 * (1.0 + b.gradient[k].abs()));
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(8))]

    /// ∇g and ∇²g against central finite differences on a problem of two
    /// sample blocks.
    #[test]
    fn gradient_and_hessian_match_finite_differences_over_two_blocks(
        index in 0u64..1000,
        eta in 0.3f64..5.0,
        epsilon in 0.05f64..3.0,
    ) {
        let n = 400;
        let (r, phi) = problem_data(index, n, &rbf26(), 1.0);
        let d = phi.ncols();
        let q = vec![1.0 / n as f64; n];
        let target: Vec<f64> = (0..d).map(|j| phi.col(j).iter().zip(&q).map(|(f, q)| f * q).sum()).collect();
        let dual = RepsDual::new(r, phi, &q, target, epsilon);
        prop_assert_eq!(dual::sample_blocks(n, d).len(), 2);
        let mut s = stream(index + 5000);
        let mut x = vec![eta];
        x.extend((0..d).map(|_| 0.3 * s.standard_normal()));
        derivatives_match_finite_differences(&dual, &x)?;
    }
}

/// The reduced features' product gives each entry the bits of the plain
/// sum from zero over every feature in order (a product, then a sum), zero
/// terms included: with a triangular whitener as the Cholesky path makes,
/// a dense one as the eigendecomposition makes, sample counts that do not
/// fill a block, and its tasks on one thread or two.
#[test]
fn the_reduced_features_are_the_plain_sums_bit_for_bit() {
    use crate::core::exec::Sequential;
    let two = crate::run::threads::Threads::new(2);
    let mut s = stream(880);
    for (n, d, r, triangular) in [
        (1, 1, 1, true),
        (7, 3, 2, true),
        (400, 26, 25, true),
        (400, 26, 25, false),
        (333, 9, 6, false),
        (2050, 12, 11, true),
    ] {
        // Entries of both signs and of very different sizes, and zeros.
        let shifted = Mat::from_fn(n, d, |_, _| s.standard_normal() * libm::exp(4.0 * s.standard_normal()));
        let whitener =
            Mat::from_fn(d, r, |j, c| if triangular && j > c + d - r { 0.0 } else { s.standard_normal() });
        let plain = Mat::from_fn(n, r, |i, c| {
            let mut acc = 0.0;
            for j in 0..d {
                acc += shifted[(i, j)] * whitener[(j, c)];
            }
            acc
        });
        for exec in [&Sequential as &dyn Executor, &two] {
            let mut reduced = Mat::zeros(n, r);
            reduce(&shifted, &whitener, &mut reduced, exec);
            for c in 0..r {
                for i in 0..n {
                    assert_eq!(
                        reduced[(i, c)].to_bits(),
                        plain[(i, c)].to_bits(),
                        "{n}×{d}×{r} entry ({i}, {c})"
                    );
                }
            }
        }
    }
}

/// A start at a problem's own solution is the normalised solution: the
/// solver takes at most one step from it and lands where the cold solve
/// did, with full-rank features (the whitener of a Cholesky factor) and
/// with collinear ones (of an eigendecomposition, fewer columns than
/// features).
#[test]
fn a_start_at_the_solution_is_where_the_solver_ends() {
    let (r, phi) = problem_data(31, 420, &rbf26(), 3.0);
    // A copy of column 3 and a constant column: rank 25 of 27 columns.
    let collinear = Mat::from_fn(420, 27, |i, j| match j {
        25 => phi[(i, 3)],
        26 => 0.5,
        _ => phi[(i, j)],
    });
    for (what, features) in [("full rank", phi.as_ref()), ("collinear", collinear.as_ref())] {
        let problem = RepsProblem::builder(&r, features).epsilon(0.8).build().unwrap();
        let cold = newton().solve(&problem).unwrap();
        let start = DualStart::of(&cold).expect("the bound is active");
        let warm = newton().solve_from(&problem, Some(&start), &Sequential).unwrap();
        assert!(warm.iterations <= 1, "{what}: {} steps from the solution", warm.iterations);
        assert!(cold.iterations >= 4, "{what}: the cold solve took {} steps", cold.iterations);
        let werr = max_difference(&warm.weights, &cold.weights);
        assert!(werr <= 1e-9, "{what}: weights differ by {werr}");
        assert!((warm.kl - 0.8).abs() <= 1e-9 && warm.feature_error <= 1e-8, "{what}");
    }
}

/// The next iteration's dual (20 of 400 samples replaced) from the last
/// one's solution needs fewer evaluations than from the cold start, and
/// finds the same solution.
#[test]
fn the_last_solution_starts_the_next_dual_closer() {
    let (r, phi) = problem_data(41, 420, &rbf26(), 1.0);
    let last = RepsProblem::builder(&r[..400], phi.subrows(0, 400)).epsilon(0.8).build().unwrap();
    let next = RepsProblem::builder(&r[20..], phi.subrows(20, 400)).epsilon(0.8).build().unwrap();
    let start = DualStart::of(&newton().solve(&last).unwrap()).unwrap();
    let cold = newton().solve(&next).unwrap();
    let warm = newton().solve_from(&next, Some(&start), &Sequential).unwrap();
    let count = |s: &RepsSolution| s.evaluations.cost + s.evaluations.hessian;
    assert!(
        count(&warm) < count(&cold),
        "{:?} from the last solution, {:?} cold",
        warm.evaluations,
        cold.evaluations
    );
    let werr = max_difference(&warm.weights, &cold.weights);
    assert!(werr <= 1e-9, "weights differ by {werr}");
    // A start of another number of features is ignored.
    let other = DualStart { eta: start.eta, theta: start.theta[1..].to_vec() };
    let ignored = newton().solve_from(&next, Some(&other), &Sequential).unwrap();
    assert_eq!(ignored, cold);
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    /// From any start, however far off (η from 1e-4 to 1e4 times the
    /// returns' scale, θ up to 1e4 times it), the solver meets the
    /// tolerances and finds the cold solve's weights: a start that does
    /// not converge within its steps gives way to the cold start.
    #[test]
    fn any_start_ends_at_the_cold_solution(
        index in 0u64..10_000,
        n in 5usize..120,
        epsilon in 0.05f64..2.0,
        log_eta in -4.0f64..4.0,
        log_theta in -4.0f64..4.0,
        quadratic in proptest::bool::ANY,
    ) {
        let features = if quadratic { FeatureMap::Quadratic } else { FeatureMap::Linear };
        let (r, phi) = problem_data(index, n, &features, 2.0);
        let problem = RepsProblem::builder(&r, phi.as_ref()).epsilon(epsilon).build().unwrap();
        let Ok(cold) = newton().solve(&problem) else { return Ok(()) };
        let mut s = stream(50_000 + index);
        let start = DualStart {
            eta: 2.0 * 10f64.powf(log_eta),
            theta: (0..problem.n_features()).map(|_| 2.0 * 10f64.powf(log_theta) * s.standard_normal()).collect(),
        };
        let warm = newton()
            .solve_from(&problem, Some(&start), &Sequential)
            .map_err(|e| TestCaseError::fail(format!("{e}")))?;
        prop_assert_eq!(warm.kl_bound_active, cold.kl_bound_active);
        prop_assert!(warm.feature_error <= 1e-8 && warm.kl <= epsilon + 1e-8);
        let wmax = cold.weights.iter().copied().fold(0.0, f64::max);
        let werr = max_difference(&warm.weights, &cold.weights);
        prop_assert!(werr <= 1e-6 * wmax, "weights differ by {werr} (max weight {wmax})");
    }
}
