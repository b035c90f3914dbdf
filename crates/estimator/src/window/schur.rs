//! Levenberg–Marquardt with the scalar variables no two factors share (the landmarks' inverse
//! depths λ) eliminated in closed form.
//!
//! Ordering: the reduced variables r (keyframe states, biases, clocks, yaw, extrinsic, …) first,
//! the eliminated scalars e after. Each `H_ee` is 1×1 (no factor touches two eliminated
//! variables, by construction of the set), so the damped system
//!
//! ```text
//! [H_rr  H_re] [δr]   [g_r]
//! [H_er  D_e ] [δe] = −[g_e]
//! ```
//!
//! reduces to `(H_rr − H_re D_e⁻¹ H_er) δr = −(g_r − H_re D_e⁻¹ g_e)` and
//! `δe = −D_e⁻¹ (g_e + H_er δr)` — the same step as the full system up to rounding.
//!
//! Everything that depends on the graph only (the ordering, which factor slot goes where, the
//! `H_re` segments, the sparsity pattern of the reduced matrix, where each factor block and each
//! Schur update lands in it, and faer's symbolic Cholesky, kept across solves while the pattern
//! stays) is built once per solve; each iteration fills preallocated buffers from
//! [`Factor::normal_into`] (per-factor `JᵀJ`, `Jᵀr`) and factorizes into a reused buffer.

// The block loops index several buffers at computed offsets at once.
#![allow(clippy::needless_range_loop)]

use std::collections::{BTreeSet, HashMap, HashSet};

use std::sync::Arc;

use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::cholesky::llt::factor::LltRegularization;
use faer::sparse::SparseColMat;
use faer::sparse::linalg::SupernodalThreshold;
use faer::sparse::linalg::cholesky::{
    CholeskySymbolicParams, SymbolicCholesky, SymmetricOrdering, factorize_symbolic_cholesky,
};
use faer::{Conj, Par, Side};
use nalgebra::{DMatrix, DVector};

use super::WindowError;
use super::factors::Factor;
use super::solver::{Graph, LinearSolver, Ordering, SolveReport, SolverConfig, SymbolicCache, retract_all};
use super::values::{VarId, Variable};

/// Where a factor's key goes.
#[derive(Debug, Clone, Copy)]
enum Slot {
    /// A reduced variable at (offset, dim).
    Reduced(usize, usize),
    /// Eliminated scalar number `k`.
    Eliminated(usize),
}

/// One key of one factor: its slot, the column of its block in the factor's Jacobian buffer,
/// and (for reduced keys of factors that touch an eliminated variable) where its `H_re`
/// segment starts in [`Structure::hre`].
#[derive(Debug, Clone, Copy)]
struct KeySlot {
    slot: Slot,
    column: usize,
    hre_at: usize,
}

/// The graph-dependent part, built once per solve.
struct Structure {
    ordering: Ordering,
    /// Dimension of the reduced system.
    n_r: usize,
    /// Number of eliminated scalars.
    n_e: usize,
    /// Per factor: its key slots (`slots[slot_start[f]..slot_start[f + 1]]`), its residual dim.
    slot_start: Vec<usize>,
    slots: Vec<KeySlot>,
    dims: Vec<usize>,
    /// Per eliminated scalar: its `H_re` segments (offset, dim, position in `hre`).
    seg_start: Vec<usize>,
    segments: Vec<(usize, usize, usize)>,
    hre_len: usize,
    /// Largest residual dim and Jacobian buffer length over the factors.
    max_dim: usize,
    max_jac: usize,
    max_width: usize,
    /// The reduced matrix's lower-triangle pattern (CSC, rows sorted within each column) and
    /// the position of each diagonal entry in it.
    col_ptr: Vec<usize>,
    row_idx: Vec<usize>,
    diag_pos: Vec<usize>,
    /// Per factor (`pair_pos[pair_start[f]..pair_start[f + 1]]`): for each pair of its reduced
    /// keys (a, b) with b's offset ≤ a's, in key order, and each column of b, the CSC position
    /// where that column of the block starts.
    pair_start: Vec<usize>,
    pair_pos: Vec<usize>,
    /// Per eliminated scalar (`schur_pos[schur_start[e]..schur_start[e + 1]]`): for each pair
    /// of its `H_re` segments (a, b) with b's offset ≤ a's, in segment order, and each column of
    /// b, the CSC position where that column of the block starts (so that the Schur update
    /// writes contiguous runs without searching the pattern).
    schur_start: Vec<usize>,
    schur_pos: Vec<usize>,
}

