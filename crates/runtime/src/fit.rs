//! What `chiro run` runs on a log when its configuration leaves it open: the whole system
//! wherever the log has the sensors for it.
//!
//! A config file states what it sets; everything it does not set is chosen here from the log's
//! channels (after `[runtime.topics]` renames them):
//! - `[estimator]` (the whole table absent): camera (colour + depth + camera info) and IMU →
//!   the visual–inertial estimator (`mode = "vio"`; raw GNSS in the log places it in the world);
//!   IMU and raw GNSS without a camera → `mode = "auto"` (IMU + GNSS); otherwise off.
//! - `runtime.pose_source`: the estimator's camera poses when it makes them (`vio`); otherwise
//!   the configured default (the log's `/ground_truth/pose`, which the output then says).
//! - `segnet.enabled`: on when the log has colour images; `segnet.model`: the model under the
//!   configured model's folder whose label map is the log's own (the simulator's
//!   `/sim/label_map`, say), else the configured default.
//! - `hsg.enabled`: on whenever the TSDF stage has depth, a camera and poses to fuse.
//! - On a simulated log (chiro-sim's `/sim/label_map`), with `[estimator]` absent: the VIO's
//!   front end tuned for the simulator's flat-shaded surfaces as `chiro demo` tunes it
//!   ([`SIM_VIO_GRID_CELL_PX`], [`SIM_VIO_MIN_CORNER_SCORE`], [`SIM_VIO_MIN_TRACKED`]).
//!
//! Nothing here reads the truth: a simulated log's ground-truth channels only ever feed the
//! map when a config names them (`pose_source = "ground_truth"`, `labels_source`).

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use chiro_types::labels::LabelMap;

use crate::config::Config;
use crate::estimator_stage::{EstimatorMode, GNSS_RAW};
use crate::import::topics;
use crate::log::LogError;
use crate::wire::{self, StringMsg};

/// The VIO's feature grid at 320 px on a simulated log: half chiro-estimator's default, since
/// the simulator's apron and façades give too few corners with depth on the default grid.
pub const SIM_VIO_GRID_CELL_PX: usize = 16;
/// The VIO's corner threshold on a simulated log (chiro-estimator's default 2): the simulator's
/// flat-shaded surfaces are weakly textured.
pub const SIM_VIO_MIN_CORNER_SCORE: f64 = 0.5;
/// Inlier features a VIO keyframe needs on a simulated log (chiro-estimator's default 12).
pub const SIM_VIO_MIN_TRACKED: usize = 8;

/// The label-map topic only chiro-sim writes.
const SIM_LABEL_MAP: &str = "/sim/label_map";

/// The parts of a configuration its file set (the rest may be chosen from the log).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Explicit {
    /// The file has an `[estimator]` table.
    pub estimator: bool,
    /// `runtime.pose_source` is set.
    pub pose_source: bool,
    /// `segnet.enabled` is set.
    pub segnet_enabled: bool,
    /// `segnet.model` is set.
    pub segnet_model: bool,
    /// `hsg.enabled` is set.
    pub hsg_enabled: bool,
}

impl Explicit {
    /// Everything set: nothing is chosen from the log.
    pub const ALL: Explicit =
        Explicit { estimator: true, pose_source: true, segnet_enabled: true, segnet_model: true, hsg_enabled: true };

    /// What the TOML `text` sets (its tables and keys; the values are checked by
    /// [`Config::from_toml_str`]). Text that does not parse sets nothing here.
    pub fn of_toml(text: &str) -> Self {
        let Ok(table) = text.parse::<toml::Table>() else { return Explicit::default() };
        let has = |t: &str, key: &str| table.get(t).and_then(|v| v.as_table()).is_some_and(|v| v.contains_key(key));
        Explicit {
            estimator: table.contains_key("estimator"),
            pose_source: has("runtime", "pose_source"),
            segnet_enabled: has("segnet", "enabled"),
            segnet_model: has("segnet", "model"),
            hsg_enabled: has("hsg", "enabled"),
        }
    }
}

/// The channels of a log that decide what runs.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LogContents {
    /// Topics, under chiro's names (`[runtime.topics]` applied).
    pub topics: BTreeSet<String>,
    /// The label map the log carries on `runtime.label_map_source` (the simulator's), if any.
    pub label_map: Option<LabelMap>,
}

