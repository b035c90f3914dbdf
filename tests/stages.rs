//! `chiro run`'s segnet, TSDF and scene-graph stages on short simulated logs: what `chiro
//! export` takes out of the output, byte-identical lock-step output across two runs, the scene
//! graph's deltas, the TSDF block budget; and the TSDF and HSG stages as their own processes
//! (`chiro node`) between `chiro replay` and `chiro record`.
#![allow(clippy::expect_used, clippy::unwrap_used)]

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use chiro_runtime::import::topics;

fn chiro(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_chiro")).args(args).output().expect("the chiro binary runs")
}

fn ok(args: &[&str]) -> String {
    let out = chiro(args);
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "chiro {args:?} failed:\n{text}");
    text
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// A 1 s, 160x120 simulated flight (11 frames) of `scenario`.
fn sim_log(dir: &Path, scenario: &str) -> PathBuf {
    let log = dir.join(format!("{scenario}.mcap"));
    ok(&["sim", "--scenario", scenario, "--duration", "1", "--resolution", "160x120", "-o", s(&log)]);
    log
}

/// `config` with every other value at its default, written out whole: nothing is left for
/// `chiro run` to choose from the log (these tests look at one stage at the simulator's true
/// poses, not at the whole system it runs by default).
fn whole_config(dir: &Path, name: &str, config: &str) -> PathBuf {
    let path = dir.join(name);
    let cfg = chiro_runtime::config::Config::from_toml_str(config, name).unwrap();
    std::fs::write(&path, cfg.to_toml_string()).unwrap();
    path
}

/// Runs `log` in lock-step twice with `config` ([`whole_config`]); asserts the outputs are the
/// same bytes. Returns the output and the run's summary.
fn run_twice(dir: &Path, log: &Path, config: &str) -> (PathBuf, String) {
    let cfg = whole_config(dir, "config.toml", config);
    let (a, b) = (dir.join("a.mcap"), dir.join("b.mcap"));
    let summary = ok(&["run", s(log), "-o", s(&a), "-c", s(&cfg), "--pace", "lockstep"]);
    ok(&["run", s(log), "-o", s(&b), "-c", s(&cfg), "--pace", "lockstep"]);
    assert!(std::fs::read(&a).unwrap() == std::fs::read(&b).unwrap(), "lock-step outputs differ");
    (a, summary)
}

#[test]
fn hsg_stage_publishes_a_scene_graph_with_a_story() {
    let tmp = tempfile::tempdir().unwrap();
    let log = sim_log(tmp.path(), "apartment");
    // The simulator's true labels are fused as semantics (floors give stories); a 1 s flight
    // sees little floor, so the floor area a story needs is lowered.
    // The merged integrator: with the projective one (the default) this 1 s flight's map has
    // too little floor for a story (0 stories at allocation stride 4 and 1 alike).
    let (out, _) = run_twice(
        tmp.path(),
        &log,
        "[runtime]\nlabels_source = \"/camera/labels/image_raw\"\n[tsdf]\nintegrator = \"merged\"\n\
         [hsg]\nenabled = true\nperiod_s = 0.5\n[hsg.builder]\nmin_floor_area_m2 = 0.2\nmin_slab_floor_area_m2 = 0.05\n",
    );
    let json = tmp.path().join("graph.json");
    let text = ok(&["export", "hsg", s(&out), "-o", s(&json)]);
    // Every 0.5 s of the 1 s log plus the final one.
    assert!(text.contains("of 3 scene graphs"), "{text}");
    let (graph, _) = chiro_hsg::io::read_file(&json, Some(chiro_hsg::io::Format::Chiro)).unwrap();
    // The deltas, applied in order from an empty graph, give the same final graph.
    let (from_deltas, n) = chiro_runtime::tsdf_stage::graph_from_deltas(&out).unwrap();
    assert_eq!(n, 3, "one delta per scene graph");
    assert_eq!(
        chiro_hsg::io::to_string(&from_deltas, chiro_hsg::io::Format::Chiro).unwrap(),
        std::fs::read_to_string(&json).unwrap(),
        "the deltas do not give the exported graph"
    );
    let stories = graph.layer_vertices(chiro_hsg::LayerId::STORIES).count();
    let rooms = graph.layer_vertices(chiro_hsg::LayerId::ROOMS).count();
    assert!(stories >= 1, "no story in the scene graph ({rooms} rooms)");

    // Without [hsg] nothing is published, and export says so.
    let plain = tmp.path().join("plain.mcap");
    let defaults = whole_config(tmp.path(), "defaults.toml", "");
    ok(&["run", s(&log), "-o", s(&plain), "-c", s(&defaults), "--pace", "lockstep"]);
    let e = chiro(&["export", "hsg", s(&plain), "-o", s(&json)]);
    assert!(!e.status.success() && String::from_utf8_lossy(&e.stderr).contains("/chiro/hsg"));
}