fn missing(id: VarId) -> WindowError {
    WindowError::MissingVariable { id: id.0, what: "ordering" }
}

impl Structure {
    fn new(graph: &Graph, factors: &[&dyn Factor]) -> Result<Self, WindowError> {
        // Which factors touch each variable.
        let mut touching: HashMap<VarId, Vec<usize>> = HashMap::new();
        for (f, factor) in factors.iter().enumerate() {
            for k in factor.keys() {
                touching.entry(*k).or_default().push(f);
            }
        }
        // Eliminate scalars greedily, fewest factors first, so that no factor touches two.
        let mut candidates: Vec<(usize, VarId)> = touching
            .iter()
            .filter(|(id, _)| matches!(graph.values.get(**id), Some(Variable::Scalar(_))))
            .map(|(id, fs)| (fs.len(), *id))
            .collect();
        candidates.sort_unstable();
        let mut eliminated: Vec<VarId> = Vec::new();
        let mut chosen: HashSet<VarId> = HashSet::new();
        for (_, id) in candidates {
            let fs = touching.get(&id).map(Vec::as_slice).unwrap_or(&[]);
            let free = fs.iter().all(|&f| factors[f].keys().iter().all(|k| *k == id || !chosen.contains(k)));
            if free {
                chosen.insert(id);
                eliminated.push(id);
            }
        }
        eliminated.sort_unstable();
        let mut reduced: Vec<VarId> = touching.keys().copied().filter(|id| !chosen.contains(id)).collect();
        reduced.sort_unstable();
        let mut ordering = Ordering::default();
        for id in reduced.iter().chain(eliminated.iter()) {
            let dim = graph.values.get(*id).ok_or_else(|| missing(*id))?.dim();
            ordering.index.insert(*id, ordering.blocks.len());
            ordering.blocks.push((*id, ordering.dim, dim));
            ordering.dim += dim;
        }
        let n_e = eliminated.len();
        let n_r = ordering.dim - n_e;
        // Factor slots.
        let mut slot_start = Vec::with_capacity(factors.len() + 1);
        let mut slots = Vec::new();
        let mut dims = Vec::with_capacity(factors.len());
        let (mut max_dim, mut max_jac, mut max_width) = (0, 0, 0);
        let mut segs_of: Vec<BTreeSet<(usize, usize)>> = vec![BTreeSet::new(); n_e];
        for factor in factors {
            slot_start.push(slots.len());
            let m = factor.dim();
            let mut column = 0;
            let first = slots.len();
            for k in factor.keys() {
                let (off, dim) = ordering.block(*k).ok_or_else(|| missing(*k))?;
                let slot = if off >= n_r { Slot::Eliminated(off - n_r) } else { Slot::Reduced(off, dim) };
                slots.push(KeySlot { slot, column, hre_at: usize::MAX });
                column += dim;
            }
            for a in first..slots.len() {
                if let Slot::Eliminated(e) = slots[a].slot {
                    for b in &slots[first..] {
                        if let Slot::Reduced(off, dim) = b.slot {
                            segs_of[e].insert((off, dim));
                        }
                    }
                }
            }
            dims.push(m);
            max_dim = max_dim.max(m);
            max_jac = max_jac.max(m * column);
            max_width = max_width.max(column);
        }
        slot_start.push(slots.len());
        let mut seg_start = Vec::with_capacity(n_e + 1);
        let mut segments = Vec::new();
        let mut hre_len = 0;
        for segs in &segs_of {
            seg_start.push(segments.len());
            for (off, dim) in segs {
                segments.push((*off, *dim, hre_len));
                hre_len += dim;
            }
        }
        seg_start.push(segments.len());
        // Where each reduced slot's H_re segment lies (a factor touches at most one eliminated).
        for f in 0..factors.len() {
            let range = slot_start[f]..slot_start[f + 1];
            let e = slots[range.clone()].iter().find_map(|s| match s.slot {
                Slot::Eliminated(e) => Some(e),
                Slot::Reduced(..) => None,
            });
            let Some(e) = e else { continue };
            let segs = &segments[seg_start[e]..seg_start[e + 1]];
            for s in &mut slots[range] {
                if let Slot::Reduced(off, _) = s.slot {
                    s.hre_at = segs.iter().find(|(o, _, _)| *o == off).map_or(usize::MAX, |(_, _, p)| *p);
                }
            }
        }
        let mut st = Structure {
            ordering,
            n_r,
            n_e,
            slot_start,
            slots,
            dims,
            seg_start,
            segments,
            hre_len,
            max_dim,
            max_jac,
            max_width,
            col_ptr: Vec::new(),
            row_idx: Vec::new(),
            diag_pos: Vec::new(),
            pair_start: Vec::new(),
            pair_pos: Vec::new(),
            schur_start: Vec::new(),
            schur_pos: Vec::new(),
        };
        st.build_pattern();
        let mut pair_start = Vec::with_capacity(st.dims.len() + 1);
        let mut pair_pos = Vec::new();
        for f in 0..st.dims.len() {
            pair_start.push(pair_pos.len());
            let ks = &st.slots[st.slot_start[f]..st.slot_start[f + 1]];
            for a in ks {
                let Slot::Reduced(oa, _) = a.slot else { continue };
                for b in ks {
                    let Slot::Reduced(ob, db) = b.slot else { continue };
                    if ob > oa {
                        continue;
                    }
                    for jj in 0..db {
                        let i0 = if oa == ob { jj } else { 0 };
                        pair_pos.push(st.pos(oa + i0, ob + jj));
                    }
                }
            }
        }
        pair_start.push(pair_pos.len());
        st.pair_start = pair_start;
        st.pair_pos = pair_pos;
        let mut schur_start = Vec::with_capacity(st.n_e + 1);
        let mut schur_pos = Vec::new();
        for e in 0..st.n_e {
            schur_start.push(schur_pos.len());
            let segs = &st.segments[st.seg_start[e]..st.seg_start[e + 1]];
            for &(oa, _, _) in segs {
                for &(ob, db, _) in segs {
                    if ob > oa {
                        continue;
                    }
                    for jj in 0..db {
                        let i0 = if oa == ob { jj } else { 0 };
                        schur_pos.push(st.pos(oa + i0, ob + jj));
                    }
                }
            }
        }
        schur_start.push(schur_pos.len());
        st.schur_start = schur_start;
        st.schur_pos = schur_pos;
        Ok(st)
    }

