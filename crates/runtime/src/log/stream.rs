//! A log's messages in log-time order, read from the file one chunk at a time with a bounded
//! read-ahead, so that a run's memory does not grow with the log's length.
//!
//! MCAP does not promise that a file's messages are in time order (a recorder writes them as
//! they arrive; chunks may overlap). [`LogPlan::of`] scans the file once and measures its
//! *disorder* `W`: the most a message's log time lies behind one written before it. The stream
//! then keeps a small heap and releases a message once its time is more than `W` behind the
//! newest time read: no later message can come before it, so the order is exactly that of a
//! stable sort by log time (ties in file order), with only `W`'s worth of messages held. A file
//! in time order (every chiro log) has `W = 0`.

use std::cmp::Reverse;
use std::collections::BinaryHeap;
use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, SyncSender};

use super::{LogError, LogMessage, scan_file, scan_file_until};

/// What a first scan of a log found: its time span, size and disorder.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LogPlan {
    /// Earliest log time, ns (`None`: no messages).
    pub first_ns: Option<u64>,
    /// Latest log time, ns.
    pub last_ns: Option<u64>,
    /// Messages.
    pub messages: u64,
    /// The largest amount by which a message's log time is behind an earlier message's, ns.
    pub disorder_ns: u64,
    /// The topics that have messages, sorted.
    pub topics: Vec<String>,
    /// The damage that ended the scan, when messages came before it (the plan covers those;
    /// a stream of the file gives them, then the damage as its error).
    pub damage: Option<String>,
}

impl LogPlan {
    /// Scans `path` (one chunk in memory at a time). A file that cannot be read, or damaged
    /// before its first message (not an MCAP file, say), is an error; damage after messages is
    /// noted in [`LogPlan::damage`], so that what came before it can still be processed.
    pub fn of(path: &Path) -> Result<Self, LogError> {
        let mut plan =
            LogPlan { first_ns: None, last_ns: None, messages: 0, disorder_ns: 0, topics: Vec::new(), damage: None };
        let mut topics = std::collections::BTreeSet::new();
        let scan = scan_file(path, |id, ch, t, _| {
            if topics.insert(id) {
                plan.topics.push(ch.topic.clone());
            }
            if let Some(newest) = plan.last_ns {
                plan.disorder_ns = plan.disorder_ns.max(newest.saturating_sub(t));
            }
            plan.first_ns = Some(plan.first_ns.map_or(t, |f| f.min(t)));
            plan.last_ns = Some(plan.last_ns.map_or(t, |l| l.max(t)));
            plan.messages += 1;
        });
        plan.topics.sort();
        plan.topics.dedup();
        match scan.damage {
            Some(e) if plan.messages == 0 => Err(e),
            Some(e) => {
                plan.damage = Some(e.to_string());
                Ok(plan)
            }
            None => Ok(plan),
        }
    }
}

/// A message with its file position, ordered by (log time, position).
struct Pending(LogMessage, u64);

impl PartialEq for Pending {
    fn eq(&self, other: &Self) -> bool {
        (self.0.log_time_ns, self.1) == (other.0.log_time_ns, other.1)
    }
}
impl Eq for Pending {}
impl PartialOrd for Pending {
    fn partial_cmp(&self, other: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(other))
    }
}
impl Ord for Pending {
    fn cmp(&self, other: &Self) -> std::cmp::Ordering {
        (self.0.log_time_ns, self.1).cmp(&(other.0.log_time_ns, other.1))
    }
}

