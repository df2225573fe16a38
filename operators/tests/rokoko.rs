//! `capture.rokoko_udp` end to end: datagrams built from the Rokoko Studio format are sent over
//! loopback UDP to a receiver host, and a second host reads its `left_hand` / `right_hand`
//! outputs. Hosts are stepped by hand at the current CLOCK_MONOTONIC time; every wait has a
//! timeout and nothing asserts a duration.

use std::net::{SocketAddr, UdpSocket};
use std::time::{Duration, Instant};

use dexflow_operators::sources::rokoko::{
    RokokoReceiver, unity_to_runtime_position, unity_to_runtime_rotation,
};
use dexflow_runtime::catalog::{Catalog, PathSegment};
use dexflow_runtime::clock::now_ns;
use dexflow_runtime::host::Host;
use dexflow_runtime::launch::{InputLaunch, NodeLaunch};
use dexflow_runtime::operator::*;
use dexflow_runtime::port::{EdgeParams, Transport};
use dexflow_schemas::HandJoints;
use glam::{DMat3, DQuat, DVec3};
use iceoryx2::port::listener::Listener;
use iceoryx2::prelude::*;
use serde_json::{Value, json};

const TIMEOUT: Duration = Duration::from_secs(10);
const MS: u64 = 1_000_000;

// ---------------------------------------------------------------------------------------------
// The frame conversion, written independently of the operator: p_r = M p_u, R_r = M R_u Mᵀ.

/// Unity (x right, y up, z forward) -> runtime (x forward, y left, z up), as a matrix.
fn m() -> DMat3 {
    // Columns: where Unity's right, up and forward go.
    DMat3::from_cols(
        DVec3::new(0.0, -1.0, 0.0),
        DVec3::new(0.0, 0.0, 1.0),
        DVec3::new(1.0, 0.0, 0.0),
    )
}

fn quat(q: [f64; 4]) -> DQuat {
    DQuat::from_xyzw(q[0], q[1], q[2], q[3])
}

fn test_quaternions() -> Vec<DQuat> {
    let mut v = vec![DQuat::IDENTITY];
    for k in 0..24 {
        let k = k as f64;
        let axis = DVec3::new((k * 0.7).sin(), 1.0 - k * 0.1, (k * 1.3).cos()).normalize();
        v.push(DQuat::from_axis_angle(axis, -3.0 + k * 0.27));
    }
    v
}

#[test]
fn rotating_in_unity_then_converting_equals_converting_then_rotating() {
    let vectors = [
        DVec3::X,
        DVec3::Y,
        DVec3::Z,
        DVec3::new(0.3, -1.2, 2.5),
        DVec3::new(-0.05, 0.4, -0.9),
    ];
    for q_u in test_quaternions() {
        let q_r = quat(unity_to_runtime_rotation(q_u.to_array()));
        assert!((q_r.length() - 1.0).abs() < 1e-12, "the norm is kept");
        // The rotation matrix of the converted quaternion is M R_u Mᵀ.
        let want = m() * DMat3::from_quat(q_u) * m().transpose();
        let got = DMat3::from_quat(q_r);
        assert!(got.abs_diff_eq(want, 1e-12), "{q_u:?}: {got:?} != {want:?}");
        for v in vectors {
            let unity_then_convert =
                DVec3::from_array(unity_to_runtime_position((q_u * v).to_array()));
            let convert_then_rotate = q_r * DVec3::from_array(unity_to_runtime_position(v.into()));
            assert!(
                unity_then_convert.abs_diff_eq(convert_then_rotate, 1e-12),
                "{q_u:?} {v:?}: {unity_then_convert:?} != {convert_then_rotate:?}"
            );
        }
    }
}