    /// Position in the CSC values of entry (`row`, `col`), `row ≥ col`, which the pattern holds.
    fn pos(&self, row: usize, col: usize) -> usize {
        let (a, b) = (self.col_ptr[col], self.col_ptr[col + 1]);
        a + self.row_idx[a..b].partition_point(|&r| r < row)
    }

    /// The lower-triangle sparsity pattern of the reduced matrix (blocks that share a factor
    /// or an eliminated variable, and the whole diagonal), as sorted CSC.
    fn build_pattern(&mut self) {
        // Per reduced block column: the row blocks below (or at) it.
        let mut below: Vec<(usize, usize, usize)> = Vec::new();
        let reduced = |s: &KeySlot| match s.slot {
            Slot::Reduced(o, d) => Some((o, d)),
            Slot::Eliminated(_) => None,
        };
        let mut add = |(oa, da): (usize, usize), (ob, _): (usize, usize)| {
            if oa >= ob {
                below.push((ob, oa, da));
            }
        };
        for f in 0..self.dims.len() {
            let ks = &self.slots[self.slot_start[f]..self.slot_start[f + 1]];
            for a in ks.iter().filter_map(reduced) {
                for b in ks.iter().filter_map(reduced) {
                    add(a, b);
                }
            }
        }
        for e in 0..self.n_e {
            let segs = &self.segments[self.seg_start[e]..self.seg_start[e + 1]];
            for a in segs {
                for b in segs {
                    add((a.0, a.1), (b.0, b.1));
                }
            }
        }
        // Every reduced block's diagonal block (a variable no reduced pair touches still gets
        // its diagonal entries).
        for (_, off, dim) in &self.ordering.blocks {
            if *off < self.n_r {
                below.push((*off, *off, *dim));
            }
        }
        below.sort_unstable();
        below.dedup();
        // Block columns in order; within one, row blocks in order.
        let mut col_ptr = Vec::with_capacity(self.n_r + 1);
        let mut row_idx = Vec::new();
        let mut diag_pos = vec![0; self.n_r];
        let mut by_col: Vec<Vec<(usize, usize)>> = vec![Vec::new(); self.n_r];
        for (ob, oa, da) in below {
            if ob < self.n_r {
                by_col[ob].push((oa, da));
            }
        }
        let dim_at: HashMap<usize, usize> =
            self.ordering.blocks.iter().filter(|(_, o, _)| *o < self.n_r).map(|(_, o, d)| (*o, *d)).collect();
        let mut c = 0;
        while c < self.n_r {
            let db = dim_at.get(&c).copied().unwrap_or(1);
            for jj in 0..db {
                col_ptr.push(row_idx.len());
                for &(oa, da) in &by_col[c] {
                    for i in 0..da {
                        let r = oa + i;
                        if r >= c + jj {
                            if r == c + jj {
                                diag_pos[r] = row_idx.len();
                            }
                            row_idx.push(r);
                        }
                    }
                }
            }
            c += db;
        }
        col_ptr.push(row_idx.len());
        self.col_ptr = col_ptr;
        self.row_idx = row_idx;
        self.diag_pos = diag_pos;
    }

