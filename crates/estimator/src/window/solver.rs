//! Levenberg–Marquardt on the sparse normal equations (faer sparse Cholesky), with robust
//! kernels applied by iteratively reweighted least squares (√ρ′ scaling), and a dense
//! Cholesky path for comparison.

use std::collections::HashMap;

use faer::Side;
use faer::linalg::solvers::Solve;
use faer::sparse::linalg::solvers::{Llt, SymbolicLlt};
use faer::sparse::{SparseColMat, Triplet};
use nalgebra::{DMatrix, DVector};

use super::WindowError;
use super::factors::{Factor, FactorKind, Linearization, mul_tn};
use super::values::{Values, VarId, Variable};

/// The window's factor graph: variables and factors (removed factors leave holes).
#[derive(Debug, Default)]
pub struct Graph {
    /// The current estimate.
    pub values: Values,
    factors: Vec<Option<Box<dyn Factor>>>,
    /// The last solve's reduced-system pattern and its symbolic Cholesky factorization, reused
    /// by the next solve when the pattern is the same (a sliding window in steady state).
    pub(super) symbolic_cache: SymbolicCache,
}

/// A sparsity pattern (CSC, lower triangle) and its symbolic Cholesky factorization.
#[derive(Default)]
pub(super) struct SymbolicCache {
    pub(super) col_ptr: Vec<usize>,
    pub(super) row_idx: Vec<usize>,
    pub(super) symbolic: Option<std::sync::Arc<faer::sparse::linalg::cholesky::SymbolicCholesky<usize>>>,
    /// Solves that reused it, and that had to factorize anew.
    pub(super) hits: usize,
    pub(super) misses: usize,
}

impl std::fmt::Debug for SymbolicCache {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SymbolicCache")
            .field("n", &self.col_ptr.len().saturating_sub(1))
            .field("nnz", &self.row_idx.len())
            .field("hits", &self.hits)
            .field("misses", &self.misses)
            .finish()
    }
}

/// Index of a factor in a [`Graph`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct FactorId(pub usize);

impl Graph {
    /// An empty graph.
    pub fn new() -> Self {
        Self::default()
    }
    /// Adds a factor.
    pub fn add(&mut self, f: Box<dyn Factor>) -> FactorId {
        self.factors.push(Some(f));
        FactorId(self.factors.len() - 1)
    }
    /// Removes a factor.
    pub fn remove(&mut self, id: FactorId) -> Option<Box<dyn Factor>> {
        self.factors.get_mut(id.0).and_then(Option::take)
    }
    /// The factor `id`.
    pub fn factor(&self, id: FactorId) -> Option<&dyn Factor> {
        self.factors.get(id.0).and_then(|f| f.as_deref())
    }
    /// All present factors with their ids.
    pub fn factors(&self) -> impl Iterator<Item = (FactorId, &dyn Factor)> + '_ {
        self.factors.iter().enumerate().filter_map(|(i, f)| f.as_deref().map(|f| (FactorId(i), f)))
    }
    /// Number of present factors.
    pub fn num_factors(&self) -> usize {
        self.factors.iter().filter(|f| f.is_some()).count()
    }
    /// Ids of the factors that touch `var`.
    pub fn factors_of(&self, var: VarId) -> Vec<FactorId> {
        self.factors().filter(|(_, f)| f.keys().contains(&var)).map(|(id, _)| id).collect()
    }
    /// ½ Σ ρ(‖r‖²) over all factors (residuals only, no Jacobians).
    pub fn cost(&self) -> Result<f64, WindowError> {
        let mut c = 0.0;
        for (_, f) in self.factors() {
            c += 0.5 * f.kernel().evaluate(f.residual_norm_squared(&self.values)?).0;
        }
        Ok(c)
    }
    /// [`Self::cost`] by full linearizations (the previous implementation, for the baseline).
    fn cost_linearized(&self) -> Result<f64, WindowError> {
        let mut c = 0.0;
        for (_, f) in self.factors() {
            let l = f.linearize(&self.values)?;
            c += 0.5 * f.kernel().evaluate(l.residual.norm_squared()).0;
        }
        Ok(c)
    }
    /// The squared whitened residual norm of each factor of `kind`.
    pub fn chi2_of(&self, kind: FactorKind) -> Result<Vec<(FactorId, f64)>, WindowError> {
        let mut v = Vec::new();
        for (id, f) in self.factors().filter(|(_, f)| f.kind() == kind) {
            v.push((id, f.linearize(&self.values)?.residual.norm_squared()));
        }
        Ok(v)
    }
    pub(super) fn update_factors(&mut self) -> bool {
        let values = &self.values;
        let mut changed = false;
        for f in self.factors.iter_mut().flatten() {
            changed |= f.update(values);
        }
        changed
    }
}

