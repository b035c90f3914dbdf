//! One module per subcommand: its clap arguments and its `run`.
//!
//! A subcommand whose issue has not landed yet returns [`not_built`]: it says so and the
//! process exits non-zero. It never pretends to have done the work.

pub mod demo;
pub mod export;
pub mod fuse;
pub mod gnss;
pub mod hsg;
pub mod import;
pub mod info;
pub mod node;
pub mod record;
pub mod replay;
pub mod run;
pub mod segment;
pub mod sim;

/// The error of a subcommand that is declared but not implemented yet.
pub fn not_built(command: &str, what: &str) -> anyhow::Error {
    anyhow::anyhow!("`chiro {command}` is not built yet ({what}); see README.md for what works today")
}

#[cfg(test)]
mod tests {
    #[test]
    fn not_built_names_the_command_and_the_work() {
        let e = super::not_built("replay", "the iceoryx2 pipeline, issue 8").to_string();
        assert!(e.contains("`chiro replay`") && e.contains("not built yet") && e.contains("issue 8"), "{e}");
    }
}
