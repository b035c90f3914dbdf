//! The sliding-window solve with visual factors: chiro-sim's flight, 10 keyframes 0.3 s apart
//! with the simulator's noisy 200 Hz IMU between them, synthetic landmarks (20 new per keyframe,
//! 2–8 m in front of the camera) seen with 1 px noise, inverse-depth reprojection factors.
//! Arms: the steady state (a new keyframe and its features added to a window solved up to the
//! previous keyframe, then solved: the cost per keyframe) and the whole window solved from the
//! IMU prediction. Solvers: the Schur-complement solver (inverse depths eliminated, pattern
//! built once per solve, residual-only trial costs) with faer's sparse Cholesky or nalgebra's
//! dense Cholesky on the reduced system, and, as the baseline, the previous implementation
//! (`schur_complement: false`: full system, `HashMap` assembly, re-linearizing cost) on the
//! same problem. Stopping rules: the defaults (`SolverConfig::default()`, Ceres-like) and, as
//! their baseline, the previous tolerances (`SolverConfig::previous_rule`, with which LM ran all
//! 30 iterations); the arm's iterations and final cost are printed first.
// A bench is a test harness: a failed setup should stop it loudly.
#![allow(clippy::expect_used, clippy::unwrap_used)]

use std::hint::black_box;

#[path = "common/window_visual_problem.rs"]
mod problem;

use chiro_estimator::window::solver as window_solver;
use chiro_estimator::window::{LinearSolver, SolverConfig};
use criterion::{BatchSize, Criterion, criterion_group, criterion_main};
use problem::{KEYFRAMES, problem, t, window};

fn window_visual(c: &mut Criterion) {
    let p = problem();
    let mut w = window(&p, KEYFRAMES, true);
    let status = w.visual_status().expect("vision");
    let report = w.solve().expect("solve");
    eprintln!(
        "window with vision: {KEYFRAMES} keyframes, {} landmarks in the problem, {} factors, dimension {}",
        status.active_landmarks,
        w.graph.num_factors(),
        report.dimension
    );
    // The stopping rules: the defaults (Ceres-like relative cost decrease 1e-6 etc.) and, as the
    // baseline, the previous tolerances (1e-9 relative: LM ran its 30 iterations).
    let base = SolverConfig { max_iterations: 30, ..SolverConfig::default() };
    for (name, cfg) in [("stopping_rules", base), ("previous_rule", base.previous_rule())] {
        let mut w = window(&p, KEYFRAMES - 1, true);
        let (pim, obs) = &p.frames[KEYFRAMES - 1];
        let i = w.add_keyframe(t(KEYFRAMES - 1), pim.clone().expect("pim"), None).expect("keyframe");
        w.add_features(i, obs).expect("features");
        w.activate_pending_landmarks().expect("activate");
        let r = window_solver::solve(&mut w.graph, &cfg).expect("solve");
        eprintln!(
            "new keyframe, {name}: {} iterations, cost {:.9} -> {:.9}",
            r.iterations, r.initial_cost, r.final_cost
        );
    }
    for (name, linear_solver, schur_complement, previous) in [
        ("schur_sparse_cholesky", LinearSolver::SparseCholesky, true, false),
        ("schur_sparse_cholesky_previous_rule", LinearSolver::SparseCholesky, true, true),
        ("schur_dense_cholesky", LinearSolver::DenseCholesky, true, false),
        ("previous_full_sparse_cholesky", LinearSolver::SparseCholesky, false, true),
    ] {
        let config = SolverConfig { linear_solver, schur_complement, ..base };
        let config = if previous { config.previous_rule() } else { config };
        let mut group = c.benchmark_group("window_visual_10kf");
        group.sample_size(10);
        // Steady state: keyframe 10 and its features join a window solved up to keyframe 9.
        group.bench_function(format!("new_keyframe_{name}"), |b| {
            b.iter_batched(
                || {
                    let mut w = window(&p, KEYFRAMES - 1, true);
                    let (pim, obs) = &p.frames[KEYFRAMES - 1];
                    let i = w.add_keyframe(t(KEYFRAMES - 1), pim.clone().expect("pim"), None).expect("keyframe");
                    w.add_features(i, obs).expect("features");
                    w.activate_pending_landmarks().expect("activate");
                    w
                },
                |mut w| black_box(window_solver::solve(&mut w.graph, &config).expect("solve")),
                BatchSize::PerIteration,
            )
        });
        // The whole window from the IMU prediction (initial λ triangulated from it).
        group.bench_function(format!("whole_window_{name}"), |b| {
            b.iter_batched(
                || {
                    let mut w = window(&p, KEYFRAMES, false);
                    w.activate_pending_landmarks().expect("activate");
                    w
                },
                |mut w| black_box(window_solver::solve(&mut w.graph, &config).expect("solve")),
                BatchSize::PerIteration,
            )
        });
        group.finish();
    }
}

criterion_group!(benches, window_visual);
criterion_main!(benches);
