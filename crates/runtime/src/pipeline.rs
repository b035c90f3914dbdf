//! Stages, bounded queues and the in-process pipeline behind `chiro run`.
//!
//! A [`Stage`] has a small lifecycle: [`Stage::start`], [`Stage::process`] per input message,
//! [`Stage::stop`] (which may emit final outputs). In `fast` and `realtime` pacing each stage is
//! a thread fed by a [`BoundedQueue`] that drops the oldest message when full and counts it;
//! in `lockstep` pacing every message goes through every stage in a fixed order with nothing
//! dropped, so the output log is byte-identical for the same input and configuration.

use std::collections::VecDeque;
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

mod bus;

use crate::import::topics;
use crate::log::{LogError, LogMessage, LogPlan, LogWriter, OrderedMessages};
use crate::wire::{self, Header, PoseStampedMsg, RosMessage, TfMessage, TransformStampedMsg};

/// How a log is paced.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Pace {
    /// At the log's own rate; a stage that falls behind drops the oldest input.
    Realtime,
    /// As fast as the source reads; drops allowed.
    Fast,
    /// Every message through every stage in order, nothing dropped; deterministic output.
    Lockstep,
}

/// Why the pipeline stopped.
#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    /// Reading or writing a log.
    #[error(transparent)]
    Log(#[from] LogError),
    /// A stage failed on a message.
    #[error("stage {stage}: message on {topic} at {log_time_ns} ns: {cause}")]
    Stage {
        /// The stage.
        stage: String,
        /// The input topic.
        topic: String,
        /// The input's log time.
        log_time_ns: u64,
        /// What went wrong.
        cause: String,
    },
    /// The input log is damaged part way: the messages before the damage went through every
    /// stage and the output log is finished with them.
    #[error("{cause}; the {messages} messages before it were processed and the output is finished")]
    InputDamaged {
        /// The damage.
        cause: LogError,
        /// Input messages processed.
        messages: u64,
    },
    /// A stage thread panicked (a bug, reported rather than hidden).
    #[error("stage {0} thread panicked")]
    Panicked(String),
}

/// A message's bytes: built on the heap (a stage's output, a message read from a log), or a
/// sample in iceoryx2 shared memory that every stage reads in place. Cloning shares the bytes
/// (a stage that keeps a frame until it pairs up keeps the sample, not a copy); the bytes
/// themselves are reached through `Deref<Target = [u8]>`.
#[derive(Clone)]
pub struct Payload(PayloadBytes);

#[derive(Clone)]
enum PayloadBytes {
    Heap(Arc<[u8]>),
    Shared(Arc<crate::ipc::Frame>),
}

impl Payload {
    /// Whether the bytes are a sample in iceoryx2 shared memory (read in place, not copied).
    pub fn is_shared_memory(&self) -> bool {
        matches!(self.0, PayloadBytes::Shared(_))
    }
}

impl std::ops::Deref for Payload {
    type Target = [u8];
    fn deref(&self) -> &[u8] {
        match &self.0 {
            PayloadBytes::Heap(b) => b,
            PayloadBytes::Shared(f) => f.bytes(),
        }
    }
}

impl std::fmt::Debug for Payload {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let place = if self.is_shared_memory() { "shared memory" } else { "heap" };
        write!(f, "Payload({} bytes, {place})", self.len())
    }
}

impl PartialEq for Payload {
    fn eq(&self, other: &Self) -> bool {
        **self == **other
    }
}

impl From<Vec<u8>> for Payload {
    fn from(v: Vec<u8>) -> Self {
        Payload(PayloadBytes::Heap(v.into()))
    }
}

impl From<&[u8]> for Payload {
    fn from(v: &[u8]) -> Self {
        Payload(PayloadBytes::Heap(v.into()))
    }
}

impl From<Arc<[u8]>> for Payload {
    fn from(v: Arc<[u8]>) -> Self {
        Payload(PayloadBytes::Heap(v))
    }
}

impl From<crate::ipc::Frame> for Payload {
    fn from(f: crate::ipc::Frame) -> Self {
        Payload(PayloadBytes::Shared(Arc::new(f)))
    }
}

/// One message between stages: a topic with its encoding and schema, a time and the bytes.
#[derive(Debug, Clone, PartialEq)]
pub struct Envelope {
    /// The topic.
    pub topic: Arc<str>,
    /// The message encoding.
    pub message_encoding: Arc<str>,
    /// Schema name, encoding and text, if any.
    pub schema: Option<Arc<(String, String, Vec<u8>)>>,
    /// Log time, ns.
    pub log_time_ns: u64,
    /// The payload (shared, never copied between stages).
    pub data: Payload,
}

impl Envelope {
    /// A CDR message of a ROS 2 type.
    pub fn ros<'a, M: RosMessage<'a>>(topic: &str, log_time_ns: u64, msg: &M) -> Self {
        Envelope {
            topic: topic.into(),
            message_encoding: wire::CDR_ENCODING.into(),
            schema: Some(Arc::new((
                M::TYPE_NAME.to_owned(),
                wire::ROS2MSG_SCHEMA_ENCODING.to_owned(),
                M::SCHEMA.as_bytes().to_vec(),
            ))),
            log_time_ns,
            data: wire::encode(msg).into(),
        }
    }

    /// A JSON message (schema-less JSON channel).
    pub fn json(topic: &str, log_time_ns: u64, value: &serde_json::Value) -> Self {
        Envelope {
            topic: topic.into(),
            message_encoding: "json".into(),
            schema: None,
            log_time_ns,
            data: value.to_string().into_bytes().into(),
        }
    }

    fn from_log(m: LogMessage, schemas: &mut Vec<Arc<(String, String, Vec<u8>)>>) -> Self {
        let schema = match (m.schema_name, m.schema_encoding, m.schema_data) {
            (Some(n), Some(e), Some(d)) => {
                let s = (n, e, d.to_vec());
                Some(match schemas.iter().find(|x| ***x == s) {
                    Some(x) => x.clone(),
                    None => {
                        let a = Arc::new(s);
                        schemas.push(a.clone());
                        a
                    }
                })
            }
            _ => None,
        };
        Envelope {
            topic: m.topic.into(),
            message_encoding: m.message_encoding.into(),
            schema,
            log_time_ns: m.log_time_ns,
            data: m.data.into(),
        }
    }
}