#[test]
fn the_conversion_is_a_handedness_flip_to_x_forward_y_left_z_up() {
    let c = |v: DVec3| DVec3::from_array(unity_to_runtime_position(v.into()));
    let (right, up, forward) = (DVec3::X, DVec3::Y, DVec3::Z);
    assert_eq!(c(forward), DVec3::X, "forward is +x");
    assert_eq!(c(-right), DVec3::Y, "left is +y");
    assert_eq!(c(up), DVec3::Z, "up is +z");
    for v in [DVec3::new(0.3, -1.2, 2.5), DVec3::new(-7.0, 0.5, 0.25)] {
        assert_eq!(c(v), m() * v);
    }
    assert_eq!(m().determinant(), -1.0, "a reflection: handedness changes");
    // Unity is left-handed: +90° about up turns forward to the right. The same physical turn in
    // the right-handed runtime frame is -90° about up (z).
    let yaw_u = DQuat::from_axis_angle(up, core::f64::consts::FRAC_PI_2);
    assert!((yaw_u * forward).abs_diff_eq(right, 1e-12));
    let yaw_r = quat(unity_to_runtime_rotation(yaw_u.to_array()));
    let want = DQuat::from_axis_angle(DVec3::Z, -core::f64::consts::FRAC_PI_2);
    assert!(yaw_r.abs_diff_eq(want, 1e-12), "{yaw_r:?}");
    assert!((yaw_r * c(forward)).abs_diff_eq(c(right), 1e-12));
}

// ---------------------------------------------------------------------------------------------
// Packets, from the format description.

const SIDES: [&str; 2] = ["left", "right"];
const FINGERS: [&str; 5] = ["Thumb", "Index", "Middle", "Ring", "Little"];
const SEGMENTS: [&str; 4] = ["Proximal", "Medial", "Distal", "Tip"];

/// The 21 joint keys of one side in glove order: wrist, then per finger proximal..tip.
fn joint_names(side: usize) -> Vec<String> {
    let s = SIDES[side];
    let mut v = vec![format!("{s}Hand")];
    for f in FINGERS {
        for g in SEGMENTS {
            v.push(format!("{s}{f}{g}"));
        }
    }
    v
}

/// Known Unity values of joint `j` of `side`; `marker` is coded into the wrist's height so that
/// every packet's frames can be told apart.
fn unity_joint(side: usize, j: usize, marker: u32) -> ([f64; 3], DQuat) {
    let (s, j, k) = (side as f64, j as f64, marker as f64);
    let position = [
        (2.0 * s - 1.0) * 0.3 + 0.01 * j,
        if j == 0.0 {
            1.0 + 0.1 * k
        } else {
            1.1 + 0.002 * j
        },
        0.2 + 0.003 * j - 0.05 * s,
    ];
    let axis = DVec3::new(1.0 + j, 2.0 - s, 0.5 * j - 3.0).normalize();
    (
        position,
        DQuat::from_axis_angle(axis, 0.1 + 0.05 * j + 0.01 * k),
    )
}

fn joint_json(p: [f64; 3], q: DQuat) -> Value {
    json!({
        "position": { "x": p[0], "y": p[1], "z": p[2] },
        "rotation": { "x": q.x, "y": q.y, "z": q.z, "w": q.w },
    })
}

/// An actor with both gloves (and two body joints that are not of the hands).
fn actor(name: &str, marker: u32) -> Value {
    let mut body = serde_json::Map::new();
    body.insert("hip".into(), joint_json([0.0, 0.9, 0.0], DQuat::IDENTITY));
    for side in 0..2 {
        for (j, key) in joint_names(side).into_iter().enumerate() {
            let (p, q) = unity_joint(side, j, marker);
            body.insert(key, joint_json(p, q));
        }
    }
    body.insert("head".into(), joint_json([0.0, 1.7, 0.0], DQuat::IDENTITY));
    json!({
        "name": name,
        "color": [255, 0, 0],
        "meta": { "hasGloves": true, "hasLeftGlove": true, "hasRightGlove": true, "hasBody": true,
                  "hasFace": false },
        "dimensions": { "totalHeight": 1.8 },
        "body": body,
    })
}

fn scene(actors: Vec<Value>) -> Value {
    json!({ "version": 3, "fps": 60, "scene": { "timestamp": 123.25, "actors": actors } })
}

fn packet(marker: u32) -> Value {
    scene(vec![actor("Actor1", marker)])
}

fn bytes(v: &Value) -> Vec<u8> {
    serde_json::to_vec(v).unwrap()
}

