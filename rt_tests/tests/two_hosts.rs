//! The correction graph split across two hosts on one machine, bridged by Zenoh: the NUC side
//! (rig, down, retarget, pedal) and the workstation side (cloud, policy, correction, control, the
//! simulated robot) each run as `dexflow run graphs/dexcap_correction.yaml --host H`, in their own
//! iceoryx2 domain, and, where this machine permits it, in their own Linux network namespace
//! joined by a veth pair that the test sets up (otherwise both on loopback).
//!
//! Checked, from both hosts' recordings and from the workstation's live streams:
//! - every crossing stream arrives (`down/rgbd`, `down/chest`, `retarget/command`,
//!   `pedal/pedal`): what the workstation received is what the NUC sent, sequence numbers and
//!   payloads unchanged, every stamp moved by exactly one of the clock offsets the bridge
//!   published (and that offset within its own error bound of the true one: zero, one clock);
//! - a cut link (the veth taken down; on loopback, the NUC's bridge stopped with SIGSTOP) holds
//!   the robot: every command published once the last human sample is older than the
//!   controller's `max_human_age_ms` is a HOLD; both bridges publish `link_down`, then `link_up`
//!   when the link returns, and both recorders hold those events; the workstation notes the
//!   samples that never arrived as `stream_gap` events;
//! - the run recovers: the robot tracks again after the link returns, and both sides stop
//!   cleanly with nothing left in /dev/shm.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use dexflow_operators::Builtins;
use dexflow_rt_tests::*;
use dexflow_runtime::record::codec::{Kind, Sample};
use dexflow_runtime::record::shm;
use dexflow_schemas::command_mode;
use iceoryx2::prelude::*;

const GRAPH: &str = "graphs/dexcap_correction.yaml";
const GRAPH_NAME: &str = "dexcap-correction";
const CROSSING: [&str; 4] = ["down/chest", "down/rgbd", "pedal/pedal", "retarget/command"];
/// The controller's default `max_human_age_ms`.
const MAX_HUMAN_AGE_NS: u64 = 250_000_000;

/// How the two hosts are joined, and how the link between them is cut.
enum Link {
    /// Two network namespaces and a veth pair.
    Netns { nuc: String, ws: String },
    /// Both on loopback; a cut is the NUC's bridge process stopped.
    Loopback { port: u16 },
}

impl Link {
    fn setup(tag: &str) -> Link {
        let nuc = format!("dfn{tag}");
        let ws = format!("dfw{tag}");
        let ok = (|| {
            ip(&["netns", "add", &nuc])?;
            ip(&["netns", "add", &ws])?;
            ip(&[
                "link", "add", "dfveth0", "netns", &nuc, "type", "veth", "peer", "name", "dfveth1",
                "netns", &ws,
            ])?;
            ip(&["-n", &nuc, "addr", "add", "10.213.0.1/24", "dev", "dfveth0"])?;
            ip(&["-n", &ws, "addr", "add", "10.213.0.2/24", "dev", "dfveth1"])?;
            for (ns, dev) in [(&nuc, "dfveth0"), (&ws, "dfveth1")] {
                ip(&["-n", ns, "link", "set", dev, "up"])?;
                ip(&["-n", ns, "link", "set", "lo", "up"])?;
            }
            Ok::<(), String>(())
        })();
        match ok {
            Ok(()) => Link::Netns { nuc, ws },
            Err(why) => {
                eprintln!("network namespaces not available ({why}): both hosts on loopback");
                let _ = ip(&["netns", "del", &nuc]);
                let _ = ip(&["netns", "del", &ws]);
                let port = std::net::TcpListener::bind("127.0.0.1:0")
                    .and_then(|l| l.local_addr())
                    .map(|a| a.port())
                    .expect("a free port");
                Link::Loopback { port }
            }
        }
    }

    fn endpoints(&self) -> (String, String) {
        match self {
            Link::Netns { .. } => ("tcp/10.213.0.1:7447".into(), "tcp/10.213.0.1:7447".into()),
            Link::Loopback { port } => (
                format!("tcp/127.0.0.1:{port}"),
                format!("tcp/127.0.0.1:{port}"),
            ),
        }
    }

