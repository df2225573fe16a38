//! The recorder writes the graph's events (`dexflow/<graph>/_events`) into its recording.
//!
//! Each test runs the recorder in this process, in an iceoryx2 domain of its own, publishes graph
//! events (and one sample that is not one) as the supervisor does, stops the recorder and reads
//! the file back with the `mcap` crate: the channel and its schema, every event at its own time
//! in the order published, and the `dexflow.events` counts of every file.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use dexflow_runtime::events::{self, GraphEvent, kind};
use dexflow_runtime::launch::{InputLaunch, NodeLaunch};
use dexflow_runtime::port::EdgeParams;
use dexflow_runtime::record::codec::{Kind, Sample};
use dexflow_runtime::record::recorder::{self, RecorderConfig};
use dexflow_runtime::record::shm;
use dexflow_runtime::record::spec::{RecordSpec, SplitSpec};
use dexflow_schemas::{FrameName, Pose};
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::PortFactory;

const TIMEOUT: Duration = Duration::from_secs(30);

/// The iceoryx2 domain of one test; dropped after every node of the test, it removes the domain's
/// node counter so the test leaves /dev/shm as it found it.
struct Domain {
    config: iceoryx2::config::Config,
    prefix: String,
}

impl Domain {
    fn new(test: &str) -> Self {
        let prefix = format!("dfe_{}_{test}_", std::process::id());
        let mut config = iceoryx2::config::Config::global_config().clone();
        config.global.prefix = FileName::new(prefix.as_bytes()).unwrap();
        Self { config, prefix }
    }
}

impl Drop for Domain {
    fn drop(&mut self) {
        dexflow_runtime::node_main::remove_domain_counter_if_unused(&self.config);
    }
}

/// Files in /dev/shm and under /tmp/iceoryx2 that belong to an iceoryx2 prefix.
fn leftovers(prefix: &str) -> Vec<String> {
    fn walk(dir: &Path, prefix: &str, depth: usize, found: &mut Vec<String>) {
        let Ok(rd) = std::fs::read_dir(dir) else {
            return;
        };
        for e in rd.flatten() {
            let path = e.path();
            if e.file_name().to_string_lossy().starts_with(prefix) {
                found.push(path.display().to_string());
            }
            if depth > 0 && path.is_dir() {
                walk(&path, prefix, depth - 1, found);
            }
        }
    }
    let mut found = Vec::new();
    walk(Path::new("/dev/shm"), prefix, 0, &mut found);
    walk(Path::new("/tmp/iceoryx2"), prefix, 3, &mut found);
    found.sort();
    found
}

/// A directory of the test's own, removed when dropped (also when the test fails).
struct TempDir(PathBuf);

