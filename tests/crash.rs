//! Crashes and signals around the `chiro` binary: kill -9 during `chiro run -o` and `chiro
//! record` keeps every finished chunk readable; SIGTERM finishes the log; a killed `chiro
//! replay` leaves nothing that blocks the next one. Counts are checked against the Python
//! `mcap` stream reader where the project venv has it.
#![allow(clippy::expect_used, clippy::unwrap_used)]

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use chiro_runtime::import::topics;
use chiro_runtime::log::LogWriter;
use chiro_runtime::wire::{Header, PoseStampedMsg, Quaternion, Vector3};

const CHUNK_BYTES: u64 = 4096;

/// How long a test waits for one event (a line on a child's stderr, a process's exit, a file
/// size): generous, because under a load of 14 on two cores a debug `chiro` has taken more
/// than a minute to start and set up its services, but bounded, so a hang fails the test with
/// what was seen instead of blocking the suite.
const EVENT_TIMEOUT: Duration = Duration::from_secs(240);

fn chiro() -> Command {
    Command::new(env!("CARGO_BIN_EXE_chiro"))
}

/// A log of `n` ground-truth poses at 100 Hz.
fn pose_log(path: &Path, n: u32) {
    let mut w = LogWriter::create(path).unwrap();
    for i in 0..n {
        let t_ns = u64::from(i) * 10_000_000;
        let msg = PoseStampedMsg {
            header: Header {
                sec: (t_ns / 1_000_000_000) as i32,
                nanosec: (t_ns % 1_000_000_000) as u32,
                frame_id: "world".into(),
            },
            position: Vector3 { x: f64::from(i) * 0.01, y: 0.0, z: 1.0 },
            orientation: Quaternion { x: 0.0, y: 0.0, z: 0.0, w: 1.0 },
        };
        w.write_ros(topics::GROUND_TRUTH_POSE, t_ns, &msg).unwrap();
    }
    w.finish().unwrap();
}

fn wait_for_bytes(path: &Path, bytes: u64, child: &mut Child) {
    let t0 = Instant::now();
    while std::fs::metadata(path).map_or(0, |m| m.len()) < bytes {
        assert!(
            child.try_wait().unwrap().is_none(),
            "the process ended before writing {bytes} B to {}",
            path.display()
        );
        assert!(t0.elapsed() < EVENT_TIMEOUT, "{} did not reach {bytes} B", path.display());
        std::thread::sleep(Duration::from_millis(20));
    }
}

struct Info {
    ok: bool,
    messages: u64,
    stdout: String,
    stderr: String,
}

fn info(path: &Path) -> Info {
    let out = chiro().arg("info").arg(path).output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    let messages = stdout
        .lines()
        .find_map(|l| l.strip_prefix("messages:"))
        .map(|n| n.trim().parse().unwrap())
        .expect("chiro info prints a message count");
    Info { ok: out.status.success(), messages, stdout, stderr: String::from_utf8_lossy(&out.stderr).into_owned() }
}

/// Messages the Python `mcap` stream reader yields before the file's damage, if the venv has it.
fn python_count(path: &Path) -> Option<u64> {
    let py = Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python");
    let script = r#"
import sys
from mcap.stream_reader import StreamReader
from mcap.records import Message
n = 0
try:
    with open(sys.argv[1], 'rb') as f:
        for r in StreamReader(f, skip_magic=False, emit_chunks=False, validate_crcs=True).records:
            if isinstance(r, Message):
                n += 1
except Exception:
    pass
print(n)
"#;
    let out = Command::new(&py).arg("-c").arg(script).arg(path).output().ok()?;
    if !out.status.success() {
        eprintln!("SKIP python oracle: {}", String::from_utf8_lossy(&out.stderr));
        return None;
    }
    String::from_utf8_lossy(&out.stdout).trim().parse().ok()
}

