//! The chiro pipeline: stages over iceoryx2, MCAP record and replay, and the configuration.
//! The only crate that knows transports and file formats.
//!
//! Built so far: the configuration file ([`config::Config`]): one TOML table per crate, typed,
//! unknown fields rejected with their place named, validated once at start.
//!
//! ```
//! use chiro_runtime::config::Config;
//! let cfg = Config::from_toml_str("[tsdf]\nvoxel_size_m = 0.1\ntruncation_m = 0.3\n", "inline").unwrap();
//! assert_eq!(cfg.tsdf.voxel_size_m, 0.1);
//! assert!(Config::from_toml_str("[tsdf]\nvoxel_size = 0.1\n", "inline").is_err());
//! ```
#![warn(missing_docs)]

pub mod config;
