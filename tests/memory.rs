//! `chiro run`'s peak memory does not grow with the log's length (issue 18, "a streaming
//! source"): the same 320×240 flight as a 15 s log and as a 60 s log (its messages four times
//! over, each pass after the last in log time, so the stages see the same frames four times and
//! the map stays the same size), the peak resident set of each run measured by the kernel
//! (`wait4`'s `ru_maxrss`). The log is read chunk by chunk with a bounded read-ahead, so the
//! 60 s run's peak must stay within 15 % of the 15 s run's.
#![allow(clippy::expect_used, clippy::unwrap_used)]

use std::path::Path;
use std::process::Command;

use chiro_runtime::log::{LogWriter, read_messages};

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Runs the chiro binary with `args`; its exit success and peak RSS, KiB. The child is reaped
/// by `wait4` itself (which gives its resource usage), not by `Child::wait`.
#[allow(clippy::zombie_processes)]
fn peak_rss_kib(args: &[&str]) -> (bool, i64) {
    let child = Command::new(env!("CARGO_BIN_EXE_chiro")).args(args).spawn().expect("the chiro binary runs");
    let pid = libc::pid_t::try_from(child.id()).unwrap();
    let mut status = 0;
    // SAFETY: an all-zero `rusage` is a valid value of the plain C struct.
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    // SAFETY: `pid` is our own child, not yet waited for (the `Child` is never waited on);
    // `status` and `usage` are valid for writes for the call.
    let got = unsafe { libc::wait4(pid, &mut status, 0, &mut usage) };
    assert_eq!(got, pid, "wait4: {}", std::io::Error::last_os_error());
    (libc::WIFEXITED(status) && libc::WEXITSTATUS(status) == 0, usage.ru_maxrss)
}

#[test]
fn peak_memory_does_not_grow_with_the_log_length() {
    let tmp = tempfile::tempdir().unwrap();
    let short = tmp.path().join("15s.mcap");
    let sim = Command::new(env!("CARGO_BIN_EXE_chiro"))
        .args(["sim", "--scenario", "two-story-office", "--duration", "15", "--resolution", "320x240", "-o", s(&short)])
        .output()
        .unwrap();
    assert!(sim.status.success(), "{}", String::from_utf8_lossy(&sim.stderr));
    // The 60 s log: the 15 s log's messages four times, each pass 1 s after the last.
    let msgs = read_messages(&short).unwrap();
    let first = msgs.iter().map(|m| m.log_time_ns).min().unwrap();
    let span = msgs.iter().map(|m| m.log_time_ns).max().unwrap() - first + 1_000_000_000;
    let long = tmp.path().join("60s.mcap");
    let mut w = LogWriter::create(&long).unwrap();
    for pass in 0..4u64 {
        for m in &msgs {
            let schema = match (&m.schema_name, &m.schema_encoding, &m.schema_data) {
                (Some(n), Some(e), Some(d)) => Some((n.as_str(), e.as_str(), &d[..])),
                _ => None,
            };
            let id = w.channel(&m.topic, &m.message_encoding, schema).unwrap();
            w.write(id, m.log_time_ns + pass * span, &m.data).unwrap();
        }
    }
    w.finish().unwrap();
    drop(msgs);
    // The map at the simulator's poses (no estimator, no network): what is left to grow with
    // the log is the reading.
    let cfg = tmp.path().join("map.toml");
    let text = chiro_runtime::config::Config::from_toml_str("[tsdf]\nvoxel_size_m = 0.1\n", "map.toml")
        .unwrap()
        .to_toml_string();
    std::fs::write(&cfg, text).unwrap();
    let mut rss = Vec::new();
    for log in [&short, &long] {
        let out = tmp.path().join("out.mcap");
        let (ok, kib) = peak_rss_kib(&["run", s(log), "-o", s(&out), "-c", s(&cfg)]);
        assert!(ok, "chiro run {} failed", log.display());
        rss.push(kib);
    }
    let (bytes_15, bytes_60) = (std::fs::metadata(&short).unwrap().len(), std::fs::metadata(&long).unwrap().len());
    eprintln!(
        "peak RSS: 15 s log ({:.1} MiB) {:.1} MiB, 60 s log ({:.1} MiB) {:.1} MiB, ratio {:.3}",
        bytes_15 as f64 / 1048576.0,
        rss[0] as f64 / 1024.0,
        bytes_60 as f64 / 1048576.0,
        rss[1] as f64 / 1024.0,
        rss[1] as f64 / rss[0] as f64
    );
    assert!(rss[1] as f64 <= 1.15 * rss[0] as f64, "peak RSS {} KiB (60 s) vs {} KiB (15 s)", rss[1], rss[0]);
}
