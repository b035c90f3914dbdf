//! The configuration file: one table per crate, every field with a documented default.

use std::path::Path;

use crate::estimator_stage::EstimatorStageConfig;
use crate::pipeline::RuntimeConfig;
use crate::segnet_stage::SegnetStageConfig;
use crate::tsdf_stage::{HsgStageConfig, TsdfStageConfig};

/// Why a configuration is unusable.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("cannot read config {path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
    /// Malformed TOML, an unknown field or a wrong type (the message names line and field).
    #[error("config {source_name}: {error}")]
    Parse {
        /// Where the text came from.
        source_name: String,
        /// The parse error.
        error: toml::de::Error,
    },
    /// A value out of range.
    #[error("config {source_name}: {error}")]
    Invalid {
        /// Where the text came from.
        source_name: String,
        /// What is wrong.
        error: String,
    },
}

/// The whole configuration of a `chiro run`.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// The pipeline (queues, pose source, output chunks).
    pub runtime: RuntimeConfig,
    /// The estimator stage (chiro-estimator's sliding window on IMU + raw GNSS; off by default).
    pub estimator: EstimatorStageConfig,
    /// The TSDF stage: chiro-tsdf's parameters plus the integrator and the memory bound
    /// (`integrator`, `allocation_stride`, `max_blocks`, `keep_radius_m`).
    pub tsdf: TsdfStageConfig,
    /// The segnet stage (chiro-segnet; off by default).
    pub segnet: SegnetStageConfig,
    /// The scene-graph stage (chiro-hsg over the TSDF stage's map; off by default).
    pub hsg: HsgStageConfig,
}

impl Config {
    /// Parses and validates TOML text; `source_name` names the input in errors.
    pub fn from_toml_str(text: &str, source_name: &str) -> Result<Self, ConfigError> {
        let cfg: Config =
            toml::from_str(text).map_err(|error| ConfigError::Parse { source_name: source_name.to_owned(), error })?;
        cfg.runtime.validate().map_err(|error| ConfigError::Invalid { source_name: source_name.to_owned(), error })?;
        cfg.tsdf.validate().map_err(|error| ConfigError::Invalid { source_name: source_name.to_owned(), error })?;
        cfg.estimator
            .validate()
            .map_err(|error| ConfigError::Invalid { source_name: source_name.to_owned(), error })?;
        cfg.segnet.validate().map_err(|error| ConfigError::Invalid { source_name: source_name.to_owned(), error })?;
        cfg.hsg.validate().map_err(|error| ConfigError::Invalid { source_name: source_name.to_owned(), error })?;
        Ok(cfg)
    }