/// How the normal equations are solved.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum LinearSolver {
    /// faer sparse Cholesky (supernodal/simplicial as faer chooses).
    #[default]
    SparseCholesky,
    /// nalgebra dense Cholesky (the baseline).
    DenseCholesky,
}

/// Levenberg–Marquardt settings.
///
/// # Stopping rules
///
/// A solve ends at the first of these, as in Ceres Solver and GTSAM (every cost here is
/// ½ Σ ρ(‖r‖²) over the whitened residuals r, so it is dimensionless, in units of χ²/2):
///
/// - **cost** (Ceres' `function_tolerance`, GTSAM's relative/absolute error tolerances): after an
///   accepted step that lowered the cost by `Δ`, stop when `Δ ≤ relative_tolerance · cost` (the
///   cost after the step) or `Δ ≤ absolute_tolerance`;
/// - **step** (Ceres' `parameter_tolerance`, here absolute): stop when the step's Euclidean norm
///   in the tangent space (rad, m, m/s, 1/m, … mixed) is below `step_tolerance`;
/// - **gradient** (Ceres' `gradient_tolerance`): stop, before factorizing, when the largest entry
///   of the gradient `Jᵀ√ρ′r` (whitened units per tangent unit) is at or below
///   `gradient_tolerance`;
/// - **budget**: `max_iterations` trials (accepted or rejected), or damping λ above 10¹².
///
/// The defaults are Ceres' (relative 10⁻⁶, gradient 10⁻¹⁰, step 10⁻⁸), with an absolute floor of
/// 10⁻¹⁰ for problems whose cost goes to zero (noise-free tests). [`SolverConfig::previous_rule`]
/// gives the tolerances used before (relative 10⁻⁹, absolute 10⁻¹², step 10⁻¹⁰, no gradient
/// check), with which LM practically always ran to `max_iterations`; it is kept as the benchmark
/// baseline.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SolverConfig {
    /// Most iterations (accepted or not).
    pub max_iterations: usize,
    /// Initial damping λ (relative to diag(H)).
    pub initial_lambda: f64,
    /// Stop when an accepted step's cost decrease is at most this fraction of the cost after it
    /// (dimensionless; Ceres' `function_tolerance`, default 10⁻⁶).
    pub relative_tolerance: f64,
    /// Stop when an accepted step's cost decrease is at most this (cost units, χ²/2; default
    /// 10⁻¹⁰).
    pub absolute_tolerance: f64,
    /// Stop when the step norm (tangent units) falls below this (default 10⁻⁸).
    pub step_tolerance: f64,
    /// Stop, before factorizing, when the largest gradient entry ‖Jᵀr‖∞ (whitened units) is at
    /// or below this: the estimate is already a stationary point (a sliding window after a new
    /// keyframe that only an IMU factor joined, at its prediction). Default 10⁻¹⁰; 0 turns the
    /// check off.
    pub gradient_tolerance: f64,
    /// The linear solver.
    pub linear_solver: LinearSolver,
    /// Eliminate the scalar variables that no factor shares (the inverse depths λ) in closed
    /// form (Schur complement), assemble with a pattern built once per solve into preallocated
    /// buffers and evaluate trial steps by residuals only. `false`: the previous full-system
    /// assembly (per-factor `DMatrix` Jacobians summed in a `HashMap`, re-linearizing cost), kept
    /// as the benchmark baseline and as the reference of the tests.
    pub schur_complement: bool,
}

