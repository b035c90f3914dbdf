//! The iceoryx2 services between stage processes: frames as `[u8]` slices behind a
//! `#[repr(C)]` [`FrameHeader`], written once by the producer into shared memory and read in
//! place by every subscriber.
//!
//! Services are sized deliberately: a publisher's pool holds
//! `subscribers × buffer + history + loans` samples of `max_frame_bytes` (the slice may grow by
//! powers of two when a larger frame comes), and the estimate is logged when a service opens.
//! A node created here first removes the resources of dead nodes of its own pipeline (a killed
//! run), so stale shared memory does not block the next one. A pipeline's nodes are named
//! `ROLE@PREFIX` (see [`ChiroNode::for_pipeline`]); iceoryx2's node liveness
//! ([`Node::list`], [`NodeState::Dead`]) tells which of them died without closing (kill -9, a
//! crash). The recorder looks for such nodes while it runs: each is reported once as a
//! [`DeadStage`] (a warning naming the stage, a `/chiro/diagnostics` message with the count)
//! and its stale resources are removed, so the stage can be started again.

use std::time::Duration;

use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;

use crate::wire::WIRE_VERSION;

/// What a frame's bytes are.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum FrameKind {
    /// Packed RGB, 3 bytes per pixel.
    Rgb8 = 1,
    /// u16 millimetres, little endian.
    DepthMm = 2,
    /// Planar C×H×W f32 class probabilities.
    Probabilities = 3,
    /// A mesh block (vertices and triangles).
    MeshBlock = 4,
    /// A whole ROS 2 CDR message (an image's pixels inside it are read in place too).
    Cdr = 5,
}

impl FrameKind {
    /// From the header's `kind` field.
    pub fn from_u32(v: u32) -> Option<Self> {
        Some(match v {
            1 => FrameKind::Rgb8,
            2 => FrameKind::DepthMm,
            3 => FrameKind::Probabilities,
            4 => FrameKind::MeshBlock,
            5 => FrameKind::Cdr,
            _ => return None,
        })
    }
}

/// The header in front of every frame slice.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("chiro::FrameHeader")]
pub struct FrameHeader {
    /// [`WIRE_VERSION`] of the writer.
    pub wire_version: u32,
    /// [`FrameKind`] as `u32`.
    pub kind: u32,
    /// Columns.
    pub width: u32,
    /// Rows.
    pub height: u32,
    /// Bytes per row.
    pub step: u32,
    /// Channels (probabilities: classes).
    pub channels: u32,
    /// Stamp, ns since the Unix epoch.
    pub stamp_ns: i64,
    /// Producer's frame counter.
    pub sequence: u64,
}

/// Why a service cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum IpcError {
    /// A service, node or port could not be created (iceoryx2's message).
    #[error("iceoryx2 {what} {name}: {cause}")]
    Setup {
        /// Node, service, publisher or subscriber.
        what: &'static str,
        /// The service name.
        name: String,
        /// iceoryx2's error.
        cause: String,
    },
    /// Sending or receiving failed.
    #[error("iceoryx2 service {name}: {cause}")]
    Transfer {
        /// The service name.
        name: String,
        /// iceoryx2's error.
        cause: String,
    },
    /// A header of another wire version or kind.
    #[error("service {name}: frame of wire version {found} (expected {WIRE_VERSION})")]
    WireVersion {
        /// The service name.
        name: String,
        /// The version found.
        found: u32,
    },
}

/// How a frame service is sized.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ServiceSizing {
    /// Initial slice length of each sample (grows by powers of two past it).
    pub max_frame_bytes: usize,
    /// Subscribers the service admits.
    pub max_subscribers: usize,
    /// Samples each subscriber may hold unread (the oldest is overwritten beyond it).
    pub subscriber_buffer: usize,
    /// Samples each subscriber may hold received at once (a stage that keeps frames until
    /// they pair up: the TSDF stage's depth, colour and probabilities).
    pub subscriber_borrowed: usize,
    /// Samples the publisher may hold loaned at once.
    pub max_loans: usize,
}

impl ServiceSizing {
    /// One 640×480 RGB frame per sample, 4 subscribers, 2 buffered each, 2 loans.
    pub const VGA_RGB: ServiceSizing = ServiceSizing {
        max_frame_bytes: 640 * 480 * 3,
        max_subscribers: 4,
        subscriber_buffer: 2,
        subscriber_borrowed: 2,
        max_loans: 2,
    };

    /// Samples in the publisher's pool (iceoryx2's count: each subscriber's buffer and
    /// borrowed samples, and the publisher's loans).
    pub fn samples(&self) -> usize {
        self.max_subscribers * (self.subscriber_buffer + self.subscriber_borrowed) + self.max_loans
    }

    /// Shared memory the publisher's data segment takes, bytes (payload and header per sample).
    pub fn shared_memory_bytes(&self) -> usize {
        self.samples() * (self.max_frame_bytes + std::mem::size_of::<FrameHeader>())
    }
}

/// A chiro iceoryx2 node: dead nodes' resources removed at creation; [`ChiroNode::wait`] ends
/// on Ctrl-C / SIGTERM.
#[derive(Debug)]
pub struct ChiroNode {
    node: Node<ipc_threadsafe::Service>,
    /// The part of the node name after `@` (the pipeline's prefix; empty without one): only
    /// dead nodes of the same scope are reported and cleaned by this node.
    scope: String,
    /// The dead nodes this node removed when it was created.
    dead_at_start: Vec<DeadStage>,
}

/// A stage process that died without closing its iceoryx2 node (kill -9, a crash), found by
/// iceoryx2's node liveness; its stale resources have been removed.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DeadStage {
    /// The stage it ran: `pose`, `source` (`chiro replay`), `recorder`, ...; the node name for
    /// a node that is not a chiro stage.
    pub stage: String,
    /// The iceoryx2 node name (`ROLE@PREFIX`).
    pub node: String,
    /// The dead process's id.
    pub pid: i64,
}

impl std::fmt::Display for DeadStage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "stage {} (process {}, iceoryx2 node {})", self.stage, self.pid, self.node)
    }
}

/// The scope of a node name: what follows the first `@` (roles have none), or empty.
fn scope_of(name: &str) -> &str {
    name.split_once('@').map_or("", |(_, scope)| scope)
}

/// The stage a chiro node name stands for.
fn stage_of(name: &str) -> String {
    let role = name.split_once('@').map_or(name, |(role, _)| role);
    match role {
        "chiro-replay" => "source".to_owned(),
        "chiro-record" => "recorder".to_owned(),
        _ => role.strip_prefix("chiro-node-").unwrap_or(role).to_owned(),
    }
}

/// A frame service's publisher.
pub struct FramePublisher {
    name: String,
    publisher: Publisher<ipc_threadsafe::Service, [u8], FrameHeader>,
    sequence: u64,
}

/// A frame service's subscriber.
pub struct FrameSubscriber {
    name: String,
    subscriber: Subscriber<ipc_threadsafe::Service, [u8], FrameHeader>,
}