impl LogContents {
    /// Scans `log` for its topics (renamed by `cfg.runtime.topics`) and its label map.
    pub fn read(log: &Path, cfg: &Config) -> Result<Self, LogError> {
        let summary = crate::log::summarize(log)?;
        // Damage part way: the channels before it decide (the run processes those messages
        // and then reports the damage); damage before any message is an error.
        if let Some(damage) = summary.damage {
            if summary.message_count == 0 {
                return Err(damage);
            }
            tracing::warn!("{damage}: choosing the stages from the channels before it");
        }
        let topics: BTreeSet<String> = summary
            .channels
            .values()
            .filter(|c| c.message_count > 0)
            .filter_map(|c| cfg.runtime.topics.rename(&c.topic).map(str::to_owned))
            .collect();
        let mut label_map = None;
        if topics.contains(&cfg.runtime.label_map_source) {
            let text = crate::log::first_message(log, &cfg.runtime.label_map_source)?;
            label_map = text
                .and_then(|data| wire::decode::<StringMsg>(&data).ok())
                .and_then(|m| LabelMap::from_json_str(&m.data, &cfg.runtime.label_map_source).ok());
        }
        Ok(LogContents { topics, label_map })
    }

    fn has(&self, topic: &str) -> bool {
        self.topics.contains(topic)
    }

    /// Colour, depth and camera info.
    pub fn has_camera(&self) -> bool {
        self.has(topics::COLOR) && self.has(topics::DEPTH) && self.has(topics::COLOR_INFO)
    }

    /// Raw GNSS (chiro's epochs, UBX or RINEX observations).
    pub fn has_raw_gnss(&self) -> bool {
        self.has(GNSS_RAW) || self.has(topics::UBX) || self.has(topics::RINEX_OBS)
    }
}

/// Sets in `cfg` what `explicit` leaves open, from `log`; returns one line per choice (what and
/// why), for the run's output.
pub fn fit(cfg: &mut Config, explicit: &Explicit, log: &LogContents) -> Vec<String> {
    let mut said = Vec::new();
    let (camera, imu, gnss) = (log.has_camera(), log.has(topics::IMU), log.has_raw_gnss());
    if !explicit.estimator {
        if camera && imu {
            cfg.estimator.enabled = true;
            cfg.estimator.mode = EstimatorMode::Vio;
            if log.has(SIM_LABEL_MAP) {
                cfg.estimator.vio_grid_cell_px = SIM_VIO_GRID_CELL_PX;
                cfg.estimator.vio_min_corner_score = SIM_VIO_MIN_CORNER_SCORE;
                cfg.estimator.vio_min_tracked = SIM_VIO_MIN_TRACKED;
                said.push(format!(
                    "vio front end: tuned for the simulator (grid {SIM_VIO_GRID_CELL_PX} px at 320 px, corner score \
                     {SIM_VIO_MIN_CORNER_SCORE}, {SIM_VIO_MIN_TRACKED} tracked features), as chiro demo"
                ));
            }
            said.push(if gnss {
                "estimator: vio (the log has a camera and an IMU; its raw GNSS places the odometry in the world)"
                    .to_owned()
            } else {
                "estimator: vio (the log has a camera and an IMU; no raw GNSS: poses stay in odom)".to_owned()
            });
        } else if imu && gnss {
            cfg.estimator.enabled = true;
            cfg.estimator.mode = EstimatorMode::Auto;
            said.push("estimator: IMU + raw GNSS (the log has no camera)".to_owned());
        } else {
            cfg.estimator.enabled = false;
            said.push(format!(
                "estimator: off (it needs an IMU with a camera or raw GNSS; the log has{} {})",
                if imu { "" } else { " no IMU," },
                if camera { "a camera" } else { "no camera (colour + depth + camera info)" }
            ));
        }
    }
    let vio = cfg.estimator.runs() && cfg.estimator.mode == EstimatorMode::Vio;
    if !explicit.pose_source {
        if vio {
            cfg.runtime.pose_source = "estimator".to_owned();
            said.push("poses: the estimator's camera poses".to_owned());
        } else if camera && log.has(cfg.runtime.pose_topic()) {
            said.push(format!("poses: the log's {} (no estimator makes camera poses here)", cfg.runtime.pose_topic()));
        }
    }
    if !explicit.segnet_enabled {
        cfg.segnet.enabled = log.has(topics::COLOR);
    }
    if cfg.segnet.enabled && !explicit.segnet_model {
        match (&log.label_map, model_for(&cfg.segnet.model, log.label_map.as_ref())) {
            (Some(_), Some(model)) => {
                said.push(format!("segnet: {} (its label map is the log's)", model.display()));
                cfg.segnet.model = model;
            }
            (Some(_), None) => said
                .push(format!("segnet: {} (no model beside it has the log's label map)", cfg.segnet.model.display())),
            (None, _) => said.push(format!("segnet: {}", cfg.segnet.model.display())),
        }
    }
    let poses = vio || log.has(cfg.runtime.pose_topic());
    if !explicit.hsg_enabled {
        cfg.hsg.enabled = camera && poses;
        if cfg.hsg.enabled {
            said.push("hsg: on (the map has depth and poses)".to_owned());
        }
    }
    said
}