impl Default for SolverConfig {
    fn default() -> Self {
        SolverConfig {
            max_iterations: 50,
            initial_lambda: 1e-4,
            relative_tolerance: 1e-6,
            absolute_tolerance: 1e-10,
            step_tolerance: 1e-8,
            gradient_tolerance: 1e-10,
            linear_solver: LinearSolver::SparseCholesky,
            schur_complement: true,
        }
    }
}

impl SolverConfig {
    /// These settings with the stopping tolerances used before the defaults above (relative
    /// 10⁻⁹, absolute 10⁻¹², step 10⁻¹⁰, gradient check off): the benchmark baseline.
    pub fn previous_rule(self) -> Self {
        SolverConfig {
            relative_tolerance: 1e-9,
            absolute_tolerance: 1e-12,
            step_tolerance: 1e-10,
            gradient_tolerance: 0.0,
            ..self
        }
    }
    /// Checks the settings: at least one iteration, λ₀ ≥ 0 and tolerances finite and ≥ 0.
    pub fn validate(&self) -> Result<(), String> {
        if self.max_iterations == 0 {
            return Err("max_iterations must be at least 1".into());
        }
        for (name, v) in [
            ("initial_lambda", self.initial_lambda),
            ("relative_tolerance", self.relative_tolerance),
            ("absolute_tolerance", self.absolute_tolerance),
            ("step_tolerance", self.step_tolerance),
            ("gradient_tolerance", self.gradient_tolerance),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(format!("{name} {v} must be finite and at least 0"));
            }
        }
        Ok(())
    }
    /// The cost rule: an accepted step lowered the cost by `decrease` to `cost`.
    pub(super) fn cost_converged(&self, decrease: f64, cost: f64) -> bool {
        decrease <= self.relative_tolerance * cost || decrease <= self.absolute_tolerance
    }
    /// The step rule on the step's Euclidean norm.
    pub(super) fn step_converged(&self, step_norm: f64) -> bool {
        step_norm < self.step_tolerance
    }
    /// The gradient rule on the gradient's entries (off when `gradient_tolerance` is 0).
    pub(super) fn gradient_converged(&self, gradient: &[f64]) -> bool {
        self.gradient_tolerance > 0.0 && gradient.iter().all(|g| g.abs() <= self.gradient_tolerance)
    }
}

/// What a solve did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SolveReport {
    /// Cost before.
    pub initial_cost: f64,
    /// Cost after.
    pub final_cost: f64,
    /// Iterations run.
    pub iterations: usize,
    /// Tangent dimension of the system.
    pub dimension: usize,
}

/// Column offsets of the variables that factors touch.
#[derive(Debug, Clone, Default)]
pub struct Ordering {
    /// (variable, offset, dim) in column order.
    pub blocks: Vec<(VarId, usize, usize)>,
    pub(super) index: HashMap<VarId, usize>,
    /// Total dimension.
    pub dim: usize,
}

impl Ordering {
    /// Every variable touched by a factor of `graph`, in id order; `first` variables come first.
    pub fn new(graph: &Graph, first: &[VarId]) -> Result<Self, WindowError> {
        let mut ids: Vec<VarId> = graph.factors().flat_map(|(_, f)| f.keys().iter().copied()).collect();
        ids.sort();
        ids.dedup();
        ids.retain(|id| !first.contains(id));
        let mut o = Ordering::default();
        for id in first.iter().chain(ids.iter()) {
            let v = graph.values.get(*id).ok_or(WindowError::MissingVariable { id: id.0, what: "ordering" })?;
            o.index.insert(*id, o.blocks.len());
            o.blocks.push((*id, o.dim, v.dim()));
            o.dim += v.dim();
        }
        Ok(o)
    }
    /// Offset and dim of `id`.
    pub fn block(&self, id: VarId) -> Option<(usize, usize)> {
        self.index.get(&id).and_then(|&k| self.blocks.get(k)).map(|(_, o, d)| (*o, *d))
    }
}

/// A robustly reweighted linearization: `√ρ′·r`, `√ρ′·J`, and ρ.
fn reweighted(f: &dyn Factor, values: &Values) -> Result<(Linearization, f64), WindowError> {
    let mut l = f.linearize(values)?;
    let (rho, drho) = f.kernel().evaluate(l.residual.norm_squared());
    if drho != 1.0 {
        let s = drho.max(0.0).sqrt();
        l.residual *= s;
        for j in &mut l.jacobians {
            *j *= s;
        }
    }
    Ok((l, rho))
}