impl std::fmt::Debug for FramePublisher {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FramePublisher").field("name", &self.name).field("sequence", &self.sequence).finish()
    }
}

impl std::fmt::Debug for FrameSubscriber {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FrameSubscriber").field("name", &self.name).finish()
    }
}

fn setup(what: &'static str, name: &str, cause: impl std::fmt::Debug) -> IpcError {
    IpcError::Setup { what, name: name.to_owned(), cause: format!("{cause:?}") }
}

/// iceoryx2's log-level variable (read by [`set_log_level_from_env_or_default`]).
const ICEORYX2_LOG_LEVEL_ENV: &str = "IOX2_LOG_LEVEL";

/// iceoryx2's global configuration (the first config file it finds: `config/iceoryx2.toml` in
/// the working directory, the user's, `/etc/iceoryx2/iceoryx2.toml`; else its defaults),
/// looked up once per process.
///
/// Without a config file, the normal case (chiro needs none), iceoryx2's first lookup warns "No
/// config file was loaded" on stderr, on every run. The lookup is done here with iceoryx2's log
/// level at `Error`, so that neither it nor a later `Config::global_config()` of the process
/// (which finds the lookup done) prints it; with `IOX2_LOG_LEVEL` set, iceoryx2 logs at that
/// level, the lookup included. The configuration itself is still the global one, the same for
/// every process of a pipeline and for the node lists.
fn iceoryx2_config() -> &'static iceoryx2::config::Config {
    static LOOKUP: std::sync::Once = std::sync::Once::new();
    LOOKUP.call_once(|| {
        if std::env::var_os(ICEORYX2_LOG_LEVEL_ENV).is_some() {
            set_log_level_from_env_or_default();
            iceoryx2::config::Config::global_config();
        } else {
            set_log_level(LogLevel::Error);
            iceoryx2::config::Config::global_config();
            // iceoryx2's default level (chiro sets it nowhere else).
            set_log_level(LogLevel::Info);
        }
    });
    iceoryx2::config::Config::global_config()
}

impl ChiroNode {
    /// Creates a node named `name` and removes what dead nodes of its scope (the part of the
    /// name after `@`) left behind, with a warning for each.
    pub fn new(name: &str) -> Result<Self, IpcError> {
        let node_name = NodeName::new(name).map_err(|e| setup("node name", name, e))?;
        // iceoryx2 by default removes every dead node (of any pipeline) when a node is created
        // or dropped and when a service is opened: then the recorder of the pipeline whose
        // stage died might never see it. Cleanup is scoped to the pipeline here instead.
        let mut config = iceoryx2_config().clone();
        config.global.node.cleanup_dead_nodes_on_creation = false;
        config.global.node.cleanup_dead_nodes_on_destruction = false;
        config.global.service.cleanup_dead_nodes_on_open = false;
        let node = NodeBuilder::new()
            .name(&node_name)
            .config(&config)
            .create::<ipc_threadsafe::Service>()
            .map_err(|e| setup("node", name, e))?;
        let mut me = ChiroNode { node, scope: scope_of(name).to_owned(), dead_at_start: Vec::new() };
        let dead = me.remove_dead_nodes();
        for d in &dead {
            tracing::warn!("{d} had died; its stale iceoryx2 resources are removed");
        }
        tracing::info!("iceoryx2 node {name}: {} dead node(s) cleaned", dead.len());
        me.dead_at_start = dead;
        Ok(me)
    }

    /// The node of `role` (`chiro-record`, `chiro-node-pose`, ...) in the pipeline whose
    /// services are named with `prefix`: named `ROLE@PREFIX` (cut to iceoryx2's 128 bytes).
    pub fn for_pipeline(role: &str, prefix: &str) -> Result<Self, IpcError> {
        let mut name = format!("{role}@{prefix}");
        while name.len() > NodeName::max_len() {
            name.pop();
        }
        Self::new(&name)
    }

    /// The dead nodes of its scope this node found and removed when it was created.
    pub fn dead_at_start(&self) -> &[DeadStage] {
        &self.dead_at_start
    }

    /// Finds the nodes of this node's scope whose process died without closing them
    /// ([`NodeState::Dead`]) and removes their stale resources
    /// ([`DeadNodeView::try_remove_stale_resources`](iceoryx2::node::DeadNodeView::try_remove_stale_resources)).
    /// Returns those removed here (a node another process is cleaning, or whose details cannot
    /// be read, is left to it).
    pub fn remove_dead_nodes(&self) -> Vec<DeadStage> {
        use iceoryx2::node::NodeView;
        let mut dead = Vec::new();
        let listed = Node::<ipc_threadsafe::Service>::list(self.node.config(), |state| {
            if let NodeState::Dead(view) = state {
                let Some(details) = view.details().clone() else { return CallbackProgression::Continue };
                let name = details.name().as_str().to_owned();
                if scope_of(&name) == self.scope {
                    let pid = i64::from(details.process_id().value());
                    match view.try_remove_stale_resources() {
                        Ok(()) => dead.push(DeadStage { stage: stage_of(&name), node: name, pid }),
                        Err(e) => tracing::debug!("dead iceoryx2 node {name}: cleanup left to another process: {e:?}"),
                    }
                }
            }
            CallbackProgression::Continue
        });
        if let Err(e) = listed {
            tracing::warn!("iceoryx2 node list: {e:?}");
        }
        dead
    }

    /// The live nodes of this node's scope other than itself: (node name, process id).
    pub fn alive_nodes(&self) -> Vec<(String, i64)> {
        use iceoryx2::node::NodeView;
        let mut alive = Vec::new();
        let me = *self.node.id();
        let listed = Node::<ipc_threadsafe::Service>::list(self.node.config(), |state| {
            if let NodeState::Alive(view) = state
                && *view.id() != me
                && let Some(details) = view.details().clone()
            {
                let name = details.name().as_str().to_owned();
                if scope_of(&name) == self.scope {
                    alive.push((name, i64::from(details.process_id().value())));
                }
            }
            CallbackProgression::Continue
        });
        if let Err(e) = listed {
            tracing::debug!("iceoryx2 node list: {e:?}");
        }
        alive.sort();
        alive
    }

    /// Sleeps `cycle`; `false` once Ctrl-C or SIGTERM arrived.
    pub fn wait(&self, cycle: Duration) -> bool {
        self.node.wait(cycle).is_ok()
    }

    fn service(
        &self,
        name: &str,
        sizing: ServiceSizing,
    ) -> Result<
        iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc_threadsafe::Service, [u8], FrameHeader>,
        IpcError,
    > {
        let service_name = ServiceName::new(name).map_err(|e| setup("service name", name, e))?;
        self.node
            .service_builder(&service_name)
            .publish_subscribe::<[u8]>()
            .user_header::<FrameHeader>()
            .max_publishers(MAX_PUBLISHERS)
            .max_subscribers(sizing.max_subscribers)
            .subscriber_max_buffer_size(sizing.subscriber_buffer)
            .subscriber_max_borrowed_samples(sizing.subscriber_borrowed.max(1))
            .history_size(0)
            .enable_safe_overflow(true)
            .open_or_create()
            .map_err(|e| setup("service", name, e))
    }

