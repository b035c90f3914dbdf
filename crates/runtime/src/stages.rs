//! The stages a configuration asks for: all of them for `chiro run` (threads of one
//! process), or one of them for `chiro node <stage>` (its own process on the iceoryx2
//! services, [`crate::ipc::run_node`]).

use crate::config::Config;
use crate::estimator_stage::EstimatorStage;
use crate::import::topics;
use crate::pipeline::{PoseStage, Stage};
use crate::segnet_stage::SegnetStage;
use crate::tsdf_stage::TsdfStage;

/// A stage that runs as its own process.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StageName {
    /// Trajectory and `/tf` from the pose source ([`PoseStage`]).
    Pose,
    /// chiro-estimator's sliding window ([`EstimatorStage`]; `[estimator]`, the mode must not
    /// be off).
    Estimator,
    /// BatNet segmentation ([`SegnetStage`]; `[segnet]`).
    Segnet,
    /// The semantic TSDF and its mesh ([`TsdfStage`]; the scene graph is the hsg stage's).
    Tsdf,
    /// The scene graph ([`TsdfStage::hsg_only`]: a map of its own from the same inputs, only
    /// the graph and its deltas published).
    Hsg,
}

/// The TSDF stage of `cfg`, with the labels it fuses (a log channel, or segnet's).
fn tsdf(cfg: &Config) -> Result<TsdfStage, String> {
    let mut tsdf = TsdfStage::new(&cfg.tsdf, cfg.runtime.pose_topic())
        .map_err(|e| format!("tsdf stage: {e}"))?
        .with_sync_tolerance(cfg.runtime.sync_tolerance_s);
    if !cfg.runtime.labels_source.is_empty() {
        tsdf = tsdf.with_labels(&cfg.runtime.labels_source, &cfg.runtime.label_map_source);
    } else if cfg.segnet.enabled {
        tsdf = tsdf.with_probabilities(topics::PROBABILITIES, topics::LABEL_MAP);
    }
    Ok(tsdf)
}

fn estimator(cfg: &Config) -> Result<EstimatorStage, String> {
    Ok(EstimatorStage::new(&cfg.estimator)
        .map_err(|e| format!("estimator stage ([estimator]): {e}"))?
        .with_sync_tolerance(cfg.runtime.sync_tolerance_s))
}

fn segnet(cfg: &Config) -> Result<SegnetStage, String> {
    SegnetStage::new(&cfg.segnet).map_err(|e| format!("segnet stage ([segnet]): {e}"))
}

/// The stages of `chiro run`, in pipeline order: the estimator (or, without it, the pose
/// stage), segnet when enabled, and the TSDF stage (with the scene graph when `[hsg]` is
/// enabled).
pub fn run_stages(cfg: &Config) -> Result<Vec<Box<dyn Stage>>, String> {
    let estimator_runs = cfg.estimator.runs();
    if !estimator_runs && cfg.runtime.pose_source == "estimator" {
        return Err("runtime.pose_source = \"estimator\" needs the estimator stage ([estimator] enabled = true, \
                    mode not off)"
            .to_owned());
    }
    let mut stages: Vec<Box<dyn Stage>> = Vec::new();
    // With the estimator, `/chiro/pose` and `/tf` are its estimates (and the mapping stages
    // may take its camera poses); without it, the pose stage republishes the pose source.
    if estimator_runs {
        stages.push(Box::new(estimator(cfg)?));
    } else {
        stages.push(Box::new(PoseStage::new(cfg.runtime.pose_topic())));
    }
    if cfg.segnet.enabled {
        stages.push(Box::new(segnet(cfg)?));
    }
    stages.push(Box::new(tsdf(cfg)?.with_hsg(&cfg.hsg).map_err(|e| format!("hsg stage: {e}"))?));
    Ok(stages)
}

/// The one stage `chiro node <name>` runs. The estimator and segnet stages run whatever their
/// table's `enabled` says (starting the process is the request); the estimator's mode must
/// not be `off`.
pub fn node_stage(cfg: &Config, name: StageName) -> Result<Box<dyn Stage>, String> {
    Ok(match name {
        StageName::Pose => Box::new(PoseStage::new(cfg.runtime.pose_topic())),
        StageName::Estimator => {
            let mut c = cfg.estimator.clone();
            c.enabled = true;
            if !c.runs() {
                return Err("the estimator stage needs [estimator] mode other than off".to_owned());
            }
            Box::new(
                EstimatorStage::new(&c)
                    .map_err(|e| format!("estimator stage ([estimator]): {e}"))?
                    .with_sync_tolerance(cfg.runtime.sync_tolerance_s),
            )
        }
        StageName::Segnet => {
            let c = crate::segnet_stage::SegnetStageConfig { enabled: true, ..cfg.segnet.clone() };
            Box::new(SegnetStage::new(&c).map_err(|e| format!("segnet stage ([segnet]): {e}"))?)
        }
        StageName::Tsdf => Box::new(tsdf(cfg)?),
        StageName::Hsg => Box::new(tsdf(cfg)?.hsg_only(&cfg.hsg).map_err(|e| format!("hsg stage: {e}"))?),
    })
}
