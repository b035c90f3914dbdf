//! The `window_visual` bench's steady-state arm (a new keyframe and its features join a
//! 10-keyframe window solved up to the previous keyframe; Schur complement, sparse and dense
//! Cholesky; sparse also with the previous stopping rule, the baseline) timed in the solving
//! thread's CPU time (`/proc/thread-self/schedstat`), so that a loaded machine still gives
//! comparable figures. Same problem as `benches/window_visual.rs`
//! (`benches/common/window_visual_problem.rs`). On this VM schedstat advances in 4 ms scheduler
//! ticks, so each figure is a multiple of 4 ms: compare medians over many repetitions.
//!
//! `REPS=15 cargo run --release -p chiro-estimator --example window_visual_cpu`
// A bench is a test harness: a failed setup should stop it loudly.
#![allow(clippy::expect_used, clippy::unwrap_used)]

#[path = "../../../benches/common/window_visual_problem.rs"]
mod problem;

use chiro_estimator::window::solver as window_solver;
use chiro_estimator::window::{LinearSolver, SolverConfig};
use problem::{KEYFRAMES, problem, t, window};

fn main() {
    let p = problem();
    let reps: usize = std::env::var("REPS").ok().and_then(|s| s.parse().ok()).unwrap_or(20);
    for (name, linear_solver, previous) in [
        ("sparse", LinearSolver::SparseCholesky, false),
        ("sparse, previous stopping rule", LinearSolver::SparseCholesky, true),
        ("dense", LinearSolver::DenseCholesky, false),
    ] {
        let config =
            SolverConfig { linear_solver, schur_complement: true, max_iterations: 30, ..SolverConfig::default() };
        let config = if previous { config.previous_rule() } else { config };
        let mut times = Vec::new();
        let mut rep = None;
        for _ in 0..reps {
            let mut w = window(&p, KEYFRAMES - 1, true);
            let (pim, obs) = &p.frames[KEYFRAMES - 1];
            let i = w.add_keyframe(t(KEYFRAMES - 1), pim.clone().expect("pim"), None).expect("keyframe");
            w.add_features(i, obs).expect("features");
            w.activate_pending_landmarks().expect("activate");
            let c0 = cpu_ns();
            let r = window_solver::solve(&mut w.graph, &config).expect("solve");
            times.push((cpu_ns() - c0) as f64 * 1e-6);
            rep = Some((r, w.graph.cost().expect("cost")));
        }
        times.sort_by(f64::total_cmp);
        eprintln!("{name}: median {:.2} ms min {:.2} ms, report {:?}", times[times.len() / 2], times[0], rep);
    }
}

fn cpu_ns() -> u64 {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()
        .and_then(|s| s.split_whitespace().next().and_then(|x| x.parse().ok()))
        .unwrap_or(0)
}