    /// The publisher of frame service `name`.
    pub fn publisher(&self, name: &str, sizing: ServiceSizing) -> Result<FramePublisher, IpcError> {
        let service = self.service(name, sizing)?;
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(sizing.max_frame_bytes)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .max_loaned_samples(sizing.max_loans)
            .create()
            .map_err(|e| setup("publisher", name, e))?;
        tracing::info!(
            "iceoryx2 service {name}: {} samples x {} B = {:.1} MiB shared memory",
            sizing.samples(),
            sizing.max_frame_bytes,
            sizing.shared_memory_bytes() as f64 / (1024.0 * 1024.0)
        );
        Ok(FramePublisher { name: name.to_owned(), publisher, sequence: 0 })
    }

    /// A subscriber of frame service `name`.
    pub fn subscriber(&self, name: &str, sizing: ServiceSizing) -> Result<FrameSubscriber, IpcError> {
        self.subscriber_with_buffer(name, sizing, sizing.subscriber_buffer)
    }

    /// A subscriber of frame service `name` that holds at most `buffer` samples unread (at
    /// most the service's `subscriber_buffer`; the oldest is overwritten beyond it).
    pub fn subscriber_with_buffer(
        &self,
        name: &str,
        sizing: ServiceSizing,
        buffer: usize,
    ) -> Result<FrameSubscriber, IpcError> {
        let service = self.service(name, sizing)?;
        let subscriber = service
            .subscriber_builder()
            .buffer_size(buffer.clamp(1, sizing.subscriber_buffer.max(1)))
            .create()
            .map_err(|e| setup("subscriber", name, e))?;
        Ok(FrameSubscriber { name: name.to_owned(), subscriber })
    }
}

impl FramePublisher {
    /// Loans `len` bytes of shared memory (zeroed) for a frame with `header`; the header's
    /// `wire_version` and `sequence` are set here. Write the frame into
    /// [`LoanedFrame::bytes_mut`] in place, then [`LoanedFrame::send`] it.
    pub fn loan(&mut self, mut header: FrameHeader, len: usize) -> Result<LoanedFrame, IpcError> {
        let mut sample = self
            .publisher
            .loan_slice(len)
            .map_err(|e| IpcError::Transfer { name: self.name.clone(), cause: format!("{e:?}") })?;
        header.wire_version = WIRE_VERSION;
        header.sequence = self.sequence;
        *sample.user_header_mut() = header;
        self.sequence += 1;
        Ok(LoanedFrame { name: self.name.clone(), sample })
    }

    /// Loans, lets `fill` write the frame in place, and sends it.
    pub fn publish_with(
        &mut self,
        header: FrameHeader,
        len: usize,
        fill: impl FnOnce(&mut [u8]),
    ) -> Result<(), IpcError> {
        let mut frame = self.loan(header, len)?;
        fill(frame.bytes_mut());
        frame.send()
    }

    /// Publishes `bytes`, written once into an uninitialized loan (the one copy a producer
    /// that holds the frame elsewhere makes; no zeroing first).
    pub fn publish(&mut self, mut header: FrameHeader, bytes: &[u8]) -> Result<(), IpcError> {
        let mut sample = self
            .publisher
            .loan_slice_uninit(bytes.len())
            .map_err(|e| IpcError::Transfer { name: self.name.clone(), cause: format!("{e:?}") })?;
        header.wire_version = WIRE_VERSION;
        header.sequence = self.sequence;
        *sample.user_header_mut() = header;
        self.sequence += 1;
        let sample = sample.write_from_slice(bytes);
        sample.send().map(|_| ()).map_err(|e| IpcError::Transfer { name: self.name.clone(), cause: format!("{e:?}") })
    }
}

/// A frame being written in the publisher's shared memory.
pub struct LoanedFrame {
    name: String,
    sample: iceoryx2::sample_mut::SampleMut<ipc_threadsafe::Service, [u8], FrameHeader>,
}

impl std::fmt::Debug for LoanedFrame {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LoanedFrame").field("name", &self.name).field("header", self.sample.user_header()).finish()
    }
}

impl LoanedFrame {
    /// The frame's bytes, to write in place.
    pub fn bytes_mut(&mut self) -> &mut [u8] {
        self.sample.payload_mut()
    }
    /// Delivers the frame to every subscriber (no copy).
    pub fn send(self) -> Result<(), IpcError> {
        self.sample.send().map(|_| ()).map_err(|e| IpcError::Transfer { name: self.name, cause: format!("{e:?}") })
    }
}

/// A received frame, read in place in shared memory (held, it stays borrowed from the
/// publisher's pool until dropped).
pub struct Frame {
    sample: Sample<ipc_threadsafe::Service, [u8], FrameHeader>,
}

// SAFETY: a received sample is immutable: `Frame` only ever reads its header and payload
// through `&self` (`Sample::user_header`, `Sample::payload`, plain loads of shared memory the
// publisher no longer writes), and the sample is released once, by its single owner's drop
// (`Frame` is not `Clone`; shared, it sits behind an `Arc`). Reads from several threads at once
// are then reads of unchanging memory. `Sample` itself is `Send` for `ipc_threadsafe`.
unsafe impl Sync for Frame {}

impl std::fmt::Debug for Frame {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Frame").field("header", self.header()).field("len", &self.bytes().len()).finish()
    }
}

impl Frame {
    /// The header.
    pub fn header(&self) -> &FrameHeader {
        self.sample.user_header()
    }
    /// The frame's bytes, in the publisher's shared memory.
    pub fn bytes(&self) -> &[u8] {
        self.sample.payload()
    }
}

impl FrameSubscriber {
    /// The next frame, if one is waiting.
    pub fn receive(&self) -> Result<Option<Frame>, IpcError> {
        let sample = self
            .subscriber
            .receive()
            .map_err(|e| IpcError::Transfer { name: self.name.clone(), cause: format!("{e:?}") })?;
        match sample {
            Some(sample) if sample.user_header().wire_version != WIRE_VERSION => {
                Err(IpcError::WireVersion { name: self.name.clone(), found: sample.user_header().wire_version })
            }
            Some(sample) => Ok(Some(Frame { sample })),
            None => Ok(None),
        }
    }
}

/// A channel that travels over iceoryx2 between stage processes: its topic, the message
/// encoding and schema it has in a log (the same as `chiro run` writes), and the initial
/// sample size of its service.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServiceTopic {
    /// The log topic (the service is named `PREFIX` + topic).
    pub topic: String,
    /// The message encoding (`cdr`, `json`, `ubx`, `rinex`).
    pub encoding: &'static str,
    /// Schema name, encoding and text, if the channel has one.
    pub schema: Option<(&'static str, &'static str, &'static str)>,
    /// Initial slice length of a sample, bytes (grows by powers of two past it).
    pub initial_bytes: usize,
}