/// A pipeline stage. Only [`Stage::process`] is required.
pub trait Stage: Send {
    /// The stage's name (in diagnostics and errors).
    fn name(&self) -> &str;
    /// Whether the stage wants messages of `topic`.
    fn accepts(&self, topic: &str) -> bool;
    /// Called once before the first message.
    fn start(&mut self) -> Result<(), String> {
        Ok(())
    }
    /// One input; outputs go to `out`.
    fn process(&mut self, input: &Envelope, out: &mut Vec<Envelope>) -> Result<(), String>;
    /// The topics of this stage's outputs that later stages may take as inputs (each output
    /// on one of them goes to every later stage that [`Stage::accepts`] it; the rest are
    /// only recorded). Default: none.
    fn outputs(&self) -> &[&'static str] {
        &[]
    }
    /// Inputs the stage could not use so far (counted and warned about, not fatal), e.g. a
    /// color frame the segnet stage could not segment.
    fn failed(&self) -> u64 {
        0
    }
    /// Called once after the last message; may emit final outputs.
    fn stop(&mut self, _out: &mut Vec<Envelope>) -> Result<(), String> {
        Ok(())
    }
    /// Why emitting nothing is normal for the inputs seen so far (the TSDF stage on a log
    /// without depth images), or `None` when an idle stage means the run failed. Default: none.
    fn idle_reason(&self) -> Option<String> {
        None
    }
    /// The stage's own counters (the TSDF stage's blocks and pruning, say), published with its
    /// [`StageStats`] as `counters`. Default: none.
    fn counters(&self) -> Option<serde_json::Value> {
        None
    }
    /// Whether inputs of `topic` must not be dropped by the stage's queue in `fast`/`realtime`
    /// pacing (the estimator's IMU and GNSS): they are kept up to [`LOSSLESS_CAPACITY`] while
    /// the other inputs (images) are dropped oldest first beyond `queue_capacity`. Default: no.
    fn lossless(&self, _topic: &str) -> bool {
        false
    }
}

/// How many lossless inputs ([`Stage::lossless`]) a stage's queue holds before it drops the
/// oldest of them too (with 200 Hz IMU, about 5 minutes of log time).
pub const LOSSLESS_CAPACITY: usize = 65_536;

/// A bounded FIFO that drops its oldest entry when full (and counts the drops). Items pushed
/// as lossless ([`BoundedQueue::push_lossless`]) have their own, larger bound: a full queue of
/// ordinary items drops the oldest ordinary one and keeps them.
#[derive(Debug)]
pub struct BoundedQueue<T> {
    inner: Mutex<QueueState<T>>,
    ready: Condvar,
    capacity: usize,
    lossless_capacity: usize,
}

#[derive(Debug)]
struct QueueState<T> {
    /// (item, lossless).
    items: VecDeque<(T, bool)>,
    lossless: usize,
    dropped: u64,
    dropped_lossless: u64,
    closed: bool,
}

impl<T> BoundedQueue<T> {
    /// A queue of at most `capacity` (≥ 1) items.
    pub fn new(capacity: usize) -> Self {
        Self::with_lossless(capacity, LOSSLESS_CAPACITY)
    }

    /// A queue of at most `capacity` ordinary and `lossless_capacity` lossless items.
    pub fn with_lossless(capacity: usize, lossless_capacity: usize) -> Self {
        BoundedQueue {
            inner: Mutex::new(QueueState {
                items: VecDeque::new(),
                lossless: 0,
                dropped: 0,
                dropped_lossless: 0,
                closed: false,
            }),
            ready: Condvar::new(),
            capacity: capacity.max(1),
            lossless_capacity: lossless_capacity.max(1),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, QueueState<T>> {
        // A poisoned lock means a stage panicked; the state itself is still consistent.
        self.inner.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// Appends; when `capacity` ordinary items wait the oldest of them is dropped and counted.
    pub fn push(&self, item: T) {
        let mut s = self.lock();
        if s.items.len() - s.lossless >= self.capacity
            && let Some(i) = s.items.iter().position(|(_, lossless)| !lossless)
        {
            s.items.remove(i);
            s.dropped += 1;
        }
        s.items.push_back((item, false));
        self.ready.notify_one();
    }

    /// Appends an item that ordinary items never push out; only beyond `lossless_capacity`
    /// of them is the oldest lossless one dropped (and counted, in [`Self::dropped`] and
    /// [`Self::dropped_lossless`]).
    pub fn push_lossless(&self, item: T) {
        let mut s = self.lock();
        if s.lossless >= self.lossless_capacity
            && let Some(i) = s.items.iter().position(|(_, lossless)| *lossless)
        {
            s.items.remove(i);
            s.lossless -= 1;
            s.dropped += 1;
            s.dropped_lossless += 1;
        }
        s.items.push_back((item, true));
        s.lossless += 1;
        self.ready.notify_one();
    }

    /// The oldest item, waiting for one; `None` once closed and empty.
    pub fn pop(&self) -> Option<T> {
        let mut s = self.lock();
        loop {
            if let Some((x, lossless)) = s.items.pop_front() {
                if lossless {
                    s.lossless -= 1;
                }
                return Some(x);
            }
            if s.closed {
                return None;
            }
            s = self.ready.wait(s).unwrap_or_else(std::sync::PoisonError::into_inner);
        }
    }

    /// No more pushes; `pop` drains what is left then returns `None`.
    pub fn close(&self) {
        self.lock().closed = true;
        self.ready.notify_all();
    }

    /// Items dropped so far.
    pub fn dropped(&self) -> u64 {
        self.lock().dropped
    }

    /// Lossless items dropped so far (the lossless bound was reached).
    pub fn dropped_lossless(&self) -> u64 {
        self.lock().dropped_lossless
    }
}

/// Per-stage counters, published as diagnostics.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct StageStats {
    /// The stage.
    pub stage: String,
    /// Inputs processed.
    pub processed: u64,
    /// Inputs dropped by its queue.
    pub dropped: u64,
    /// Outputs emitted.
    pub emitted: u64,
    /// Inputs the stage could not use ([`Stage::failed`]; omitted while 0).
    #[serde(skip_serializing_if = "is_zero")]
    pub failed: u64,
    /// Mean processing time, µs (omitted in lockstep output to keep it deterministic).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mean_latency_us: Option<f64>,
    /// Worst processing time, µs (likewise).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub max_latency_us: Option<f64>,
    /// Why the stage did no work and that is normal ([`Stage::idle_reason`]; final only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub idle_reason: Option<String>,
    /// The stage's own counters ([`Stage::counters`]; in `fast`/`realtime` pacing only in the
    /// final diagnostics).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub counters: Option<serde_json::Value>,
}

fn is_zero(n: &u64) -> bool {
    *n == 0
}

/// What a run did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RunReport {
    /// Input messages read.
    pub input_messages: u64,
    /// Per stage.
    pub stages: Vec<StageStats>,
    /// Per stage, the wall time spent in its `process` and `stop` calls, s (not in the output
    /// log, which stays byte-identical in lock-step).
    pub busy_s: Vec<f64>,
}

/// The stages of a finished run that did no work, one line each saying how: a stage that took
/// no input (none of its topics in the log, and no earlier stage gave it any), or one that took
/// input and emitted nothing (the TSDF stage with depth but no pose at the depth's stamps,
/// say; its counters are in the line). Every chiro stage emits on its inputs, so either means
/// the run did not do what its configuration asked.
pub fn idle_stages(report: &RunReport) -> Vec<String> {
    report
        .stages
        .iter()
        .filter(|s| s.idle_reason.is_none())
        .filter_map(|s| {
            let counters = s.counters.as_ref().map(|c| format!("; its counters: {c}")).unwrap_or_default();
            if s.processed == 0 {
                Some(format!(
                    "stage {} took no input: none of the topics it reads is in the log (rename the log's topics in \
                     [runtime.topics]; `chiro info LOG` lists them){counters}",
                    s.stage
                ))
            } else if s.emitted == 0 {
                Some(format!(
                    "stage {} took {} inputs and emitted nothing ({} failed){counters}",
                    s.stage, s.processed, s.failed
                ))
            } else {
                None
            }
        })
        .collect()
}

/// The pose stage: turns a pose channel of the log (`pose_source`) into chiro's trajectory
/// (`/chiro/pose`) and the `world → body` transform on `/tf`.
#[derive(Debug)]
pub struct PoseStage {
    source_topic: String,
}

impl PoseStage {
    /// Reads `geometry_msgs/PoseStamped` from `source_topic`.
    pub fn new(source_topic: &str) -> Self {
        PoseStage { source_topic: source_topic.to_owned() }
    }
}

impl Stage for PoseStage {
    fn name(&self) -> &str {
        "pose"
    }
    fn accepts(&self, topic: &str) -> bool {
        topic == self.source_topic
    }
    fn process(&mut self, input: &Envelope, out: &mut Vec<Envelope>) -> Result<(), String> {
        // The channel's type decides how it reads (PoseStamped, PoseWithCovarianceStamped,
        // Odometry); another type is an error naming topic, found and expected types.
        let schema = input.schema.as_ref().map(|s| s.0.as_str());
        let p = wire::pose_from(&input.topic, schema, &input.data).map_err(|e| e.to_string())?;
        let q = &p.orientation;
        let norm = (q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w).sqrt();
        if !(norm.is_finite() && (norm - 1.0).abs() < 1e-3) {
            return Err(format!("orientation is not a unit quaternion (norm {norm})"));
        }
        let world = Header { frame_id: "world".into(), ..p.header.clone() };
        out.push(Envelope::ros(topics::POSE, input.log_time_ns, &PoseStampedMsg { header: world.clone(), ..p }));
        let tf = TransformStampedMsg {
            header: world,
            child_frame_id: "body".into(),
            translation: p.position,
            rotation: p.orientation,
        };
        out.push(Envelope::ros(topics::TF, input.log_time_ns, &TfMessage { transforms: vec![tf] }));
        Ok(())
    }
}

/// Pipeline settings (the `[runtime]` table of the config).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RuntimeConfig {
    /// Input queue length of each stage (oldest dropped beyond it, except in lockstep).
    pub queue_capacity: usize,
    /// Where the mapping stages take their poses from (`world_from_camera` as
    /// `geometry_msgs/PoseStamped`, `PoseWithCovarianceStamped` or `nav_msgs/Odometry`):
    /// `ground_truth` (the log's [`topics::GROUND_TRUTH_POSE`]), `estimator` (the estimator
    /// stage's camera poses; needs `[estimator] enabled`) or a log topic. Default here: the
    /// ground-truth topic; `chiro run` takes `estimator` on a log with a camera and an IMU when
    /// the file does not set it ([`crate::fit`]).
    pub pose_source: String,
    /// Output chunk size, bytes (the most a crash loses).
    pub chunk_bytes: u64,
    /// Log time between the per-stage diagnostics messages (processed, dropped, emitted; and
    /// latency except in lockstep), s; 0 writes only the final one.
    pub diagnostics_period_s: f64,
    /// The input log's topic names (`[runtime.topics]`), for bags recorded with other names.
    pub topics: InputTopics,
    /// A log channel of `mono8` class-id images (`sensor_msgs/Image`, the depth's size and
    /// stamps) that the TSDF stage fuses as semantics, e.g. `/camera/labels/image_raw` of a
    /// `chiro sim` log; empty (the default): the segnet stage's `/chiro/labels` (with its
    /// `/chiro/label_map`) when `[segnet]` is enabled, else the map has no semantics.
    pub labels_source: String,
    /// The log channel with the label map of `labels_source` (`std_msgs/String` of label-map
    /// JSON; default `/sim/label_map`, what `chiro sim` writes).
    pub label_map_source: String,
    /// How far apart a depth image and the colour, pose and class probabilities it is fused
    /// with may be, s: the nearest within this are paired, as `message_filters`'
    /// ApproximateTime pairs them (a RealSense's depth comes a few ms after its colour).
    /// Default 0.01 s, under a third of a 30 Hz frame period.
    pub sync_tolerance_s: f64,
}

