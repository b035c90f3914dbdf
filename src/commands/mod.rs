//! One module per subcommand: its clap arguments and its `run`. Every subcommand is built
//! (the last, `chiro node` for every stage, landed with issue 8).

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