#[test]
fn segnet_stage_publishes_label_images() {
    if std::env::var_os("ORT_DYLIB_PATH").is_none() {
        // `make test` sets it; in CI a missing ONNX Runtime is a failure, not a skip.
        assert!(std::env::var_os("CI").is_none(), "ORT_DYLIB_PATH is not set in CI (make test sets it)");
        eprintln!("skipping segnet_stage_publishes_label_images: ORT_DYLIB_PATH is not set (make test sets it)");
        return;
    }
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let model = root.join("models/batnet-tiny-camvid.onnx");
    let labels_json = root.join("models/batnet-tiny-camvid.labels.json");
    let classes = chiro_types::labels::LabelMap::load(&labels_json).unwrap().len();
    let tmp = tempfile::tempdir().unwrap();
    let log = sim_log(tmp.path(), "apartment");
    // One intra-op thread: ONNX Runtime's result then does not depend on thread scheduling.
    let (out, summary) =
        run_twice(tmp.path(), &log, &format!("[segnet]\nenabled = true\nmodel = {:?}\nintra_threads = 1\n", s(&model)));
    // The TSDF stage takes segnet's 11 label images and its label map besides the 44 frames'
    // color, camera info, depth and pose messages.
    assert!(
        summary.contains("stage segnet: 11 processed") && summary.contains("stage tsdf: 56 processed"),
        "{summary}"
    );
    let dir = tmp.path().join("labels");
    let text = ok(&["export", "labels", s(&out), "-o", s(&dir)]);
    assert!(text.contains("wrote 11 label images"), "{text}");
    let mut seen = std::collections::BTreeSet::new();
    for i in 0..11 {
        let png = image::open(dir.join(format!("labels-{i:06}.png"))).unwrap();
        assert_eq!((png.width(), png.height()), (160, 120));
        let px = png.as_luma8().expect("8-bit gray").as_raw().clone();
        assert!(px.iter().all(|&l| usize::from(l) < classes), "label out of range (classes {classes})");
        seen.extend(px);
    }
    assert!(!seen.is_empty());

    // A model that is not there: a clear error naming the stage, not a panic.
    let bad = tmp.path().join("bad.toml");
    std::fs::write(&bad, "[segnet]\nenabled = true\nmodel = \"/nonexistent/m.onnx\"\n").unwrap();
    let e = chiro(&["run", s(&log), "-o", s(&tmp.path().join("c.mcap")), "-c", s(&bad)]);
    assert_eq!(e.status.code(), Some(1), "{}", String::from_utf8_lossy(&e.stderr));
    assert!(String::from_utf8_lossy(&e.stderr).contains("segnet"));
}

/// The last `/chiro/diagnostics` entry of `stage` in `out`: its JSON.
fn final_stage_diagnostics(out: &Path, stage: &str) -> serde_json::Value {
    let msgs = chiro_runtime::log::read_messages(out).unwrap();
    msgs.iter()
        .filter(|m| m.topic == topics::DIAGNOSTICS)
        .filter_map(|m| serde_json::from_slice::<serde_json::Value>(&m.data).ok())
        .flat_map(|v| v["stages"].as_array().cloned().unwrap_or_default())
        .rfind(|st| st["stage"] == stage)
        .unwrap_or_else(|| panic!("no diagnostics of stage {stage} in {}", out.display()))
}