/// The messages of a log in log-time order (see the module docs), read by a thread that stays
/// at most `read_ahead` messages ahead of the consumer. Damage ends the stream with its error
/// after every message before it. Dropping the stream stops the reading.
#[derive(Debug)]
pub struct OrderedMessages {
    rx: Option<Receiver<Result<LogMessage, LogError>>>,
    cancel: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl OrderedMessages {
    /// Starts reading `path` with the disorder of `plan` (from [`LogPlan::of`] on the same file).
    pub fn open(path: &Path, plan: &LogPlan, read_ahead: usize) -> Result<Self, LogError> {
        let (tx, rx) = std::sync::mpsc::sync_channel(read_ahead.max(1));
        let cancel = Arc::new(AtomicBool::new(false));
        let (path_owned, disorder, flag) = (path.to_owned(), plan.disorder_ns, cancel.clone());
        let thread = std::thread::Builder::new()
            .name("chiro-log-reader".to_owned())
            .spawn(move || read(&path_owned, disorder, &tx, flag))
            .map_err(|cause| LogError::Io { path: path.to_owned(), cause })?;
        Ok(OrderedMessages { rx: Some(rx), cancel, thread: Some(thread) })
    }
}

/// The reader thread: scan, reorder within `disorder_ns`, send.
fn read(path: &Path, disorder_ns: u64, tx: &SyncSender<Result<LogMessage, LogError>>, cancel: Arc<AtomicBool>) {
    let mut heap: BinaryHeap<Reverse<Pending>> = BinaryHeap::new();
    let (mut newest, mut position) = (0u64, 0u64);
    let stop = cancel.clone();
    let scan = scan_file_until(path, Some(cancel), |_, ch, t, data| {
        if stop.load(Ordering::Relaxed) {
            return;
        }
        let m = LogMessage::of(ch, t, data);
        newest = newest.max(t);
        heap.push(Reverse(Pending(m, position)));
        position += 1;
        // Released once no later message can be earlier: more than `disorder_ns` behind.
        while heap.peek().is_some_and(|Reverse(p)| p.0.log_time_ns.saturating_add(disorder_ns) < newest) {
            if let Some(Reverse(p)) = heap.pop()
                && tx.send(Ok(p.0)).is_err()
            {
                stop.store(true, Ordering::Relaxed);
                return;
            }
        }
    });
    if stop.load(Ordering::Relaxed) {
        return;
    }
    while let Some(Reverse(p)) = heap.pop() {
        if tx.send(Ok(p.0)).is_err() {
            return;
        }
    }
    if let Some(e) = scan.damage {
        let _ = tx.send(Err(e));
    }
}

impl Iterator for OrderedMessages {
    type Item = Result<LogMessage, LogError>;
    fn next(&mut self) -> Option<Self::Item> {
        self.rx.as_ref()?.recv().ok()
    }
}

impl Drop for OrderedMessages {
    fn drop(&mut self) {
        self.cancel.store(true, Ordering::Relaxed);
        // Without a receiver a reader blocked in `send` gets an error at once and ends.
        drop(self.rx.take());
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::log::LogWriter;

    /// Writes messages with the given log times in this order on two channels, payload = index.
    fn log_with_times(path: &Path, times: &[u64]) {
        let mut w = LogWriter::create_with(path, crate::log::Compression::Zstd, 4096).unwrap();
        let a = w.channel("/a", "json", None).unwrap();
        let b = w.channel("/b", "json", None).unwrap();
        for (i, &t) in times.iter().enumerate() {
            w.write(if i % 2 == 0 { a } else { b }, t, format!("{i:0>600}").as_bytes()).unwrap();
        }
        w.finish().unwrap();
    }

    /// The stream gives exactly a stable sort by log time, for ordered and disordered files,
    /// across many chunks, with any read-ahead.
    #[test]
    fn order_is_a_stable_sort_by_log_time() {
        let tmp = tempfile::tempdir().unwrap();
        let ordered: Vec<u64> = (0..300).map(|i| i / 3 * 1_000).collect();
        // Bursts written late (as a recorder with per-topic buffers gives), ties included.
        let disordered: Vec<u64> =
            (0..300u64).map(|i| if i % 7 == 3 { (i * 1_000).saturating_sub(40_000) } else { i * 1_000 } / 2).collect();
        for (name, times) in [("ordered", ordered), ("disordered", disordered)] {
            let path = tmp.path().join(format!("{name}.mcap"));
            log_with_times(&path, &times);
            let plan = LogPlan::of(&path).unwrap();
            assert_eq!(plan.messages, 300);
            let mut want: Vec<(u64, usize)> = times.iter().copied().zip(0..).collect();
            want.sort_by_key(|x| x.0);
            for read_ahead in [1, 64] {
                let got: Vec<(u64, usize)> = OrderedMessages::open(&path, &plan, read_ahead)
                    .unwrap()
                    .map(|m| {
                        let m = m.unwrap();
                        (m.log_time_ns, std::str::from_utf8(&m.data).unwrap().parse().unwrap())
                    })
                    .collect();
                assert_eq!(got, want, "{name}, read-ahead {read_ahead}");
            }
            if name == "ordered" {
                assert_eq!(plan.disorder_ns, 0);
            } else {
                assert!(plan.disorder_ns > 0);
            }
        }
    }

    /// A truncated file: every message before the damage, then its error; dropping a stream
    /// half way ends its thread.
    #[test]
    fn damage_ends_the_stream_after_what_came_before() {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("a.mcap");
        log_with_times(&path, &(0..300).map(|i| i * 10).collect::<Vec<_>>());
        let plan = LogPlan::of(&path).unwrap();
        let mut s = OrderedMessages::open(&path, &plan, 2).unwrap();
        assert!(s.next().unwrap().is_ok());
        drop(s);
        let bytes = std::fs::read(&path).unwrap();
        let cut = tmp.path().join("cut.mcap");
        std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
        let cut_plan = LogPlan::of(&cut).unwrap();
        assert!(cut_plan.damage.as_deref().is_some_and(|d| d.contains("not a finished MCAP")), "{cut_plan:?}");
        assert!(cut_plan.messages > 10 && cut_plan.messages < 300);
        std::fs::write(&cut, b"not an mcap file").unwrap();
        assert!(matches!(LogPlan::of(&cut), Err(LogError::Damaged { .. })), "no message: an error");
        std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
        let items: Vec<_> = OrderedMessages::open(&cut, &plan, 8).unwrap().collect();
        let (ok, err): (Vec<_>, Vec<_>) = items.iter().partition(|r| r.is_ok());
        assert!(ok.len() > 10 && ok.len() < 300, "{}", ok.len());
        assert_eq!(err.len(), 1);
        assert!(items.last().unwrap().is_err(), "the error comes last");
    }
}