/// After a kill -9: `chiro info` fails naming the unfinished record, has read everything up
/// to it (what is lost is less than one chunk) and agrees with the Python reader.
fn check_killed_log(path: &Path) -> u64 {
    let i = info(path);
    assert!(!i.ok, "an unfinished log must not pass:\n{}", i.stdout);
    assert!(i.stderr.contains("not a finished MCAP file"), "{}", i.stderr);
    assert!(i.messages > 0, "{}\n{}", i.stdout, i.stderr);
    // "... it ends inside or before the record at byte N ...": the bytes after N are the
    // chunk being written, compressed: less than one chunk.
    let at: u64 = i.stderr.split("record at byte ").nth(1).unwrap().split_whitespace().next().unwrap().parse().unwrap();
    let len = std::fs::metadata(path).unwrap().len();
    assert!(len - at < CHUNK_BYTES + 512, "{} B after the last whole record at {at} of {len}", len - at);
    match python_count(path) {
        Some(n) => assert_eq!(i.messages, n, "python's stream reader reads {n} messages"),
        None => eprintln!("SKIP: no Python mcap reader for the cross-check"),
    }
    i.messages
}

fn tmp() -> tempfile::TempDir {
    tempfile::tempdir().unwrap()
}

fn config(dir: &Path) -> PathBuf {
    let cfg = dir.join("c.toml");
    std::fs::write(&cfg, format!("[runtime]\nchunk_bytes = {CHUNK_BYTES}\n")).unwrap();
    cfg
}

#[test]
fn kill_9_during_run_keeps_every_finished_chunk() {
    let d = tmp();
    let (input, out) = (d.path().join("in.mcap"), d.path().join("out.mcap"));
    pose_log(&input, 3000);
    let mut child = chiro()
        .args(["run", "--pace", "realtime", "-c"])
        .arg(config(d.path()))
        .arg(&input)
        .arg("-o")
        .arg(&out)
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    wait_for_bytes(&out, 6 * CHUNK_BYTES, &mut child);
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    let n = check_killed_log(&out);
    assert!(n < 3 * 3000, "{n}");
}

#[test]
fn kill_9_during_record_keeps_every_finished_chunk() {
    let d = tmp();
    let (input, out) = (d.path().join("in.mcap"), d.path().join("rec.mcap"));
    pose_log(&input, 3000);
    let prefix = format!("chiro-crash-{}", std::process::id());
    let mut rec = chiro()
        .args(["record", "--chunk-bytes", &CHUNK_BYTES.to_string(), "--prefix", &prefix, "-o"])
        .arg(&out)
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    let mut replay = chiro().args(["replay", "--prefix", &prefix]).arg(&input).stdout(Stdio::null()).spawn().unwrap();
    wait_for_bytes(&out, 4 * CHUNK_BYTES, &mut rec);
    rec.kill().unwrap();
    rec.wait().unwrap();
    replay.kill().unwrap();
    replay.wait().unwrap();
    check_killed_log(&out);
    // The next process of the pipeline reports both dead stages and removes what they left.
    let next = chiro().args(["replay", "--seek", "1000", "--prefix", &prefix]).arg(&input).output().unwrap();
    assert!(next.status.success());
    let stderr = String::from_utf8_lossy(&next.stderr);
    assert!(stderr.contains("stage recorder") && stderr.contains("stage source"), "{stderr}");
}

fn sigterm(child: &Child) {
    let st = Command::new("kill").args(["-TERM", &child.id().to_string()]).status().unwrap();
    assert!(st.success());
}