    /// The pattern as a zero-valued faer matrix.
    fn pattern(&self) -> Result<SparseColMat<usize, f64>, WindowError> {
        let symbolic = faer::sparse::SymbolicSparseColMat::new_checked(
            self.n_r,
            self.n_r,
            self.col_ptr.clone(),
            None,
            self.row_idx.clone(),
        );
        Ok(SparseColMat::new(symbolic, vec![0.0; self.row_idx.len()]))
    }
}

/// The preallocated numeric buffers.
struct Buffers {
    /// Reduced matrix: the values of the lower-triangle CSC pattern of [`Structure`].
    h: Vec<f64>,
    /// The damped, Schur-complemented copy of `h` that is factorized.
    s: Vec<f64>,
    g: DVector<f64>,
    /// Eliminated diagonal, gradient, and `H_re` segments.
    d_e: Vec<f64>,
    hre: Vec<f64>,
    residual: Vec<f64>,
    jacobian: Vec<f64>,
    /// The factor being assembled: its JᵀJ (column-major) and Jᵀr.
    local_h: Vec<f64>,
    local_g: Vec<f64>,
}

/// The robustly reweighted normal equations at the current estimate: fills `buf` (undamped)
/// and returns nothing else; the cost of the point is known to the caller.
fn assemble(graph: &Graph, factors: &[&dyn Factor], st: &Structure, buf: &mut Buffers) -> Result<(), WindowError> {
    let n_r = st.n_r;
    buf.h.fill(0.0);
    let h = buf.h.as_mut_slice();
    buf.g.fill(0.0);
    buf.d_e.fill(0.0);
    buf.hre.fill(0.0);
    let g = buf.g.as_mut_slice();
    for (f, factor) in factors.iter().enumerate() {
        let ks = &st.slots[st.slot_start[f]..st.slot_start[f + 1]];
        let width = ks.last().map_or(0, |k| k.column + slot_dim(k.slot));
        let s2 = factor.normal_into(
            &graph.values,
            width,
            (&mut buf.residual, &mut buf.jacobian),
            &mut buf.local_h,
            &mut buf.local_g,
        )?;
        let (_, drho) = factor.kernel().evaluate(s2);
        if drho != 1.0 {
            // (√ρ′J)ᵀ(√ρ′J) = ρ′JᵀJ, (√ρ′J)ᵀ(√ρ′r) = ρ′Jᵀr.
            let w = drho.max(0.0);
            buf.local_h[..width * width].iter_mut().for_each(|x| *x *= w);
            buf.local_g[..width].iter_mut().for_each(|x| *x *= w);
        }
        let (hl, gl) = (&buf.local_h[..width * width], &buf.local_g[..width]);
        let hl_at = |row: usize, col: usize| hl[col * width + row];
        let mut pairs = st.pair_pos[st.pair_start[f]..st.pair_start[f + 1]].iter();
        for a in ks {
            match a.slot {
                Slot::Reduced(oa, da) => {
                    for i in 0..da {
                        g[oa + i] += gl[a.column + i];
                    }
                    for b in ks {
                        match b.slot {
                            Slot::Reduced(ob, db) if ob <= oa => {
                                for jj in 0..db {
                                    let i0 = if oa == ob { jj } else { 0 };
                                    let Some(&k0) = pairs.next() else { return Err(WindowError::Singular) };
                                    let c = b.column + jj;
                                    // An all-zero Jacobian column (zero on the diagonal of JᵀJ)
                                    // adds nothing.
                                    if hl_at(c, c) == 0.0 {
                                        continue;
                                    }
                                    for (dst, i) in h[k0..k0 + da - i0].iter_mut().zip(i0..da) {
                                        *dst += hl_at(a.column + i, c);
                                    }
                                }
                            }
                            Slot::Eliminated(_) if a.hre_at != usize::MAX => {
                                for i in 0..da {
                                    buf.hre[a.hre_at + i] += hl_at(a.column + i, b.column);
                                }
                            }
                            _ => {}
                        }
                    }
                }
                Slot::Eliminated(e) => {
                    g[n_r + e] += gl[a.column];
                    buf.d_e[e] += hl_at(a.column, a.column);
                }
            }
        }
    }
    Ok(())
}