    /// Reads, parses and validates a file.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path)
            .map_err(|source| ConfigError::Io { path: path.display().to_string(), source })?;
        Self::from_toml_str(&text, &path.display().to_string())
    }

    /// The effective configuration as TOML.
    pub fn to_toml_string(&self) -> String {
        toml::to_string_pretty(self).unwrap_or_default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_round_trip() {
        let cfg = Config::default();
        let text = cfg.to_toml_string();
        assert!(text.contains("voxel_size_m"), "{text}");
        assert_eq!(Config::from_toml_str(&text, "t").unwrap(), cfg);
        assert_eq!(Config::from_toml_str("", "empty").unwrap(), cfg);
    }

    #[test]
    fn errors_name_the_place() {
        let e = Config::from_toml_str("[tsdf]\nvoxel_sise_m = 0.1\n", "my.toml").unwrap_err().to_string();
        assert!(e.contains("my.toml") && e.contains("voxel_sise_m"), "{e}");
        let e = Config::from_toml_str("[tsfd]\n", "my.toml").unwrap_err().to_string();
        assert!(e.contains("tsfd"), "{e}");
        let e = Config::from_toml_str("[tsdf]\nvoxel_size_m = -1.0\n", "my.toml").unwrap_err().to_string();
        assert!(e.contains("voxel_size_m"), "{e}");
        let e = Config::from_toml_str("[runtime]\nqueue_capacity = 0\n", "my.toml").unwrap_err().to_string();
        assert!(e.contains("my.toml") && e.contains("queue_capacity"), "{e}");
        assert!(matches!(Config::load(Path::new("/nonexistent.toml")), Err(ConfigError::Io { .. })));
        let e = Config::from_toml_str("[segnet]\nenable = true\n", "my.toml").unwrap_err().to_string();
        assert!(e.contains("my.toml") && e.contains("enable"), "{e}");
        let e = Config::from_toml_str("[hsg]\nperiod_s = -1.0\n", "my.toml").unwrap_err().to_string();
        assert!(e.contains("hsg.period_s"), "{e}");
        let e = Config::from_toml_str("[hsg.builder]\nmin_floor_area = 1.0\n", "my.toml").unwrap_err().to_string();
        assert!(e.contains("min_floor_area"), "{e}");
        let cfg = Config::from_toml_str("[segnet]\nenabled = true\n[hsg]\nenabled = true\n", "t").unwrap();
        assert!(cfg.segnet.enabled && cfg.hsg.enabled && !Config::default().segnet.enabled);
    }

    #[test]
    fn tsdf_table_takes_the_integrator_and_the_memory_bound() {
        use crate::tsdf_stage::IntegratorKind;
        let d = Config::default();
        assert_eq!((d.tsdf.integrator, d.tsdf.max_blocks, d.tsdf.keep_radius_m), (IntegratorKind::Projective, 0, 0.0));
        let text = d.to_toml_string();
        for key in ["integrator = \"projective\"", "max_blocks = 0", "keep_radius_m = 0.0", "voxel_size_m"] {
            assert!(text.contains(key), "{key} in {text}");
        }
        let cfg = Config::from_toml_str(
            "[tsdf]\nintegrator = \"merged\"\nmax_blocks = 500\nkeep_radius_m = 4.5\nvoxel_size_m = 0.1\ntruncation_m = 0.3\n",
            "t",
        )
        .unwrap();
        assert_eq!(
            (cfg.tsdf.integrator, cfg.tsdf.max_blocks, cfg.tsdf.keep_radius_m, cfg.tsdf.map.voxel_size_m),
            (IntegratorKind::Merged, 500, 4.5, 0.1)
        );
        assert!(cfg.tsdf.bounded() && !d.tsdf.bounded());
        assert_eq!(Config::from_toml_str(&cfg.to_toml_string(), "again").unwrap(), cfg);
        let e = Config::from_toml_str("[tsdf]\nintegrator = \"fast\"\n", "my.toml").unwrap_err().to_string();
        assert!(e.contains("my.toml") && e.contains("fast"), "{e}");
        let e = Config::from_toml_str("[tsdf]\nkeep_radius_m = -1.0\n", "my.toml").unwrap_err().to_string();
        assert!(e.contains("tsdf.keep_radius_m"), "{e}");
        let e = Config::from_toml_str("[tsdf]\nmax_block = 3\n", "my.toml").unwrap_err().to_string();
        assert!(e.contains("max_block"), "{e}");
    }

    #[test]
    fn input_topics_are_configured_validated_and_renamed() {
        use crate::import::topics;
        let text = Config::default().to_toml_string();
        assert!(text.contains("[runtime.topics]") && text.contains(topics::COLOR), "{text}");
        let cfg = Config::from_toml_str("[runtime.topics]\ncolor = \"/cam/rgb\"\n", "t").unwrap();
        let t = &cfg.runtime.topics;
        assert_eq!((t.color.as_str(), t.depth.as_str()), ("/cam/rgb", topics::DEPTH));
        assert_eq!(t.rename("/cam/rgb"), Some(topics::COLOR));
        assert_eq!(t.rename(topics::DEPTH), Some(topics::DEPTH));
        assert_eq!(t.rename(topics::COLOR), None, "the default name is no longer the color input");
        assert_eq!(t.rename("/other"), Some("/other"));
        let e = Config::from_toml_str("[runtime.topics]\ncolour = \"/x\"\n", "my.toml").unwrap_err().to_string();
        assert!(e.contains("my.toml") && e.contains("colour"), "{e}");
        let e = Config::from_toml_str("[runtime.topics]\ndepth = \"depth\"\n", "my.toml").unwrap_err().to_string();
        assert!(e.contains("runtime.topics.depth"), "{e}");
        let e = Config::from_toml_str("[runtime.topics]\ndepth = \"/imu\"\n", "my.toml").unwrap_err().to_string();
        assert!(e.contains("runtime.topics.imu") && e.contains("runtime.topics.depth"), "{e}");
    }

    /// Every example config shipped in `configs/` parses and validates.
    #[test]
    fn shipped_configs_are_valid() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs");
        let mut n = 0;
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_some_and(|e| e == "toml") {
                Config::load(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
                n += 1;
            }
        }
        assert!(n >= 1, "no configs in {}", dir.display());
    }
}
