//! Marginalization (Eq. 2): the factors touching the variables to remove are linearized, the
//! removed block is eliminated by a Schur complement, and what remains on the kept variables
//! becomes one [`MarginalFactor`] `r_p + J_p·(χ ⊟ χ_lin)` whose Jacobian stays at the first
//! estimate χ_lin.

use nalgebra::{DMatrix, DVector};

use super::WindowError;
use super::factors::{Factor, MarginalFactor};
use super::solver::{FactorId, Graph, Ordering, normal_equations};
use super::values::VarId;

/// Eigenvalues below this fraction of the largest are treated as zero (unobservable directions
/// of the prior, e.g. the global yaw of an IMU-only window).
const EIGEN_FLOOR: f64 = 1e-12;

/// Symmetric pseudo-inverse by eigen-decomposition.
fn pseudo_inverse(m: &DMatrix<f64>) -> DMatrix<f64> {
    let eig = m.clone().symmetric_eigen();
    let max = eig.eigenvalues.iter().fold(0.0f64, |a, b| a.max(b.abs()));
    let inv = eig.eigenvalues.map(|l| if l > EIGEN_FLOOR * max && l > 0.0 { 1.0 / l } else { 0.0 });
    &eig.eigenvectors * DMatrix::from_diagonal(&inv) * eig.eigenvectors.transpose()
}

/// Marginalizes `vars` out of `graph`: removes them and every factor that touches them, and adds
/// the marginal prior on the variables those factors also touched. Returns the new factor (none
/// when nothing else was connected).
pub fn marginalize(graph: &mut Graph, vars: &[VarId]) -> Result<Option<FactorId>, WindowError> {
    let touching: Vec<FactorId> =
        graph.factors().filter(|(_, f)| f.keys().iter().any(|k| vars.contains(k))).map(|(id, _)| id).collect();
    let mut local = Graph::new();
    local.values = graph.values.clone();
    for id in &touching {
        if let Some(f) = graph.remove(*id) {
            local.add(f);
        }
    }
    let present: Vec<VarId> = vars.iter().copied().filter(|v| graph.values.get(*v).is_some()).collect();
    let ordering = Ordering::new(&local, &present)?;
    let m: usize = present.iter().filter_map(|v| ordering.block(*v)).map(|(_, d)| d).sum();
    for v in vars {
        graph.values.remove(*v);
    }
    let n = ordering.dim;
    if n == m {
        return Ok(None);
    }
    let (h, g, _) = normal_equations(&local, &ordering)?;
    let k = n - m;
    let hmm = h.view((0, 0), (m, m)).into_owned();
    let hkm = h.view((m, 0), (k, m)).into_owned();
    let hkk = h.view((m, m), (k, k)).into_owned();
    let hmm_inv = pseudo_inverse(&hmm);
    let h_star = &hkk - &hkm * &hmm_inv * hkm.transpose();
    let g_star = g.rows(m, k) - &hkm * &hmm_inv * g.rows(0, m);
    let h_star = (&h_star + h_star.transpose()) * 0.5;
    let eig = h_star.symmetric_eigen();
    let max = eig.eigenvalues.iter().fold(0.0f64, |a, b| a.max(b.abs()));
    let keep: Vec<usize> = (0..k).filter(|&i| eig.eigenvalues[i] > EIGEN_FLOOR * max).collect();
    let mut jac = DMatrix::<f64>::zeros(keep.len(), k);
    let mut r0 = DVector::<f64>::zeros(keep.len());
    for (row, &i) in keep.iter().enumerate() {
        let l = eig.eigenvalues[i];
        let v = eig.eigenvectors.column(i);
        jac.row_mut(row).copy_from(&(v.transpose() * l.sqrt()));
        r0[row] = v.dot(&g_star) / l.sqrt();
    }
    let kept: Vec<VarId> = ordering.blocks.iter().skip(present.len()).map(|(id, _, _)| *id).collect();
    let lin = kept
        .iter()
        .map(|id| graph.values.get(*id).copied().ok_or(WindowError::MissingVariable { id: id.0, what: "kept" }))
        .collect::<Result<Vec<_>, _>>()?;
    let factor = MarginalFactor::new(kept, lin, jac, r0)?;
    Ok(Some(graph.add(Box::new(factor) as Box<dyn Factor>)))
}