impl ServiceTopic {
    fn ros<M: crate::wire::RosMessage<'static>>(topic: &str, initial_bytes: usize) -> Self {
        ServiceTopic {
            topic: topic.to_owned(),
            encoding: crate::wire::CDR_ENCODING,
            schema: Some((M::TYPE_NAME, crate::wire::ROS2MSG_SCHEMA_ENCODING, M::SCHEMA)),
            initial_bytes,
        }
    }

    fn raw(
        topic: &str,
        encoding: &'static str,
        schema: Option<(&'static str, &'static str, &'static str)>,
        initial_bytes: usize,
    ) -> Self {
        ServiceTopic { topic: topic.to_owned(), encoding, schema, initial_bytes }
    }

    /// How the channel's service is sized ([`ServiceSizing`]): deep buffers for small
    /// messages (IMU, GNSS, poses), [`RECORDER_FRAME_BUFFER`] frames otherwise.
    pub fn sizing(&self) -> ServiceSizing {
        sizing_for(self.initial_bytes)
    }

    /// Samples a stage's subscriber of this channel holds unread: the whole buffer for small
    /// messages, [`STAGE_FRAME_BUFFER`] frames otherwise (a slow stage drops the oldest).
    pub fn stage_buffer(&self) -> usize {
        if is_small(self.initial_bytes) { self.sizing().subscriber_buffer } else { STAGE_FRAME_BUFFER }
    }

    /// The iceoryx2 service name of this channel in the pipeline `prefix`.
    pub fn service_name(&self, prefix: &str) -> String {
        service_name(prefix, &self.topic)
    }

    /// The [`Envelope`](crate::pipeline::Envelope) of a message of this channel.
    pub fn envelope(&self, log_time_ns: u64, data: &[u8]) -> crate::pipeline::Envelope {
        crate::pipeline::Envelope {
            topic: self.topic.as_str().into(),
            message_encoding: self.encoding.into(),
            schema: self
                .schema
                .map(|(n, e, t)| std::sync::Arc::new((n.to_owned(), e.to_owned(), t.as_bytes().to_vec()))),
            log_time_ns,
            data: data.into(),
        }
    }
}

/// The simulator's class-id images (`chiro sim`), a labels source the TSDF stage can fuse.
pub const SIM_LABELS: &str = "/camera/labels/image_raw";

/// Every channel that travels over iceoryx2 in the pipeline `cfg` configures: the inputs
/// chiro's stages read (camera, depth, IMU, GNSS, poses, the simulator's labels and the
/// configured `labels_source` / `label_map_source`) and every stage output (poses, `/tf`,
/// the estimator's outputs, labels, mesh, scene graph and its deltas, diagnostics).
pub fn service_topics(cfg: &crate::pipeline::RuntimeConfig) -> Vec<ServiceTopic> {
    use crate::estimator_stage as est;
    use crate::import::topics as t;
    use crate::wire::{
        CameraInfoMsg as C, GnssEpochMsg as G, ImageMsg as I, ImuMsg as U, NavSatFixMsg as N, PoseStampedMsg as P,
        StringMsg as S, TfMessage as F,
    };
    const IMG: usize = 1 << 20;
    const SMALL: usize = 4 << 10;
    const MID: usize = 64 << 10;
    let mut v = vec![
        ServiceTopic::ros::<I<'static>>(t::COLOR, IMG),
        ServiceTopic::ros::<I<'static>>(t::DEPTH, IMG),
        ServiceTopic::ros::<C>(t::COLOR_INFO, SMALL),
        ServiceTopic::ros::<U>(t::IMU, SMALL),
        ServiceTopic::ros::<N>(t::FIX, SMALL),
        ServiceTopic::ros::<P>(t::GROUND_TRUTH_POSE, SMALL),
        ServiceTopic::ros::<P>(t::POSE, SMALL),
        ServiceTopic::ros::<F>(t::TF, SMALL),
        ServiceTopic::ros::<F>(est::TF_STATIC, SMALL),
        ServiceTopic::ros::<G>(est::GNSS_RAW, SMALL),
        ServiceTopic::raw(t::UBX, crate::import::UBX_ENCODING, None, MID),
        ServiceTopic::raw(t::RINEX_NAV, crate::import::RINEX_ENCODING, None, MID),
        ServiceTopic::ros::<I<'static>>(SIM_LABELS, IMG),
        ServiceTopic::ros::<P>(est::CAMERA_POSE, SMALL),
        ServiceTopic::ros::<N>(est::FIX, SMALL),
        ServiceTopic::ros::<N>(t::ENU_ORIGIN, SMALL),
        ServiceTopic::raw(est::STATE, "json", Some(("chiro.EstimatorState", "jsonschema", est::STATE_SCHEMA)), SMALL),
        ServiceTopic::raw(
            est::STATUS,
            "json",
            Some(("chiro.EstimatorStatus", "jsonschema", est::STATUS_SCHEMA)),
            SMALL,
        ),
        ServiceTopic::ros::<I<'static>>(t::LABELS, IMG),
        ServiceTopic::ros::<crate::wire::ClassProbabilitiesMsg<'static>>(t::PROBABILITIES, IMG),
        ServiceTopic::ros::<S>(t::LABEL_MAP, SMALL),
        ServiceTopic::raw(
            crate::tsdf_stage::MESH_TOPIC,
            "json",
            Some((crate::tsdf_stage::SCENE_UPDATE_SCHEMA, "jsonschema", crate::tsdf_stage::SCENE_UPDATE_SCHEMA_TEXT)),
            IMG,
        ),
        ServiceTopic::ros::<S>(t::HSG, IMG),
        ServiceTopic::raw(t::HSG_DELTA, "json", None, MID),
        ServiceTopic::raw(t::DIAGNOSTICS, "json", None, SMALL),
    ];
    if !cfg.label_map_source.is_empty() && !v.iter().any(|s| s.topic == cfg.label_map_source) {
        v.push(ServiceTopic::ros::<S>(&cfg.label_map_source, SMALL));
    }
    if !cfg.labels_source.is_empty() && !v.iter().any(|s| s.topic == cfg.labels_source) {
        v.push(ServiceTopic::ros::<I<'static>>(&cfg.labels_source, IMG));
    }
    if !v.iter().any(|s| s.topic == cfg.pose_topic()) {
        v.push(ServiceTopic::ros::<P>(cfg.pose_topic(), SMALL));
    }
    v
}

/// How long `replay` keeps its publishers after the last message so subscribers drain them.
pub const REPLAY_LINGER: Duration = Duration::from_millis(500);

fn service_name(prefix: &str, topic: &str) -> String {
    format!("{prefix}{topic}")
}

fn sizing_for(initial: usize) -> ServiceSizing {
    // Small messages (IMU, GNSS, poses) get a deep buffer so a subscriber that is busy with a
    // frame does not lose them. Frames: the recorder may hold RECORDER_FRAME_BUFFER (it must
    // not lose inputs when the CPU is busy), a stage STAGE_FRAME_BUFFER (a slow stage drops
    // the oldest and counts it).
    let subscriber_buffer = if is_small(initial) { SMALL_MESSAGE_BUFFER } else { RECORDER_FRAME_BUFFER };
    ServiceSizing {
        max_frame_bytes: initial,
        max_subscribers: 8,
        subscriber_buffer,
        subscriber_borrowed: 2,
        max_loans: 2,
    }
}

fn is_small(initial: usize) -> bool {
    initial <= 4 << 10
}

/// Frames (images, mesh, graphs) the recorder's subscriber may hold unread.
pub const RECORDER_FRAME_BUFFER: usize = 16;
/// Frames a stage process's subscriber may hold unread (the oldest is dropped beyond it).
pub const STAGE_FRAME_BUFFER: usize = 4;

/// Publishers a service admits (every stage process publishes its diagnostics on one).
pub const MAX_PUBLISHERS: usize = 8;

/// Samples a subscriber of a small-message service (IMU, GNSS, poses) may hold unread.
pub const SMALL_MESSAGE_BUFFER: usize = 256;

/// How `chiro replay` plays a log into the services.
#[derive(Debug, Clone, Copy)]
pub struct ReplayOptions<'a> {
    /// At the log's rate (else as fast as possible).
    pub realtime: bool,
    /// Start this many seconds into the log.
    pub seek_s: f64,
    /// Start again at the end.
    pub looping: bool,
    /// The pipeline's `[runtime]` table: the input topic names and the channels
    /// ([`service_topics`]).
    pub runtime: &'a crate::pipeline::RuntimeConfig,
}