/// The topics of the input log that chiro reads (the `[runtime.topics]` table), defaults the
/// [`topics`] chiro's importers write. `chiro run` renames each of them to chiro's own name as
/// it reads the log, so the stages and the output see [`topics`]' names (the output keeps the
/// inputs under those names).
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct InputTopics {
    /// `sensor_msgs/Image` rgb8 (default [`topics::COLOR`]).
    pub color: String,
    /// `sensor_msgs/CameraInfo` of the color camera (default [`topics::COLOR_INFO`]).
    pub color_info: String,
    /// `sensor_msgs/Image` 16UC1 depth, mm (default [`topics::DEPTH`]).
    pub depth: String,
    /// `sensor_msgs/Imu` (default [`topics::IMU`]).
    pub imu: String,
    /// `sensor_msgs/NavSatFix` (default [`topics::FIX`]).
    pub fix: String,
    /// Raw UBX frames (default [`topics::UBX`]).
    pub ubx: String,
}

impl Default for InputTopics {
    fn default() -> Self {
        InputTopics {
            color: topics::COLOR.to_owned(),
            color_info: topics::COLOR_INFO.to_owned(),
            depth: topics::DEPTH.to_owned(),
            imu: topics::IMU.to_owned(),
            fix: topics::FIX.to_owned(),
            ubx: topics::UBX.to_owned(),
        }
    }
}

impl InputTopics {
    /// (field, configured name, chiro's name) for every input topic.
    pub fn pairs(&self) -> [(&'static str, &str, &'static str); 6] {
        [
            ("color", &self.color, topics::COLOR),
            ("color_info", &self.color_info, topics::COLOR_INFO),
            ("depth", &self.depth, topics::DEPTH),
            ("imu", &self.imu, topics::IMU),
            ("fix", &self.fix, topics::FIX),
            ("ubx", &self.ubx, topics::UBX),
        ]
    }

    /// chiro's name for a topic of the input log: the configured input topics become
    /// [`topics`]' names; a log topic that has one of chiro's input names but is not the
    /// configured one (it was moved elsewhere) is `None` (ignored); any other topic is kept.
    pub fn rename<'a>(&self, log_topic: &'a str) -> Option<&'a str> {
        let pairs = self.pairs();
        if let Some((_, _, ours)) = pairs.iter().find(|(_, configured, _)| *configured == log_topic) {
            return Some(ours);
        }
        if pairs.iter().any(|(_, _, ours)| *ours == log_topic) {
            return None;
        }
        Some(log_topic)
    }

    /// [`InputTopics::rename`] over a log's messages: renamed in place, the ignored removed.
    /// Then converts color and depth encodings the stages do not read (`bgra8`, `32FC1`, ...)
    /// to `rgb8` / `16UC1` ([`crate::normalize`]).
    pub fn apply(&self, messages: &mut Vec<crate::log::LogMessage>) {
        messages.retain_mut(|m| match self.rename(&m.topic) {
            Some(ours) if ours != m.topic => {
                m.topic = ours.to_owned();
                true
            }
            Some(_) => true,
            None => false,
        });
        let n = crate::normalize::normalize(messages);
        if n != crate::normalize::Converted::default() {
            tracing::info!(
                "converted {} color images to rgb8 and {} depth images from 32FC1 to 16UC1 mm",
                n.color,
                n.depth
            );
        }
    }

    /// Each a topic starting with '/', no two the same.
    pub fn validate(&self) -> Result<(), String> {
        let pairs = self.pairs();
        for (i, (field, name, _)) in pairs.iter().enumerate() {
            if !name.starts_with('/') || name.len() < 2 || name.chars().any(char::is_whitespace) {
                return Err(format!("runtime.topics.{field} must be a topic starting with '/', is {name:?}"));
            }
            if let Some((other, _, _)) = pairs.iter().take(i).find(|(_, n, _)| n == name) {
                return Err(format!("runtime.topics.{field} is the same topic as runtime.topics.{other}: {name:?}"));
            }
        }
        Ok(())
    }
}