/// Accumulates `JᵀJ` and `Jᵀr` of every factor; calls `put(row_offset, col_offset, block)`
/// for each block of the lower block triangle (row offset ≥ column offset) and returns
/// (g, cost).
fn accumulate(
    graph: &Graph,
    ordering: &Ordering,
    mut put: impl FnMut(usize, usize, &DMatrix<f64>),
) -> Result<(DVector<f64>, f64), WindowError> {
    let mut g = DVector::<f64>::zeros(ordering.dim);
    let mut cost = 0.0;
    for (_, f) in graph.factors() {
        let (l, rho) = reweighted(f, &graph.values)?;
        cost += 0.5 * rho;
        let blocks: Vec<Option<(usize, usize)>> = f.keys().iter().map(|k| ordering.block(*k)).collect();
        for (a, ja) in l.jacobians.iter().enumerate() {
            let Some(Some((oa, _))) = blocks.get(a) else { continue };
            let jta_r = mul_tn(ja, &DMatrix::from_column_slice(l.residual.len(), 1, l.residual.as_slice()));
            for (i, v) in jta_r.iter().enumerate() {
                g[*oa + i] += v;
            }
            for (b, jb) in l.jacobians.iter().enumerate() {
                let Some(Some((ob, _))) = blocks.get(b) else { continue };
                if ob > oa {
                    continue;
                }
                put(*oa, *ob, &mul_tn(ja, jb));
            }
        }
    }
    Ok((g, cost))
}

/// The dense normal equations `H δ = −g` of `graph` in `ordering` and the cost.
pub fn normal_equations(graph: &Graph, ordering: &Ordering) -> Result<(DMatrix<f64>, DVector<f64>, f64), WindowError> {
    let n = ordering.dim;
    let mut h = DMatrix::<f64>::zeros(n, n);
    let (g, cost) = accumulate(graph, ordering, |r, c, b| {
        let mut v = h.view_mut((r, c), b.shape());
        v += b;
    })?;
    // Lower block triangle → full: blocks on the diagonal arrive whole.
    for c in 0..n {
        for r in (c + 1)..n {
            h[(c, r)] = h[(r, c)];
        }
    }
    Ok((h, g, cost))
}

/// Solves `(H + λ·diag(H)) δ = −g` once, sparse or dense.
fn damped_step(
    graph: &Graph,
    ordering: &Ordering,
    lambda: f64,
    solver: LinearSolver,
    symbolic: &mut Option<SymbolicLlt<usize>>,
) -> Result<(DVector<f64>, f64), WindowError> {
    let n = ordering.dim;
    // Predicted decrease of the quadratic model: ½(−gᵀδ + λ δᵀDδ).
    let predicted = |delta: &DVector<f64>, g: &DVector<f64>, d: &[f64]| {
        let dd: f64 = delta.iter().zip(d).map(|(x, di)| x * x * lambda * di.clamp(1e-6, 1e32)).sum();
        0.5 * (dd - g.dot(delta))
    };
    match solver {
        LinearSolver::DenseCholesky => {
            let (mut h, g, _) = normal_equations(graph, ordering)?;
            let d: Vec<f64> = (0..n).map(|k| h[(k, k)]).collect();
            for k in 0..n {
                h[(k, k)] += lambda * d[k].clamp(1e-6, 1e32) + 1e-12;
            }
            let chol = h.cholesky().ok_or(WindowError::Singular)?;
            let delta = chol.solve(&(-&g));
            let p = predicted(&delta, &g, &d);
            Ok((delta, p))
        }
        LinearSolver::SparseCholesky => {
            // Sum the blocks first (hundreds of GNSS factors share a few blocks), then emit
            // every entry of the lower triangle, zero or not: the pattern must depend on the
            // graph only so that the symbolic factorization can be reused across iterations.
            let mut blocks: HashMap<(usize, usize), DMatrix<f64>> = HashMap::new();
            let (g, _) = accumulate(graph, ordering, |r, c, b| {
                blocks.entry((r, c)).and_modify(|m| *m += b).or_insert_with(|| b.clone());
            })?;
            let mut keys: Vec<(usize, usize)> = blocks.keys().copied().collect();
            keys.sort_unstable();
            let mut triplets: Vec<Triplet<usize, usize, f64>> = Vec::with_capacity(64 * n);
            let mut diag = vec![0.0; n];
            for (r0, c0) in keys {
                let Some(b) = blocks.get(&(r0, c0)) else { continue };
                for c in 0..b.ncols() {
                    for r in 0..b.nrows() {
                        let (row, col) = (r0 + r, c0 + c);
                        if row == col {
                            diag[row] += b[(r, c)];
                        } else if row > col {
                            triplets.push(Triplet::new(row, col, b[(r, c)]));
                        }
                    }
                }
            }
            for (k, d) in diag.iter().enumerate() {
                triplets.push(Triplet::new(k, k, d + lambda * d.clamp(1e-6, 1e32) + 1e-12));
            }
            let h = SparseColMat::<usize, f64>::try_new_from_triplets(n, n, &triplets)
                .map_err(|_| WindowError::Singular)?;
            let sym = match symbolic {
                Some(s) => s.clone(),
                None => {
                    let s = SymbolicLlt::try_new(h.symbolic(), Side::Lower).map_err(|_| WindowError::Singular)?;
                    *symbolic = Some(s.clone());
                    s
                }
            };
            let llt = Llt::try_new_with_symbolic(sym, h.as_ref(), Side::Lower).map_err(|_| WindowError::Singular)?;
            let mut rhs = faer::Mat::<f64>::from_fn(n, 1, |r, _| -g[r]);
            llt.solve_in_place(rhs.as_mut());
            let delta = DVector::from_fn(n, |r, _| rhs[(r, 0)]);
            let p = predicted(&delta, &g, &diag);
            Ok((delta, p))
        }
    }
}