/// The ONNX model in `default_model`'s folder whose label map (`MODEL.labels.json`) has the
/// classes of `label_map` (names in id order), the first in name order; `None` without one.
fn model_for(default_model: &Path, label_map: Option<&LabelMap>) -> Option<PathBuf> {
    let want: Vec<&str> = label_map?.classes.iter().map(|c| c.name.as_str()).collect();
    let dir = default_model.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let mut models: Vec<PathBuf> = std::fs::read_dir(dir)
        .ok()?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "onnx"))
        .collect();
    models.sort();
    models.into_iter().find(|m| {
        LabelMap::load(&chiro_segnet::labels_path_for(m))
            .is_ok_and(|l| l.classes.iter().map(|c| c.name.as_str()).eq(want.iter().copied()))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn log_of(topics: &[&str]) -> LogContents {
        LogContents { topics: topics.iter().map(|t| (*t).to_owned()).collect(), label_map: None }
    }

    const CAMERA: [&str; 3] = [topics::COLOR, topics::DEPTH, topics::COLOR_INFO];

    #[test]
    fn explicit_parts_are_read_from_the_toml() {
        assert_eq!(Explicit::of_toml(""), Explicit::default());
        let e = Explicit::of_toml("[estimator]\n[runtime]\npose_source = \"ground_truth\"\n[segnet]\nmodel = \"m\"\n");
        assert_eq!(
            e,
            Explicit {
                estimator: true,
                pose_source: true,
                segnet_enabled: false,
                segnet_model: true,
                hsg_enabled: false
            }
        );
        assert!(Explicit::of_toml("[hsg]\nenabled = false\n").hsg_enabled);
    }

    #[test]
    fn camera_and_imu_run_the_whole_system_on_estimated_poses() {
        let mut cfg = Config::default();
        let log = log_of(&[CAMERA[0], CAMERA[1], CAMERA[2], topics::IMU, GNSS_RAW, topics::GROUND_TRUTH_POSE]);
        let said = fit(&mut cfg, &Explicit::default(), &log);
        assert!(cfg.estimator.runs() && cfg.estimator.mode == EstimatorMode::Vio, "{said:?}");
        assert_eq!(cfg.runtime.pose_source, "estimator", "the truth must not feed the map");
        assert!(cfg.segnet.enabled && cfg.hsg.enabled, "{said:?}");
        assert!(said.iter().any(|s| s.contains("raw GNSS places")), "{said:?}");
    }

    #[test]
    fn what_the_file_sets_stays() {
        let mut cfg = Config::default();
        let log = log_of(&[CAMERA[0], CAMERA[1], CAMERA[2], topics::IMU, topics::GROUND_TRUTH_POSE]);
        fit(&mut cfg, &Explicit::ALL, &log);
        assert_eq!(cfg, Config::default());
    }

    #[test]
    fn a_camera_without_imu_maps_at_the_logs_poses_and_says_so() {
        let mut cfg = Config::default();
        let log = log_of(&[CAMERA[0], CAMERA[1], CAMERA[2], topics::GROUND_TRUTH_POSE]);
        let said = fit(&mut cfg, &Explicit::default(), &log);
        assert!(!cfg.estimator.runs() && cfg.hsg.enabled && cfg.segnet.enabled, "{said:?}");
        assert!(said.iter().any(|s| s.contains(topics::GROUND_TRUTH_POSE)), "{said:?}");
        // IMU + GNSS, no camera: the GNSS-IMU window, no map stages.
        let mut cfg = Config::default();
        fit(&mut cfg, &Explicit::default(), &log_of(&[topics::IMU, topics::UBX]));
        assert!(cfg.estimator.runs() && cfg.estimator.mode == EstimatorMode::Auto);
        assert!(!cfg.segnet.enabled && !cfg.hsg.enabled);
    }

    /// The simulator's label map picks the simulator-trained model shipped in `models/`.
    #[test]
    fn the_model_follows_the_logs_label_map() {
        let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models");
        let sim = LabelMap::load(&models.join("batnet-tiny-sim.labels.json")).unwrap();
        let default_model = models.join("batnet-tiny-camvid.onnx");
        assert_eq!(model_for(&default_model, Some(&sim)), Some(models.join("batnet-tiny-sim.onnx")));
        assert_eq!(model_for(&default_model, None), None);
        let mut cfg = Config::default();
        cfg.segnet.model = default_model;
        let mut log = log_of(&[topics::COLOR]);
        log.label_map = Some(sim);
        fit(&mut cfg, &Explicit::default(), &log);
        assert!(cfg.segnet.enabled);
        assert_eq!(cfg.segnet.model, models.join("batnet-tiny-sim.onnx"));
    }
}