/// The body of the first actor, to edit.
fn body(v: &mut Value) -> &mut serde_json::Map<String, Value> {
    v["scene"]["actors"][0]["body"].as_object_mut().unwrap()
}

/// The marker of a published frame.
fn marker_of(h: &HandJoints) -> u32 {
    // The wrist's Unity height (1 + 0.1 k) is the runtime's z.
    ((h.positions[0][2] as f64 - 1.0) / 0.1).round() as u32
}

/// Checks every joint of a published frame against the Unity values it came from.
fn assert_converted(h: &HandJoints, side: usize, marker: u32, frame: &str) {
    assert_eq!(h.side, side as u32);
    assert_eq!(h.frame_id.as_str(), frame);
    for j in 0..21 {
        let (p_u, q_u) = unity_joint(side, j, marker);
        let want_p = m() * DVec3::from_array(p_u);
        let got_p = DVec3::from_array(h.positions[j].map(f64::from));
        assert!(
            got_p.abs_diff_eq(want_p, 1e-6),
            "side {side} joint {j}: position {got_p:?}, expected {want_p:?}"
        );
        let want_r = m() * DMat3::from_quat(q_u) * m().transpose();
        let got_q = quat(h.orientations[j].map(f64::from));
        assert!((got_q.length() - 1.0).abs() < 1e-6);
        assert!(
            DMat3::from_quat(got_q).abs_diff_eq(want_r, 1e-5),
            "side {side} joint {j}: rotation {got_q:?}"
        );
    }
}

// ---------------------------------------------------------------------------------------------
// Hosts.

#[derive(Debug, serde::Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
struct Empty {}

/// Reads both hands as latest values and records what it saw.
struct Probe {
    hands: [Input<HandJoints>; 2],
    seen: [Vec<HandJoints>; 2],
    stale: [bool; 2],
}

impl Operator for Probe {
    const KIND: &'static str = "test.hand_probe";
    type Config = Empty;
    type State = ();
    fn new(_: Empty, p: &mut PortDecl) -> Result<Self, InitError> {
        Ok(Self {
            hands: [p.input("left"), p.input("right")],
            seen: [vec![], vec![]],
            stale: [true; 2],
        })
    }
    fn step(&mut self, ctx: &mut Ctx<'_>) -> Result<Step, StepError> {
        for side in 0..2 {
            self.stale[side] = ctx.is_stale(&self.hands[side]);
            if let Some(h) = ctx.fresh(&self.hands[side]) {
                self.seen[side].push(*h);
            }
        }
        Ok(Step::Continue)
    }
}

/// The iceoryx2 domain of one test; dropped after its hosts, it removes the domain's node
/// counter so the test leaves /dev/shm as it found it.
struct Domain(iceoryx2::config::Config);
impl Drop for Domain {
    fn drop(&mut self) {
        dexflow_runtime::node_main::remove_domain_counter_if_unused(&self.0);
    }
}

impl core::ops::Deref for Domain {
    type Target = iceoryx2::config::Config;
    fn deref(&self) -> &Self::Target {
        &self.0
    }
}

fn domain(test: &str) -> Domain {
    let mut c = iceoryx2::config::Config::global_config().clone();
    c.global.prefix =
        FileName::new(format!("dfr_{}_{}_", std::process::id(), test).as_bytes()).unwrap();
    Domain(c)
}

fn edge(service: &str) -> EdgeParams {
    EdgeParams {
        service: service.to_owned(),
        buffer: 16,
        max_subscribers: 4,
        max_publishers: 2,
        max_slice_len: 0,
    }
}

fn node(graph: &str, node: &str) -> NodeLaunch {
    NodeLaunch {
        operator: "test".to_owned(),
        ..NodeLaunch::new(graph, node)
    }
}

fn receiver_launch(graph: &str, config: Value) -> NodeLaunch {
    let mut l = node(graph, "gloves");
    l.operator = "capture.rokoko_udp".into();
    l.rate_hz = Some(60.0);
    l.config = config;
    for out in ["left_hand", "right_hand"] {
        l.outputs
            .insert(out.into(), edge(&format!("dexflow/{graph}/gloves/{out}")));
    }
    l
}

