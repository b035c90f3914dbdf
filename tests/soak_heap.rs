//! Heap accounting behind the soak (issue 8: "the same log replayed in a loop with steady
//! memory"): `chiro run`'s stages over a simulated flight played `PASSES` times in one run,
//! with every heap allocation of the process counted (a counting global allocator) and the
//! live heap sampled at the start of each pass by a probe stage at the end of the pipeline.
//!
//! The MCAP writer keeps one chunk index entry per finished chunk for the file's summary, so
//! the heap must grow with the recording. That growth is measured on its own: the run's output
//! written again, message by message, through a bare writer with the same chunk size (the
//! same chunks, so the same index), sampled at the same points. What the pipeline's growth
//! leaves after that is what the stages keep per pass: it must be (close to) nothing.
//!
//! Lock-step pacing, so every pass does exactly the same work (in `fast`/`realtime` pacing a
//! busy stage drops inputs at random, and the TSDF map then only slowly reaches the flight's
//! full extent: see BENCHMARKS.md, chiro-runtime, soak).
#![allow(clippy::expect_used, clippy::unwrap_used)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::path::Path;
use std::sync::atomic::{AtomicI64, Ordering};
use std::sync::{Arc, Mutex};

use chiro_runtime::config::Config;
use chiro_runtime::pipeline::{Envelope, LOOP_GAP_NS, Pace, RunOptions, Stage};

/// Live heap bytes of the process.
static LIVE: AtomicI64 = AtomicI64::new(0);

struct Counting;

// SAFETY: every call is forwarded to the system allocator with the same arguments; the
// counter is only bookkeeping.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        // SAFETY: the caller's contract, forwarded.
        let p = unsafe { System.alloc(layout) };
        if !p.is_null() {
            LIVE.fetch_add(layout.size() as i64, Ordering::Relaxed);
        }
        p
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        // SAFETY: the caller's contract, forwarded.
        let p = unsafe { System.alloc_zeroed(layout) };
        if !p.is_null() {
            LIVE.fetch_add(layout.size() as i64, Ordering::Relaxed);
        }
        p
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: the caller's contract, forwarded.
        unsafe { System.dealloc(ptr, layout) };
        LIVE.fetch_sub(layout.size() as i64, Ordering::Relaxed);
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        // SAFETY: the caller's contract, forwarded.
        let p = unsafe { System.realloc(ptr, layout, new_size) };
        if !p.is_null() {
            LIVE.fetch_add(new_size as i64 - layout.size() as i64, Ordering::Relaxed);
        }
        p
    }
}

#[global_allocator]
static ALLOCATOR: Counting = Counting;

const PASSES: u32 = 6;

/// Samples the live heap once a pass (last in the pipeline, so every stage has finished the
/// messages before).
struct Probe {
    first_ns: u64,
    period_ns: u64,
    pass: Option<u64>,
    samples: Arc<Mutex<Vec<i64>>>,
}

impl Stage for Probe {
    fn name(&self) -> &str {
        "probe"
    }
    fn accepts(&self, _topic: &str) -> bool {
        true
    }
    fn process(&mut self, input: &Envelope, _out: &mut Vec<Envelope>) -> Result<(), String> {
        // Half way through each pass: the log reader (its own thread, streaming the file with a
        // bounded read-ahead) reopens the file at each pass start, so there its queue is at a
        // random fill. Half way, after a moment to settle, it waits on a full queue of the same
        // messages every pass.
        let into = input.log_time_ns - self.first_ns;
        let pass = into / self.period_ns;
        if self.pass != Some(pass) && into % self.period_ns >= self.period_ns / 2 {
            self.pass = Some(pass);
            std::thread::sleep(std::time::Duration::from_millis(100));
            let live = LIVE.load(Ordering::Relaxed);
            self.samples.lock().unwrap().push(live);
        }
        Ok(())
    }
}

/// The live heap at the start of each pass of a lock-step run of `stages` (plus the probe).
fn run(log: &Path, out: &Path, cfg: &Config, period_ns: u64, first_ns: u64) -> Vec<i64> {
    let samples = Arc::new(Mutex::new(Vec::with_capacity(PASSES as usize + 1)));
    let mut stages = chiro_runtime::stages::run_stages(cfg).unwrap();
    stages.push(Box::new(Probe { first_ns, period_ns, pass: None, samples: samples.clone() }));
    let opts = RunOptions { pace: Pace::Lockstep, loops: PASSES, ..Default::default() };
    chiro_runtime::pipeline::run_with(log, out, stages, &opts, &cfg.runtime).unwrap();
    let live = samples.lock().unwrap().clone();
    assert_eq!(live.len(), PASSES as usize);
    live
}

