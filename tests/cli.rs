//! The `chiro` binary's command layer: help, verbosity, exit codes.
#![allow(clippy::expect_used, clippy::unwrap_used)]

use std::process::Command;

fn chiro(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_chiro")).args(args).output().expect("the chiro binary runs")
}

#[test]
fn help_lists_every_subcommand() {
    let out = chiro(&["--help"]);
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    let expected = [
        "run", "node", "replay", "record", "info", "import", "export", "sim", "demo", "fuse", "segment", "gnss", "hsg",
    ];
    for name in expected {
        assert!(
            text.lines().any(|l| l.trim_start().starts_with(&format!("{name} "))),
            "`{name}` missing from:\n{text}"
        );
    }
    assert!(text.contains("--verbose"));
}

#[test]
fn every_subcommand_has_help() {
    let mut checked = 0;
    for name in
        ["run", "node", "replay", "record", "info", "import", "export", "sim", "demo", "fuse", "segment", "gnss", "hsg"]
    {
        let out = chiro(&[name, "--help"]);
        assert!(out.status.success(), "`chiro {name} --help` failed");
        assert!(!out.stdout.is_empty());
        checked += 1;
    }
    assert_eq!(checked, 13);
}

#[test]
fn usage_errors_exit_non_zero() {
    let out = chiro(&["no-such-command"]);
    assert!(!out.status.success());
    assert_eq!(out.status.code(), Some(2), "clap's usage error code");
    let out = chiro(&["-vvv", "info"]);
    assert!(!out.status.success(), "missing FILE must fail");
}

#[test]
fn run_print_config_shows_the_effective_toml() {
    let dir = std::env::temp_dir().join(format!("chiro-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let cfg = dir.join("c.toml");
    std::fs::write(&cfg, "[runtime]\nqueue_capacity = 3\n").unwrap();
    let out = chiro(&["run", "--print-config", "-c", cfg.to_str().unwrap()]);
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    // The file's value, and the defaults of everything it left out.
    assert!(text.contains("queue_capacity = 3") && text.contains("voxel_size_m"), "{text}");
    std::fs::write(&cfg, "[runtime]\nqueue_capasity = 3\n").unwrap();
    let out = chiro(&["run", "--print-config", "-c", cfg.to_str().unwrap()]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("queue_capasity"));
    let out = chiro(&["run", "x.mcap", "-o", "y.mcap", "--loop", "0"]);
    assert_eq!(out.status.code(), Some(2), "--loop 0 is a usage error");
    let _ = std::fs::remove_dir_all(&dir);
}

/// `chiro info` on every shared MCAP file: the good ones exit 0, the broken ones (a chunk that
/// is not closed; a chunk whose messages name a channel defined nowhere, which the Python
/// reader rejects too) exit 1 with one error naming the file, and none panics.
#[test]
fn info_on_every_shared_mcap_file_exits_cleanly() {
    let dir = std::env::var_os("CHIRO_DATA_DIR")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data"))
        .join("mcap");
    if !dir.is_dir() {
        assert!(std::env::var_os("CI").is_none(), "the shared data is missing in CI (set CHIRO_DATA_DIR)");
        eprintln!("SKIP: no {} (set CHIRO_DATA_DIR)", dir.display());
        return;
    }
    let broken = ["chunk_not_closed.mcap", "zstd_chunk_with_padding.mcap"];
    let mut seen = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        let name = path.file_name().unwrap().to_string_lossy().into_owned();
        let out = chiro(&["info", path.to_str().unwrap()]);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!stderr.contains("panicked"), "{name}: {stderr}");
        if broken.contains(&name.as_str()) {
            assert_eq!(out.status.code(), Some(1), "{name}");
            assert!(stderr.contains("Error:") && stderr.contains(&name), "{name}: {stderr}");
            assert!(String::from_utf8_lossy(&out.stdout).contains("damaged:   yes"));
        } else {
            assert!(out.status.success(), "{name}: {stderr}");
        }
        seen += 1;
    }
    assert!(seen >= 7);
}