    /// `dexflow run` of one host's share, inside its namespace when there is one.
    fn command(&self, host: &str) -> Command {
        let ns = match (self, host) {
            (Link::Netns { nuc, .. }, "nuc") => Some(nuc.clone()),
            (Link::Netns { ws, .. }, _) => Some(ws.clone()),
            _ => None,
        };
        match ns {
            Some(ns) => {
                let mut c = Command::new("ip");
                c.args(["netns", "exec", &ns]).arg(dexflow());
                c
            }
            None => Command::new(dexflow()),
        }
    }

    fn cut(&self, nuc_prefix: &str) {
        match self {
            Link::Netns { nuc, .. } => ip(&["-n", nuc, "link", "set", "dfveth0", "down"]).unwrap(),
            Link::Loopback { .. } => signal_bridge(nuc_prefix, libc::SIGSTOP),
        }
    }

    fn restore(&self, nuc_prefix: &str) {
        match self {
            Link::Netns { nuc, ws } => {
                ip(&["-n", nuc, "link", "set", "dfveth0", "up"]).unwrap();
                ip(&["-n", ws, "link", "set", "dfveth1", "up"]).unwrap();
            }
            Link::Loopback { .. } => signal_bridge(nuc_prefix, libc::SIGCONT),
        }
    }
}

impl Drop for Link {
    fn drop(&mut self) {
        if let Link::Netns { nuc, ws } = self {
            let _ = ip(&["netns", "del", nuc]);
            let _ = ip(&["netns", "del", ws]);
        }
    }
}

fn ip(args: &[&str]) -> Result<(), String> {
    let out = Command::new("ip")
        .args(args)
        .stdin(Stdio::null())
        .output()
        .map_err(|e| format!("ip: {e}"))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!(
            "ip {}: {}",
            args.join(" "),
            String::from_utf8_lossy(&out.stderr).trim()
        ))
    }
}

fn signal_bridge(prefix: &str, sig: i32) {
    let nodes = ps(prefix, GRAPH_NAME).expect("dexflow ps on the NUC");
    let (_, pid, _, _) = nodes
        .iter()
        .find(|(id, ..)| id == "_bridge")
        .unwrap_or_else(|| panic!("no bridge in {nodes:?}"));
    // SAFETY: signalling a process of this test's graph.
    unsafe { libc::kill(*pid as libc::pid_t, sig) };
}

/// One host's `dexflow run` (inside its namespace when there is one), as a [`Running`]: stopped
/// with SIGINT and reaped when dropped (`ip netns exec` execs dexflow in place, so the child is
/// dexflow itself).
fn start_host(link: &Link, graph: &Path, host: &str, prefix: &str, record: &Path) -> Running {
    let (listen, connect) = link.endpoints();
    let mut c = link.command(host);
    c.arg("run")
        .arg(graph)
        .args(["--host", host, "--summary", "--record"])
        .arg(record)
        .args(match host {
            "nuc" => ["--listen", listen.as_str()],
            _ => ["--connect", connect.as_str()],
        })
        .current_dir(workspace())
        .env("DEXFLOW_IOX_PREFIX", prefix)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    Running {
        child: Some(c.spawn().expect("start dexflow run --host")),
        prefix: prefix.to_owned(),
    }
}

type EventsSubscriber = iceoryx2::port::subscriber::Subscriber<ipc::Service, [u8], ()>;