/// `values ⊞ δ` for the variables in `ordering`.
pub fn retract_all(values: &Values, ordering: &Ordering, delta: &DVector<f64>) -> Result<Values, WindowError> {
    let mut out = values.clone();
    for (id, off, dim) in &ordering.blocks {
        let v = values.get(*id).ok_or(WindowError::MissingVariable { id: id.0, what: "retract" })?;
        let moved: Variable = v.retract(delta.rows(*off, *dim).as_slice());
        out.set(*id, moved);
    }
    Ok(out)
}

/// Levenberg–Marquardt until convergence; the estimate in `graph.values` is updated in place.
pub fn solve(graph: &mut Graph, config: &SolverConfig) -> Result<SolveReport, WindowError> {
    if config.schur_complement {
        return super::schur::solve(graph, config);
    }
    solve_full(graph, config)
}

/// The previous implementation: the full system assembled through a `HashMap`, cost by full
/// linearizations.
fn solve_full(graph: &mut Graph, config: &SolverConfig) -> Result<SolveReport, WindowError> {
    graph.update_factors();
    let ordering = Ordering::new(graph, &[])?;
    let initial_cost = graph.cost_linearized()?;
    let mut cost = initial_cost;
    let mut lambda = config.initial_lambda;
    let mut nu = 2.0;
    // The pattern is fixed during a solve: factor it symbolically once.
    let mut symbolic: Option<SymbolicLlt<usize>> = None;
    let mut iterations = 0;
    while iterations < config.max_iterations {
        iterations += 1;
        let (delta, predicted) = match damped_step(graph, &ordering, lambda, config.linear_solver, &mut symbolic) {
            Ok(s) => s,
            Err(WindowError::Singular) if lambda < 1e8 => {
                lambda = (lambda * 10.0).max(1e-6);
                continue;
            }
            Err(e) => return Err(e),
        };
        if !delta.iter().all(|d| d.is_finite()) {
            lambda = (lambda * 10.0).max(1e-6);
            continue;
        }
        if config.step_converged(delta.norm()) {
            break;
        }
        let trial = retract_all(&graph.values, &ordering, &delta)?;
        let old = std::mem::replace(&mut graph.values, trial);
        let new_cost = graph.cost_linearized()?;
        let actual = cost - new_cost;
        let rho = if predicted > 0.0 { actual / predicted } else { -1.0 };
        if new_cost.is_finite() && actual >= 0.0 && rho > 0.0 {
            // Nielsen's update: shrink λ by up to 3× when the model predicted well.
            lambda *= (1.0f64 / 3.0).max(1.0 - (2.0 * rho - 1.0).powi(3));
            lambda = lambda.max(1e-15);
            nu = 2.0;
            cost = if graph.update_factors() { graph.cost_linearized()? } else { new_cost };
            if config.cost_converged(actual, cost) {
                break;
            }
        } else {
            graph.values = old;
            lambda = (lambda * nu).max(1e-9);
            nu *= 2.0;
            if lambda > 1e12 {
                break;
            }
        }
    }
    Ok(SolveReport { initial_cost, final_cost: cost, iterations, dimension: ordering.dim })
}