fn wait_exit(child: &mut Child) -> std::process::ExitStatus {
    let t0 = Instant::now();
    loop {
        if let Some(st) = child.try_wait().unwrap() {
            return st;
        }
        assert!(t0.elapsed() < EVENT_TIMEOUT, "no exit {EVENT_TIMEOUT:?} after SIGTERM");
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn sigterm_during_run_finishes_a_readable_log() {
    let d = tmp();
    let (input, out) = (d.path().join("in.mcap"), d.path().join("out.mcap"));
    pose_log(&input, 3000);
    let mut child = chiro()
        .args(["run", "--pace", "realtime", "-c"])
        .arg(config(d.path()))
        .arg(&input)
        .arg("-o")
        .arg(&out)
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    wait_for_bytes(&out, 3 * CHUNK_BYTES, &mut child);
    sigterm(&child);
    assert!(wait_exit(&mut child).success());
    let i = info(&out);
    assert!(i.ok, "{}\n{}", i.stdout, i.stderr);
    assert!(i.messages > 0 && i.messages < 3 * 3000 + 30, "{}", i.stdout);
    // The final diagnostics record that the input was cut short.
    let msgs = chiro_runtime::log::read_messages(&out).unwrap();
    let last = msgs.iter().rev().find(|m| m.topic == topics::DIAGNOSTICS).unwrap();
    let text = String::from_utf8_lossy(&last.data);
    assert!(text.contains("\"stopped_early\":true") && text.contains("\"final\":true"), "{text}");
}

/// A `chiro replay` killed with -9 leaves its publisher behind in shared memory; the next replay
/// on the same services must start (dead-node cleanup), and a recorder stopped with SIGTERM
/// must finish a readable log with what it received.
#[test]
fn killed_replay_does_not_block_the_next_and_sigterm_finishes_the_recording() {
    let d = tmp();
    let (input, out) = (d.path().join("in.mcap"), d.path().join("rec.mcap"));
    pose_log(&input, 200); // 2 s in real time
    let prefix = format!("chiro-stale-{}", std::process::id());
    let mut first = chiro().args(["replay", "--prefix", &prefix]).arg(&input).stdout(Stdio::null()).spawn().unwrap();
    std::thread::sleep(Duration::from_millis(700));
    assert!(first.try_wait().unwrap().is_none(), "the first replay ended early");
    first.kill().unwrap();
    first.wait().unwrap();

    let mut rec = chiro().args(["record", "--prefix", &prefix, "-o"]).arg(&out).stdout(Stdio::piped()).spawn().unwrap();
    std::thread::sleep(Duration::from_millis(300));
    let second = chiro().args(["replay", "--prefix", &prefix]).arg(&input).output().unwrap();
    assert!(second.status.success(), "second replay: {}", String::from_utf8_lossy(&second.stderr));
    assert!(String::from_utf8_lossy(&second.stdout).contains("published 200 messages"));
    sigterm(&rec);
    assert!(wait_exit(&mut rec).success());
    // The recorder, started after the kill, counts the dead source it cleaned.
    let mut summary = String::new();
    std::io::Read::read_to_string(&mut rec.stdout.take().unwrap(), &mut summary).unwrap();
    assert!(summary.contains("dead stage processes: 1 (source)"), "{summary}");
    let i = info(&out);
    assert!(i.ok, "{}\n{}", i.stdout, i.stderr);
    assert!(i.messages > 100, "the recorder kept only {} of 200", i.messages);
}

/// A stage process killed with -9 mid-run is started again without restarting the others: the
/// new `chiro node pose` takes over the services of the dead one (its stale publisher is
/// cleaned), and the recorder, which kept running, has poses from before the kill and after
/// the restart, and every input.
#[test]
fn a_killed_stage_process_restarts_without_the_others() {
    let d = tmp();
    let (input, out) = (d.path().join("in.mcap"), d.path().join("rec.mcap"));
    pose_log(&input, 400); // 4 s in real time
    let prefix = format!("chiro-restart-{}", std::process::id());
    let spawn = |args: &[&str]| chiro().args(args).stdout(Stdio::null()).stderr(Stdio::null()).spawn().unwrap();
    let mut rec = chiro().args(["record", "--prefix", &prefix, "-o"]).arg(&out).stdout(Stdio::null()).spawn().unwrap();
    let mut node = spawn(&["node", "pose", "--prefix", &prefix]);
    std::thread::sleep(Duration::from_millis(500));
    let mut replay = chiro().args(["replay", "--prefix", &prefix]).arg(&input).stdout(Stdio::null()).spawn().unwrap();
    std::thread::sleep(Duration::from_millis(1200));
    node.kill().unwrap();
    node.wait().unwrap();
    std::thread::sleep(Duration::from_millis(200));
    let mut node = spawn(&["node", "pose", "--prefix", &prefix]);
    assert!(replay.wait().unwrap().success());
    for p in [&node, &rec] {
        sigterm(p);
    }
    assert!(wait_exit(&mut node).success(), "the restarted node did not end cleanly");
    assert!(wait_exit(&mut rec).success());
    let msgs = chiro_runtime::log::read_messages(&out).unwrap();
    let count = |t: &str| msgs.iter().filter(|m| m.topic == t).count();
    assert_eq!(count(topics::GROUND_TRUTH_POSE), 400, "the recorder lost inputs");
    let poses: Vec<u64> = msgs.iter().filter(|m| m.topic == topics::POSE).map(|m| m.log_time_ns).collect();
    assert!(poses.iter().any(|&t| t < 1_000_000_000), "no poses from the first node");
    assert!(poses.iter().any(|&t| t > 3_000_000_000), "no poses from the restarted node");
    assert!(poses.len() < 400, "the gap while the node was dead should be visible: {}", poses.len());
}

/// A child whose stderr lines arrive on a channel as they are written.
struct Watched {
    child: Child,
    lines: std::sync::mpsc::Receiver<String>,
    seen: Vec<String>,
}

impl Watched {
    fn spawn(cmd: &mut Command) -> Self {
        use std::io::BufRead;
        let mut child = cmd.stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
        let stderr = child.stderr.take().unwrap();
        let (tx, lines) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in std::io::BufReader::new(stderr).lines().map_while(Result::ok) {
                let _ = tx.send(line);
            }
        });
        Watched { child, lines, seen: Vec::new() }
    }

    /// Waits (at most [`EVENT_TIMEOUT`]) for a stderr line with every one of `words`; returns
    /// it. Fails early, with what was seen, if the child exits without writing it.
    fn wait_line(&mut self, words: &[&str]) -> String {
        let t0 = Instant::now();
        loop {
            if let Some(l) = self.seen.iter().find(|l| words.iter().all(|w| l.contains(w))) {
                return l.clone();
            }
            let left = EVENT_TIMEOUT.checked_sub(t0.elapsed());
            match left.map(|d| self.lines.recv_timeout(d)) {
                Some(Ok(l)) => self.seen.push(l),
                Some(Err(std::sync::mpsc::RecvTimeoutError::Disconnected)) => panic!(
                    "the child exited ({:?}) without a stderr line with {words:?}; seen:\n{}",
                    self.child.try_wait(),
                    self.seen.join("\n")
                ),
                _ => panic!("no stderr line with {words:?} in {EVENT_TIMEOUT:?}; seen:\n{}", self.seen.join("\n")),
            }
        }
    }

    /// Waits (at most [`EVENT_TIMEOUT`]) for the child to exit; its status and stdout.
    fn finish(mut self) -> (std::process::ExitStatus, String) {
        let st = wait_exit(&mut self.child);
        let mut out = String::new();
        if let Some(mut stdout) = self.child.stdout.take() {
            std::io::Read::read_to_string(&mut stdout, &mut out).unwrap();
        }
        // The rest of stderr, for the failure message.
        while let Ok(l) = self.lines.recv_timeout(Duration::from_secs(1)) {
            self.seen.push(l);
        }
        (st, format!("{out}\n{}", self.seen.join("\n")))
    }
}