fn slot_dim(s: Slot) -> usize {
    match s {
        Slot::Reduced(_, d) => d,
        Slot::Eliminated(_) => 1,
    }
}

/// The reduced solver: dense (nalgebra) or sparse with the symbolic factorization reused (one
/// per solve, so the size difference of the variants does not matter).
#[allow(clippy::large_enum_variant)]
enum Reduced {
    Dense,
    Sparse {
        matrix: SparseColMat<usize, f64>,
        symbolic: Arc<SymbolicCholesky<usize>>,
        /// The factor's values and the factorization's and solve's workspace, reused by every
        /// iteration of the solve.
        l_values: Vec<f64>,
        work: MemBuffer,
        x: faer::Mat<f64>,
    },
}

/// Solves the damped system with the eliminated scalars Schur-complemented; returns δ in the
/// structure's ordering and the predicted decrease of the quadratic model.
fn damped_step(
    st: &Structure,
    buf: &mut Buffers,
    lambda: f64,
    solver: &mut Reduced,
) -> Result<(DVector<f64>, f64), WindowError> {
    let (n_r, n_e) = (st.n_r, st.n_e);
    let damp = |d: f64| d + lambda * d.clamp(1e-6, 1e32) + 1e-12;
    buf.s.copy_from_slice(&buf.h);
    let mut rhs = DVector::from_fn(n_r, |i, _| -buf.g[i]);
    for k in 0..n_r {
        let p = st.diag_pos[k];
        buf.s[p] = damp(buf.h[p]);
    }
    let de: Vec<f64> = buf.d_e.iter().map(|d| damp(*d)).collect();
    {
        let sv = buf.s.as_mut_slice();
        for e in 0..n_e {
            let inv = 1.0 / de[e];
            if !inv.is_finite() {
                return Err(WindowError::Singular);
            }
            let ge = buf.g[n_r + e];
            let segs = &st.segments[st.seg_start[e]..st.seg_start[e + 1]];
            let mut at = st.schur_pos[st.schur_start[e]..st.schur_start[e + 1]].iter();
            for &(oa, da, pa) in segs {
                let ha = &buf.hre[pa..pa + da];
                for i in 0..da {
                    rhs[oa + i] += ha[i] * inv * ge;
                }
                for &(ob, db, pb) in segs {
                    if ob > oa {
                        continue;
                    }
                    let hb = &buf.hre[pb..pb + db];
                    for jj in 0..db {
                        let Some(&k0) = at.next() else { return Err(WindowError::Singular) };
                        // A column the landmark does not touch (a reprojection does not
                        // depend on velocity) adds nothing.
                        if hb[jj] == 0.0 {
                            continue;
                        }
                        let w = hb[jj] * inv;
                        let i0 = if oa == ob { jj } else { 0 };
                        for (dst, x) in sv[k0..k0 + da - i0].iter_mut().zip(&ha[i0..]) {
                            *dst -= x * w;
                        }
                    }
                }
            }
        }
    }
    let delta_r: DVector<f64> = match solver {
        Reduced::Dense => {
            let mut s = DMatrix::<f64>::zeros(n_r, n_r);
            for c in 0..n_r {
                for k in st.col_ptr[c]..st.col_ptr[c + 1] {
                    let r = st.row_idx[k];
                    s[(r, c)] = buf.s[k];
                    s[(c, r)] = buf.s[k];
                }
            }
            s.cholesky().ok_or(WindowError::Singular)?.solve(&rhs)
        }
        Reduced::Sparse { matrix, symbolic, l_values, work, x } => {
            matrix.val_mut().copy_from_slice(&buf.s);
            let stack = MemStack::new(work);
            let llt = symbolic
                .factorize_numeric_llt(
                    l_values,
                    matrix.as_ref(),
                    Side::Lower,
                    LltRegularization::default(),
                    Par::Seq,
                    stack,
                    Default::default(),
                )
                .map_err(|_| WindowError::Singular)?;
            for r in 0..n_r {
                x[(r, 0)] = rhs[r];
            }
            llt.solve_in_place_with_conj(Conj::No, x.as_mut(), Par::Seq, MemStack::new(work));
            DVector::from_fn(n_r, |r, _| x[(r, 0)])
        }
    };
    // Back-substitution: δe = −(g_e + H_er δr) / D_e.
    let mut delta = DVector::<f64>::zeros(n_r + n_e);
    delta.rows_mut(0, n_r).copy_from(&delta_r);
    for e in 0..n_e {
        let mut acc = buf.g[n_r + e];
        for &(oa, da, pa) in &st.segments[st.seg_start[e]..st.seg_start[e + 1]] {
            for i in 0..da {
                acc += buf.hre[pa + i] * delta_r[oa + i];
            }
        }
        delta[n_r + e] = -acc / de[e];
    }
    // Predicted decrease of the quadratic model: ½(−gᵀδ + λ δᵀDδ), D the undamped diagonal.
    let mut dd = 0.0;
    for k in 0..n_r {
        dd += delta[k] * delta[k] * lambda * buf.h[st.diag_pos[k]].clamp(1e-6, 1e32);
    }
    for e in 0..n_e {
        dd += delta[n_r + e] * delta[n_r + e] * lambda * buf.d_e[e].clamp(1e-6, 1e32);
    }
    let predicted = 0.5 * (dd - buf.g.dot(&delta));
    Ok((delta, predicted))
}