impl Default for RuntimeConfig {
    fn default() -> Self {
        RuntimeConfig {
            queue_capacity: 8,
            pose_source: topics::GROUND_TRUTH_POSE.to_owned(),
            chunk_bytes: crate::log::DEFAULT_CHUNK_BYTES,
            diagnostics_period_s: 1.0,
            topics: InputTopics::default(),
            labels_source: String::new(),
            label_map_source: "/sim/label_map".to_owned(),
            sync_tolerance_s: 0.01,
        }
    }
}

impl RuntimeConfig {
    /// The topic `pose_source` stands for.
    pub fn pose_topic(&self) -> &str {
        match self.pose_source.as_str() {
            "ground_truth" => topics::GROUND_TRUTH_POSE,
            "estimator" => crate::estimator_stage::CAMERA_POSE,
            t => t,
        }
    }

    /// Positive range checks.
    pub fn validate(&self) -> Result<(), String> {
        if !(1..=65_536).contains(&self.queue_capacity) {
            return Err(format!("runtime.queue_capacity must be in 1..=65536, is {}", self.queue_capacity));
        }
        if !(self.pose_source.starts_with('/') || ["ground_truth", "estimator"].contains(&self.pose_source.as_str())) {
            return Err(format!(
                "runtime.pose_source must be ground_truth, estimator or a topic starting with '/', is {:?}",
                self.pose_source
            ));
        }
        if !(self.diagnostics_period_s.is_finite() && self.diagnostics_period_s >= 0.0) {
            return Err(format!(
                "runtime.diagnostics_period_s must be finite and >= 0, is {}",
                self.diagnostics_period_s
            ));
        }
        if !(4096..=1 << 30).contains(&self.chunk_bytes) {
            return Err(format!("runtime.chunk_bytes must be in 4096..=2^30, is {}", self.chunk_bytes));
        }
        if !(self.labels_source.is_empty() || self.labels_source.starts_with('/')) {
            return Err(format!(
                "runtime.labels_source must be empty or a topic starting with '/', is {:?}",
                self.labels_source
            ));
        }
        if !(self.sync_tolerance_s.is_finite() && (0.0..=1.0).contains(&self.sync_tolerance_s)) {
            return Err(format!("runtime.sync_tolerance_s must be in 0..=1 s, is {}", self.sync_tolerance_s));
        }
        if !self.label_map_source.starts_with('/') {
            return Err(format!(
                "runtime.label_map_source must be a topic starting with '/', is {:?}",
                self.label_map_source
            ));
        }
        self.topics.validate()
    }
}

fn write_envelope(w: &mut LogWriter, e: &Envelope) -> Result<(), LogError> {
    let schema = e.schema.as_ref().map(|s| (s.0.as_str(), s.1.as_str(), s.2.as_slice()));
    let id = w.channel(&e.topic, &e.message_encoding, schema)?;
    w.write(id, e.log_time_ns, &e.data)
}

/// How `chiro run` plays its input.
#[derive(Debug, Clone, Copy)]
pub struct RunOptions<'a> {
    /// Pacing.
    pub pace: Pace,
    /// Start this many seconds after the log's first message (earlier messages are skipped).
    pub seek_s: f64,
    /// Play the (sought) log this many times (≥ 1); pass k's log times are shifted by k ×
    /// (its span + [`LOOP_GAP_NS`]) so the output stays in time order.
    pub loops: u32,
    /// Set from outside (Ctrl-C / SIGTERM) to stop reading input; what is in flight is
    /// processed and the output log is finished.
    pub stop: Option<&'a AtomicBool>,
}

impl Default for RunOptions<'_> {
    fn default() -> Self {
        RunOptions { pace: Pace::Fast, seek_s: 0.0, loops: 1, stop: None }
    }
}

/// Log time between the end of one loop pass and the start of the next, ns.
pub const LOOP_GAP_NS: u64 = 1_000_000;

/// Runs `stages` over the log at `input`, writing inputs and outputs to `output`.
pub fn run(
    input: &Path,
    output: &Path,
    stages: Vec<Box<dyn Stage>>,
    pace: Pace,
    cfg: &RuntimeConfig,
) -> Result<RunReport, PipelineError> {
    run_with(input, output, stages, &RunOptions { pace, ..Default::default() }, cfg)
}

/// How many input messages the log reader may be ahead of the pipeline (the run's bounded
/// read-ahead: at 320×240 a few MB).
pub const READ_AHEAD_MESSAGES: usize = 64;

/// The input messages of a run: the log in log-time order (streamed, [`OrderedMessages`]),
/// sought, renamed to chiro's topics, and played `loops` times.
struct Inputs {
    path: std::path::PathBuf,
    plan: LogPlan,
    seek_from_ns: u64,
    loops: u64,
    topics: InputTopics,
}

impl Inputs {
    fn load(input: &Path, opts: &RunOptions<'_>, input_topics: &InputTopics) -> Result<Self, PipelineError> {
        let plan = LogPlan::of(input)?;
        if let Some(damage) = &plan.damage {
            tracing::warn!("{damage}: the {} messages before it are processed", plan.messages);
        }
        if plan.disorder_ns > 0 {
            tracing::info!(
                "{}: messages up to {:.3} s out of log-time order; they are put in order as they are read",
                input.display(),
                plan.disorder_ns as f64 * 1e-9
            );
        }
        let seek_ns = if opts.seek_s.is_finite() && opts.seek_s > 0.0 { (opts.seek_s * 1e9) as u64 } else { 0 };
        Ok(Inputs {
            path: input.to_owned(),
            seek_from_ns: plan.first_ns.unwrap_or(0).saturating_add(seek_ns),
            plan,
            loops: u64::from(opts.loops.max(1)),
            topics: input_topics.clone(),
        })
    }

    /// Every message of every pass, shifted to its pass; a read error ends it.
    fn stream(&self) -> InputStream<'_> {
        InputStream {
            inputs: self,
            pass: 0,
            current: None,
            start_ns: None,
            schemas: Vec::new(),
            converted: crate::normalize::Converted::default(),
        }
    }
}

/// [`Inputs::stream`].
struct InputStream<'a> {
    inputs: &'a Inputs,
    pass: u64,
    current: Option<OrderedMessages>,
    /// The first sought message's log time (a pass lasts from it to the log's last, plus
    /// [`LOOP_GAP_NS`]).
    start_ns: Option<u64>,
    schemas: Vec<Arc<(String, String, Vec<u8>)>>,
    converted: crate::normalize::Converted,
}

