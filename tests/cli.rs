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