impl TempDir {
    fn new(test: &str) -> Self {
        let d = std::env::temp_dir().join(format!(
            "dexflow-record-events-{}-{test}",
            std::process::id()
        ));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        Self(d)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// A recorder running on a thread of this process until `stop`.
struct RunningRecorder {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<Result<Vec<PathBuf>, String>>>,
}

impl RunningRecorder {
    fn start(domain: &Domain, launch: NodeLaunch) -> Self {
        let stop = Arc::new(AtomicBool::new(false));
        let thread = {
            let (stop, config) = (stop.clone(), domain.config.clone());
            std::thread::spawn(move || recorder::record(launch, &config, &stop))
        };
        Self {
            stop,
            thread: Some(thread),
        }
    }

    /// Waits until the recorder subscribes to the events service (it opens its streams before),
    /// failing with the recorder's error if it ends first.
    fn wait_until_subscribed(&mut self, node: &Node<ipc::Service>, graph: &str) {
        let service = events::open_events_service(node, graph).unwrap();
        let start = Instant::now();
        while service.dynamic_config().number_of_subscribers() == 0 {
            if self.thread.as_ref().is_some_and(|t| t.is_finished()) {
                panic!(
                    "the recorder ended before it subscribed to `{}`: {:?}",
                    events::events_service(graph),
                    self.thread.take().unwrap().join()
                );
            }
            assert!(
                start.elapsed() < TIMEOUT,
                "the recorder did not subscribe to `{}` within {TIMEOUT:?}",
                events::events_service(graph)
            );
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    /// Stops the recorder and returns the files it wrote.
    fn stop(mut self) -> Vec<PathBuf> {
        self.stop.store(true, Ordering::SeqCst);
        let thread = self.thread.take().expect("running");
        let start = Instant::now();
        while !thread.is_finished() {
            assert!(
                start.elapsed() < TIMEOUT,
                "the recorder did not stop within {TIMEOUT:?}"
            );
            std::thread::sleep(Duration::from_millis(5));
        }
        thread
            .join()
            .expect("the recorder panicked")
            .expect("the recorder failed")
    }
}

impl Drop for RunningRecorder {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn recorder_launch(
    graph: &str,
    dir: &Path,
    spec: RecordSpec,
    streams: &[(&str, &EdgeParams)],
) -> NodeLaunch {
    let graph_file = dir.join(format!("{graph}.yaml"));
    std::fs::write(&graph_file, format!("graph: {graph}\nnodes: {{}}\n")).unwrap();
    let config = RecorderConfig {
        host: None,
        spec,
        graph_file: graph_file.display().to_string(),
        streams: streams
            .iter()
            .map(|(name, _)| (name.to_string(), Kind::Pose.type_name()))
            .collect(),
        node_configs: BTreeMap::new(),
        bridged: Default::default(),
    };
    NodeLaunch {
        operator: recorder::RECORDER_KIND.to_owned(),
        config: serde_json::to_value(config).unwrap(),
        inputs: streams
            .iter()
            .map(|(name, edge)| {
                (
                    name.to_string(),
                    InputLaunch {
                        edge: (*edge).clone(),
                        queue: edge.buffer,
                        deadline_ns: None,
                        trigger: true,
                        from: name.to_string(),
                    },
                )
            })
            .collect(),
        ..NodeLaunch::new(graph, recorder::RECORDER_NODE)
    }
}

fn event(kind: &str, node: &str, at_ns: u64, detail: serde_json::Value) -> GraphEvent {
    GraphEvent {
        kind: kind.to_owned(),
        node: node.to_owned(),
        at_ns,
        detail,
    }
}

/// Sends bytes that are JSON but not a graph event (no `node`, `at_ns`, `detail`).
fn publish_malformed(publisher: &iceoryx2::port::publisher::Publisher<ipc::Service, [u8], ()>) {
    let bytes = br#"{"kind":"swap_committed"}"#;
    let sample = publisher.loan_slice_uninit(bytes.len()).unwrap();
    sample.write_from_slice(bytes).send().unwrap();
}

/// One message of the events channel.
#[derive(Debug)]
struct EventMessage {
    sequence: u32,
    log_time: u64,
    publish_time: u64,
    event: GraphEvent,
}

/// What one file holds of the events: its channel (checked), messages and `dexflow.events`.
struct FileEvents {
    messages: Vec<EventMessage>,
    counts: BTreeMap<String, String>,
}

/// Reads a recording's events channel and checks its declaration.
fn read_events(path: &Path, graph: &str) -> FileEvents {
    let bytes = std::fs::read(path).unwrap();
    let summary = mcap::Summary::read(&bytes)
        .unwrap()
        .unwrap_or_else(|| panic!("{}: no summary", path.display()));
    let topic = format!("/{graph}/_events");
    let channels: Vec<_> = summary
        .channels
        .values()
        .filter(|c| c.topic == topic)
        .collect();
    assert_eq!(
        channels.len(),
        1,
        "{}: channels on {topic}: {channels:?}",
        path.display()
    );
    let channel = channels[0];
    assert_eq!(channel.message_encoding, "json");
    let schema = channel
        .schema
        .as_ref()
        .expect("the events channel has a schema");
    assert_eq!(schema.name, "dexflow.GraphEvent");
    assert_eq!(schema.encoding, "jsonschema");
    let json_schema: serde_json::Value = serde_json::from_slice(&schema.data).unwrap();
    assert_eq!(json_schema["type"], "object", "{json_schema}");
    for field in ["kind", "node", "at_ns", "detail"] {
        assert!(
            json_schema["properties"].get(field).is_some(),
            "the schema has no `{field}`: {json_schema}"
        );
    }
    assert_eq!(
        channel.metadata.get("dexflow.role").map(String::as_str),
        Some("event")
    );
    assert_eq!(
        channel.metadata.get("dexflow.service"),
        Some(&format!("dexflow/{graph}/_events"))
    );

    let mut messages = Vec::new();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        if m.channel.id != channel.id {
            continue;
        }
        let event: GraphEvent = serde_json::from_slice(&m.data).unwrap_or_else(|e| {
            panic!(
                "{}: an event message is not a graph event ({e}): {}",
                path.display(),
                String::from_utf8_lossy(&m.data)
            )
        });
        messages.push(EventMessage {
            sequence: m.sequence,
            log_time: m.log_time,
            publish_time: m.publish_time,
            event,
        });
    }
    let stats = summary.stats.as_ref().expect("statistics");
    assert_eq!(
        stats
            .channel_message_counts
            .get(&channel.id)
            .copied()
            .unwrap_or(0),
        messages.len() as u64,
        "{}: the statistics' count of {topic}",
        path.display()
    );
    let index = summary
        .metadata_indexes
        .iter()
        .find(|i| i.name == "dexflow.events")
        .unwrap_or_else(|| panic!("{}: no `dexflow.events` metadata", path.display()));
    let counts = mcap::read::metadata(&bytes, index).unwrap().metadata;
    FileEvents { messages, counts }
}

fn counts(pairs: &[(&str, u64)]) -> BTreeMap<String, String> {
    pairs
        .iter()
        .map(|(k, n)| (k.to_string(), n.to_string()))
        .collect()
}

#[test]
fn graph_events_are_recorded_in_order_at_their_own_time() {
    dexflow_runtime::node_main::quiet_iceoryx();
    let graph = "events";
    let domain = Domain::new("order");
    let dir = TempDir::new("order");
    let spec = RecordSpec {
        path: dir.0.join("events.mcap").display().to_string(),
        ..RecordSpec::default()
    };
    let launch = recorder_launch(graph, &dir.0, spec, &[]);
    let node = NodeBuilder::new()
        .config(&domain.config)
        .create::<ipc::Service>()
        .unwrap();
    let mut recorder = RunningRecorder::start(&domain, launch);
    recorder.wait_until_subscribed(&node, graph);

    // Times far from now and not in publishing order: the log time is the event's own.
    let published = [
        event(
            kind::SWAP_COMMITTED,
            "policy",
            7_000_000_123,
            serde_json::json!({ "old_pid": 41, "new_pid": 42, "state_bytes": 1024 }),
        ),
        event(
            kind::SWAP_REFUSED,
            "control",
            5_000_000_456,
            serde_json::json!({ "reason": "output `command` is dexflow.RobotCommand.v1, the replacement has dexflow.Pose.v1" }),
        ),
        event(
            kind::SWAP_COMMITTED,
            "policy",
            9_000_000_789,
            serde_json::json!({ "old_pid": 42, "new_pid": 43 }),
        ),
    ];
    let publisher = events::events_publisher(&node, graph).unwrap();
    events::publish(&publisher, &published[0]).unwrap();
    publish_malformed(&publisher);
    events::publish(&publisher, &published[1]).unwrap();
    events::publish(&publisher, &published[2]).unwrap();
    let files = recorder.stop();
    drop(publisher);
    drop(node);

    assert_eq!(files.len(), 1, "{files:?}");
    let got = read_events(&files[0], graph);
    assert_eq!(got.messages.len(), 3, "{:?}", got.messages);
    for (k, (m, want)) in got.messages.iter().zip(&published).enumerate() {
        assert_eq!(&m.event, want, "event {k}");
        assert_eq!(m.log_time, want.at_ns, "log time of event {k}");
        assert_eq!(m.publish_time, want.at_ns, "publish time of event {k}");
        assert_eq!(m.sequence, k as u32, "sequence of event {k}");
    }
    assert_eq!(
        got.counts,
        counts(&[
            ("swap_committed", 2),
            ("swap_refused", 1),
            ("total", 3),
            ("malformed", 1),
        ])
    );

    let prefix = domain.prefix.clone();
    drop(domain);
    assert_eq!(leftovers(&prefix), Vec::<String>::new());
}

#[test]
fn every_part_of_a_split_recording_has_the_events_channel_and_counts_its_own_events() {
    dexflow_runtime::node_main::quiet_iceoryx();
    let graph = "events-split";
    let domain = Domain::new("split");
    let dir = TempDir::new("split");
    let spec = RecordSpec {
        path: dir.0.join("split.mcap").display().to_string(),
        split: Some(SplitSpec {
            max_mb: None,
            max_s: Some(1.0),
        }),
        ..RecordSpec::default()
    };
    let edge = EdgeParams {
        service: format!("dexflow/{graph}/src/pose"),
        buffer: 16,
        max_subscribers: 4,
        max_publishers: 2,
        max_slice_len: 0,
    };
    let launch = recorder_launch(graph, &dir.0, spec, &[("src/pose", &edge)]);
    let node = NodeBuilder::new()
        .config(&domain.config)
        .create::<ipc::Service>()
        .unwrap();
    let mut recorder = RunningRecorder::start(&domain, launch);
    recorder.wait_until_subscribed(&node, graph);

    let mut poses = shm::port_kind(Kind::Pose)
        .open_output_ipc(&node, &edge)
        .unwrap();
    let publisher = events::events_publisher(&node, graph).unwrap();
    let kinds = [
        kind::SWAP_COMMITTED,
        kind::SWAP_ROLLED_BACK,
        kind::SWAP_REFUSED,
    ];
    let mut published = Vec::new();
    // A pose 2 s of capture time after the previous one starts a new part (`max_s: 1`); the
    // event after it goes into whichever part is open when the recorder receives it.
    for (k, kind) in kinds.iter().enumerate() {
        let t = 1_000_000_000 + 2_000_000_000 * k as u64;
        let mut pose: Pose = dexflow_schemas::zeroed();
        pose.header.seq = k as u64;
        pose.header.capture_ns = t;
        pose.frame_id = FrameName::new("world");
        pose.child_frame_id = FrameName::new("chest");
        pose.orientation = [0.0, 0.0, 0.0, 1.0];
        shm::publish(poses.as_mut(), &Sample::Pose(pose)).unwrap();
        let e = event(
            kind,
            "policy",
            t + 500_000_000,
            serde_json::json!({ "k": k }),
        );
        events::publish(&publisher, &e).unwrap();
        published.push(e);
    }
    let files = recorder.stop();
    drop(poses);
    drop(publisher);
    drop(node);

    assert_eq!(files.len(), 3, "one part per pose: {files:?}");
    let mut all = Vec::new();
    let mut sums: BTreeMap<String, u64> = BTreeMap::new();
    for f in &files {
        let got = read_events(f, graph);
        // Each part counts exactly the events it holds.
        let mut own: BTreeMap<String, u64> = BTreeMap::new();
        for m in &got.messages {
            *own.entry(m.event.kind.clone()).or_default() += 1;
            assert_eq!(m.log_time, m.event.at_ns, "{}", f.display());
        }
        let mut expected = counts(&[("total", got.messages.len() as u64), ("malformed", 0)]);
        expected.extend(own.iter().map(|(k, n)| (k.clone(), n.to_string())));
        assert_eq!(got.counts, expected, "{}", f.display());
        for (k, n) in own {
            *sums.entry(k).or_default() += n;
        }
        all.extend(got.messages.into_iter().map(|m| m.event));
    }
    // Every event exactly once, in the order published, across the parts.
    assert_eq!(all, published);
    assert_eq!(
        sums,
        kinds
            .iter()
            .map(|k| (k.to_string(), 1))
            .collect::<BTreeMap<_, _>>()
    );

    let prefix = domain.prefix.clone();
    drop(domain);
    assert_eq!(leftovers(&prefix), Vec::<String>::new());
}