/// A stage process killed with -9 is reported by the recorder, which keeps running: a warning
/// naming the stage, a `/chiro/diagnostics` message with the count and the count in its final
/// summary; its stale resources are removed so the stage starts again and its poses reach
/// the recording. Every step waits on an event (a log line, an exit), each bounded by
/// [`EVENT_TIMEOUT`]; there are no fixed sleeps.
#[test]
fn a_killed_stage_process_is_reported_by_the_recorder() {
    let d = tmp();
    let (input, out) = (d.path().join("in.mcap"), d.path().join("rec.mcap"));
    pose_log(&input, 100); // 1 s in real time
    let prefix = format!("chiro-dead-{}", std::process::id());
    let mut rec = Watched::spawn(chiro().args(["-v", "record", "--prefix", &prefix, "-o"]).arg(&out));
    rec.wait_line(&["chiro-record@", "dead node(s) cleaned"]);
    let mut node = Watched::spawn(chiro().args(["-v", "node", "pose", "--prefix", &prefix]));
    node.wait_line(&["chiro-node-pose@", "dead node(s) cleaned"]);
    let pid = node.child.id();
    // The recorder has seen the first node running before it is killed.
    rec.wait_line(&["stage pose", &format!("process {pid}"), "is running"]);
    node.child.kill().unwrap(); // SIGKILL
    node.child.wait().unwrap();
    let warning = rec.wait_line(&["stage pose", "died"]);
    assert!(warning.contains(&format!("process {pid}")) && warning.contains("WARN"), "{warning}");

    let mut node = Watched::spawn(chiro().args(["-v", "node", "pose", "--prefix", &prefix]));
    node.wait_line(&["chiro-node-pose@", "dead node(s) cleaned"]);
    let restarted = node.child.id();
    rec.wait_line(&["stage pose", &format!("process {restarted}"), "is running"]);
    let replay = Watched::spawn(chiro().args(["replay", "--prefix", &prefix]).arg(&input));
    let (st, text) = replay.finish();
    assert!(st.success(), "replay: {text}");
    sigterm(&node.child);
    let (st, text) = node.finish();
    assert!(st.success(), "the restarted node did not end cleanly: {text}");
    sigterm(&rec.child);
    let (st, summary) = rec.finish();
    assert!(st.success(), "{summary}");
    assert!(summary.contains("dead stage processes: 1 (pose)"), "{summary}");

    let msgs = chiro_runtime::log::read_messages(&out).unwrap();
    let diag: Vec<String> = msgs
        .iter()
        .filter(|m| m.topic == topics::DIAGNOSTICS)
        .map(|m| String::from_utf8_lossy(&m.data).into_owned())
        .filter(|d| d.contains("\"event\":\"stage_died\""))
        .collect();
    assert_eq!(diag.len(), 1, "{diag:?}");
    for field in ["\"event\":\"stage_died\"", "\"stage\":\"pose\"", "\"dead_stages\":1", &format!("\"pid\":{pid}")] {
        assert!(diag[0].contains(field), "{field} in {}", diag[0]);
    }
    assert_eq!(msgs.iter().filter(|m| m.topic == topics::GROUND_TRUTH_POSE).count(), 100);
    assert!(msgs.iter().any(|m| m.topic == topics::POSE), "no poses from the restarted node");
}