/// Writes `out`'s messages again, in order, into a new log with the same chunk size (the same
/// chunks, so the same chunk index): the live heap after the first message of each pass.
fn rewrite(out: &Path, copy: &Path, chunk_bytes: u64, period_ns: u64, first_ns: u64) -> Vec<i64> {
    let msgs = chiro_runtime::log::read_messages(out).unwrap();
    let mut live = Vec::with_capacity(PASSES as usize + 1);
    let mut w =
        chiro_runtime::log::LogWriter::create_with(copy, chiro_runtime::log::Compression::Zstd, chunk_bytes).unwrap();
    let mut pass = None;
    for m in &msgs {
        let schema = match (&m.schema_name, &m.schema_encoding, &m.schema_data) {
            (Some(n), Some(e), Some(d)) => Some((n.as_str(), e.as_str(), &d[..])),
            _ => None,
        };
        let id = w.channel(&m.topic, &m.message_encoding, schema).unwrap();
        w.write(id, m.log_time_ns, &m.data).unwrap();
        let k = (m.log_time_ns.max(first_ns) - first_ns) / period_ns;
        if pass.is_none_or(|p| k > p) {
            pass = Some(k);
            live.push(LIVE.load(Ordering::Relaxed));
        }
    }
    w.finish().unwrap();
    live
}

#[test]
fn looping_the_pipeline_keeps_no_heap_beyond_the_mcap_chunk_index() {
    let tmp = tempfile::tempdir().unwrap();
    let log = tmp.path().join("sim.mcap");
    let sim = std::process::Command::new(env!("CARGO_BIN_EXE_chiro"))
        .args(["sim", "--scenario", "apartment", "--duration", "1", "--resolution", "80x60", "-o"])
        .arg(&log)
        .output()
        .unwrap();
    assert!(sim.status.success(), "{}", String::from_utf8_lossy(&sim.stderr));
    let msgs = chiro_runtime::log::read_messages(&log).unwrap();
    let first_ns = msgs.iter().map(|m| m.log_time_ns).min().unwrap();
    let period_ns = msgs.iter().map(|m| m.log_time_ns).max().unwrap() - first_ns + LOOP_GAP_NS;
    drop(msgs);
    // The soak's stages (BENCHMARKS.md): pose, TSDF with the simulator's labels, the scene
    // graph (here every 1 s of log time, about once a pass); chunks of 64 KiB so that a short
    // run has many.
    let chunk_bytes = 65_536;
    let cfg = Config::from_toml_str(
        &format!(
            "[runtime]\nlabels_source = \"/camera/labels/image_raw\"\nchunk_bytes = {chunk_bytes}\n\
             [hsg]\nenabled = true\nperiod_s = 1.0\n"
        ),
        "soak config",
    )
    .unwrap();
    let out = tmp.path().join("full.mcap");
    let full = run(&log, &out, &cfg, period_ns, first_ns);
    let writer = rewrite(&out, &tmp.path().join("copy.mcap"), chunk_bytes, period_ns, first_ns);
    let summary = chiro_runtime::log::summarize(&out).unwrap();
    assert!(summary.damage.is_none(), "{:?}", summary.damage);
    let chunks: u64 = summary.chunk_compressions.values().sum();
    // From the third pass on (the first builds the map, the second may still grow buffers to
    // their working size).
    let (a, b) = (2, PASSES as usize - 1);
    let growth = |v: &[i64]| v[b] - v[a];
    let passes = (b - a) as i64;
    eprintln!(
        "{} messages in {chunks} chunks over {PASSES} passes; live heap at each pass: pipeline {full:?} B, \
         the same messages through a bare writer {writer:?} B",
        summary.message_count
    );
    let (pipeline, index) = (growth(&full), growth(&writer));
    eprintln!(
        "passes {a}..{b}: pipeline +{} B/pass, bare writer (the chunk index) +{} B/pass ({:.0} B per chunk), \
         the stages +{} B/pass",
        pipeline / passes,
        index / passes,
        index as f64 / (chunks as f64 * passes as f64 / f64::from(PASSES)),
        (pipeline - index) / passes
    );
    // The writer's index grows with the recording, by a bounded amount per chunk.
    assert!(index > 0 && (index as f64) < 1024.0 * chunks as f64, "{index} B for {chunks} chunks");
    // The stages keep nothing per pass. Slack: 4 KiB a pass, the noise of the two sampling
    // points (the open chunk's message index and buffers differ by a few KiB between them;
    // measured residuals 0-3.6 KiB a pass, either sign). A leak of one 80x60 depth image a
    // pass (9.6 kB) would fail.
    assert!((pipeline - index).abs() < 4096 * passes, "the stages keep {} B per pass", (pipeline - index) / passes);
}