impl InputStream<'_> {
    fn period_ns(&self) -> u64 {
        let start = self.start_ns.unwrap_or(0);
        self.inputs.plan.last_ns.unwrap_or(start).saturating_sub(start) + LOOP_GAP_NS
    }
}

impl Iterator for InputStream<'_> {
    type Item = Result<Envelope, LogError>;
    fn next(&mut self) -> Option<Self::Item> {
        loop {
            if self.current.is_none() {
                if self.pass >= self.inputs.loops {
                    return None;
                }
                match OrderedMessages::open(&self.inputs.path, &self.inputs.plan, READ_AHEAD_MESSAGES) {
                    Ok(s) => self.current = Some(s),
                    Err(e) => {
                        self.pass = self.inputs.loops;
                        return Some(Err(e));
                    }
                }
            }
            let next = self.current.as_mut().and_then(Iterator::next);
            let mut m = match next {
                None => {
                    self.current = None;
                    self.pass += 1;
                    if self.pass == 1 && self.converted != crate::normalize::Converted::default() {
                        tracing::info!(
                            "converted {} color images to rgb8 and {} depth images from 32FC1 to 16UC1 mm",
                            self.converted.color,
                            self.converted.depth
                        );
                    }
                    continue;
                }
                Some(Err(e)) => {
                    self.current = None;
                    self.pass = self.inputs.loops;
                    return Some(Err(e));
                }
                Some(Ok(m)) => m,
            };
            if m.log_time_ns < self.inputs.seek_from_ns {
                continue;
            }
            match self.inputs.topics.rename(&m.topic) {
                None => continue,
                Some(ours) if ours != m.topic => m.topic = ours.to_owned(),
                Some(_) => {}
            }
            let n = crate::normalize::normalize(std::slice::from_mut(&mut m));
            self.converted.color += n.color;
            self.converted.depth += n.depth;
            self.start_ns.get_or_insert(m.log_time_ns);
            m.log_time_ns += self.pass * self.period_ns();
            return Some(Ok(Envelope::from_log(m, &mut self.schemas)));
        }
    }
}

/// [`run`] with seek, loop and an external stop.
pub fn run_with(
    input: &Path,
    output: &Path,
    stages: Vec<Box<dyn Stage>>,
    opts: &RunOptions<'_>,
    cfg: &RuntimeConfig,
) -> Result<RunReport, PipelineError> {
    let inputs = Inputs::load(input, opts, &cfg.topics)?;
    let mut w = LogWriter::create_with(output, crate::log::Compression::Zstd, cfg.chunk_bytes)?;
    let stopped = |i: usize| i.is_multiple_of(16) && opts.stop.is_some_and(|s| s.load(Ordering::Relaxed));
    let (stats, played) = match opts.pace {
        Pace::Lockstep => run_lockstep(&inputs, stages, &mut w, cfg, &stopped)?,
        Pace::Fast | Pace::Realtime => run_threaded(&inputs, stages, &mut w, opts.pace, cfg, &stopped)?,
    };
    let mut diag = serde_json::json!({
        "pace": opts.pace, "input_messages": played.read, "stopped_early": played.stopped, "final": true,
        "stages": stats
    });
    if let Some(e) = &played.damage {
        diag["input_error"] = serde_json::Value::String(e.to_string());
    }
    write_envelope(&mut w, &Envelope::json(topics::DIAGNOSTICS, played.last_time_ns, &diag))?;
    w.finish()?;
    match played.damage {
        // What came before the damage went through every stage and is in the finished output.
        Some(cause) => Err(PipelineError::InputDamaged { cause, messages: played.read as u64 }),
        None => {
            let busy_s = if played.busy_ns.is_empty() {
                stats.iter().map(|s| s.mean_latency_us.unwrap_or(0.0) * 1e-6 * s.processed as f64).collect()
            } else {
                played.busy_ns.iter().map(|&ns| ns as f64 * 1e-9).collect()
            };
            Ok(RunReport { input_messages: played.read as u64, stages: stats, busy_s })
        }
    }
}

/// How far a run got through its input.
#[derive(Debug, Default)]
struct Played {
    /// Input messages read.
    read: usize,
    /// The last one's log time, ns.
    last_time_ns: u64,
    /// Stopped from outside before the end.
    stopped: bool,
    /// The input's damage that ended the reading.
    damage: Option<LogError>,
    /// Lock-step: per stage, ns spent in its calls.
    busy_ns: Vec<u64>,
}

/// Whether a diagnostics message is due at `t` (period boundary of log time crossed).
pub(crate) fn diagnostics_due(next_ns: &mut Option<u64>, t: u64, period_s: f64) -> bool {
    if period_s.is_nan() || period_s <= 0.0 {
        return false;
    }
    let period = (period_s * 1e9) as u64;
    match next_ns {
        None => {
            *next_ns = Some(t.saturating_add(period));
            false
        }
        Some(n) if t >= *n => {
            *next_ns = Some(t.saturating_add(period));
            true
        }
        Some(_) => false,
    }
}

fn stage_err(stage: &dyn Stage, e: Option<&Envelope>, cause: String) -> PipelineError {
    PipelineError::Stage {
        stage: stage.name().to_owned(),
        topic: e.map_or_else(|| "(stop)".to_owned(), |e| e.topic.to_string()),
        log_time_ns: e.map_or(0, |e| e.log_time_ns),
        cause,
    }
}

/// Lock-step: every message through every stage in a fixed order, on the run's iceoryx2
/// services ([`bus`]): each message a stage takes is written once into shared memory and read
/// there in place.
fn run_lockstep(
    inputs: &Inputs,
    mut stages: Vec<Box<dyn Stage>>,
    w: &mut LogWriter,
    cfg: &RuntimeConfig,
    stopped: &dyn Fn(usize) -> bool,
) -> Result<(Vec<StageStats>, Played), PipelineError> {
    let mut stats: Vec<StageStats> =
        stages.iter().map(|s| StageStats { stage: s.name().to_owned(), ..Default::default() }).collect();
    for s in stages.iter_mut() {
        s.start().map_err(|c| stage_err(s.as_ref(), None, c))?;
    }
    let mut bus = bus::Bus::new()?;
    let mut next_diag = None;
    let mut played = Played { busy_ns: vec![0; stages.len()], ..Played::default() };
    for (i, e) in inputs.stream().enumerate() {
        if stopped(i) {
            played.stopped = true;
            break;
        }
        let e = match e {
            Ok(e) => e,
            Err(damage) => {
                played.damage = Some(damage);
                break;
            }
        };
        played.read += 1;
        played.last_time_ns = e.log_time_ns;
        write_envelope(w, &e)?;
        let input_time_ns = e.log_time_ns;
        bus.publish(&e, 0, &stages)?;
        flow(VecDeque::from([(e, 0)]), &mut stages, &mut stats, &mut played.busy_ns, &mut bus, w)?;
        // Counters only (no timings): the output stays byte-identical.
        if diagnostics_due(&mut next_diag, input_time_ns, cfg.diagnostics_period_s) {
            for (s, st) in stages.iter().zip(stats.iter_mut()) {
                st.counters = s.counters();
            }
            let diag = serde_json::json!({ "pace": Pace::Lockstep, "input_messages": played.read, "stages": stats });
            write_envelope(w, &Envelope::json(topics::DIAGNOSTICS, input_time_ns, &diag))?;
        }
    }
    for k in 0..stages.len() {
        let Some(s) = stages.get_mut(k) else { continue };
        let mut out = Vec::new();
        let t0 = Instant::now();
        s.stop(&mut out).map_err(|c| stage_err(s.as_ref(), None, c))?;
        if let Some(b) = played.busy_ns.get_mut(k) {
            *b += u64::try_from(t0.elapsed().as_nanos()).unwrap_or(u64::MAX);
        }
        if let Some(st) = stats.get_mut(k) {
            st.emitted += out.len() as u64;
        }
        // A stopping stage's routed outputs still go through the stages after it.
        let routed = route(k, out, &stages, &mut bus, w)?;
        flow(routed, &mut stages, &mut stats, &mut played.busy_ns, &mut bus, w)?;
    }
    for (s, st) in stages.iter().zip(stats.iter_mut()) {
        st.counters = s.counters();
        st.idle_reason = s.idle_reason();
    }
    tracing::debug!("lock-step: {} inputs delivered in place through iceoryx2", bus.delivered);
    Ok((stats, played))
}