/// `chiro node tsdf` killed with -9 in the middle of a replayed simulated flight and started
/// again: the recorder (which kept running) reports the death and both starts on
/// `/chiro/diagnostics`, has every input, and mesh blocks from the first process and from the
/// restarted one (made from frames after the restart).
#[test]
fn a_killed_tsdf_process_restarts_and_its_mesh_continues() {
    let d = tmp();
    let (input, out) = (d.path().join("sim.mcap"), d.path().join("rec.mcap"));
    let sim = chiro()
        .args(["sim", "--scenario", "apartment", "--duration", "4", "--resolution", "80x60", "-o"])
        .arg(&input)
        .output()
        .unwrap();
    assert!(sim.status.success(), "{}", String::from_utf8_lossy(&sim.stderr));
    let first_ns = chiro_runtime::log::read_messages(&input).unwrap().iter().map(|m| m.log_time_ns).min().unwrap();
    let prefix = format!("chiro-tsdf-restart-{}", std::process::id());
    let mut rec = Watched::spawn(chiro().args(["-v", "record", "--prefix", &prefix, "-o"]).arg(&out));
    rec.wait_line(&["chiro-record@", "dead node(s) cleaned"]);
    let mut node = Watched::spawn(chiro().args(["-v", "node", "tsdf", "--prefix", &prefix]));
    node.wait_line(&["chiro-node-tsdf@", "dead node(s) cleaned"]);
    std::thread::sleep(Duration::from_millis(500));
    let t0 = Instant::now();
    let mut replay = chiro().args(["replay", "--prefix", &prefix]).arg(&input).stdout(Stdio::null()).spawn().unwrap();
    std::thread::sleep(Duration::from_millis(1500));
    node.child.kill().unwrap(); // SIGKILL
    let pid = node.child.id();
    node.child.wait().unwrap();
    rec.wait_line(&["stage tsdf", "died", &format!("process {pid}")]);
    let mut node = Watched::spawn(chiro().args(["-v", "node", "tsdf", "--prefix", &prefix]));
    node.wait_line(&["chiro-node-tsdf@", "dead node(s) cleaned"]);
    let restarted_s = t0.elapsed().as_secs_f64();
    assert!(replay.wait().unwrap().success());
    assert!(restarted_s < 3.5, "the restart took until {restarted_s:.1} s of the 4 s replay");
    sigterm(&node.child);
    assert!(wait_exit(&mut node.child).success(), "the restarted node did not end cleanly");
    sigterm(&rec.child);
    assert!(wait_exit(&mut rec.child).success());

    let msgs = chiro_runtime::log::read_messages(&out).unwrap();
    let inputs = chiro_runtime::log::read_messages(&input).unwrap();
    let count = |m: &[chiro_runtime::log::LogMessage], t: &str| m.iter().filter(|m| m.topic == t).count();
    assert_eq!(count(&msgs, topics::DEPTH), count(&inputs, topics::DEPTH), "the recorder lost inputs");
    let mesh: Vec<f64> = msgs
        .iter()
        .filter(|m| m.topic == chiro_runtime::tsdf_stage::MESH_TOPIC)
        .map(|m| (m.log_time_ns - first_ns) as f64 * 1e-9)
        .collect();
    assert!(mesh.iter().any(|&t| t < 1.5), "no mesh from the first process: {mesh:?}");
    assert!(mesh.iter().any(|&t| t > restarted_s), "no mesh after the restart at {restarted_s:.1} s: {mesh:?}");
    let events: Vec<serde_json::Value> = msgs
        .iter()
        .filter(|m| m.topic == topics::DIAGNOSTICS)
        .filter_map(|m| serde_json::from_slice(&m.data).ok())
        .filter(|v: &serde_json::Value| v["stage"] == "tsdf")
        .collect();
    let died = events.iter().filter(|v| v["event"] == "stage_died" && v["pid"] == pid).count();
    let started = events.iter().filter(|v| v["event"] == "stage_started").count();
    assert_eq!((died, started), (1, 2), "{events:?}");
}