/// One damped step of the reduced system at the current estimate (for the tests: equal to the
/// full system's step). Returns the ordering and δ in it.
#[cfg(test)]
pub fn step(graph: &Graph, lambda: f64, linear_solver: LinearSolver) -> Result<(Ordering, DVector<f64>), WindowError> {
    let factors: Vec<&dyn Factor> = graph.factors().map(|(_, f)| f).collect();
    let st = Structure::new(graph, &factors)?;
    let mut buf = buffers(&st);
    let mut reduced = reduced_solver(&st, linear_solver, &mut SymbolicCache::default())?;
    assemble(graph, &factors, &st, &mut buf)?;
    let (delta, _) = damped_step(&st, &mut buf, lambda, &mut reduced)?;
    Ok((st.ordering, delta))
}

fn buffers(st: &Structure) -> Buffers {
    Buffers {
        h: vec![0.0; st.row_idx.len()],
        s: vec![0.0; st.row_idx.len()],
        g: DVector::zeros(st.n_r + st.n_e),
        d_e: vec![0.0; st.n_e],
        hre: vec![0.0; st.hre_len],
        residual: vec![0.0; st.max_dim],
        jacobian: vec![0.0; st.max_jac],
        local_h: vec![0.0; st.max_width * st.max_width],
        local_g: vec![0.0; st.max_width],
    }
}