/// The covariance of the variables in `ordering` at the current estimate (dense inverse of
/// the undamped normal matrix).
pub fn covariance(graph: &Graph, ordering: &Ordering) -> Result<DMatrix<f64>, WindowError> {
    let (h, _, _) = normal_equations(graph, ordering)?;
    h.cholesky().ok_or(WindowError::Singular).map(|c| c.inverse())
}

#[cfg(test)]
mod stopping_tests {
    use super::*;
    use crate::window::factors::PriorFactor;

    #[test]
    fn stopping_rules_and_validation() {
        let c = SolverConfig::default();
        assert!(c.validate().is_ok());
        // Relative: a decrease of 1e-7 of the cost stops, 1e-5 does not.
        assert!(c.cost_converged(1e-7 * 1000.0, 1000.0));
        assert!(!c.cost_converged(1e-5 * 1000.0, 1000.0));
        // Absolute floor for costs going to zero.
        assert!(c.cost_converged(1e-11, 1e-9));
        assert!(!c.cost_converged(1e-9, 1e-9));
        assert!(c.step_converged(1e-9) && !c.step_converged(1e-7));
        assert!(c.gradient_converged(&[1e-11, -1e-11]) && !c.gradient_converged(&[1e-11, 1e-9]));
        let old = c.previous_rule();
        assert!(!old.gradient_converged(&[0.0]) && !old.cost_converged(1e-7 * 1000.0, 1000.0));
        assert_eq!((old.max_iterations, old.linear_solver), (c.max_iterations, c.linear_solver));
        for bad in [
            SolverConfig { max_iterations: 0, ..c },
            SolverConfig { relative_tolerance: f64::NAN, ..c },
            SolverConfig { step_tolerance: -1.0, ..c },
            SolverConfig { gradient_tolerance: f64::INFINITY, ..c },
        ] {
            assert!(bad.validate().is_err(), "{bad:?}");
        }
    }

    /// A linear least-squares problem is solved by the first Gauss–Newton step: the default rules
    /// stop right after it, at the previous rule's estimate.
    #[test]
    fn default_rules_stop_a_solved_problem_early_at_the_same_estimate() {
        let build = || {
            let mut g = Graph::new();
            let ids: Vec<VarId> = (0..4).map(|_| g.values.insert(Variable::Scalar(0.0))).collect();
            for (k, id) in ids.iter().enumerate() {
                g.add(Box::new(PriorFactor::new(*id, Variable::Scalar(k as f64 + 0.5), &[0.1]).unwrap()));
                g.add(Box::new(PriorFactor::new(*id, Variable::Scalar(k as f64 - 0.5), &[0.2]).unwrap()));
            }
            (g, ids)
        };
        let (mut a, ids) = build();
        let (mut b, _) = build();
        let new = solve(&mut a, &SolverConfig::default()).unwrap();
        let old = solve(&mut b, &SolverConfig::default().previous_rule()).unwrap();
        assert!(new.iterations < old.iterations, "{new:?} vs {old:?}");
        assert!(new.iterations <= 3, "{new:?}");
        assert!((new.final_cost - old.final_cost).abs() <= 1e-9 * old.final_cost, "{new:?} vs {old:?}");
        for id in ids {
            let (x, y) = (a.values.get(id).unwrap(), b.values.get(id).unwrap());
            assert!(x.local(y).unwrap().norm() < 1e-6, "{x:?} vs {y:?}");
        }
    }
}