/// Publishes the log's messages on the [`service_topics`] services (the source alone,
/// `chiro replay`): paced in real time or as fast as possible, from `seek_s` into the log,
/// once or in a loop, until the end or `stop` (or Ctrl-C / SIGTERM). The log's topics are
/// first renamed to chiro's by the config's `[runtime.topics]`. Returns messages sent.
pub fn replay(
    log: &std::path::Path,
    prefix: &str,
    opts: &ReplayOptions<'_>,
    stop: &std::sync::atomic::AtomicBool,
) -> Result<u64, Box<dyn std::error::Error + Send + Sync>> {
    let services = service_topics(opts.runtime);
    let mut msgs = crate::log::read_messages(log)?;
    opts.runtime.topics.apply(&mut msgs);
    msgs.sort_by_key(|m| m.log_time_ns);
    let first = msgs.first().map_or(0, |m| m.log_time_ns);
    let seek_ns = if opts.seek_s.is_finite() && opts.seek_s > 0.0 { (opts.seek_s * 1e9) as u64 } else { 0 };
    msgs.retain(|m| m.log_time_ns >= first + seek_ns && services.iter().any(|t| t.topic == m.topic));
    let node = ChiroNode::for_pipeline("chiro-replay", prefix)?;
    let mut pubs = std::collections::BTreeMap::new();
    // Publishers only for the topics the log has: the others belong to the stages.
    for st in &services {
        if msgs.iter().any(|m| m.topic == st.topic) {
            pubs.insert(
                st.topic.clone(),
                node.publisher(&service_name(prefix, &st.topic), sizing_for(st.initial_bytes))?,
            );
        }
    }
    let mut sent = 0;
    loop {
        let t0 = std::time::Instant::now();
        let start = msgs.first().map_or(0, |m| m.log_time_ns);
        for m in &msgs {
            if stop.load(std::sync::atomic::Ordering::Relaxed) {
                return Ok(sent);
            }
            if opts.realtime {
                let due = Duration::from_nanos(m.log_time_ns - start);
                while let Some(wait) = due.checked_sub(t0.elapsed()) {
                    if !node.wait(wait.min(Duration::from_millis(50))) {
                        return Ok(sent);
                    }
                }
            }
            if sent % 64 == 63 && !node.wait(Duration::ZERO) {
                return Ok(sent);
            }
            let Some(p) = pubs.get_mut(m.topic.as_str()) else { continue };
            let header = FrameHeader {
                kind: FrameKind::Cdr as u32,
                stamp_ns: i64::try_from(m.log_time_ns).unwrap_or(i64::MAX),
                ..Default::default()
            };
            p.publish(header, &m.data)?;
            sent += 1;
        }
        if !opts.looping || msgs.is_empty() {
            // Subscribers connect to a publisher's memory lazily, on their next receive; a
            // publisher that goes away at once takes undelivered samples with it.
            let until = std::time::Instant::now() + REPLAY_LINGER;
            while std::time::Instant::now() < until && !stop.load(std::sync::atomic::Ordering::Relaxed) {
                if !node.wait(Duration::from_millis(10)) {
                    break;
                }
            }
            return Ok(sent);
        }
    }
}

/// What `chiro record` did.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RecordReport {
    /// Messages written from the services (diagnostics not counted).
    pub messages: u64,
    /// The stage processes of this pipeline found dead while recording, in the order found.
    pub dead_stages: Vec<DeadStage>,
}

/// How often the recorder looks for dead stage processes.
pub const DEAD_NODE_CHECK_PERIOD: Duration = Duration::from_millis(100);