/// The workstation's live view: its robot commands and both hosts' graph events.
struct Watch {
    _nodes: Vec<Node<ipc::Service>>,
    commands: Box<dyn dexflow_runtime::port::InputPort>,
    /// The pedal's events as the workstation receives them.
    pedal: Box<dyn dexflow_runtime::port::InputPort>,
    /// Local receive time of every pedal event seen on the workstation.
    presses: Vec<u64>,
    /// Each host's graph-events subscriber.
    events: Vec<(&'static str, EventsSubscriber)>,
    /// (local receive time, mode) of every command seen.
    modes: Vec<(u64, u32)>,
    /// (host, kind, peer) of every bridge event seen.
    seen: Vec<(String, String, String)>,
}

fn iox(prefix: &str) -> iceoryx2::config::Config {
    let mut c = iceoryx2::config::Config::global_config().clone();
    c.global.prefix = iceoryx2::prelude::FileName::new(prefix.as_bytes()).unwrap();
    c
}

impl Watch {
    fn open(graph: &Path, nuc_prefix: &str, ws_prefix: &str) -> Watch {
        // The graph's model path is relative to the workspace, as for `dexflow run`.
        std::env::set_current_dir(workspace()).unwrap();
        let g = dexflow_runtime::graph::check_file(graph, &Builtins)
            .unwrap_or_else(|e| panic!("{}", dexflow_runtime::graph::render_diagnostics(&e)));
        let plan = dexflow_runtime::launch::plan_for(&g, Some("workstation"), None);
        let edge = plan["control"].outputs["command"].clone();
        let pedal = plan["correction"].inputs["pedal"].edge.clone();
        let node = |p: &str| {
            NodeBuilder::new()
                .config(&iox(p))
                .signal_handling_mode(SignalHandlingMode::Disabled)
                .create::<ipc::Service>()
                .unwrap()
        };
        let (nn, wn) = (node(nuc_prefix), node(ws_prefix));
        let commands = shm::port_kind(Kind::RobotCommand)
            .open_input_ipc(&wn, &edge, 16)
            .unwrap();
        let pedal = shm::port_kind(Kind::CorrectionEvent)
            .open_input_ipc(&wn, &pedal, 16)
            .unwrap();
        let sub = |n: &Node<ipc::Service>| {
            dexflow_runtime::events::open_events_service(n, GRAPH_NAME)
                .unwrap()
                .subscriber_builder()
                .create()
                .unwrap()
        };
        let events = vec![("nuc", sub(&nn)), ("workstation", sub(&wn))];
        Watch {
            _nodes: vec![nn, wn],
            commands,
            pedal,
            presses: Vec::new(),
            events,
            modes: Vec::new(),
            seen: Vec::new(),
        }
    }

    fn poll(&mut self) {
        while let Ok(true) = self.commands.receive_one() {
            if let Some(raw) = self.commands.held() {
                // SAFETY: held by a port opened with `port_kind(RobotCommand)`.
                if let Sample::RobotCommand(c) = unsafe { shm::take(Kind::RobotCommand, &raw) } {
                    self.modes.push((dexflow_runtime::clock::now_ns(), c.mode));
                }
            }
        }
        while let Ok(true) = self.pedal.receive_one() {
            self.presses.push(dexflow_runtime::clock::now_ns());
        }
        for (host, sub) in &self.events {
            while let Ok(Some(s)) = sub.receive() {
                if let Ok(e) = serde_json::from_slice::<serde_json::Value>(s.payload())
                    && e["node"] == "_bridge"
                {
                    self.seen.push((
                        host.to_string(),
                        e["kind"].as_str().unwrap_or("").to_owned(),
                        e["detail"]["peer"].as_str().unwrap_or("").to_owned(),
                    ));
                }
            }
        }
    }