/// `chiro node pose --restart` supervises the stage: its process killed with -9 is reported by
/// the recorder (which keeps running) and started again by the supervisor alone, without
/// touching the recorder; the restarted process's poses reach the recording; SIGTERM to the
/// supervisor ends the stage cleanly and then the supervisor. Waits on events only.
#[test]
fn a_supervised_stage_process_is_restarted_automatically() {
    let d = tmp();
    let (input, out) = (d.path().join("in.mcap"), d.path().join("rec.mcap"));
    pose_log(&input, 100); // 1 s in real time
    let prefix = format!("chiro-supervised-{}", std::process::id());
    let mut rec = Watched::spawn(chiro().args(["-v", "record", "--prefix", &prefix, "-o"]).arg(&out));
    rec.wait_line(&["chiro-record@", "dead node(s) cleaned"]);
    let mut sup = Watched::spawn(chiro().args(["-v", "node", "pose", "--restart", "--prefix", &prefix]));
    let pid_in = |line: &str| -> u32 {
        line.split("as process ").nth(1).unwrap().split_whitespace().next().unwrap().parse().unwrap()
    };
    let first = pid_in(&sup.wait_line(&["supervisor: stage pose started as process", "0 restart(s)"]));
    rec.wait_line(&["stage pose", &format!("process {first}"), "is running"]);
    let st = Command::new("kill").args(["-KILL", &first.to_string()]).status().unwrap();
    assert!(st.success());
    rec.wait_line(&["stage pose", "died", &format!("process {first}")]);
    sup.wait_line(&["supervisor: stage pose", &format!("process {first}"), "died", "restarting"]);
    let second = pid_in(&sup.wait_line(&["supervisor: stage pose started as process", "1 restart(s)"]));
    assert_ne!(first, second);
    rec.wait_line(&["stage pose", &format!("process {second}"), "is running"]);
    sup.wait_line(&["stage pose: subscribed to", "processing"]);
    let replay = Watched::spawn(chiro().args(["replay", "--prefix", &prefix]).arg(&input));
    let (st, text) = replay.finish();
    assert!(st.success(), "replay: {text}");
    sigterm(&sup.child);
    let (st, text) = sup.finish();
    assert!(st.success(), "the supervisor did not end cleanly: {text}");
    assert!(text.contains(&format!("stage pose (process {second}) ended")), "{text}");
    sigterm(&rec.child);
    let (st, summary) = rec.finish();
    assert!(st.success(), "{summary}");
    assert!(summary.contains("dead stage processes: 1 (pose)"), "{summary}");
    let msgs = chiro_runtime::log::read_messages(&out).unwrap();
    let died: Vec<serde_json::Value> = msgs
        .iter()
        .filter(|m| m.topic == topics::DIAGNOSTICS)
        .filter_map(|m| serde_json::from_slice(&m.data).ok())
        .filter(|v: &serde_json::Value| v["event"] == "stage_died")
        .collect();
    assert_eq!(died.len(), 1, "{died:?}");
    assert_eq!((died[0]["stage"].as_str(), died[0]["pid"].as_u64()), (Some("pose"), Some(u64::from(first))));
    assert_eq!(msgs.iter().filter(|m| m.topic == topics::GROUND_TRUTH_POSE).count(), 100);
    assert!(msgs.iter().any(|m| m.topic == topics::POSE), "no poses from the restarted process");
}