/// Records the `services` (see [`service_topics`]) into an MCAP log (the recorder alone,
/// `chiro record`) until `stop`, Ctrl-C or SIGTERM; the log is finished and readable then.
/// Every [`DEAD_NODE_CHECK_PERIOD`] it looks for stage processes of its pipeline that died
/// (and counts those that had died before it started): each is warned about, its stale resources removed, and a `/chiro/diagnostics` JSON message
/// (`"event":"stage_died"`, the stage, its pid and the running `dead_stages` count) written;
/// each stage process of the pipeline that starts (or restarts) gets a `"stage_started"` one.
pub fn record(
    output: &std::path::Path,
    prefix: &str,
    chunk_bytes: u64,
    services: &[ServiceTopic],
    stop: &std::sync::atomic::AtomicBool,
) -> Result<RecordReport, Box<dyn std::error::Error + Send + Sync>> {
    let node = ChiroNode::for_pipeline("chiro-record", prefix)?;
    let mut subs = Vec::new();
    for st in services {
        subs.push((st, node.subscriber(&service_name(prefix, &st.topic), sizing_for(st.initial_bytes))?));
    }
    let mut w = crate::log::LogWriter::create_with(output, crate::log::Compression::Zstd, chunk_bytes)?;
    let mut report = RecordReport::default();
    let mut last_stamp_ns = 0u64;
    let mut last_check = std::time::Instant::now();
    // Stage processes of this pipeline that had died before the recorder started count too.
    let mut found: Vec<DeadStage> = node.dead_at_start().to_vec();
    let mut alive: std::collections::BTreeMap<String, i64> = std::collections::BTreeMap::new();
    let mut run = true;
    while run {
        run = node.wait(Duration::from_millis(1)) && !stop.load(std::sync::atomic::Ordering::Relaxed);
        // Drain once more after a stop so nothing already delivered is lost. Samples are
        // copied out of shared memory first and compressed after, so a slow disk or
        // compressor does not keep the publishers' samples (and their memory) waiting.
        let mut batch = Vec::new();
        for (i, (_, sub)) in subs.iter().enumerate() {
            while let Some(f) = sub.receive()? {
                batch.push((i, u64::try_from(f.header().stamp_ns).unwrap_or(0), f.bytes().to_vec()));
            }
        }
        for (i, t, data) in batch {
            let Some((st, _)) = subs.get(i) else { continue };
            let id = w.channel(&st.topic, st.encoding, st.schema.map(|(n, e, text)| (n, e, text.as_bytes())))?;
            w.write(id, t, &data)?;
            last_stamp_ns = last_stamp_ns.max(t);
            report.messages += 1;
        }
        if last_check.elapsed() >= DEAD_NODE_CHECK_PERIOD || !run {
            last_check = std::time::Instant::now();
            found.extend(node.remove_dead_nodes());
            for d in found.drain(..) {
                alive.remove(&d.node);
                report.dead_stages.push(d.clone());
                tracing::warn!(
                    "{d} died without closing; its stale iceoryx2 resources are removed (restart it with chiro node {}); {} stage process(es) died so far",
                    d.stage,
                    report.dead_stages.len()
                );
                let diag = serde_json::json!({
                    "event": "stage_died",
                    "stage": d.stage,
                    "node": d.node,
                    "pid": d.pid,
                    "dead_stages": report.dead_stages.len(),
                });
                let id = w.channel(crate::import::topics::DIAGNOSTICS, "json", None)?;
                w.write(id, last_stamp_ns, diag.to_string().as_bytes())?;
            }
            // Stage processes that (re)started: each new one reported once.
            for (name, pid) in node.alive_nodes() {
                if alive.get(&name) == Some(&pid) || name.starts_with("chiro-record@") {
                    continue;
                }
                alive.insert(name.clone(), pid);
                let stage = stage_of(&name);
                tracing::info!("stage {stage} (process {pid}, iceoryx2 node {name}) is running");
                let diag = serde_json::json!({ "event": "stage_started", "stage": stage, "node": name, "pid": pid });
                let id = w.channel(crate::import::topics::DIAGNOSTICS, "json", None)?;
                w.write(id, last_stamp_ns, diag.to_string().as_bytes())?;
            }
        }
    }
    w.finish()?;
    Ok(report)
}

/// The process ids of the nodes of the pipeline `prefix` (node names `ROLE@PREFIX`) that died
/// and whose stale resources nobody has removed yet (the recorder removes them within
/// [`DEAD_NODE_CHECK_PERIOD`], reporting each). Removes nothing. A supervisor that restarts a
/// dead stage waits for its pid to leave this list, so that the recorder sees the death before
/// the new process (which cleans dead nodes of its pipeline when it starts) could hide it.
pub fn dead_node_pids(prefix: &str) -> Vec<i64> {
    use iceoryx2::node::NodeView;
    let mut pids = Vec::new();
    let listed = Node::<ipc_threadsafe::Service>::list(iceoryx2::config::Config::global_config(), |state| {
        if let NodeState::Dead(view) = state
            && let Some(details) = view.details().clone()
            && scope_of(details.name().as_str()) == prefix
        {
            pids.push(i64::from(details.process_id().value()));
        }
        CallbackProgression::Continue
    });
    if let Err(e) = listed {
        tracing::debug!("iceoryx2 node list: {e:?}");
    }
    pids
}

/// Sets `stop` once Ctrl-C or SIGTERM arrives, from a thread that waits on an iceoryx2 node
/// (whose signal handler catches both): how `chiro run` finishes its output log on a signal.
/// Dropping the returned guard ends the thread and closes its node (so a finished run leaves
/// no dead node behind).
pub fn stop_on_termination(stop: std::sync::Arc<std::sync::atomic::AtomicBool>) -> Result<SignalGuard, IpcError> {
    let name = format!("chiro-run-{}", std::process::id());
    let node = ChiroNode::new(&name)?;
    let done = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let done_thread = done.clone();
    let handle = std::thread::Builder::new()
        .name("chiro-signals".to_owned())
        .spawn(move || {
            while node.wait(Duration::from_millis(20)) {
                if stop.load(std::sync::atomic::Ordering::Relaxed)
                    || done_thread.load(std::sync::atomic::Ordering::Relaxed)
                {
                    return;
                }
            }
            tracing::info!("termination requested: finishing the output");
            stop.store(true, std::sync::atomic::Ordering::Relaxed);
        })
        .map_err(|e| setup("signal thread", &name, e))?;
    Ok(SignalGuard { done, handle: Some(handle) })
}

/// Ends [`stop_on_termination`]'s thread when dropped.
#[derive(Debug)]
pub struct SignalGuard {
    done: std::sync::Arc<std::sync::atomic::AtomicBool>,
    handle: Option<std::thread::JoinHandle<()>>,
}

