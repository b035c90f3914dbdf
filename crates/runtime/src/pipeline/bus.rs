//! The iceoryx2 services between the stages of an in-process lock-step run (`chiro run`): the
//! same services, headers and sizing as `chiro node` processes use, under a prefix of the run's
//! own.
//!
//! A message that a stage takes travels once: its producer (the source for a log message, a
//! stage for a routed output) writes it into a loaned sample, and every stage that accepts the
//! topic receives the sample and reads it in place ([`Payload::is_shared_memory`]); a stage that
//! keeps a frame until it pairs up (the TSDF stage's depth, colour and probabilities) keeps the
//! sample. Messages no stage takes (outputs only recorded, log topics nobody reads) do not
//! travel.
//!
//! Lock-step order is the work queue's: a topic's samples are published in the order its work
//! items are queued and each stage consumes them in that order, so the output is the same bytes
//! as without a transport. Samples for a stage that must not see a routed message (a stage
//! before its producer) are released at once.

use std::collections::BTreeMap;

use super::{Envelope, PipelineError, Stage};
use crate::ipc::{ChiroNode, FrameHeader, FrameKind, FramePublisher, FrameSubscriber, ServiceSizing};

/// Samples a stage's subscriber may hold unread: more than any stage emits on one routed
/// topic per input in lock-step.
const BUFFER: usize = 8;
/// Samples a stage may keep at once per topic: the TSDF stage keeps at most
/// `tsdf_stage::MAX_PENDING` (8) frames of a kind waiting for their pose, plus the one it is
/// processing.
const BORROWED: usize = 12;
/// The smallest initial sample, bytes (small messages; the sample grows by powers of two).
const MIN_SAMPLE_BYTES: usize = 4 << 10;

/// The ports of one topic: its publisher and, per stage, the subscriber of a stage that
/// accepts it.
struct Ports {
    publisher: FramePublisher,
    subscribers: Vec<Option<FrameSubscriber>>,
}

/// The run's services.
pub(super) struct Bus {
    node: ChiroNode,
    prefix: String,
    /// By topic; `None`: no stage takes it (recorded only).
    topics: BTreeMap<String, Option<Ports>>,
    /// Samples delivered in place, for the counters.
    pub(super) delivered: u64,
}

fn lost(topic: &str, stage: &dyn Stage) -> PipelineError {
    PipelineError::Stage {
        stage: stage.name().to_owned(),
        topic: topic.to_owned(),
        log_time_ns: 0,
        cause: "its iceoryx2 sample was not there (a subscriber buffer overflowed: a bug)".to_owned(),
    }
}

fn ipc_err(topic: &str, e: impl std::fmt::Display) -> PipelineError {
    PipelineError::Stage {
        stage: "transport".to_owned(),
        topic: topic.to_owned(),
        log_time_ns: 0,
        cause: format!("iceoryx2: {e}"),
    }
}

impl Bus {
    /// A node and services of the run's own (`chiro-run-PID-N`).
    pub(super) fn new() -> Result<Self, PipelineError> {
        static RUNS: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
        let n = RUNS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let prefix = format!("chiro-run-{}-{n}", std::process::id());
        let node = ChiroNode::for_pipeline("chiro-run", &prefix).map_err(|e| ipc_err("(node)", e))?;
        Ok(Bus { node, prefix, topics: BTreeMap::new(), delivered: 0 })
    }

    fn ports(&mut self, e: &Envelope, stages: &[Box<dyn Stage>]) -> Result<Option<&mut Ports>, PipelineError> {
        let topic = &*e.topic;
        if !self.topics.contains_key(topic) {
            let accepting: Vec<bool> = stages.iter().map(|s| s.accepts(topic)).collect();
            let subscribers = accepting.iter().filter(|a| **a).count();
            let ports = if subscribers == 0 {
                None
            } else {
                let sizing = ServiceSizing {
                    max_frame_bytes: e.data.len().max(MIN_SAMPLE_BYTES).next_power_of_two(),
                    max_subscribers: subscribers,
                    subscriber_buffer: BUFFER,
                    subscriber_borrowed: BORROWED,
                    max_loans: 2,
                };
                let name = format!("{}{topic}", self.prefix);
                let publisher = self.node.publisher(&name, sizing).map_err(|x| ipc_err(topic, x))?;
                let mut subs = Vec::with_capacity(stages.len());
                for a in accepting {
                    subs.push(if a {
                        Some(self.node.subscriber(&name, sizing).map_err(|x| ipc_err(topic, x))?)
                    } else {
                        None
                    });
                }
                Some(Ports { publisher, subscribers: subs })
            };
            self.topics.insert(topic.to_owned(), ports);
        }
        Ok(self.topics.get_mut(topic).and_then(Option::as_mut))
    }

    /// Publishes `e` (its one copy, into the loan) for the stages from `first` on that take it;
    /// the samples of accepting stages before `first` are released at once.
    pub(super) fn publish(
        &mut self,
        e: &Envelope,
        first: usize,
        stages: &[Box<dyn Stage>],
    ) -> Result<(), PipelineError> {
        let Some(ports) = self.ports(e, stages)? else { return Ok(()) };
        let header = FrameHeader {
            kind: FrameKind::Cdr as u32,
            stamp_ns: i64::try_from(e.log_time_ns).unwrap_or(i64::MAX),
            ..Default::default()
        };
        ports.publisher.publish(header, &e.data).map_err(|x| ipc_err(&e.topic, x))?;
        for sub in ports.subscribers.iter().take(first).flatten() {
            while sub.receive().map_err(|x| ipc_err(&e.topic, x))?.is_some() {}
        }
        Ok(())
    }

    /// Stage `k`'s input for the work item `e`: the sample it received, read in place; `e`
    /// itself where the topic does not travel.
    pub(super) fn take(&mut self, e: &Envelope, k: usize, stage: &dyn Stage) -> Result<Envelope, PipelineError> {
        let Some(Some(ports)) = self.topics.get(&*e.topic) else { return Ok(e.clone()) };
        let Some(Some(sub)) = ports.subscribers.get(k) else { return Ok(e.clone()) };
        let frame = sub.receive().map_err(|x| ipc_err(&e.topic, x))?.ok_or_else(|| lost(&e.topic, stage))?;
        self.delivered += 1;
        Ok(Envelope { data: frame.into(), ..e.clone() })
    }
}
