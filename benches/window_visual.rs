//! The sliding-window solve with visual factors: chiro-sim's flight, 10 keyframes 0.3 s apart
//! with the simulator's noisy 200 Hz IMU between them, synthetic landmarks (20 new per keyframe,
//! 2–8 m in front of the camera) seen with 1 px noise, inverse-depth reprojection factors.
//! Arms: the steady state (a new keyframe and its features added to a window solved up to the
//! previous keyframe, then solved: the cost per keyframe) and the whole window solved from the
//! IMU prediction. Solvers: the Schur-complement solver (inverse depths eliminated, pattern
//! built once per solve, residual-only trial costs) with faer's sparse Cholesky or nalgebra's
//! dense Cholesky on the reduced system, and, as the baseline, the previous implementation
//! (`schur_complement: false`: full system, `HashMap` assembly, re-linearizing cost) on the
//! same problem.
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
    for (name, linear_solver, schur_complement) in [
        ("schur_sparse_cholesky", LinearSolver::SparseCholesky, true),
        ("schur_dense_cholesky", LinearSolver::DenseCholesky, true),
        ("previous_full_sparse_cholesky", LinearSolver::SparseCholesky, false),
    ] {
        let config = SolverConfig { linear_solver, schur_complement, max_iterations: 30, ..SolverConfig::default() };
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