/// `[tsdf] max_blocks` bounds the map: blocks beyond the budget are dropped (farthest first)
/// and counted in the stage's diagnostics; the default is the projective integrator, `merged`
/// picks the paper's.
#[test]
fn tsdf_block_budget_is_kept_and_counted() {
    let tmp = tempfile::tempdir().unwrap();
    let log = sim_log(tmp.path(), "apartment");
    let free = tmp.path().join("free.mcap");
    let defaults = whole_config(tmp.path(), "defaults.toml", "");
    ok(&["run", s(&log), "-o", s(&free), "-c", s(&defaults), "--pace", "lockstep"]);
    let c = final_stage_diagnostics(&free, "tsdf")["counters"].clone();
    let peak = c["peak_blocks"].as_u64().unwrap();
    assert_eq!(c["frames_integrated"], 11, "{c}");
    assert_eq!((c["dropped_over_budget"].as_u64(), c["blocks"].as_u64()), (Some(0), Some(peak)), "{c}");
    let budget = peak / 2;
    let (bounded, _) = run_twice(tmp.path(), &log, &format!("[tsdf]\nmax_blocks = {budget}\n"));
    let c = final_stage_diagnostics(&bounded, "tsdf")["counters"].clone();
    assert!(c["blocks"].as_u64().unwrap() <= budget, "{c}");
    assert!(c["dropped_over_budget"].as_u64().unwrap() > 0, "{c}");
    assert_eq!(c["dropped_beyond_radius"], 0, "{c}");
    let radius = whole_config(tmp.path(), "radius.toml", "[tsdf]\nkeep_radius_m = 1.0\nintegrator = \"merged\"\n");
    let r = tmp.path().join("r.mcap");
    ok(&["run", s(&log), "-o", s(&r), "-c", s(&radius), "--pace", "lockstep"]);
    let c = final_stage_diagnostics(&r, "tsdf")["counters"].clone();
    assert!(c["dropped_beyond_radius"].as_u64().unwrap() > 0, "{c}");
    let printed = ok(&["run", "--print-config", "-c", s(&radius)]);
    assert!(printed.contains("integrator = \"merged\"") && printed.contains("keep_radius_m = 1.0"), "{printed}");
}

/// A child whose stderr lines arrive on a channel as they are written.
struct Watched {
    child: Child,
    lines: std::sync::mpsc::Receiver<String>,
    seen: Vec<String>,
}