/// A receiver bound to an ephemeral loopback port, a probe reading both of its outputs, and a
/// UDP sender.
struct Rig<S: Transport> {
    rx: Host<S, RokokoReceiver>,
    probe: Host<S, Probe>,
    sender: UdpSocket,
    to: SocketAddr,
    // Last: dropped after the hosts.
    _domain: Domain,
}

impl<S: Transport> Rig<S>
where
    Listener<S>: SynchronousMultiplexing,
{
    /// `config` is merged over `bind: 127.0.0.1:0`; `deadline_ns` applies to the probe's inputs.
    fn open(test: &str, mut config: Value, deadline_ns: Option<u64>) -> Self {
        let d = domain(test);
        let graph = format!("rokoko-{test}");
        config
            .as_object_mut()
            .unwrap()
            .entry("bind")
            .or_insert("127.0.0.1:0".into());
        let rx = Host::<S, RokokoReceiver>::launch(receiver_launch(&graph, config), &d).unwrap();
        let to = rx.operator().local_addr().expect("bound after launch");
        assert!(to.ip().is_loopback() && to.port() != 0, "{to}");
        let mut l = node(&graph, "probe");
        for (port, out) in [("left", "left_hand"), ("right", "right_hand")] {
            l.inputs.insert(
                port.into(),
                InputLaunch {
                    edge: edge(&format!("dexflow/{graph}/gloves/{out}")),
                    queue: 16,
                    deadline_ns,
                    trigger: true,
                    from: format!("gloves/{out}"),
                },
            );
        }
        let probe = Host::<S, Probe>::launch(l, &d).unwrap();
        Self {
            rx,
            probe,
            sender: UdpSocket::bind("127.0.0.1:0").unwrap(),
            to,
            _domain: d,
        }
    }

    fn send(&self, datagram: &[u8]) {
        assert_eq!(
            self.sender.send_to(datagram, self.to).unwrap(),
            datagram.len()
        );
    }

    fn step(&mut self) {
        let now = now_ns();
        self.rx.step_at(now).unwrap();
        self.probe.step_at(now).unwrap();
    }

    /// Steps both hosts until `done` holds; panics naming `what` after [`TIMEOUT`].
    fn wait_until(&mut self, what: &str, mut done: impl FnMut(&mut Self) -> bool) {
        let start = Instant::now();
        loop {
            self.step();
            if done(self) {
                return;
            }
            assert!(start.elapsed() < TIMEOUT, "timed out waiting for {what}");
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    fn seen(&self, side: usize) -> &[HandJoints] {
        &self.probe.operator().seen[side]
    }

    fn markers(&self, side: usize) -> Vec<u32> {
        self.seen(side).iter().map(marker_of).collect()
    }

    fn last_marker(&self, side: usize) -> Option<u32> {
        self.seen(side).last().map(marker_of)
    }

    fn rejected(&self, reason: &str) -> u64 {
        self.rx.rejected(reason)
    }
}

const REASONS: [&str; 8] = [
    "malformed_json",
    "truncated_packet",
    "oversized_packet",
    "unknown_actor",
    "missing_glove",
    "missing_joint",
    "non_finite",
    "quaternion_not_unit",
];

// ---------------------------------------------------------------------------------------------

fn both_hands_arrive_in_joint_order_and_converted<S: Transport>(tag: &str)
where
    Listener<S>: SynchronousMultiplexing,
{
    let mut rig = Rig::<S>::open(
        &format!("flow-{tag}"),
        json!({ "frame_id": "studio" }),
        None,
    );
    let before = now_ns();
    rig.send(&bytes(&packet(3)));
    rig.wait_until("both hands", |r| {
        !r.seen(0).is_empty() && !r.seen(1).is_empty()
    });
    let after = now_ns();
    for side in 0..2 {
        let h = rig.seen(side)[0];
        assert_converted(&h, side, 3, "studio");
        assert_eq!(h.header.seq, 0);
        assert!(
            (before..=after).contains(&h.header.capture_ns),
            "capture stamp = monotonic receipt time, not Studio's timestamp"
        );
        assert_eq!(h.header.origin_ns, h.header.capture_ns);
    }
    // Further steps without datagrams publish nothing more.
    for _ in 0..5 {
        rig.step();
    }
    assert_eq!((rig.seen(0).len(), rig.seen(1).len()), (1, 1));
    // A second frame comes through as the next sample.
    rig.send(&bytes(&packet(4)));
    rig.wait_until("the second frame", |r| {
        r.last_marker(0) == Some(4) && r.last_marker(1) == Some(4)
    });
    assert_eq!(rig.markers(0), [3, 4]);
    assert_eq!(rig.seen(1)[1].header.seq, 1);
    assert_converted(&rig.seen(1)[1], 1, 4, "studio");
    for reason in REASONS {
        assert_eq!(rig.rejected(reason), 0, "{reason}");
    }
}

/// Sends `bad`, then a good packet with `good_marker`, and waits until the good one is out on
/// both sides and `reason` has reached `count`.
fn bad_then_good<S: Transport>(
    rig: &mut Rig<S>,
    bad: &[u8],
    reason: &str,
    count: u64,
    good_marker: u32,
) where
    Listener<S>: SynchronousMultiplexing,
{
    rig.send(bad);
    rig.send(&bytes(&packet(good_marker)));
    rig.wait_until(
        &format!("{reason} = {count} and marker {good_marker}"),
        |r| {
            r.rejected(reason) >= count
                && r.last_marker(0) == Some(good_marker)
                && r.last_marker(1) == Some(good_marker)
        },
    );
    assert_eq!(rig.rejected(reason), count, "{reason}");
}

#[test]
fn bad_datagrams_are_counted_under_their_reason_and_skipped_while_good_ones_flow() {
    let mut rig = Rig::<local::Service>::open("bad", json!({ "max_packet_bytes": 16384 }), None);
    let mut marker = 1;
    let mut next = || {
        marker += 1;
        marker
    };
    let good = bytes(&packet(1));
    assert!(
        good.len() < 16384,
        "a frame of both gloves is {} bytes",
        good.len()
    );

    // Not JSON, JSON of another shape, a number JSON cannot hold.
    bad_then_good(&mut rig, b"not json", "malformed_json", 1, next());
    bad_then_good(
        &mut rig,
        b"{\"scene\":{\"actors\":[}]}",
        "malformed_json",
        2,
        next(),
    );
    bad_then_good(
        &mut rig,
        &[0xff, 0xfe, 0x00, 0x7b],
        "malformed_json",
        3,
        next(),
    );
    bad_then_good(
        &mut rig,
        b"{\"version\":3,\"fps\":60}",
        "malformed_json",
        4,
        next(),
    );
    let mut v = packet(1);
    body(&mut v)["leftHand"]["position"]["x"] = json!(12345.5);
    let huge = serde_json::to_string(&v)
        .unwrap()
        .replace("12345.5", "1e400");
    bad_then_good(&mut rig, huge.as_bytes(), "malformed_json", 5, next());

    // Cut short, empty.
    bad_then_good(
        &mut rig,
        &good[..good.len() / 2],
        "truncated_packet",
        1,
        next(),
    );
    bad_then_good(
        &mut rig,
        &good[..good.len() - 1],
        "truncated_packet",
        2,
        next(),
    );
    bad_then_good(&mut rig, b"", "truncated_packet", 3, next());

    // Too large, although valid.
    let mut big = good.clone();
    big.resize(20_000, b' ');
    assert!(serde_json::from_slice::<Value>(&big).is_ok());
    bad_then_good(&mut rig, &big, "oversized_packet", 1, next());
    let mut just = good.clone();
    just.resize(16_385, b' ');
    bad_then_good(&mut rig, &just, "oversized_packet", 2, next());
    let m = next();
    let mut fits = bytes(&packet(m));
    fits.resize(16_384, b' ');
    rig.send(&fits);
    rig.wait_until("a datagram of exactly max_packet_bytes", |r| {
        r.last_marker(0) == Some(m)
    });

    // Gloves: none at all (both sides count), `hasGloves` false although Studio animates the
    // fingers, a glove missing on one side (the other side is still published).
    let mut bare = packet(1);
    body(&mut bare).retain(|k, _| k == "hip" || k == "head");
    bare["scene"]["actors"][0]["meta"] = json!({ "hasBody": true });
    bad_then_good(&mut rig, &bytes(&bare), "missing_glove", 2, next());
    v = packet(1);
    v["scene"]["actors"][0]["meta"]["hasGloves"] = json!(false);
    bad_then_good(&mut rig, &bytes(&v), "missing_glove", 4, next());
    bad_then_good(&mut rig, &bytes(&scene(vec![])), "missing_glove", 6, next());
    let m = next();
    v = packet(m);
    v["scene"]["actors"][0]["meta"]["hasLeftGlove"] = json!(false);
    rig.send(&bytes(&v));
    rig.wait_until("the right hand of a left-less actor", |r| {
        r.last_marker(1) == Some(m) && r.rejected("missing_glove") == 7
    });
    assert_ne!(
        rig.last_marker(0),
        Some(m),
        "the left hand is not published"
    );
    let m = next();
    v = packet(m);
    body(&mut v).retain(|k, _| !k.starts_with("right"));
    v["scene"]["actors"][0]["meta"] = json!({});
    rig.send(&bytes(&v));
    rig.wait_until("the left hand of an actor without right joints", |r| {
        r.last_marker(0) == Some(m) && r.rejected("missing_glove") == 8
    });
    assert_ne!(rig.last_marker(1), Some(m));

    // Joints: one absent on the left, one without rotation on the right.
    let m = next();
    v = packet(m);
    body(&mut v).remove("leftRingDistal");
    rig.send(&bytes(&v));
    rig.wait_until("the right hand beside a left one missing a joint", |r| {
        r.last_marker(1) == Some(m) && r.rejected("missing_joint") == 1
    });
    assert_ne!(rig.last_marker(0), Some(m));
    let m = next();
    v = packet(m);
    body(&mut v)["rightIndexTip"]
        .as_object_mut()
        .unwrap()
        .remove("rotation");
    rig.send(&bytes(&v));
    rig.wait_until("the left hand beside a right one missing a rotation", |r| {
        r.last_marker(0) == Some(m) && r.rejected("missing_joint") == 2
    });
    assert_ne!(rig.last_marker(1), Some(m));

    // Non-finite values: the strings .NET writes, and a value beyond f32.
    v = packet(1);
    body(&mut v)["leftThumbTip"]["position"]["y"] = json!("NaN");
    body(&mut v)["rightMiddleMedial"]["rotation"]["w"] = json!("Infinity");
    bad_then_good(&mut rig, &bytes(&v), "non_finite", 2, next());
    v = packet(1);
    body(&mut v)["leftLittleTip"]["position"]["z"] = json!(1e39);
    body(&mut v)["rightHand"]["rotation"]["x"] = json!("-Infinity");
    bad_then_good(&mut rig, &bytes(&v), "non_finite", 4, next());

    // A quaternion far from unit length.
    let m = next();
    v = packet(m);
    body(&mut v)["rightHand"]["rotation"] = json!({ "x": 0.0, "y": 0.0, "z": 0.0, "w": 2.0 });
    rig.send(&bytes(&v));
    rig.wait_until(
        "the left hand beside a right one with a long quaternion",
        |r| r.last_marker(0) == Some(m) && r.rejected("quaternion_not_unit") == 1,
    );
    assert_ne!(rig.last_marker(1), Some(m));

    // Every count is exact, and the published frames are exactly the good ones, in order.
    let want = [
        ("malformed_json", 5),
        ("truncated_packet", 3),
        ("oversized_packet", 2),
        ("unknown_actor", 0),
        ("missing_glove", 8),
        ("missing_joint", 2),
        ("non_finite", 4),
        ("quaternion_not_unit", 1),
    ];
    for (reason, n) in want {
        assert_eq!(rig.rejected(reason), n, "{reason}");
    }
    let stats = rig.rx.stats();
    assert_eq!(
        stats.reject_count, 8,
        "every reason is in the node's statistics"
    );
    for (r, (reason, n)) in stats.rejects.iter().zip(want) {
        assert_eq!((r.reason.as_str(), r.count), (reason, n));
    }
    assert_eq!(stats.step_errors, 0);
    let left: Vec<u32> = (2..=marker).filter(|m| ![16, 18].contains(m)).collect();
    let right: Vec<u32> = (2..=marker).filter(|m| ![17, 19, 22].contains(m)).collect();
    assert_eq!(rig.markers(0), left);
    assert_eq!(rig.markers(1), right);
    for side in 0..2 {
        let last = *rig.seen(side).last().unwrap();
        assert_converted(&last, side, marker_of(&last), "world");
    }
}

#[test]
fn a_configured_actor_is_read_and_the_others_ignored() {
    let mut rig = Rig::<local::Service>::open("actor", json!({ "actor": "Bob" }), None);
    rig.send(&bytes(&scene(vec![actor("Alice", 3), actor("Bob", 7)])));
    rig.wait_until("Bob's hands", |r| {
        r.last_marker(0).is_some() && r.last_marker(1).is_some()
    });
    assert_eq!((rig.markers(0), rig.markers(1)), (vec![7], vec![7]));
    // Bob absent: counted, nothing published.
    rig.send(&bytes(&scene(vec![actor("Alice", 4)])));
    rig.wait_until("unknown_actor", |r| r.rejected("unknown_actor") == 1);
    // Bob without gloves is not replaced by Alice.
    let mut gloveless = actor("Bob", 5);
    gloveless["meta"]["hasGloves"] = json!(false);
    rig.send(&bytes(&scene(vec![gloveless, actor("Alice", 6)])));
    rig.wait_until("missing_glove", |r| r.rejected("missing_glove") == 2);
    rig.send(&bytes(&scene(vec![actor("Bob", 8), actor("Alice", 9)])));
    rig.wait_until("Bob's next frame", |r| {
        r.last_marker(0) == Some(8) && r.last_marker(1) == Some(8)
    });
    assert_eq!((rig.markers(0), rig.markers(1)), (vec![7, 8], vec![7, 8]));
    assert_eq!(rig.rejected("unknown_actor"), 1);
}

#[test]
fn without_a_configured_actor_the_first_with_gloves_is_read() {
    let mut rig = Rig::<local::Service>::open("first", json!({}), None);
    let mut no_gloves = actor("Suit", 1);
    no_gloves["meta"]["hasGloves"] = json!(false);
    rig.send(&bytes(&scene(vec![
        no_gloves,
        actor("Carol", 5),
        actor("Dave", 6),
    ])));
    rig.wait_until("Carol's hands", |r| {
        r.last_marker(0).is_some() && r.last_marker(1).is_some()
    });
    assert_eq!((rig.markers(0), rig.markers(1)), (vec![5], vec![5]));
    for reason in REASONS {
        assert_eq!(rig.rejected(reason), 0, "{reason}");
    }
}

#[test]
fn a_stream_that_stops_publishes_nothing_and_downstream_deadlines_fire() {
    let mut rig = Rig::<local::Service>::open("stops", json!({}), Some(50 * MS));
    for k in 1..=3 {
        rig.send(&bytes(&packet(k)));
        rig.wait_until("a frame", |r| {
            r.last_marker(0) == Some(k) && r.last_marker(1) == Some(k)
        });
    }
    assert_eq!(rig.probe.operator().stale, [false, false]);
    let misses = |r: &mut Rig<local::Service>| {
        let s = r.probe.stats();
        [s.inputs[0].misses, s.inputs[1].misses]
    };
    let before = misses(&mut rig);
    let seen = (rig.seen(0).len(), rig.seen(1).len());
    // The stream stops: the receiver keeps stepping and publishes nothing, so the consumer's
    // 50 ms input deadlines pass.
    rig.wait_until("both input deadlines to fire", |r| {
        let m = misses(r);
        m[0] > before[0] && m[1] > before[1]
    });
    assert_eq!((rig.seen(0).len(), rig.seen(1).len()), seen);
    assert_eq!(
        rig.probe.operator().stale,
        [true, true],
        "the consumer sees stale inputs"
    );
    assert_eq!(rig.rx.stats().step_errors, 0, "the receiver itself is fine");
    // One miss per outage, not one per step.
    for _ in 0..3 {
        rig.step();
    }
    assert_eq!(misses(&mut rig), [before[0] + 1, before[1] + 1]);
    // The stream resumes and staleness ends.
    rig.send(&bytes(&packet(9)));
    rig.wait_until("the resumed stream", |r| {
        r.last_marker(0) == Some(9) && r.last_marker(1) == Some(9)
    });
    assert_eq!(rig.probe.operator().stale, [false, false]);
}

#[test]
fn the_config_is_checked_where_it_is_written() {
    let check = |c: Value| dexflow_runtime::host::describe::<RokokoReceiver>(&c);
    let d = check(Value::Null).expect("every field has a default");
    let names: Vec<_> = d
        .outputs
        .iter()
        .map(|o| (o.name.as_str(), o.type_name.as_str()))
        .collect();
    assert_eq!(
        names,
        [
            ("left_hand", "dexflow.HandJoints.v1"),
            ("right_hand", "dexflow.HandJoints.v1")
        ]
    );
    assert!(d.inputs.is_empty());
    for (config, field, text) in [
        (
            json!({ "bind": "localhost:14551" }),
            "bind",
            "not a socket address",
        ),
        (json!({ "bind": "0.0.0.0" }), "bind", "ip:port"),
        (json!({ "actor": "" }), "actor", "must not be empty"),
        (
            json!({ "max_packet_bytes": 10 }),
            "max_packet_bytes",
            "1024 to 65535",
        ),
        (
            json!({ "max_packet_bytes": 70000 }),
            "max_packet_bytes",
            "out of range",
        ),
        (json!({ "frame_id": "" }), "frame_id", "1 to 32 bytes"),
        (
            json!({ "port": 14551 }),
            "port",
            "unknown field `port`, expected one of `bind`",
        ),
    ] {
        let e = check(config.clone()).unwrap_err();
        assert_eq!(e.path, [PathSegment::Key(field.into())], "{config}: {e:?}");
        assert!(e.message.contains(text), "{config}: {}", e.message);
    }
    // Registered among the built-ins, with a config schema.
    assert!(dexflow_operators::kinds().contains(&"capture.rokoko_udp"));
    let b = dexflow_operators::Builtins;
    assert!(
        b.describe("capture.rokoko_udp", &json!({ "actor": "A" }))
            .unwrap()
            .is_ok()
    );
    let schema = b.config_schema("capture.rokoko_udp").unwrap().to_string();
    assert!(
        schema.contains("max_packet_bytes") && schema.contains("bind"),
        "{schema}"
    );
}

#[test]
fn the_configured_port_is_bound_a_busy_one_fails_start_and_drop_frees_it() {
    let d = domain("port");
    // A free loopback port: bind an ephemeral one, keep it busy for the first launch.
    let blocker = UdpSocket::bind("127.0.0.1:0").unwrap();
    let addr = blocker.local_addr().unwrap();
    let config = json!({ "bind": addr.to_string() });
    let e = Host::<local::Service, RokokoReceiver>::launch(
        receiver_launch("rokoko-port", config.clone()),
        &d,
    )
    .unwrap_err();
    assert!(e.to_string().contains(&addr.to_string()), "{e}");
    drop(blocker);
    let rx =
        Host::<local::Service, RokokoReceiver>::launch(receiver_launch("rokoko-port", config), &d)
            .unwrap();
    assert_eq!(rx.operator().local_addr(), Some(addr));
    assert!(
        UdpSocket::bind(addr).is_err(),
        "the receiver holds the port"
    );
    // Dropping the node stops the receiver thread and closes the socket.
    drop(rx);
    UdpSocket::bind(addr).expect("the port is free again");
}

macro_rules! both_backends {
    ($($name:ident),* $(,)?) => {
        mod ipc_backend {
            $(#[test] fn $name() { super::$name::<iceoryx2::service::ipc::Service>("ipc"); })*
        }
        mod local_backend {
            $(#[test] fn $name() { super::$name::<iceoryx2::service::local::Service>("local"); })*
        }
    };
}

both_backends!(both_hands_arrive_in_joint_order_and_converted);