/// Records the outputs of stage `k`; those on its routed topics are published for the stages
/// after it and returned as work.
fn route(
    k: usize,
    out: Vec<Envelope>,
    stages: &[Box<dyn Stage>],
    bus: &mut bus::Bus,
    w: &mut LogWriter,
) -> Result<VecDeque<(Envelope, usize)>, PipelineError> {
    let mut work = VecDeque::new();
    for o in out {
        write_envelope(w, &o)?;
        if stages.get(k).is_some_and(|s| s.outputs().contains(&&*o.topic)) {
            bus.publish(&o, k + 1, stages)?;
            work.push_back((o, k + 1));
        }
    }
    Ok(work)
}

/// Runs the work items (a message and the first stage it may go to), in order, through every
/// stage from there that accepts it; routed outputs join the queue.
fn flow(
    mut work: VecDeque<(Envelope, usize)>,
    stages: &mut [Box<dyn Stage>],
    stats: &mut [StageStats],
    busy_ns: &mut [u64],
    bus: &mut bus::Bus,
    w: &mut LogWriter,
) -> Result<(), PipelineError> {
    while let Some((e, first)) = work.pop_front() {
        for k in first..stages.len() {
            let Some(s) = stages.get_mut(k) else { continue };
            if !s.accepts(&e.topic) {
                continue;
            }
            let input = bus.take(&e, k, s.as_ref())?;
            let mut out = Vec::new();
            let t0 = Instant::now();
            s.process(&input, &mut out).map_err(|c| stage_err(s.as_ref(), Some(&e), c))?;
            if let Some(b) = busy_ns.get_mut(k) {
                *b += u64::try_from(t0.elapsed().as_nanos()).unwrap_or(u64::MAX);
            }
            drop(input);
            if let Some(st) = stats.get_mut(k) {
                st.processed += 1;
                st.emitted += out.len() as u64;
                st.failed = s.failed();
            }
            work.extend(route(k, out, stages, bus, w)?);
        }
    }
    Ok(())
}

/// One producer of queue `j` is done; the last one closes it.
fn release(queues: &[Arc<BoundedQueue<Envelope>>], producers: &[Arc<std::sync::atomic::AtomicUsize>], j: usize) {
    if let (Some(q), Some(p)) = (queues.get(j), producers.get(j))
        && p.fetch_sub(1, Ordering::AcqRel) == 1
    {
        q.close();
    }
}

/// Releases a stage thread's downstream queues when dropped (also on error or panic).
struct Release {
    targets: Vec<usize>,
    queues: Vec<Arc<BoundedQueue<Envelope>>>,
    producers: Vec<Arc<std::sync::atomic::AtomicUsize>>,
}

impl Drop for Release {
    fn drop(&mut self) {
        for &j in &self.targets {
            release(&self.queues, &self.producers, j);
        }
    }
}

/// A stage thread's counters, read by the source for the periodic diagnostics.
#[derive(Debug, Default)]
struct LiveCounters {
    processed: AtomicU64,
    failed: AtomicU64,
    emitted: AtomicU64,
    total_ns: AtomicU64,
    max_ns: AtomicU64,
}