fn reduced_solver(
    st: &Structure,
    linear_solver: LinearSolver,
    cache: &mut SymbolicCache,
) -> Result<Reduced, WindowError> {
    Ok(match linear_solver {
        LinearSolver::DenseCholesky => Reduced::Dense,
        LinearSolver::SparseCholesky => {
            let matrix = st.pattern()?;
            let symbolic = match &cache.symbolic {
                Some(s) if cache.col_ptr == st.col_ptr && cache.row_idx == st.row_idx => {
                    cache.hits += 1;
                    Arc::clone(s)
                }
                _ => {
                    // The reduced matrix of a visual window is nearly dense once the landmarks
                    // are eliminated: there the supernodal (blocked) factorization is the faster
                    // one (faer's heuristic picks the simplicial one at this size); a banded
                    // IMU/GNSS window keeps faer's choice.
                    let n = st.n_r as f64;
                    let dense = st.row_idx.len() as f64 > 0.25 * n * (n + 1.0) / 2.0;
                    let params = CholeskySymbolicParams {
                        supernodal_flop_ratio_threshold: if dense {
                            SupernodalThreshold::FORCE_SUPERNODAL
                        } else {
                            SupernodalThreshold::AUTO
                        },
                        ..Default::default()
                    };
                    let s = factorize_symbolic_cholesky(matrix.symbolic(), Side::Lower, SymmetricOrdering::Amd, params)
                        .map_err(|_| WindowError::Singular)?;
                    let s = Arc::new(s);
                    cache.col_ptr.clone_from(&st.col_ptr);
                    cache.row_idx.clone_from(&st.row_idx);
                    cache.symbolic = Some(Arc::clone(&s));
                    cache.misses += 1;
                    s
                }
            };
            let req = faer::dyn_stack::StackReq::any_of(&[
                symbolic.factorize_numeric_llt_scratch::<f64>(Par::Seq, Default::default()),
                symbolic.solve_in_place_scratch::<f64>(1, Par::Seq),
            ]);
            let work = MemBuffer::try_new(req).map_err(|_| WindowError::Singular)?;
            let l_values = vec![0.0; symbolic.len_val()];
            let x = faer::Mat::<f64>::zeros(st.n_r, 1);
            Reduced::Sparse { matrix, symbolic, l_values, work, x }
        }
    })
}

/// Levenberg–Marquardt with the Schur complement (see the module doc); same acceptance and
/// damping rules as the full-system solver.
pub fn solve(graph: &mut Graph, config: &SolverConfig) -> Result<SolveReport, WindowError> {
    graph.update_factors();
    let st = {
        let factors: Vec<&dyn Factor> = graph.factors().map(|(_, f)| f).collect();
        Structure::new(graph, &factors)?
    };
    let mut buf = buffers(&st);
    let mut reduced = reduced_solver(&st, config.linear_solver, &mut graph.symbolic_cache)?;
    let initial_cost = graph.cost()?;
    let mut cost = initial_cost;
    let mut lambda = config.initial_lambda;
    let mut nu = 2.0;
    let mut iterations = 0;
    // The system only changes after an accepted step (or a factor update).
    let mut stale = true;
    while iterations < config.max_iterations {
        iterations += 1;
        if stale {
            let factors: Vec<&dyn Factor> = graph.factors().map(|(_, f)| f).collect();
            assemble(graph, &factors, &st, &mut buf)?;
            stale = false;
            if config.gradient_converged(buf.g.as_slice()) {
                break;
            }
        }
        let (delta, predicted) = match damped_step(&st, &mut buf, lambda, &mut reduced) {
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
        let trial = retract_all(&graph.values, &st.ordering, &delta)?;
        let old = std::mem::replace(&mut graph.values, trial);
        let new_cost = graph.cost()?;
        let actual = cost - new_cost;
        let rho = if predicted > 0.0 { actual / predicted } else { -1.0 };
        if new_cost.is_finite() && actual >= 0.0 && rho > 0.0 {
            lambda *= (1.0f64 / 3.0).max(1.0 - (2.0 * rho - 1.0).powi(3));
            lambda = lambda.max(1e-15);
            nu = 2.0;
            cost = if graph.update_factors() { graph.cost()? } else { new_cost };
            stale = true;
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
    Ok(SolveReport { initial_cost, final_cost: cost, iterations, dimension: st.ordering.dim })
}