impl Drop for SignalGuard {
    fn drop(&mut self) {
        self.done.store(true, std::sync::atomic::Ordering::Relaxed);
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

/// Runs one pipeline stage as its own process (`chiro node`): it subscribes to the
/// [`service_topics`] it accepts and publishes its outputs on theirs, until `stop`, Ctrl-C or
/// SIGTERM (then [`Stage::stop`](crate::pipeline::Stage::stop)'s final outputs go out too).
/// Its counters (processed, dropped: samples its subscribers lost to a full buffer, seen as
/// gaps in the publishers' sequence numbers; emitted, failed, mean and worst processing time)
/// go on `/chiro/diagnostics` every `diagnostics_period_s` of log time and once at the end.
/// Returns the stage's counters.
pub fn run_node(
    mut stage: Box<dyn crate::pipeline::Stage>,
    prefix: &str,
    runtime: &crate::pipeline::RuntimeConfig,
    stop: &std::sync::atomic::AtomicBool,
) -> Result<crate::pipeline::StageStats, Box<dyn std::error::Error + Send + Sync>> {
    let services = service_topics(runtime);
    let node = ChiroNode::for_pipeline(&format!("chiro-node-{}", stage.name()), prefix)?;
    let mut subs = Vec::new();
    for st in &services {
        if stage.accepts(&st.topic) {
            subs.push((
                st,
                node.subscriber_with_buffer(&st.service_name(prefix), st.sizing(), st.stage_buffer())?,
                None,
            ));
        }
    }
    let mut pubs: std::collections::BTreeMap<String, FramePublisher> = std::collections::BTreeMap::new();
    let mut st = crate::pipeline::StageStats { stage: stage.name().to_owned(), ..Default::default() };
    let (mut total_ns, mut max_ns) = (0u128, 0u128);
    let mut next_diag: Option<u64> = None;
    let mut last_t = 0u64;
    stage.start()?;
    // A line to wait on: from here the stage receives what is published.
    tracing::info!("stage {}: subscribed to {} service(s), processing", stage.name(), subs.len());
    let mut out = Vec::new();
    let mut publish =
        |out: &mut Vec<crate::pipeline::Envelope>, st: &mut crate::pipeline::StageStats| -> Result<(), IpcError> {
            for o in out.drain(..) {
                let Some(service) = services.iter().find(|t| *t.topic == *o.topic) else {
                    tracing::warn!("stage {}: output topic {} has no service; dropped", st.stage, o.topic);
                    continue;
                };
                if !pubs.contains_key(&*o.topic) {
                    let p = node.publisher(&service_name(prefix, &o.topic), sizing_for(service.initial_bytes))?;
                    pubs.insert(o.topic.to_string(), p);
                }
                if let Some(p) = pubs.get_mut(&*o.topic) {
                    let header = FrameHeader {
                        kind: FrameKind::Cdr as u32,
                        stamp_ns: i64::try_from(o.log_time_ns).unwrap_or(i64::MAX),
                        ..Default::default()
                    };
                    p.publish(header, &o.data)?;
                }
            }
            Ok(())
        };
    let diagnostics = |st: &crate::pipeline::StageStats, t: u64, last: bool| {
        let mut v = serde_json::json!({ "pid": std::process::id(), "stages": [st] });
        if last {
            v["final"] = serde_json::Value::Bool(true);
        }
        crate::pipeline::Envelope::json(crate::import::topics::DIAGNOSTICS, t, &v)
    };
    while node.wait(Duration::from_millis(1)) && !stop.load(std::sync::atomic::Ordering::Relaxed) {
        for (service, sub, last_seq) in subs.iter_mut() {
            while let Some(f) = sub.receive()? {
                let h = *f.header();
                // A gap in the publisher's sequence: samples overwritten in a full buffer.
                if let Some(prev) = *last_seq
                    && h.sequence > prev
                {
                    st.dropped += h.sequence - prev - 1;
                }
                *last_seq = Some(h.sequence);
                let t = u64::try_from(h.stamp_ns).unwrap_or(0);
                last_t = last_t.max(t);
                let input = service.envelope(t, f.bytes());
                drop(f);
                out.clear();
                let t0 = std::time::Instant::now();
                stage.process(&input, &mut out)?;
                let ns = t0.elapsed().as_nanos();
                total_ns += ns;
                max_ns = max_ns.max(ns);
                st.processed += 1;
                st.failed = stage.failed();
                st.emitted += out.len() as u64;
                st.mean_latency_us = Some(total_ns as f64 * 1e-3 / st.processed as f64);
                st.max_latency_us = Some(max_ns as f64 * 1e-3);
                if crate::pipeline::diagnostics_due(&mut next_diag, t, runtime.diagnostics_period_s) {
                    st.counters = stage.counters();
                    out.push(diagnostics(&st, t, false));
                }
                publish(&mut out, &mut st)?;
            }
        }
    }
    out.clear();
    stage.stop(&mut out)?;
    st.emitted += out.len() as u64;
    st.failed = stage.failed();
    st.counters = stage.counters();
    out.push(diagnostics(&st, last_t, true));
    publish(&mut out, &mut st)?;
    // Let the recorder take the final outputs before the publishers go away.
    let until = std::time::Instant::now() + REPLAY_LINGER;
    while std::time::Instant::now() < until {
        std::thread::sleep(Duration::from_millis(10));
    }
    Ok(st)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn unique(name: &str) -> String {
        static N: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
        let n = N.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        format!("chiro-test/{}/{name}/{n}", std::process::id())
    }

    /// Waits (at most 30 s) until the service of the last of `services` under `prefix` has a
    /// subscriber: `record` creates its subscribers in order, so then all of them are connected
    /// and nothing the source publishes is missed, however slow the machine.
    fn wait_for_recorder(prefix: &str, services: &[ServiceTopic]) {
        use iceoryx2::service::port_factory::PortFactory as _;
        let last = services.last().expect("services");
        let name = ServiceName::new(&service_name(prefix, &last.topic)).unwrap();
        let node = NodeBuilder::new().create::<ipc_threadsafe::Service>().unwrap();
        let deadline = std::time::Instant::now() + Duration::from_secs(30);
        loop {
            let opened = node.service_builder(&name).publish_subscribe::<[u8]>().user_header::<FrameHeader>().open();
            if opened.is_ok_and(|s| s.dynamic_config().number_of_subscribers() > 0) {
                return;
            }
            assert!(std::time::Instant::now() < deadline, "the recorder never subscribed to {name}");
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    /// A 640×480 RGB frame from one thread to another: header and every byte arrive. The
    /// publisher waits for each frame to be read before sending the next: the subscriber
    /// buffers 2 samples and overwrites the oldest (safe overflow), so three frames sent back
    /// to back may legitimately lose one when the reader thread is slow.
    #[test]
    fn vga_frame_between_threads() {
        let name = unique("vga");
        let node = ChiroNode::new("chiro-test-pub").unwrap();
        let mut publisher = node.publisher(&name, ServiceSizing::VGA_RGB).unwrap();
        let sub_name = name.clone();
        let (ready_tx, ready_rx) = std::sync::mpsc::channel();
        let (read_tx, read_rx) = std::sync::mpsc::channel();
        let receiver = std::thread::spawn(move || {
            let node = ChiroNode::new("chiro-test-sub").unwrap();
            let sub = node.subscriber(&sub_name, ServiceSizing::VGA_RGB).unwrap();
            ready_tx.send(()).unwrap();
            let mut got = Vec::new();
            for _ in 0..5000 {
                while let Some(f) = sub.receive().unwrap() {
                    let h = *f.header();
                    let ok = f.bytes().iter().enumerate().all(|(i, b)| *b == (i as u64 + h.sequence) as u8);
                    got.push((h, f.bytes().len(), ok));
                    let _ = read_tx.send(());
                }
                if got.len() == 3 {
                    break;
                }
                std::thread::sleep(Duration::from_millis(1));
            }
            got
        });
        ready_rx.recv().unwrap();
        let header = FrameHeader {
            kind: FrameKind::Rgb8 as u32,
            width: 640,
            height: 480,
            step: 1920,
            channels: 3,
            stamp_ns: 42,
            ..Default::default()
        };
        for seq in 0..3u64 {
            publisher
                .publish_with(header, 640 * 480 * 3, |dst| {
                    for (i, b) in dst.iter_mut().enumerate() {
                        *b = (i as u64 + seq) as u8;
                    }
                })
                .unwrap();
            // The reader gives up after about 5 s; so does this wait.
            read_rx.recv_timeout(Duration::from_secs(10)).expect("frame read by the subscriber");
        }
        let got = receiver.join().unwrap();
        assert_eq!(got.len(), 3, "frames received");
        for (seq, (h, len, ok)) in got.into_iter().enumerate() {
            assert_eq!(
                (h.sequence, h.width, h.height, h.wire_version, len),
                (seq as u64, 640, 480, WIRE_VERSION, 921_600)
            );
            assert_eq!(FrameKind::from_u32(h.kind), Some(FrameKind::Rgb8));
            assert!(ok, "frame {seq} content");
        }
    }

    /// `record` and `replay` in two threads over iceoryx2: every service message of the log
    /// arrives in the recording with its bytes intact.
    #[test]
    fn replay_into_record_over_iceoryx2() {
        use crate::wire::{Header, ImageMsg, PoseStampedMsg};
        let tmp = tempfile::tempdir().unwrap();
        let input = tmp.path().join("in.mcap");
        let mut w = crate::log::LogWriter::create(&input).unwrap();
        let pixels: Vec<u8> = (0..640 * 480 * 3).map(|i| (i % 251) as u8).collect();
        for i in 0..4u32 {
            let h = Header { sec: i as i32, nanosec: 0, frame_id: "camera".into() };
            let img = ImageMsg {
                header: h.clone(),
                height: 480,
                width: 640,
                encoding: "rgb8".into(),
                is_bigendian: 0,
                step: 1920,
                data: &pixels,
            };
            w.write_ros(crate::import::topics::COLOR, u64::from(i) * 1_000_000_000, &img).unwrap();
            w.write_ros(
                crate::import::topics::GROUND_TRUTH_POSE,
                u64::from(i) * 1_000_000_000,
                &PoseStampedMsg { header: h, ..Default::default() },
            )
            .unwrap();
        }
        w.write_ros("/not/a/service", 5, &PoseStampedMsg::default()).unwrap();
        w.finish().unwrap();
        let prefix = unique("rr");
        let out = tmp.path().join("out.mcap");
        let stop = std::sync::atomic::AtomicBool::new(false);
        let services = service_topics(&Default::default());
        let (sent, written) = std::thread::scope(|s| {
            let rec = s.spawn(|| record(&out, &prefix, crate::log::DEFAULT_CHUNK_BYTES, &services, &stop).unwrap());
            // The recorder's subscribers connect before the source publishes.
            wait_for_recorder(&prefix, &services);
            let runtime = crate::pipeline::RuntimeConfig::default();
            let opts = ReplayOptions { realtime: false, seek_s: 0.0, looping: false, runtime: &runtime };
            let sent = replay(&input, &prefix, &opts, &std::sync::atomic::AtomicBool::new(false)).unwrap();
            std::thread::sleep(Duration::from_millis(300));
            stop.store(true, std::sync::atomic::Ordering::Relaxed);
            (sent, rec.join().unwrap().messages)
        });
        let topics: Vec<String> = crate::log::read_messages(&out).unwrap().into_iter().map(|m| m.topic).collect();
        assert_eq!((sent, written), (8, 8), "{topics:?}");
        let back = crate::log::read_messages(&out).unwrap();
        let imgs: Vec<_> = back.iter().filter(|m| m.topic == crate::import::topics::COLOR).collect();
        assert_eq!(imgs.len(), 4);
        let img: ImageMsg = crate::wire::decode(&imgs[3].data).unwrap();
        assert_eq!((img.header.sec, img.data), (3, &pixels[..]));
    }

    /// A log whose IMU topic is `/my/imu`: with `[runtime.topics] imu = "/my/imu"` replay
    /// publishes it on chiro's `/imu` service and the recording has it there.
    #[test]
    fn replay_renames_configured_input_topics() {
        use crate::wire::ImuMsg;
        let tmp = tempfile::tempdir().unwrap();
        let input = tmp.path().join("in.mcap");
        let mut w = crate::log::LogWriter::create(&input).unwrap();
        for i in 0..3u64 {
            w.write_ros("/my/imu", i * 10_000_000, &ImuMsg::default()).unwrap();
        }
        w.finish().unwrap();
        let runtime = crate::pipeline::RuntimeConfig {
            topics: crate::pipeline::InputTopics { imu: "/my/imu".into(), ..Default::default() },
            ..Default::default()
        };
        let services = service_topics(&runtime);
        let prefix = unique("rename");
        let out = tmp.path().join("out.mcap");
        let stop = std::sync::atomic::AtomicBool::new(false);
        let never = std::sync::atomic::AtomicBool::new(false);
        let (sent, written) = std::thread::scope(|s| {
            let rec = s.spawn(|| record(&out, &prefix, crate::log::DEFAULT_CHUNK_BYTES, &services, &stop).unwrap());
            wait_for_recorder(&prefix, &services);
            let opts = ReplayOptions { realtime: false, seek_s: 0.0, looping: false, runtime: &runtime };
            let sent = replay(&input, &prefix, &opts, &never).unwrap();
            std::thread::sleep(Duration::from_millis(300));
            stop.store(true, std::sync::atomic::Ordering::Relaxed);
            (sent, rec.join().unwrap().messages)
        });
        assert_eq!((sent, written), (3, 3));
        let back = crate::log::read_messages(&out).unwrap();
        // Besides the recorder's `stage_started` diagnostics, only `/imu`.
        let data: Vec<_> = back.iter().filter(|m| m.topic != crate::import::topics::DIAGNOSTICS).collect();
        assert!(data.iter().all(|m| m.topic == crate::import::topics::IMU), "{:?}", data.first().map(|m| &m.topic));
        assert_eq!(data.len(), 3);
        let default_runtime = crate::pipeline::RuntimeConfig::default();
        let opts = ReplayOptions { realtime: false, seek_s: 0.0, looping: false, runtime: &default_runtime };
        let default_sent = replay(&input, &prefix, &opts, &never).unwrap();
        assert_eq!(default_sent, 0, "/my/imu is no service without the config");
    }

    #[test]
    fn node_names_give_scope_and_stage() {
        assert_eq!((scope_of("chiro-node-pose@chiro"), stage_of("chiro-node-pose@chiro")), ("chiro", "pose".into()));
        assert_eq!((scope_of("chiro-replay@a@b"), stage_of("chiro-replay@a@b")), ("a@b", "source".into()));
        assert_eq!((scope_of("chiro-record@x"), stage_of("chiro-record@x")), ("x", "recorder".into()));
        assert_eq!((scope_of("chiro-run-7"), stage_of("chiro-run-7")), ("", "chiro-run-7".into()));
    }

    #[test]
    fn larger_frames_grow_the_slice() {
        let name = unique("grow");
        let node = ChiroNode::new("chiro-test-grow").unwrap();
        let sizing = ServiceSizing {
            max_frame_bytes: 1024,
            max_subscribers: 1,
            subscriber_buffer: 2,
            subscriber_borrowed: 2,
            max_loans: 1,
        };
        let mut publisher = node.publisher(&name, sizing).unwrap();
        let sub = node.subscriber(&name, sizing).unwrap();
        publisher.publish(FrameHeader::default(), &vec![7u8; 5000]).unwrap();
        let f = sub.receive().unwrap().unwrap();
        assert_eq!(f.bytes().len(), 5000);
        assert!(f.bytes().iter().all(|b| *b == 7));
        // One subscriber with 2 buffered and 2 borrowed, plus the loan.
        assert_eq!(sizing.shared_memory_bytes(), 5 * (1024 + std::mem::size_of::<FrameHeader>()));
    }
}