/// A bag whose topics differ from chiro's: the 7-Scenes import with its color, depth and
/// camera-info topics renamed. With the default config `chiro run` sees no camera and makes no
/// mesh; with `[runtime.topics]` naming them the lock-step output is byte for byte the output
/// of the original log (the inputs are renamed to chiro's names as they are read).
#[test]
fn run_reads_a_log_with_configured_topic_names() {
    use chiro_runtime::import::topics;
    let data = std::env::var_os("CHIRO_DATA_DIR")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data"))
        .join("rgbd-7scenes");
    if !data.is_dir() {
        assert!(std::env::var_os("CI").is_none(), "the shared data is missing in CI (set CHIRO_DATA_DIR)");
        eprintln!("SKIP: no {} (set CHIRO_DATA_DIR)", data.display());
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let p = |n: &str| tmp.path().join(n).to_str().unwrap().to_owned();
    let out = chiro(&["import", "rgbd-folder", data.to_str().unwrap(), "-o", &p("in.mcap"), "--max-frames", "2"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let renames = [(topics::COLOR, "/cam/rgb"), (topics::DEPTH, "/cam/depth"), (topics::COLOR_INFO, "/cam/info")];
    let mut w = chiro_runtime::log::LogWriter::create(std::path::Path::new(&p("renamed.mcap"))).unwrap();
    for m in chiro_runtime::log::read_messages(std::path::Path::new(&p("in.mcap"))).unwrap() {
        let topic = renames.iter().find(|(from, _)| *from == m.topic).map_or(m.topic.as_str(), |(_, to)| to);
        let schema = match (&m.schema_name, &m.schema_encoding, &m.schema_data) {
            (Some(n), Some(e), Some(d)) => Some((n.as_str(), e.as_str(), &d[..])),
            _ => None,
        };
        let id = w.channel(topic, &m.message_encoding, schema).unwrap();
        w.write(id, m.log_time_ns, &m.data).unwrap();
    }
    w.finish().unwrap();
    std::fs::write(
        p("topics.toml"),
        "[runtime.topics]\ncolor = \"/cam/rgb\"\ndepth = \"/cam/depth\"\ncolor_info = \"/cam/info\"\n",
    )
    .unwrap();
    let printed = chiro(&["run", "--print-config", "-c", &p("topics.toml")]);
    let text = String::from_utf8_lossy(&printed.stdout);
    assert!(text.contains("[runtime.topics]") && text.contains("depth = \"/cam/depth\""), "{text}");
    assert!(text.contains(&format!("imu = \"{}\"", topics::IMU)), "the defaults are shown: {text}");
    let run = |input: &str, output: &str, cfg: Option<&str>| {
        let mut args = vec!["run", input, "-o", output, "--pace", "lockstep"];
        if let Some(c) = cfg {
            args.extend(["-c", c]);
        }
        let out = chiro(&args);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        chiro_runtime::log::read_messages(std::path::Path::new(output)).unwrap()
    };
    let mesh = |msgs: &[chiro_runtime::log::LogMessage]| msgs.iter().filter(|m| m.topic.contains("mesh")).count();
    let original = run(&p("in.mcap"), &p("a.mcap"), None);
    assert!(mesh(&original) > 0, "the original log makes a mesh");
    // Without the topics config the camera is not found: no depth, no map, and the run warns
    // that its TSDF stage had nothing to map.
    let blind = chiro(&["run", &p("renamed.mcap"), "-o", &p("b.mcap")]);
    let stderr = String::from_utf8_lossy(&blind.stderr);
    assert!(blind.status.success(), "{stderr}");
    assert!(stderr.contains("warning: stage tsdf did no work: no depth images came on"), "{stderr}");
    let blind = chiro_runtime::log::read_messages(std::path::Path::new(&p("b.mcap"))).unwrap();
    assert_eq!(mesh(&blind), 0);
    let configured = run(&p("renamed.mcap"), &p("c.mcap"), Some(&p("topics.toml")));
    assert!(mesh(&configured) > 0);
    assert_eq!(std::fs::read(p("a.mcap")).unwrap(), std::fs::read(p("c.mcap")).unwrap());
}

/// A 1 s simulated flight at 32x24 (11 frames, 2 GNSS epochs): a small log for the commands below.
fn small_sim_log(dir: &std::path::Path) -> std::path::PathBuf {
    let log = dir.join("small.mcap");
    let out = chiro(&["sim", "--duration", "1", "--resolution", "32x24", "-o", log.to_str().unwrap()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    log
}

/// Issue 20: `chiro info LOG | head -1` and `chiro run --print-config | head -1` panicked
/// ("failed printing to stdout: Broken pipe", exit 101). Here their stdout is a pipe whose read
/// end is closed before they start, so their first write finds it closed: they must end as a
/// Unix filter does, killed by SIGPIPE, with nothing on stderr. Then `chiro info` as `| head -1`
/// runs it: one line read, the pipe closed, and no panic whichever of the two is first.
#[cfg(unix)]
#[test]
fn closed_stdout_ends_quietly_without_a_panic() {
    use std::io::BufRead as _;
    use std::os::unix::process::ExitStatusExt as _;
    use std::process::Stdio;
    /// SIGPIPE's number on Linux, macOS and the BSDs.
    const SIGPIPE: i32 = 13;
    let tmp = tempfile::tempdir().unwrap();
    let log = small_sim_log(tmp.path());
    let log = log.to_str().unwrap();
    let mut checked = 0;
    for args in [&["info", log][..], &["run", "--print-config"][..]] {
        let (reader, writer) = std::io::pipe().unwrap();
        drop(reader);
        let out = Command::new(env!("CARGO_BIN_EXE_chiro")).args(args).stdout(writer).output().unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_ne!(out.status.code(), Some(101), "chiro {args:?}: {stderr}");
        assert!(!stderr.contains("panicked"), "chiro {args:?}: {stderr}");
        assert_eq!(out.status.signal(), Some(SIGPIPE), "chiro {args:?} ends as a filter does: {:?}", out.status);
        assert_eq!(stderr, "", "chiro {args:?} says nothing on stderr");
        checked += 1;
    }
    assert_eq!(checked, 2);

    let mut child = Command::new(env!("CARGO_BIN_EXE_chiro"))
        .args(["info", log])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut first = String::new();
    std::io::BufReader::new(child.stdout.take().unwrap()).read_line(&mut first).unwrap();
    assert!(first.starts_with("file:") && first.contains("small.mcap"), "{first}");
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert!(out.status.success() || out.status.signal() == Some(SIGPIPE), "{:?}: {stderr}", out.status);
}

/// Issue 20: `chiro demo --duration 3` simulated, labelled and fused the whole flight, then
/// failed with "4 epochs given, 5 needed" (`window::init` needs 5 GNSS epochs; the simulator
/// gives one a second from 0 s, so 4 s is the shortest flight). Shorter ones are a usage error
/// now, naming the minimum, before anything runs. The small resolution and true labels keep a
/// demo that did start (the bug) short.
#[test]
fn demo_refuses_a_flight_too_short_for_the_ldmf_window() {
    let tmp = tempfile::tempdir().unwrap();
    let output = tmp.path().join("demo");
    let output = output.to_str().unwrap();
    let mut checked = 0;
    for duration in ["1", "3.99", "NaN", "-5"] {
        // `=`: clap would take a separate `-5` for a flag.
        let arg = format!("--duration={duration}");
        let out = chiro(&["demo", &arg, "--resolution", "32x24", "--true-labels", "-o", output]);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "--duration {duration}: {stderr}");
        assert!(stderr.contains("--duration") && stderr.contains("at least 4 s"), "--duration {duration}: {stderr}");
        assert!(stderr.contains("5 GNSS epochs"), "{stderr}");
        checked += 1;
    }
    assert_eq!(checked, 4);
    assert!(!tmp.path().join("demo").exists(), "the refused demo wrote nothing");
    // The minimum itself parses (clap checks `--duration 4` before `--help` ends the command).
    let out = chiro(&["demo", "--duration", "4", "--help"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stdout).contains("at least 4"));
    let out = chiro(&["demo", "--duration", "3", "--help"]);
    assert_eq!(out.status.code(), Some(2), "and 3 does not");
}

/// Issue 20: every command that opens an iceoryx2 node printed iceoryx2's "No config file was
/// loaded, a config with default values will be used." on stderr (this machine has no iceoryx2
/// config file, nor has CI's). The lookup is quiet now; with `IOX2_LOG_LEVEL` set iceoryx2 logs
/// as asked, which shows the warning is there to be hidden.
#[test]
fn run_prints_no_iceoryx2_config_warning() {
    const WARNING: &str = "No config file was loaded";
    let tmp = tempfile::tempdir().unwrap();
    let log = small_sim_log(tmp.path());
    let run = |output: &str, log_level: Option<&str>| {
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_chiro"));
        cmd.args(["run", log.to_str().unwrap(), "-o", output, "--pace", "lockstep"]);
        match log_level {
            Some(level) => cmd.env("IOX2_LOG_LEVEL", level),
            None => cmd.env_remove("IOX2_LOG_LEVEL"),
        };
        let out = cmd.output().unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
        assert!(!stderr.contains("panicked"), "{stderr}");
        // The pipeline ran and finished its output (the 1 s flight is too short for the VIO to
        // give the map a pose, so the run itself reports a stage that did no work).
        let read = |p: &str| chiro_runtime::log::read_messages(std::path::Path::new(p)).unwrap().len();
        assert!(read(output) >= read(log.to_str().unwrap()), "{stderr}");
        stderr
    };
    let quiet = run(tmp.path().join("quiet.mcap").to_str().unwrap(), None);
    assert!(quiet.contains("chiro run: estimator:"), "{quiet}");
    assert!(!quiet.contains(WARNING), "{quiet}");
    let asked = run(tmp.path().join("asked.mcap").to_str().unwrap(), Some("warn"));
    assert!(asked.contains(WARNING), "IOX2_LOG_LEVEL=warn shows iceoryx2's lookup: {asked}");
}

/// A rosbag2 directory (`ros2 bag record -s mcap`: `metadata.yaml` beside the `.mcap`) is read
/// as its MCAP file; one with several files is refused naming them (issue 20: it failed with
/// "Is a directory").
#[test]
fn run_reads_a_rosbag2_directory() {
    let tmp = tempfile::tempdir().unwrap();
    let p = |n: &str| tmp.path().join(n).to_str().unwrap().to_owned();
    let bag = tmp.path().join("bag");
    std::fs::create_dir(&bag).unwrap();
    let sim = chiro(&["sim", "--duration", "1", "--resolution", "32x24", "-o", &p("bag/bag_0.mcap")]);
    assert!(sim.status.success(), "{}", String::from_utf8_lossy(&sim.stderr));
    std::fs::write(
        bag.join("metadata.yaml"),
        "rosbag2_bagfile_information:\n  version: 9\n  storage_identifier: mcap\n  relative_file_paths:\n    - bag_0.mcap\n  duration:\n    nanoseconds: 1000000000\n",
    )
    .unwrap();
    // The map at the simulator's poses only (every value written out, nothing chosen).
    let cfg = chiro_runtime::config::Config::default().to_toml_string();
    std::fs::write(p("c.toml"), cfg).unwrap();
    let from_dir = chiro(&["run", &p("bag"), "-o", &p("a.mcap"), "-c", &p("c.toml")]);
    assert!(from_dir.status.success(), "{}", String::from_utf8_lossy(&from_dir.stderr));
    let from_file = chiro(&["run", &p("bag/bag_0.mcap"), "-o", &p("b.mcap"), "-c", &p("c.toml")]);
    assert!(from_file.status.success(), "{}", String::from_utf8_lossy(&from_file.stderr));
    assert_eq!(std::fs::read(p("a.mcap")).unwrap(), std::fs::read(p("b.mcap")).unwrap());
    // Split bags: refused, naming the files.
    std::fs::remove_file(bag.join("metadata.yaml")).unwrap();
    std::fs::copy(bag.join("bag_0.mcap"), bag.join("bag_1.mcap")).unwrap();
    let split = chiro(&["run", &p("bag"), "-o", &p("c.mcap")]);
    let stderr = String::from_utf8_lossy(&split.stderr);
    assert_eq!(split.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains("not a rosbag2 directory of one MCAP file: 2 files") && stderr.contains("bag_1.mcap"),
        "{stderr}"
    );
}

/// A log cut short (a recorder killed mid-flight): `chiro run` processes every message before
/// the damage, finishes its output with them, and then fails naming the damage.
#[test]
fn run_on_a_truncated_log_keeps_what_came_before_the_damage() {
    let tmp = tempfile::tempdir().unwrap();
    let p = |n: &str| tmp.path().join(n).to_str().unwrap().to_owned();
    let sim = chiro(&["sim", "--duration", "3", "--resolution", "160x120", "-o", &p("full.mcap")]);
    assert!(sim.status.success(), "{}", String::from_utf8_lossy(&sim.stderr));
    let bytes = std::fs::read(p("full.mcap")).unwrap();
    std::fs::write(p("cut.mcap"), &bytes[..bytes.len() * 2 / 3]).unwrap();
    std::fs::write(p("c.toml"), chiro_runtime::config::Config::default().to_toml_string()).unwrap();
    let out = chiro(&["run", &p("cut.mcap"), "-o", &p("out.mcap"), "-c", &p("c.toml")]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("not a finished MCAP file") && stderr.contains("output is finished"), "{stderr}");
    let n = stderr.split(" messages before it were processed").next().and_then(|s| s.rsplit(' ').next());
    let processed: usize = n.and_then(|n| n.parse().ok()).unwrap_or_else(|| panic!("{stderr}"));
    let written = chiro_runtime::log::read_messages(std::path::Path::new(&p("out.mcap"))).unwrap();
    assert!(processed > 100, "{stderr}");
    assert!(written.len() >= processed, "{} written, {processed} processed", written.len());
}