fn run_threaded(
    inputs: &Inputs,
    stages: Vec<Box<dyn Stage>>,
    w: &mut LogWriter,
    pace: Pace,
    cfg: &RuntimeConfig,
    stopped: &(dyn Fn(usize) -> bool + Sync),
) -> Result<(Vec<StageStats>, Played), PipelineError> {
    // The recorder's queue blocks instead of dropping: results are never lost, a slow disk
    // slows the stages, whose own queues then drop.
    let (to_recorder, recorder_rx) = std::sync::mpsc::sync_channel::<Envelope>(cfg.queue_capacity * 4);
    let queues: Vec<Arc<BoundedQueue<Envelope>>> =
        stages.iter().map(|_| Arc::new(BoundedQueue::new(cfg.queue_capacity))).collect();
    let counters: Vec<Arc<LiveCounters>> = stages.iter().map(|_| Arc::new(LiveCounters::default())).collect();
    let names: Vec<String> = stages.iter().map(|s| s.name().to_owned()).collect();
    // Per input topic (chiro's names), per stage: 0 not accepted, 1 accepted, 2 accepted and
    // lossless.
    let accepts: std::collections::BTreeMap<String, Vec<u8>> = inputs
        .plan
        .topics
        .iter()
        .filter_map(|t| inputs.topics.rename(t))
        .map(|t| {
            let row = stages
                .iter()
                .map(|s| {
                    if !s.accepts(t) {
                        0
                    } else if s.lossless(t) {
                        2
                    } else {
                        1
                    }
                })
                .collect();
            (t.to_owned(), row)
        })
        .collect();
    // Routed outputs: stage i's outputs on its `outputs()` topics go to the later stages that
    // accept them. A stage's queue closes once the source and every stage routing to it are done.
    let routes: Vec<Vec<(&'static str, Vec<usize>)>> = stages
        .iter()
        .enumerate()
        .map(|(i, s)| {
            let targets =
                |t: &str| (i + 1..stages.len()).filter(|&j| stages.get(j).is_some_and(|x| x.accepts(t))).collect();
            s.outputs().iter().map(|t| (*t, targets(t))).filter(|(_, v): &(_, Vec<usize>)| !v.is_empty()).collect()
        })
        .collect();
    let producers: Vec<Arc<std::sync::atomic::AtomicUsize>> = (0..stages.len())
        .map(|j| {
            let upstream = routes.iter().filter(|r| r.iter().any(|(_, v)| v.contains(&j))).count();
            Arc::new(std::sync::atomic::AtomicUsize::new(1 + upstream))
        })
        .collect();
    std::thread::scope(|scope| -> Result<(Vec<StageStats>, Played), PipelineError> {
        let mut handles = Vec::new();
        for (i, ((mut stage, q), live)) in
            stages.into_iter().zip(queues.iter().cloned()).zip(counters.iter().cloned()).enumerate()
        {
            let tx = to_recorder.clone();
            let my_routes = routes.get(i).cloned().unwrap_or_default();
            let mut downstream: Vec<usize> = my_routes.iter().flat_map(|(_, v)| v.iter().copied()).collect();
            downstream.sort_unstable();
            downstream.dedup();
            // Releases the downstream queues when the thread ends, however it ends.
            let _release = Release { targets: downstream, queues: queues.clone(), producers: producers.clone() };
            let route_queues = queues.clone();
            let route = move |o: &Envelope| {
                if let Some((_, targets)) = my_routes.iter().find(|(t, _)| *t == &*o.topic) {
                    for j in targets {
                        if let Some(q) = route_queues.get(*j) {
                            q.push(o.clone());
                        }
                    }
                }
            };
            handles.push(scope.spawn(move || -> Result<StageStats, PipelineError> {
                let _release = _release;
                let mut st = StageStats { stage: stage.name().to_owned(), ..Default::default() };
                stage.start().map_err(|c| stage_err(stage.as_ref(), None, c))?;
                let mut out = Vec::new();
                let (mut total_us, mut max_us) = (0.0f64, 0.0f64);
                while let Some(e) = q.pop() {
                    out.clear();
                    let t0 = Instant::now();
                    stage.process(&e, &mut out).map_err(|c| stage_err(stage.as_ref(), Some(&e), c))?;
                    let elapsed = t0.elapsed();
                    let us = elapsed.as_secs_f64() * 1e6;
                    total_us += us;
                    max_us = max_us.max(us);
                    st.processed += 1;
                    st.emitted += out.len() as u64;
                    let ns = u64::try_from(elapsed.as_nanos()).unwrap_or(u64::MAX);
                    live.processed.fetch_add(1, Ordering::Relaxed);
                    live.emitted.fetch_add(out.len() as u64, Ordering::Relaxed);
                    live.failed.store(stage.failed(), Ordering::Relaxed);
                    live.total_ns.fetch_add(ns, Ordering::Relaxed);
                    live.max_ns.fetch_max(ns, Ordering::Relaxed);
                    for o in out.drain(..) {
                        route(&o);
                        // The recorder only goes away on error, which the caller reports.
                        let _ = tx.send(o);
                    }
                }
                out.clear();
                stage.stop(&mut out).map_err(|c| stage_err(stage.as_ref(), None, c))?;
                st.emitted += out.len() as u64;
                for o in out.drain(..) {
                    route(&o);
                    let _ = tx.send(o);
                }
                st.dropped = q.dropped();
                st.failed = stage.failed();
                st.counters = stage.counters();
                st.idle_reason = stage.idle_reason();
                if st.processed > 0 {
                    st.mean_latency_us = Some(total_us / st.processed as f64);
                    st.max_latency_us = Some(max_us);
                }
                Ok(st)
            }));
        }
        // The source, which also publishes the live per-stage counters as diagnostics.
        let source_tx = to_recorder.clone();
        drop(to_recorder);
        let queues_src = queues.clone();
        let source = scope.spawn(move || -> Played {
            let t0 = Instant::now();
            let mut first = None;
            let mut next_diag = None;
            let mut played = Played::default();
            for (i, e) in inputs.stream().enumerate() {
                if stopped(i) {
                    played.stopped = true;
                    break;
                }
                let e = match e {
                    Ok(e) => e,
                    Err(damage) => {
                        played.damage = Some(damage);
                        break;
                    }
                };
                let first = *first.get_or_insert(e.log_time_ns);
                if pace == Pace::Realtime {
                    let due = Duration::from_nanos(e.log_time_ns.saturating_sub(first));
                    if let Some(wait) = due.checked_sub(t0.elapsed()) {
                        std::thread::sleep(wait);
                    }
                }
                played.read += 1;
                played.last_time_ns = e.log_time_ns;
                let read = played.read;
                let _ = source_tx.send(e.clone());
                let row = accepts.get(&*e.topic).map_or(&[][..], Vec::as_slice);
                for (q, acc) in queues_src.iter().zip(row) {
                    match acc {
                        1 => q.push(e.clone()),
                        2 => q.push_lossless(e.clone()),
                        _ => {}
                    }
                }
                if diagnostics_due(&mut next_diag, e.log_time_ns, cfg.diagnostics_period_s) {
                    let stages: Vec<StageStats> = names
                        .iter()
                        .zip(&counters)
                        .zip(&queues_src)
                        .map(|((name, c), q)| {
                            let processed = c.processed.load(Ordering::Relaxed);
                            let total_ns = c.total_ns.load(Ordering::Relaxed);
                            StageStats {
                                stage: name.clone(),
                                processed,
                                dropped: q.dropped(),
                                emitted: c.emitted.load(Ordering::Relaxed),
                                failed: c.failed.load(Ordering::Relaxed),
                                mean_latency_us: (processed > 0).then(|| total_ns as f64 * 1e-3 / processed as f64),
                                max_latency_us: (processed > 0).then(|| c.max_ns.load(Ordering::Relaxed) as f64 * 1e-3),
                                counters: None,
                                idle_reason: None,
                            }
                        })
                        .collect();
                    let diag = serde_json::json!({ "pace": pace, "input_messages": read, "stages": stages });
                    let _ = source_tx.send(Envelope::json(topics::DIAGNOSTICS, e.log_time_ns, &diag));
                }
            }
            for j in 0..queues_src.len() {
                release(&queues_src, &producers, j);
            }
            played
        });
        let mut write_result = Ok(());
        for e in recorder_rx.iter() {
            if let Err(err) = write_envelope(w, &e) {
                write_result = Err(err);
                for q in &queues {
                    q.close();
                }
                break;
            }
        }
        let played = source.join().map_err(|_| PipelineError::Panicked("source".to_owned()))?;
        let mut stats = Vec::new();
        for h in handles {
            let name = format!("#{}", stats.len());
            stats.push(h.join().map_err(|_| PipelineError::Panicked(name))??);
        }
        write_result?;
        Ok((stats, played))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn queue_drops_the_oldest_and_counts() {
        let q = BoundedQueue::new(3);
        for i in 0..10 {
            q.push(i);
        }
        q.close();
        let got: Vec<i32> = std::iter::from_fn(|| q.pop()).collect();
        assert_eq!(got, vec![7, 8, 9]);
        assert_eq!(q.dropped(), 7);
    }

    #[test]
    fn lossless_items_are_not_pushed_out_by_ordinary_ones() {
        let q = BoundedQueue::with_lossless(2, 3);
        for i in 0..6 {
            q.push_lossless(100 + i);
            q.push(i);
        }
        q.close();
        let got: Vec<i32> = std::iter::from_fn(|| q.pop()).collect();
        // The 3 newest lossless (their own bound), the 2 newest ordinary, in push order.
        assert_eq!(got, vec![103, 104, 4, 105, 5]);
        assert_eq!((q.dropped(), q.dropped_lossless()), (7, 3));
    }

    /// Sleeps on every `/img`, counts `/imu`; `/imu` is lossless.
    struct Slow(u64);
    impl Stage for Slow {
        fn name(&self) -> &str {
            "slow"
        }
        fn accepts(&self, topic: &str) -> bool {
            topic == "/imu" || topic == "/img"
        }
        fn lossless(&self, topic: &str) -> bool {
            topic == "/imu"
        }
        fn process(&mut self, input: &Envelope, _: &mut Vec<Envelope>) -> Result<(), String> {
            if &*input.topic == "/img" {
                std::thread::sleep(Duration::from_millis(2));
            } else {
                self.0 += 1;
            }
            Ok(())
        }
        fn counters(&self) -> Option<serde_json::Value> {
            Some(serde_json::json!({ "imu": self.0 }))
        }
    }

    /// In `fast` pacing a stage slower than the source drops images, never its lossless IMU.
    #[test]
    fn fast_pace_drops_images_not_lossless_imu() {
        let tmp = tempfile::tempdir().unwrap();
        let input = tmp.path().join("in.mcap");
        let mut w = LogWriter::create(&input).unwrap();
        let (imu, img) = (w.channel("/imu", "json", None).unwrap(), w.channel("/img", "json", None).unwrap());
        for t in 0..2000u64 {
            w.write(imu, t * 5_000_000, b"{}").unwrap();
            if t % 10 == 0 {
                w.write(img, t * 5_000_000, b"{}").unwrap();
            }
        }
        w.finish().unwrap();
        let cfg = RuntimeConfig { queue_capacity: 2, ..Default::default() };
        let report = run(&input, &tmp.path().join("out.mcap"), vec![Box::new(Slow(0))], Pace::Fast, &cfg).unwrap();
        let st = &report.stages[0];
        assert_eq!(st.counters, Some(serde_json::json!({ "imu": 2000 })), "{st:?}");
        assert!(st.dropped > 0, "the images should have been dropped: {st:?}");
    }

    /// Emits `/routed` (a later stage takes it) and `/recorded` (only recorded) per input, and
    /// one more `/routed` at stop.
    struct Producer;
    impl Stage for Producer {
        fn name(&self) -> &str {
            "producer"
        }
        fn accepts(&self, topic: &str) -> bool {
            topic == "/in"
        }
        fn outputs(&self) -> &[&'static str] {
            &["/routed"]
        }
        fn process(&mut self, input: &Envelope, out: &mut Vec<Envelope>) -> Result<(), String> {
            for t in ["/routed", "/recorded"] {
                out.push(Envelope { topic: t.into(), ..input.clone() });
            }
            Ok(())
        }
        fn stop(&mut self, out: &mut Vec<Envelope>) -> Result<(), String> {
            out.push(Envelope::json("/routed", 1_000, &serde_json::json!({})));
            Ok(())
        }
    }

    /// Counts what it gets.
    struct Consumer(u64, &'static str);
    impl Stage for Consumer {
        fn name(&self) -> &str {
            self.1
        }
        fn accepts(&self, topic: &str) -> bool {
            topic == "/routed" || topic == "/recorded"
        }
        fn process(&mut self, _: &Envelope, _: &mut Vec<Envelope>) -> Result<(), String> {
            self.0 += 1;
            Ok(())
        }
    }

    #[test]
    fn outputs_are_routed_to_later_stages_only() {
        let tmp = tempfile::tempdir().unwrap();
        let input = tmp.path().join("in.mcap");
        let mut w = LogWriter::create(&input).unwrap();
        let id = w.channel("/in", "json", None).unwrap();
        for t in 0..5u64 {
            w.write(id, t, b"{}").unwrap();
        }
        w.finish().unwrap();
        let cfg = RuntimeConfig { queue_capacity: 64, ..Default::default() };
        for pace in [Pace::Lockstep, Pace::Fast] {
            let output = tmp.path().join("out.mcap");
            let stages: Vec<Box<dyn Stage>> =
                vec![Box::new(Consumer(0, "before")), Box::new(Producer), Box::new(Consumer(0, "after"))];
            let report = run(&input, &output, stages, pace, &cfg).unwrap();
            let count = |name: &str| report.stages.iter().find(|s| s.stage == name).unwrap().processed;
            // 5 routed outputs plus the one emitted at stop; not `/recorded`; not the earlier stage.
            assert_eq!((count("before"), count("producer"), count("after")), (0, 5, 6), "{pace:?}");
            let msgs = crate::log::read_messages(&output).unwrap();
            assert_eq!(msgs.iter().filter(|m| m.topic == "/routed").count(), 6, "{pace:?}");
            assert_eq!(msgs.iter().filter(|m| m.topic == "/recorded").count(), 5, "{pace:?}");
        }
    }

    /// Keeps every input it takes (as the TSDF stage keeps frames until they pair up) and
    /// notes where its bytes were when it got them.
    #[derive(Default)]
    struct Keeper {
        kept: Vec<(Payload, usize)>,
    }
    impl Stage for Keeper {
        fn name(&self) -> &str {
            "keeper"
        }
        fn accepts(&self, topic: &str) -> bool {
            topic == "/img"
        }
        fn process(&mut self, input: &Envelope, out: &mut Vec<Envelope>) -> Result<(), String> {
            self.kept.push((input.data.clone(), input.data.as_ptr() as usize));
            out.push(Envelope::json("/seen", input.log_time_ns, &serde_json::json!({})));
            Ok(())
        }
        fn stop(&mut self, _: &mut Vec<Envelope>) -> Result<(), String> {
            // Regression guard against a copying transport: every frame a stage received is a
            // sample in iceoryx2 shared memory, still where it was when received, with its bytes.
            for (i, (p, at)) in self.kept.iter().enumerate() {
                if !p.is_shared_memory() || p.as_ptr() as usize != *at || p.len() != 100_000 {
                    return Err(format!("frame {i}: {p:?} at {:#x}, received at {at:#x}", p.as_ptr() as usize));
                }
                if p.iter().any(|&b| b != i as u8) {
                    return Err(format!("frame {i}: its bytes changed"));
                }
            }
            Ok(())
        }
    }

    /// Lock-step over iceoryx2: a stage reads each frame in place in shared memory, can keep
    /// it, and the kept frames are distinct samples (no copy, no reuse while held).
    #[test]
    fn lockstep_stages_read_frames_in_place_in_shared_memory() {
        let tmp = tempfile::tempdir().unwrap();
        let input = tmp.path().join("in.mcap");
        let mut w = LogWriter::create(&input).unwrap();
        let img = w.channel("/img", "cdr", None).unwrap();
        for t in 0..8u64 {
            w.write(img, t * 100_000_000, &vec![t as u8; 100_000]).unwrap();
        }
        w.finish().unwrap();
        let report = run(
            &input,
            &tmp.path().join("out.mcap"),
            vec![Box::new(Keeper::default())],
            Pace::Lockstep,
            &RuntimeConfig::default(),
        )
        .unwrap();
        assert_eq!((report.stages[0].processed, report.stages[0].emitted), (8, 8));
    }

    #[test]
    fn config_validation_names_the_field() {
        assert!(RuntimeConfig::default().validate().is_ok());
        let e = RuntimeConfig { queue_capacity: 0, ..Default::default() }.validate().unwrap_err();
        assert!(e.contains("queue_capacity"), "{e}");
        let e = RuntimeConfig { pose_source: "pose".into(), ..Default::default() }.validate().unwrap_err();
        assert!(e.contains("pose_source"), "{e}");
    }
}
