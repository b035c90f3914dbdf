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