    /// Polls until `f` holds (at most `timeout`).
    fn until(&mut self, timeout: Duration, what: &str, mut f: impl FnMut(&Watch) -> bool) {
        let start = Instant::now();
        loop {
            self.poll();
            if f(self) {
                return;
            }
            assert!(
                start.elapsed() < timeout,
                "{what}: not within {timeout:?}; seen events {:?}, last modes {:?}",
                self.seen,
                self.modes.iter().rev().take(5).collect::<Vec<_>>()
            );
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    fn count(&self, host: &str, kind: &str) -> usize {
        self.seen
            .iter()
            .filter(|(h, k, _)| h == host && k == kind)
            .count()
    }
}

fn out_dir() -> PathBuf {
    let d = workspace().join("target/rt_tests/two_hosts");
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn events_of<'a>(r: &'a Recording, kind: &str) -> Vec<&'a serde_json::Value> {
    r.events.iter().filter(|e| e["kind"] == kind).collect()
}

#[test]
fn the_correction_graph_runs_on_two_hosts_and_holds_the_robot_while_the_link_is_cut() {
    let nuc_prefix = prefix("2hnuc");
    let ws_prefix = prefix("2hws");
    let tag = std::process::id().to_string();
    let link = Link::setup(&tag);
    let dir = out_dir();
    let record = dir.join("corr.mcap");
    let _ = dexflow();
    // The correction graph, with the pedal's second press late enough to come after the cut.
    let original = std::fs::read_to_string(workspace().join(GRAPH)).unwrap();
    assert!(original.contains("script: [4.0, 8.0]"));
    let graph = dir.join("dexcap_correction.yaml");
    std::fs::write(
        &graph,
        original.replace("script: [4.0, 8.0]", "script: [4.0, 14.0]"),
    )
    .unwrap();

    let mut watch = Watch::open(&graph, &nuc_prefix, &ws_prefix);
    let ws = start_host(&link, &graph, "workstation", &ws_prefix, &record);
    let nuc = start_host(&link, &graph, "nuc", &nuc_prefix, &record);

    // Running: the robot tracks (the human's stream crossed and the policy answered), and the
    // pedal's first press crossed.
    watch.until(
        Duration::from_secs(180),
        "the robot tracking and the first press",
        |w| {
            w.modes.iter().any(|(_, m)| *m == command_mode::TRACK)
                && w.count("nuc", "link_up") >= 1
                && w.count("workstation", "link_up") >= 1
                && !w.presses.is_empty()
        },
    );

    // The cut: both sides see the link go, the robot holds.
    let cut_at = dexflow_runtime::clock::now_ns();
    link.cut(&nuc_prefix);
    // (On loopback the NUC's bridge is stopped, so it notes the cut once it runs again.)
    watch.until(
        Duration::from_secs(60),
        "the workstation noting the cut",
        |w| w.count("workstation", "link_down") >= 1,
    );
    watch.until(Duration::from_secs(60), "the robot holding", |w| {
        w.modes
            .iter()
            .any(|(t, m)| *t > cut_at && *m == command_mode::HOLD)
    });
    let restore_at = dexflow_runtime::clock::now_ns();
    link.restore(&nuc_prefix);

    // The recovery.
    watch.until(
        Duration::from_secs(120),
        "both bridges noting the cut and the return",
        |w| {
            w.count("nuc", "link_down") >= 1
                && w.count("nuc", "link_up") >= 2
                && w.count("workstation", "link_up") >= 2
        },
    );
    watch.until(Duration::from_secs(120), "the robot tracking again", |w| {
        w.modes
            .iter()
            .any(|(t, m)| *t > restore_at && *m == command_mode::TRACK)
    });
    // The pedal's second press, after the cut, crosses too.
    watch.until(Duration::from_secs(120), "the second press", |w| {
        w.presses.iter().any(|t| *t > restore_at)
    });
    let back_at = dexflow_runtime::clock::now_ns();
    watch.until(Duration::from_secs(60), "a second more", |_| {
        dexflow_runtime::clock::now_ns() > back_at + 1_000_000_000
    });
    drop(watch);

    let nuc_out = nuc.interrupt(Duration::from_secs(60));
    let ws_out = ws.interrupt(Duration::from_secs(60));
    let (nuc_text, ws_text) = (text(&nuc_out), text(&ws_out));
    std::fs::write(dir.join("nuc.log"), &nuc_text).unwrap();
    std::fs::write(dir.join("workstation.log"), &ws_text).unwrap();
    assert!(nuc_out.status.success(), "nuc:\n{nuc_text}");
    assert!(ws_out.status.success(), "workstation:\n{ws_text}");
    drop(link);

    let nuc_file = dir.join("corr-nuc.mcap");
    let ws_file = dir.join("corr-workstation.mcap");
    let nuc_rec = read_recording(&nuc_file);
    let ws_rec = read_recording(&ws_file);
    assert_eq!(nuc_rec.error, None, "{}", nuc_file.display());
    assert_eq!(ws_rec.error, None, "{}", ws_file.display());

    // Each host recorded its own streams, and the workstation those it received.
    for s in ["rig/rgbd", "down/rgbd", "retarget/command"] {
        assert!(nuc_rec.samples.contains_key(s), "nuc recorded {s}");
    }
    for s in ["control/command", "policy/actions", "cloud/points"] {
        assert!(ws_rec.samples.contains_key(s), "workstation recorded {s}");
        assert!(!nuc_rec.samples.contains_key(s), "{s} is not the NUC's");
    }
    assert!(
        !ws_rec.samples.contains_key("rig/rgbd"),
        "rig/rgbd does not cross"
    );

    // The offsets the workstation's bridge applied, each within its own error bound of the truth
    // (one machine: zero).
    let offsets: BTreeSet<i64> = events_of(&ws_rec, "clock_offset")
        .iter()
        .map(|e| {
            let off = e["detail"]["offset_ns"].as_i64().unwrap();
            let bound = e["detail"]["error_bound_ns"].as_u64().unwrap();
            assert!(
                off.unsigned_abs() <= bound,
                "offset {off} ns outside its bound {bound} ns"
            );
            off
        })
        .collect();
    assert!(!offsets.is_empty(), "no clock_offset event");

    // Every crossing stream arrived, as the NUC sent it.
    for s in CROSSING {
        let sent: BTreeMap<u64, &Sample> = nuc_rec.samples[s]
            .iter()
            .map(|x| (x.header().seq, x))
            .collect();
        let got = ws_rec
            .samples
            .get(s)
            .unwrap_or_else(|| panic!("{s} never reached the workstation"));
        assert!(!got.is_empty(), "{s}: nothing received");
        for x in got {
            let h = *x.header();
            let orig = sent
                .get(&h.seq)
                .unwrap_or_else(|| panic!("{s}: seq {} received but not sent", h.seq));
            let o = *orig.header();
            let moved = o.capture_ns as i64 - h.capture_ns as i64;
            assert!(
                offsets.contains(&moved),
                "{s} seq {}: capture stamp moved by {moved} ns, not by a published offset {offsets:?}",
                h.seq
            );
            assert_eq!(
                o.publish_ns as i64 - h.publish_ns as i64,
                moved,
                "{s}: publish"
            );
            if o.origin_ns != 0 {
                assert_eq!(
                    o.origin_ns as i64 - h.origin_ns as i64,
                    moved,
                    "{s}: origin"
                );
            }
            // The payload, bit for bit, once the stamps are put back (a frame's depth exposure
            // is a stamp too).
            let mut back = (*x).clone();
            *back.header_mut() = o;
            if let (Sample::Rgbd(bh, _), Sample::Rgbd(oh, _)) = (&mut back, *orig) {
                if oh.depth_capture_ns != 0 {
                    assert_eq!(
                        oh.depth_capture_ns as i64 - bh.depth_capture_ns as i64,
                        moved,
                        "{s}: depth stamp"
                    );
                }
                bh.depth_capture_ns = oh.depth_capture_ns;
            }
            assert!(back == **orig, "{s} seq {}: payload changed", h.seq);
        }
        let seqs: Vec<u64> = got.iter().map(|x| x.header().seq).collect();
        assert!(
            seqs.windows(2).all(|w| w[0] < w[1]),
            "{s}: out of order or repeated"
        );
    }

    // The cut, in both recordings.
    for (name, r) in [("nuc", &nuc_rec), ("workstation", &ws_rec)] {
        assert!(
            !events_of(r, "link_down").is_empty(),
            "{name}: no link_down recorded"
        );
        let ups = events_of(r, "link_up");
        assert!(
            ups.len() >= 2,
            "{name}: link_up at start and after the cut, got {ups:?}"
        );
        let again = ups.last().unwrap();
        assert!(
            again["detail"]["down_ms"].as_f64().is_some_and(|d| d > 0.0),
            "{name}: the return says how long the link was down: {again}"
        );
    }
    // The reliable human stream lost samples during the cut, and the workstation says which.
    let gaps = events_of(&ws_rec, "stream_gap");
    let human = ws_rec.samples["retarget/command"]
        .iter()
        .map(|x| x.header().seq)
        .collect::<Vec<_>>();
    let missing: u64 = human
        .windows(2)
        .filter(|w| w[1] > w[0] + 1)
        .map(|w| w[1] - w[0] - 1)
        .sum();
    assert!(missing > 0, "the cut lost no human sample?");
    let noted: u64 = gaps
        .iter()
        .filter(|g| g["detail"]["stream"] == "retarget/command")
        .map(|g| g["detail"]["missing"].as_u64().unwrap())
        .sum();
    assert_eq!(
        noted, missing,
        "stream_gap events account for every missing human sample"
    );
    // The NUC recorded its own streams through the cut: nothing of its own is missing.
    for s in ["down/chest", "retarget/command"] {
        let seqs: Vec<u64> = nuc_rec.samples[s].iter().map(|x| x.header().seq).collect();
        assert!(
            seqs.windows(2).all(|w| w[1] == w[0] + 1),
            "nuc's own {s} has a gap"
        );
    }

    // The hold: every command of a tick at which the last human sample before the cut was older
    // than the controller's limit is a HOLD, up to the first human sample after the cut (no
    // sample captured later can have arrived earlier).
    let human_times: Vec<u64> = ws_rec.samples["retarget/command"]
        .iter()
        .map(|x| x.header().capture_ns)
        .collect();
    let commands: Vec<(u64, u32)> = ws_rec.samples["control/command"]
        .iter()
        .map(|x| match x {
            // The tick's time: the controller judges the human's age against it.
            Sample::RobotCommand(c) => (c.header.capture_ns, c.mode),
            _ => unreachable!(),
        })
        .collect();
    // The cut is the longest silence of the human's stream (a lease, 2 s, at least).
    let (last_before, first_after) = human_times
        .windows(2)
        .map(|w| (w[0], w[1]))
        .max_by_key(|(a, b)| b.saturating_sub(*a))
        .expect("human samples");
    assert!(
        last_before < restore_at && first_after > cut_at,
        "the longest silence of the human's stream is not the cut"
    );
    let in_cut: Vec<&(u64, u32)> = commands
        .iter()
        .filter(|(t, _)| *t > last_before + MAX_HUMAN_AGE_NS && *t < first_after)
        .collect();
    assert!(!in_cut.is_empty(), "no command during the cut");
    assert!(
        in_cut.iter().all(|(_, m)| *m == command_mode::HOLD),
        "a command during the cut was not a HOLD"
    );
    assert!(
        commands
            .iter()
            .any(|(t, m)| *t > first_after && *m == command_mode::TRACK),
        "the robot never tracked again"
    );
    // And it held because the human was lost (the controller's count in the run summary).
    let held = ws_text
        .lines()
        .find(|l| l.starts_with("control ") && l.contains("hold_human_lost"))
        .unwrap_or_else(|| panic!("no hold_human_lost count in the summary:\n{ws_text}"));
    let n: u64 = held
        .split_whitespace()
        .last()
        .and_then(|c| c.parse().ok())
        .unwrap();
    assert!(
        n >= in_cut.len() as u64,
        "{held}: fewer than the {} held ticks seen",
        in_cut.len()
    );

    assert!(
        leftovers(&nuc_prefix).is_empty() && leftovers(&ws_prefix).is_empty(),
        "left in /dev/shm: {:?} {:?}",
        leftovers(&nuc_prefix),
        leftovers(&ws_prefix)
    );
}

#[test]
fn check_prints_each_hosts_share_and_every_crossing_edge_with_its_qos() {
    let p = prefix("2hcheck");
    let out = dexflow_cmd(&p, &["check", GRAPH], Duration::from_secs(60));
    let t = text(&out);
    assert!(out.status.success(), "{t}");
    assert!(
        t.contains("host nuc: down, pedal, retarget, rig (bridge: LAN discovery)"),
        "{t}"
    );
    assert!(
        t.contains("host workstation: cloud, control, correction, policy, robot"),
        "{t}"
    );
    for (stream, qos) in [
        ("down/chest", "reliable"),
        ("down/rgbd", "latest-only"),
        ("pedal/pedal", "reliable"),
        ("retarget/command", "reliable"),
    ] {
        let line = t
            .lines()
            .find(|l| l.contains(&format!("crossing: {stream} ")))
            .unwrap_or_else(|| panic!("no crossing line for {stream}:\n{t}"));
        assert!(
            line.ends_with(&format!("nuc -> workstation, {qos}")),
            "{line}"
        );
    }
    assert_eq!(t.matches("crossing:").count(), 4, "{t}");

    // A host the graph does not place anything on, and a bad endpoint, are refused up front.
    let out = dexflow_cmd(
        &p,
        &["run", GRAPH, "--host", "robot-pc", "--for", "1s"],
        Duration::from_secs(60),
    );
    let t = text(&out);
    assert!(!out.status.success());
    assert!(
        t.contains("no node of `graphs/dexcap_correction.yaml` is placed on host `robot-pc` (its hosts: nuc, workstation)"),
        "{t}"
    );
    let out = dexflow_cmd(
        &p,
        &[
            "run",
            GRAPH,
            "--host",
            "nuc",
            "--listen",
            "udp/0.0.0.0:7447",
            "--for",
            "1s",
        ],
        Duration::from_secs(60),
    );
    let t = text(&out);
    assert!(!out.status.success());
    assert!(t.contains("protocol `udp` is not available"), "{t}");
    assert!(leftovers(&p).is_empty(), "{:?}", leftovers(&p));
}