impl Watched {
    fn spawn(args: &[&str]) -> Self {
        use std::io::BufRead;
        let mut child = Command::new(env!("CARGO_BIN_EXE_chiro"))
            .args(args)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let stderr = child.stderr.take().unwrap();
        let (tx, lines) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in std::io::BufReader::new(stderr).lines().map_while(Result::ok) {
                let _ = tx.send(line);
            }
        });
        Watched { child, lines, seen: Vec::new() }
    }

    /// Waits (at most 120 s) for a stderr line with every one of `words`.
    fn wait_line(&mut self, words: &[&str]) {
        let t0 = Instant::now();
        loop {
            if self.seen.iter().any(|l| words.iter().all(|w| l.contains(w))) {
                return;
            }
            let left = Duration::from_secs(120).checked_sub(t0.elapsed());
            match left.map(|d| self.lines.recv_timeout(d)) {
                Some(Ok(l)) => self.seen.push(l),
                _ => panic!("no stderr line with {words:?}; seen:\n{}", self.seen.join("\n")),
            }
        }
    }

    /// SIGTERM, then the exit status (at most 120 s) and stdout.
    fn terminate(mut self) -> String {
        let st = Command::new("kill").args(["-TERM", &self.child.id().to_string()]).status().unwrap();
        assert!(st.success());
        let t0 = Instant::now();
        loop {
            if let Some(st) = self.child.try_wait().unwrap() {
                let mut out = String::new();
                std::io::Read::read_to_string(&mut self.child.stdout.take().unwrap(), &mut out).unwrap();
                assert!(st.success(), "exit {st}: {out}\n{}", self.seen.join("\n"));
                return out;
            }
            assert!(t0.elapsed() < Duration::from_secs(120), "no exit after SIGTERM");
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

/// `chiro replay` + `chiro node tsdf` + `chiro node hsg` + `chiro record` as four processes on
/// the same iceoryx2 services (`--prefix`): the recording has the inputs, the TSDF stage's mesh,
/// the HSG stage's graphs and deltas (which give the last graph) and both stages' diagnostics
/// (processed, dropped, latency, counters).
#[test]
fn tsdf_and_hsg_stages_run_as_their_own_processes() {
    let tmp = tempfile::tempdir().unwrap();
    let log = sim_log(tmp.path(), "apartment");
    let cfg = tmp.path().join("nodes.toml");
    std::fs::write(
        &cfg,
        "[runtime]\nlabels_source = \"/camera/labels/image_raw\"\ndiagnostics_period_s = 0.5\n\
         [hsg]\nperiod_s = 0.5\n[hsg.builder]\nmin_floor_area_m2 = 0.2\nmin_slab_floor_area_m2 = 0.05\n",
    )
    .unwrap();
    let out = tmp.path().join("rec.mcap");
    let prefix = format!("chiro-nodes-{}", std::process::id());
    let common = ["--prefix", &prefix, "-c", s(&cfg)];
    let mut rec = Watched::spawn(&[&["-v", "record", "-o", s(&out)][..], &common].concat());
    let mut tsdf = Watched::spawn(&[&["-v", "node", "tsdf"][..], &common].concat());
    let mut hsg = Watched::spawn(&[&["-v", "node", "hsg"][..], &common].concat());
    rec.wait_line(&["chiro-record@", "dead node(s) cleaned"]);
    tsdf.wait_line(&["chiro-node-tsdf@", "dead node(s) cleaned"]);
    hsg.wait_line(&["chiro-node-hsg@", "dead node(s) cleaned"]);
    // Let the subscribers connect before the source publishes.
    std::thread::sleep(Duration::from_millis(800));
    ok(&[&["replay", s(&log)][..], &common].concat());
    let tsdf_summary = tsdf.terminate();
    let hsg_summary = hsg.terminate();
    rec.terminate();
    assert!(tsdf_summary.contains("stage tsdf:"), "{tsdf_summary}");
    assert!(hsg_summary.contains("stage hsg:"), "{hsg_summary}");

    let msgs = chiro_runtime::log::read_messages(&out).unwrap();
    let count = |t: &str| msgs.iter().filter(|m| m.topic == t).count();
    let depth: Vec<u64> = msgs.iter().filter(|m| m.topic == topics::DEPTH).map(|m| m.log_time_ns).collect();
    assert_eq!(depth.len(), 11, "the recorder lost inputs: {depth:?}");
    assert!(count(chiro_runtime::tsdf_stage::MESH_TOPIC) > 0, "no mesh from the tsdf process");
    assert!(count(topics::HSG) >= 1 && count(topics::HSG) == count(topics::HSG_DELTA));
    let t = final_stage_diagnostics(&out, "tsdf");
    let h = final_stage_diagnostics(&out, "hsg");
    for d in [&t, &h] {
        assert!(d["processed"].as_u64().unwrap() > 0 && d["mean_latency_us"].as_f64().is_some(), "{d}");
        assert!(d["dropped"].as_u64().is_some(), "{d}");
        assert!(d["counters"]["frames_integrated"].as_u64().unwrap() > 0, "{d}");
    }
    assert!(h["counters"]["graphs_published"].as_u64().unwrap() >= 1, "{h}");
    // The mesh channel is only the tsdf process's.
    assert_eq!(t["counters"]["graphs_published"], 0, "{t}");
    let (from_deltas, n) = chiro_runtime::tsdf_stage::graph_from_deltas(&out).unwrap();
    assert_eq!(n, count(topics::HSG));
    let last: chiro_runtime::wire::StringMsg =
        chiro_runtime::wire::decode(&msgs.iter().rev().find(|m| m.topic == topics::HSG).unwrap().data).unwrap();
    assert_eq!(chiro_hsg::io::to_string(&from_deltas, chiro_hsg::io::Format::Chiro).unwrap(), last.data);
}

/// `chiro node estimator` between `chiro replay` and `chiro record`: the estimator's status
/// (and its diagnostics) reach the recording from its own process.
#[test]
fn estimator_stage_runs_as_its_own_process() {
    let tmp = tempfile::tempdir().unwrap();
    let log = sim_log(tmp.path(), "apartment");
    let cfg = tmp.path().join("est.toml");
    std::fs::write(&cfg, "[estimator]\nenabled = true\n").unwrap();
    let out = tmp.path().join("rec.mcap");
    let prefix = format!("chiro-est-node-{}", std::process::id());
    let common = ["--prefix", &prefix, "-c", s(&cfg)];
    let mut rec = Watched::spawn(&[&["-v", "record", "-o", s(&out)][..], &common].concat());
    let mut est = Watched::spawn(&[&["-v", "node", "estimator"][..], &common].concat());
    rec.wait_line(&["chiro-record@", "dead node(s) cleaned"]);
    est.wait_line(&["chiro-node-estimator@", "dead node(s) cleaned"]);
    std::thread::sleep(Duration::from_millis(800));
    ok(&[&["replay", s(&log)][..], &common].concat());
    let summary = est.terminate();
    rec.terminate();
    assert!(summary.contains("stage estimator:"), "{summary}");
    let msgs = chiro_runtime::log::read_messages(&out).unwrap();
    let status = msgs.iter().filter(|m| m.topic == chiro_runtime::estimator_stage::STATUS).count();
    assert!(status > 0, "no estimator status from its process");
    let d = final_stage_diagnostics(&out, "estimator");
    // Every IMU sample reached the stage (the IMU service's buffer holds 256 samples).
    assert!(d["processed"].as_u64().unwrap() >= msgs.iter().filter(|m| m.topic == topics::IMU).count() as u64, "{d}");
}

/// `chiro node segnet` as its own process between `chiro replay` (real time) and `chiro
/// record`, with the shipped model trained on the simulator (`models/batnet-tiny-sim.onnx`):
/// every colour frame the stage took gives one `mono8` label image of the frame's size, with
/// the frame's stamp and classes of the model's label map; the label map goes out once; the
/// stage's diagnostics count every frame (processed or dropped). Skipped, with a message, when
/// ONNX Runtime is not found (the project venv's onnxruntime wheel, or `ORT_DYLIB_PATH`).
#[test]
fn segnet_stage_runs_as_its_own_process() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    if let Err(e) = chiro_segnet::ort_dylib::locate(root) {
        eprintln!("SKIP segnet_stage_runs_as_its_own_process: no ONNX Runtime: {e}");
        return;
    }
    let model = root.join("models/batnet-tiny-sim.onnx");
    let classes = chiro_types::labels::LabelMap::load(&root.join("models/batnet-tiny-sim.labels.json")).unwrap().len();
    let tmp = tempfile::tempdir().unwrap();
    let log = sim_log(tmp.path(), "apartment");
    let cfg = tmp.path().join("segnet.toml");
    std::fs::write(&cfg, format!("[segnet]\nmodel = {:?}\nintra_threads = 1\n", s(&model))).unwrap();
    let out = tmp.path().join("rec.mcap");
    let prefix = format!("chiro-segnet-node-{}", std::process::id());
    let common = ["--prefix", &prefix, "-c", s(&cfg)];
    let mut rec = Watched::spawn(&[&["-v", "record", "-o", s(&out)][..], &common].concat());
    let mut seg = Watched::spawn(&[&["-v", "node", "segnet"][..], &common].concat());
    rec.wait_line(&["chiro-record@", "dead node(s) cleaned"]);
    // The model is loaded and every subscriber exists once the stage says so.
    seg.wait_line(&["stage segnet: subscribed to", "processing"]);
    ok(&[&["replay", s(&log)][..], &common].concat());
    let summary = seg.terminate();
    rec.terminate();
    assert!(summary.contains("stage segnet:"), "{summary}");

    let msgs = chiro_runtime::log::read_messages(&out).unwrap();
    let color: Vec<u64> = msgs.iter().filter(|m| m.topic == topics::COLOR).map(|m| m.log_time_ns).collect();
    assert_eq!(color.len(), 11, "the recorder lost inputs");
    let labels: Vec<_> = msgs.iter().filter(|m| m.topic == topics::LABELS).collect();
    let d = final_stage_diagnostics(&out, "segnet");
    let (processed, dropped) = (d["processed"].as_u64().unwrap(), d["dropped"].as_u64().unwrap());
    eprintln!("segnet node: {processed} processed, {dropped} dropped, {} label images; {d}", labels.len());
    assert_eq!(processed + dropped, 11, "every frame is processed or counted as dropped: {d}");
    assert!(processed >= 1 && d["mean_latency_us"].as_f64().is_some(), "{d}");
    assert_eq!(labels.len() as u64, processed, "one label image per processed frame: {d}");
    for m in &labels {
        let img: chiro_runtime::wire::ImageMsg = chiro_runtime::wire::decode(&m.data).unwrap();
        assert_eq!((img.width, img.height, img.step, img.encoding.as_str()), (160, 120, 160, "mono8"));
        assert!(color.contains(&m.log_time_ns), "a label image at {} ns, no frame there", m.log_time_ns);
        assert!(img.data.iter().all(|&l| usize::from(l) < classes), "label out of range (classes {classes})");
    }
    assert_eq!(msgs.iter().filter(|m| m.topic == topics::LABEL_MAP).count(), 1);
}

/// `chiro run` with no config on a simulated log runs the whole system (issue 18): the
/// estimator (vio) makes the poses, segnet the probabilities and labels with the simulator's
/// model, the TSDF fuses them at the estimated poses (never the truth), and the scene graph is
/// built while the log plays; `--print-config LOG` shows those choices.
#[test]
fn run_without_a_config_is_the_whole_system_on_estimated_poses() {
    let tmp = tempfile::tempdir().unwrap();
    let log = tmp.path().join("office.mcap");
    ok(&["sim", "--scenario", "two-story-office", "--duration", "8", "--resolution", "160x120", "-o", s(&log)]);
    let printed = ok(&["run", s(&log), "--print-config"]);
    for line in ["pose_source = \"estimator\"", "mode = \"vio\"", "batnet-tiny-sim.onnx"] {
        assert!(printed.contains(line), "{line} in\n{printed}");
    }
    let out = tmp.path().join("out.mcap");
    let text = ok(&["run", s(&log), "-o", s(&out)]);
    assert!(text.contains("chiro run: poses: the estimator's camera poses"), "{text}");
    for stage in ["stage estimator", "stage segnet", "stage tsdf"] {
        assert!(text.contains(stage), "{stage} in\n{text}");
    }
    let msgs = chiro_runtime::log::read_messages(&out).unwrap();
    let count = |t: &str| msgs.iter().filter(|m| m.topic == t).count();
    let frames = count(topics::DEPTH);
    assert_eq!(count(topics::PROBABILITIES), frames, "probabilities for every frame");
    assert_eq!(count(topics::LABELS), frames);
    let camera_poses = count(chiro_runtime::estimator_stage::CAMERA_POSE);
    eprintln!("{frames} frames, {} poses, {camera_poses} camera poses", count(topics::POSE));
    // Measured: 44 of 81 (the take-off gives few features with depth).
    assert!(count(topics::POSE) > 0 && camera_poses > frames * 2 / 5, "{camera_poses} camera poses of {frames} frames");
    assert!(count(chiro_runtime::tsdf_stage::MESH_TOPIC) > 0, "no mesh at the estimated poses");
    // The scene graph during the run (every 5 s of log time) and at the end, not only once.
    assert!(count(topics::HSG) >= 2, "{} scene graphs", count(topics::HSG));
    let c = final_stage_diagnostics(&out, "tsdf")["counters"].clone();
    let fused = c["frames_integrated"].as_u64().unwrap();
    eprintln!("tsdf: {c}");
    assert!(fused as usize > frames * 2 / 5, "{fused} of {frames} frames fused: {c}");
    // The map's poses are the estimator's: the truth's topic is not a TSDF input.
    assert_eq!(c["poses_received"].as_u64().unwrap() as usize, count(chiro_runtime::estimator_stage::CAMERA_POSE));
}

/// A stage that takes input and emits nothing fails the run loudly (issue 18: the TSDF stage
/// with depth but no poses); the output is still finished.
#[test]
fn a_stage_that_emits_nothing_fails_the_run() {
    let tmp = tempfile::tempdir().unwrap();
    let log = sim_log(tmp.path(), "apartment");
    let cfg = whole_config(tmp.path(), "c.toml", "[runtime]\npose_source = \"/no/such/pose\"\n");
    let out = tmp.path().join("out.mcap");
    let e = chiro(&["run", s(&log), "-o", s(&out), "-c", s(&cfg)]);
    let stderr = String::from_utf8_lossy(&e.stderr);
    assert_eq!(e.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("stage tsdf took") && stderr.contains("inputs and emitted nothing"), "{stderr}");
    assert!(stderr.contains("\"depth_frames\":11") && stderr.contains("\"poses_received\":0"), "{stderr}");
    assert!(stderr.contains("stage pose took no input"), "{stderr}");
    assert!(chiro_runtime::log::read_messages(&out).is_ok(), "the output is finished");
}

/// Depth stamped 4 ms after its colour frame (a RealSense without aligned timestamps): the
/// estimator pairs them and the TSDF fuses at its poses within `runtime.sync_tolerance_s`
/// (issue 20: every frame was `depth_missing`, the poses the identity, exit 0). With the
/// tolerance at 0 nothing pairs, and the run says so and fails.
#[test]
fn depth_a_few_ms_after_colour_is_paired() {
    use chiro_runtime::log::{LogWriter, read_messages};
    use chiro_runtime::wire::{self, ImageMsg};
    let tmp = tempfile::tempdir().unwrap();
    let log = tmp.path().join("office.mcap");
    ok(&["sim", "--scenario", "two-story-office", "--duration", "8", "--resolution", "160x120", "-o", s(&log)]);
    let shifted = tmp.path().join("shifted.mcap");
    let mut w = LogWriter::create(&shifted).unwrap();
    const LATE_NS: u64 = 4_000_000;
    for m in read_messages(&log).unwrap() {
        let schema = match (&m.schema_name, &m.schema_encoding, &m.schema_data) {
            (Some(n), Some(e), Some(d)) => Some((n.as_str(), e.as_str(), &d[..])),
            _ => None,
        };
        let id = w.channel(&m.topic, &m.message_encoding, schema).unwrap();
        if m.topic == topics::DEPTH {
            let mut img: ImageMsg = wire::decode(&m.data).unwrap();
            let ns = u64::from(img.header.nanosec) + LATE_NS;
            img.header.sec += i32::try_from(ns / 1_000_000_000).unwrap();
            img.header.nanosec = u32::try_from(ns % 1_000_000_000).unwrap();
            w.write(id, m.log_time_ns + LATE_NS, &wire::encode(&img)).unwrap();
        } else {
            w.write(id, m.log_time_ns, &m.data).unwrap();
        }
    }
    w.finish().unwrap();
    // The VIO with the simulator's front-end tuning (what `chiro run` picks on a simulated log).
    let odometry = "[estimator]\nenabled = true\nmode = \"vio\"\nvio_grid_cell_px = 16\nvio_min_corner_score = 0.5\n\
                    vio_min_tracked = 8\n[runtime]\npose_source = \"estimator\"\n";
    let (out, summary) = run_twice(tmp.path(), &shifted, odometry);
    let c = final_stage_diagnostics(&out, "tsdf")["counters"].clone();
    let frames = c["depth_frames"].as_u64().unwrap();
    let fused = c["frames_integrated"].as_u64().unwrap();
    eprintln!("{summary}\ntsdf: {c}");
    // As many as with equal stamps (run_without_a_config_is_the_whole_system: 44 of 81).
    assert!(frames >= 80 && fused * 5 >= frames * 2, "{fused} of {frames} frames fused: {c}");
    let poses: Vec<chiro_runtime::wire::PoseStampedMsg> = read_messages(&out)
        .unwrap()
        .iter()
        .filter(|m| m.topic == chiro_runtime::estimator_stage::CAMERA_POSE)
        .map(|m| wire::decode(&m.data).unwrap())
        .collect();
    let moved = poses.iter().filter(|p| p.position.x.abs() + p.position.y.abs() + p.position.z.abs() > 0.05).count();
    assert!(moved > poses.len() / 2, "{moved} of {} camera poses moved from the start", poses.len());
    // Exact stamps only: no depth pairs with its colour, the map gets no pose, the run fails.
    let exact = whole_config(tmp.path(), "exact.toml", &format!("{odometry}sync_tolerance_s = 0.0\n"));
    let e = chiro(&["run", s(&shifted), "-o", s(&tmp.path().join("e.mcap")), "-c", s(&exact)]);
    let stderr = String::from_utf8_lossy(&e.stderr);
    assert_eq!(e.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("stage tsdf took"), "{stderr}");
}
