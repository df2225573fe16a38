//! Rokoko Studio's JSON live stream of the Smartgloves, received over UDP.
//!
//! Studio's "custom connection" sends one JSON document per UDP datagram, one datagram per
//! frame (about 60 Hz):
//!
//! ```json
//! { "version": 3, "fps": 60,
//!   "scene": { "timestamp": 12.5,
//!              "actors": [ { "name": "Actor1", "meta": { "hasGloves": true },
//!                            "body": { "leftHand": { "position": { "x": 0.1, "y": 1.2, "z": 0.3 },
//!                                                    "rotation": { "x": 0, "y": 0, "z": 0, "w": 1 } },
//!                                      "leftThumbProximal": { ... }, ... } } ] } }
//! ```
//!
//! [`RokokoReceiver`] (kind `capture.rokoko_udp`) binds a UDP socket in [`Operator::start`] and
//! hands it to a receiver thread, which blocks on `recv`, parses and converts each datagram and
//! leaves the newest complete frame of each hand in a single slot. The periodic step only takes
//! what arrived since the previous step and publishes it on `left_hand` / `right_hand`
//! ([`HandJoints`]): a stream that stops publishes nothing, so the input deadlines of the
//! consumers fire.
//!
//! # Joints
//! Per side the 21 joints are read in the [`HandJoints`] order: `<side>Hand` (the wrist), then
//! `Thumb`, `Index`, `Middle`, `Ring`, `Little`, each `Proximal`, `Medial`, `Distal`, `Tip`
//! (`leftThumbProximal` ... `leftLittleTip`, the same with `right`). Other body joints (`hip`,
//! `head`, ...) and unknown fields are ignored.
//!
//! # Frames
//! Studio sends Unity coordinates: x right, y up, z forward, left-handed, metres. The runtime is
//! right-handed; this operator uses x forward, y left, z up (the robotics convention):
//! `x_r = z_u`, `y_r = -x_u`, `z_r = y_u`, i.e. `p_r = M p_u` with
//!
//! ```text
//!     | 0  0  1 |
//! M = |-1  0  0 |      det M = -1: a change of handedness, a reflection.
//!     | 0  1  0 |
//! ```
//!
//! A rotation matrix `R_u` acting in Unity coordinates is, in runtime coordinates,
//! `R_r = M R_u Mᵀ` (convert to Unity, rotate, convert back). `M` is improper, but `P = -M` is a
//! proper rotation (det `P` = (-1)³ det `M` = 1), and the two signs cancel:
//! `R_r = (-P) R_u (-P)ᵀ = P R_u Pᵀ`. As quaternions that is `q_r = p q_u p*`, which turns the
//! vector part by `P` and keeps the scalar part:
//! `(x, y, z, w)_r = (-z_u, x_u, -y_u, w_u)` (see [`unity_to_runtime_rotation`]). The joint's
//! own axes are relabelled the same way as the world's (its local forward becomes local x), so
//! `R_r (M v) = M (R_u v)` for every vector `v`. Every joint's orientation (x, y, z, w) is sent
//! as Studio gives it, in the converted frame; `frame_id` (config, default `world`) names that
//! frame, the Studio scene frame converted.
//!
//! # Stamps
//! `capture_ns` is the CLOCK_MONOTONIC time ([`dexflow_runtime::clock::now_ns`]) at which the
//! receiver thread got the datagram. Studio's own `scene.timestamp` runs on Studio's clock (another
//! clock, possibly on another machine) and is not used for any stamp.
//!
//! # Rejections
//! Every datagram that cannot be used is counted and skipped; the node keeps running. The
//! receiver thread counts into atomics and each step moves the counts to [`Ctx::reject`], so they
//! appear in `dexflow top` under these reasons:
//!
//! | reason                | counted per | when                                                         |
//! |-----------------------|-------------|--------------------------------------------------------------|
//! | `malformed_json`      | datagram    | not JSON, not the Studio shape, or a number JSON cannot hold (`1e400`) |
//! | `truncated_packet`    | datagram    | the JSON ends early (a datagram cut short)                   |
//! | `oversized_packet`    | datagram    | larger than `max_packet_bytes` (not parsed)                  |
//! | `unknown_actor`       | datagram    | the configured `actor` is not in the scene                   |
//! | `missing_glove`       | hand        | no actor with gloves, `hasGloves` / `hasLeftGlove` / `hasRightGlove` false, or no joint of that hand |
//! | `missing_joint`       | hand        | some of the 21 joints, or a joint's position or rotation, absent |
//! | `non_finite`          | hand        | NaN or infinity (`"NaN"`, `"Infinity"`, a value beyond f32)  |
//! | `quaternion_not_unit` | hand        | a rotation far from unit length ([`validate::QUATERNION_TOLERANCE`]) |
//!
//! A hand that is rejected does not stop the other hand of the same datagram from being
//! published. When `hasGloves` is false Studio still animates the fingers of the body model; that
//! data does not come from a glove, so it is rejected as `missing_glove` rather than published.
//!
//! # Example
//! ```
//! use dexflow_operators::sources::rokoko::RokokoReceiver;
//! let d = dexflow_runtime::host::describe::<RokokoReceiver>(
//!     &serde_json::json!({ "bind": "127.0.0.1:14551", "actor": "Actor1" }),
//! )
//! .unwrap();
//! let outputs: Vec<_> = d.outputs.iter().map(|o| o.name.as_str()).collect();
//! assert_eq!(outputs, ["left_hand", "right_hand"]);
//! assert!(dexflow_runtime::host::describe::<RokokoReceiver>(
//!     &serde_json::json!({ "bind": "localhost" })
//! )
//! .is_err());
//! ```

use std::borrow::Cow;
use std::net::{SocketAddr, UdpSocket};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, PoisonError, TryLockError};
use std::thread::JoinHandle;
use std::time::Duration;

use dexflow_runtime::operator::*;
use dexflow_schemas::{FrameName, HAND_JOINTS, HandJoints, Message};
use schemars::JsonSchema;
use serde::Deserialize;
use serde::de::{self, Deserializer, IgnoredAny, MapAccess, Visitor};

use crate::validate;

/// The largest UDP payload of a datagram.
pub const MAX_UDP_PAYLOAD: usize = 65_535;
/// The smallest `max_packet_bytes` accepted: a frame of both gloves alone is several KiB.
pub const MIN_PACKET_BYTES: usize = 1024;
/// How often the receiver thread looks up from a blocking `recv` to check for shutdown.
const RECV_POLL: Duration = Duration::from_millis(100);

/// Config of [`RokokoReceiver`].
#[derive(Debug, Clone, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct RokokoReceiverConfig {
    /// UDP socket address to listen on, `ip:port` (Studio's custom connection sends to it;
    /// DexCap used port 14551). `127.0.0.1:<port>` only accepts a Studio on the same machine.
    #[serde(default = "default_bind")]
    pub bind: String,
    /// Name of the Studio actor whose gloves to read; absent: the first actor with gloves.
    #[serde(default)]
    pub actor: Option<String>,
    /// Datagrams larger than this are counted as `oversized_packet` and skipped.
    #[serde(default = "default_max_packet_bytes")]
    pub max_packet_bytes: usize,
    /// Frame the hands are published in: the Studio scene frame converted to the runtime's
    /// right-handed x forward, y left, z up.
    #[serde(default = "default_frame_id")]
    pub frame_id: String,
}

fn default_bind() -> String {
    "0.0.0.0:14551".into()
}
fn default_max_packet_bytes() -> usize {
    65_507
}
fn default_frame_id() -> String {
    "world".into()
}

impl Default for RokokoReceiverConfig {
    fn default() -> Self {
        Self {
            bind: default_bind(),
            actor: None,
            max_packet_bytes: default_max_packet_bytes(),
            frame_id: default_frame_id(),
        }
    }
}

/// Converts a position from Unity's frame (x right, y up, z forward, left-handed) to the
/// runtime's (x forward, y left, z up, right-handed): `(z, -x, y)`.
///
/// ```
/// use dexflow_operators::sources::rokoko::unity_to_runtime_position;
/// // One metre forward, half a metre to the right, at 1.5 m height.
/// assert_eq!(unity_to_runtime_position([0.5, 1.5, 1.0]), [1.0, -0.5, 1.5]);
/// ```
pub fn unity_to_runtime_position(p: [f64; 3]) -> [f64; 3] {
    [p[2], -p[0], p[1]]
}

/// Converts a rotation quaternion (x, y, z, w) from Unity's frame to the runtime's, as the module
/// documentation derives: `(-z, x, -y, w)`, the conjugation by the proper rotation `-M`.
///
/// ```
/// use dexflow_operators::sources::rokoko::unity_to_runtime_rotation;
/// // +90° about Unity's up turns forward to the right (Unity is left-handed); in the runtime's
/// // right-handed frame, turning right is -90° about up.
/// let s = std::f64::consts::FRAC_1_SQRT_2;
/// assert_eq!(unity_to_runtime_rotation([0.0, s, 0.0, s]), [-0.0, 0.0, -s, s]);
/// ```
pub fn unity_to_runtime_rotation(q: [f64; 4]) -> [f64; 4] {
    [-q[2], q[0], -q[1], q[3]]
}

/// Why a datagram, or one hand of it, was not published.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Reject {
    MalformedJson,
    TruncatedPacket,
    OversizedPacket,
    UnknownActor,
    MissingGlove,
    MissingJoint,
    NonFinite,
    QuaternionNotUnit,
}

/// The reject reason names, in [`Reject`] order (`dexflow top` shows the first eight of a node).
const REJECT_NAMES: [&str; 8] = [
    "malformed_json",
    "truncated_packet",
    "oversized_packet",
    "unknown_actor",
    "missing_glove",
    "missing_joint",
    "non_finite",
    "quaternion_not_unit",
];

/// What the receiver thread and the step share.
#[derive(Debug, Default)]
struct Shared {
    /// The newest accepted frame per side not yet published (left, right).
    slots: [Mutex<Option<HandJoints>>; 2],
    /// Rejections not yet moved to the host's counters, in [`Reject`] order.
    rejects: [AtomicU64; 8],
    /// Receive errors other than timeouts (reported by housekeeping).
    socket_errors: AtomicU64,
    /// Asks the receiver thread to end.
    stop: AtomicBool,
}

impl Shared {
    fn count(&self, r: Reject) {
        self.rejects[r as usize].fetch_add(1, Ordering::Relaxed);
    }
}

/// Receives Rokoko Studio's JSON live stream (one JSON frame per UDP datagram) and publishes the
/// 21 joints of each glove as [`HandJoints`] on `left_hand` and `right_hand`, converted from
/// Unity's left-handed Y-up frame to the runtime's right-handed Z-up frame. See the
/// [module documentation](self) for the format, the conversion, the stamps and the rejections.
///
/// Run it periodically (`rate_hz` at or above Studio's frame rate, e.g. 60): each step publishes a
/// hand only if a new frame of it arrived since the previous step.
///
/// ```
/// use dexflow_operators::sources::rokoko::RokokoReceiver;
/// use dexflow_runtime::operator::Operator;
/// assert_eq!(RokokoReceiver::KIND, "capture.rokoko_udp");
/// ```
#[derive(Debug)]
pub struct RokokoReceiver {
    bind: SocketAddr,
    max_packet_bytes: usize,
    decoder: Arc<Decoder>,
    outputs: [Output<HandJoints>; 2],
    reasons: [RejectReason; 8],
    shared: Arc<Shared>,
    thread: Option<JoinHandle<()>>,
    local_addr: Option<SocketAddr>,
    reported_socket_errors: u64,
}

impl RokokoReceiver {
    /// The address the socket is bound to, once started (with port 0 in `bind`, the port the
    /// system chose).
    pub fn local_addr(&self) -> Option<SocketAddr> {
        self.local_addr
    }
}

impl Operator for RokokoReceiver {
    const KIND: &'static str = "capture.rokoko_udp";
    type Config = RokokoReceiverConfig;
    type State = ();

    fn new(c: RokokoReceiverConfig, ports: &mut PortDecl) -> Result<Self, InitError> {
        let bind: SocketAddr = c.bind.parse().map_err(|_| {
            InitError::config(
                "bind",
                format!(
                    "`{}` is not a socket address; expected `ip:port`, e.g. `0.0.0.0:14551` or \
                     `127.0.0.1:14551`",
                    c.bind
                ),
            )
        })?;
        if c.actor.as_deref() == Some("") {
            return Err(InitError::config(
                "actor",
                "must not be empty; leave it out to take the first actor with gloves",
            ));
        }
        if !(MIN_PACKET_BYTES..=MAX_UDP_PAYLOAD).contains(&c.max_packet_bytes) {
            return Err(InitError::config(
                "max_packet_bytes",
                format!(
                    "{} is out of range; expected {MIN_PACKET_BYTES} to {MAX_UDP_PAYLOAD} (a UDP \
                     payload)",
                    c.max_packet_bytes
                ),
            ));
        }
        if c.frame_id.is_empty() || c.frame_id.len() > 32 {
            return Err(InitError::config(
                "frame_id",
                "expected a name of 1 to 32 bytes",
            ));
        }
        let outputs = [ports.output("left_hand"), ports.output("right_hand")];
        let reasons = REJECT_NAMES.map(|n| ports.reject_reason(n));
        Ok(Self {
            bind,
            max_packet_bytes: c.max_packet_bytes,
            decoder: Arc::new(Decoder {
                actor: c.actor,
                frame_id: FrameName::new(&c.frame_id),
            }),
            outputs,
            reasons,
            shared: Arc::default(),
            thread: None,
            local_addr: None,
            reported_socket_errors: 0,
        })
    }

    fn start(&mut self) -> Result<(), InitError> {
        if self.thread.is_some() {
            return Ok(());
        }
        let socket = UdpSocket::bind(self.bind).map_err(|e| {
            InitError::Other(format!(
                "cannot bind the Rokoko UDP socket to {}: {e}",
                self.bind
            ))
        })?;
        socket.set_read_timeout(Some(RECV_POLL)).map_err(|e| {
            InitError::Other(format!("cannot set a read timeout on {}: {e}", self.bind))
        })?;
        self.local_addr = socket.local_addr().ok();
        let shared = Arc::clone(&self.shared);
        let decoder = Arc::clone(&self.decoder);
        let max = self.max_packet_bytes;
        let thread = std::thread::Builder::new()
            .name("rokoko-udp".into())
            .spawn(move || receive_loop(&socket, &decoder, max, &shared))
            .map_err(|e| InitError::Other(format!("cannot start the Rokoko receiver: {e}")))?;
        self.thread = Some(thread);
        Ok(())
    }

    fn step(&mut self, ctx: &mut Ctx<'_>) -> Result<Step, StepError> {
        let mut result = Ok(Step::Continue);
        for (slot, out) in self.shared.slots.iter().zip(&self.outputs) {
            // Never wait for the receiver thread: if it is writing the slot right now, the frame
            // stays there and goes out on the next step.
            let frame = match slot.try_lock() {
                Ok(mut held) => held.take(),
                Err(TryLockError::Poisoned(p)) => p.into_inner().take(),
                Err(TryLockError::WouldBlock) => None,
            };
            if let Some(frame) = frame
                && let Err(e) = ctx.send(out, &frame)
                && result.is_ok()
            {
                result = Err(e);
            }
        }
        // After the slots: a rejection counted before a published frame is seen with it.
        for (count, &reason) in self.shared.rejects.iter().zip(&self.reasons) {
            for _ in 0..count.swap(0, Ordering::Relaxed) {
                ctx.reject(reason);
            }
        }
        if self.thread.as_ref().is_some_and(|t| t.is_finished()) && result.is_ok() {
            return Err(StepError::Fault("the Rokoko receiver thread has stopped"));
        }
        result
    }

    fn housekeeping(&mut self) {
        let errors = self.shared.socket_errors.load(Ordering::Relaxed);
        if errors != self.reported_socket_errors {
            eprintln!(
                "{}: {} UDP receive error(s) on {} so far",
                Self::KIND,
                errors,
                self.bind
            );
            self.reported_socket_errors = errors;
        }
    }
}

impl Drop for RokokoReceiver {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::Release);
        if let Some(t) = self.thread.take() {
            // The thread looks at `stop` at least every `RECV_POLL`.
            let _ = t.join();
        }
    }
}

/// The receiver thread: blocks on the socket, decodes, fills the slots.
fn receive_loop(socket: &UdpSocket, decoder: &Decoder, max: usize, shared: &Shared) {
    // One byte more than accepted: a datagram that fills the buffer was larger than `max`
    // (the kernel cuts what does not fit).
    let mut buf = vec![0u8; max + 1];
    while !shared.stop.load(Ordering::Acquire) {
        match socket.recv(&mut buf) {
            Ok(n) => {
                let received_ns = dexflow_runtime::clock::now_ns();
                if n > max {
                    shared.count(Reject::OversizedPacket);
                } else {
                    decoder.handle(&buf[..n], received_ns, shared);
                }
            }
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock
                        | std::io::ErrorKind::TimedOut
                        | std::io::ErrorKind::Interrupted
                ) => {}
            Err(_) => {
                shared.socket_errors.fetch_add(1, Ordering::Relaxed);
                // Do not spin on a socket that keeps failing.
                std::thread::sleep(Duration::from_millis(10));
            }
        }
    }
}

/// Turns a datagram into hand frames.
#[derive(Debug)]
struct Decoder {
    actor: Option<String>,
    frame_id: FrameName,
}

impl Decoder {
    fn handle(&self, bytes: &[u8], received_ns: u64, shared: &Shared) {
        let packet: Packet<'_> = match serde_json::from_slice(bytes) {
            Ok(p) => p,
            Err(e) if e.is_eof() => return shared.count(Reject::TruncatedPacket),
            Err(_) => return shared.count(Reject::MalformedJson),
        };
        let actors = &packet.scene.actors;
        let actor = match &self.actor {
            Some(name) => match actors.iter().find(|a| a.name == name.as_str()) {
                Some(a) => a,
                None => return shared.count(Reject::UnknownActor),
            },
            None => match actors.iter().find(|a| a.has_gloves()) {
                Some(a) => a,
                None => {
                    shared.count(Reject::MissingGlove);
                    return shared.count(Reject::MissingGlove);
                }
            },
        };
        for (side, slot) in shared.slots.iter().enumerate() {
            match self.hand(actor, side, received_ns) {
                Ok(frame) => {
                    *slot.lock().unwrap_or_else(PoisonError::into_inner) = Some(frame);
                }
                Err(r) => shared.count(r),
            }
        }
    }

    fn hand(&self, actor: &Actor<'_>, side: usize, received_ns: u64) -> Result<HandJoints, Reject> {
        if !actor.has_glove(side) {
            return Err(Reject::MissingGlove);
        }
        let mut h = HandJoints::zeroed();
        h.header.capture_ns = received_ns;
        h.frame_id = self.frame_id;
        h.side = side as u32;
        for (j, joint) in actor.body.joints[side].iter().enumerate() {
            let Some(Joint {
                position: Some(p),
                rotation: Some(q),
            }) = joint
            else {
                return Err(Reject::MissingJoint);
            };
            let p = unity_to_runtime_position([p.x.0, p.y.0, p.z.0]);
            let q = unity_to_runtime_rotation([q.x.0, q.y.0, q.z.0, q.w.0]);
            // Values beyond f32 become infinite here and are rejected as non-finite below.
            h.positions[j] = p.map(|v| v as f32);
            h.orientations[j] = q.map(|v| v as f32);
        }
        validate::hand(&h).map_err(|f| match f {
            validate::Fault::QuaternionNotUnit => Reject::QuaternionNotUnit,
            // `side` is set above, so the only other fault `hand` reports is a non-finite value.
            _ => Reject::NonFinite,
        })
    }
}

/// The joint names after the `left` / `right` prefix, in [`HandJoints`] order.
const JOINT_SUFFIXES: [&str; HAND_JOINTS] = [
    "Hand",
    "ThumbProximal",
    "ThumbMedial",
    "ThumbDistal",
    "ThumbTip",
    "IndexProximal",
    "IndexMedial",
    "IndexDistal",
    "IndexTip",
    "MiddleProximal",
    "MiddleMedial",
    "MiddleDistal",
    "MiddleTip",
    "RingProximal",
    "RingMedial",
    "RingDistal",
    "RingTip",
    "LittleProximal",
    "LittleMedial",
    "LittleDistal",
    "LittleTip",
];
const SIDE_PREFIXES: [&str; 2] = ["left", "right"];

/// `(side, joint)` of a body key, `None` for joints that are not of a hand.
fn hand_joint_index(key: &str) -> Option<(usize, usize)> {
    SIDE_PREFIXES.iter().enumerate().find_map(|(side, prefix)| {
        let rest = key.strip_prefix(prefix)?;
        JOINT_SUFFIXES
            .iter()
            .position(|s| *s == rest)
            .map(|j| (side, j))
    })
}

// The wire format. Unknown fields are ignored: Studio sends much more than the gloves (body,
// face, props), and newer versions add fields.

#[derive(Deserialize)]
struct Packet<'a> {
    #[serde(borrow)]
    scene: Scene<'a>,
}

#[derive(Deserialize)]
struct Scene<'a> {
    #[serde(borrow, default)]
    actors: Vec<Actor<'a>>,
}

#[derive(Deserialize)]
struct Actor<'a> {
    #[serde(borrow)]
    name: Cow<'a, str>,
    #[serde(default)]
    meta: Meta,
    #[serde(default)]
    body: HandBody,
}

impl Actor<'_> {
    /// Whether the actor has a glove on this side: not denied by `meta`, and with joints.
    fn has_glove(&self, side: usize) -> bool {
        let flag = [self.meta.has_left_glove, self.meta.has_right_glove][side];
        self.meta.has_gloves != Some(false)
            && flag != Some(false)
            && self.body.joints[side].iter().any(Option::is_some)
    }
    fn has_gloves(&self) -> bool {
        self.has_glove(0) || self.has_glove(1)
    }
}

#[derive(Deserialize, Default)]
struct Meta {
    #[serde(rename = "hasGloves", default)]
    has_gloves: Option<bool>,
    #[serde(rename = "hasLeftGlove", default)]
    has_left_glove: Option<bool>,
    #[serde(rename = "hasRightGlove", default)]
    has_right_glove: Option<bool>,
}

/// The hand joints of `body`, by side and [`HandJoints`] index; every other joint is skipped
/// unparsed.
#[derive(Default)]
struct HandBody {
    joints: [[Option<Joint>; HAND_JOINTS]; 2],
}

impl<'de> Deserialize<'de> for HandBody {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct BodyVisitor;
        impl<'de> Visitor<'de> for BodyVisitor {
            type Value = HandBody;
            fn expecting(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
                f.write_str("a map of joint names to joints")
            }
            fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<HandBody, A::Error> {
                let mut body = HandBody::default();
                while let Some(JointKey(key)) = map.next_key()? {
                    match key {
                        Some((side, j)) => body.joints[side][j] = Some(map.next_value()?),
                        None => {
                            map.next_value::<IgnoredAny>()?;
                        }
                    }
                }
                Ok(body)
            }
        }
        d.deserialize_map(BodyVisitor)
    }
}

/// A body key, resolved to a hand joint without allocating.
struct JointKey(Option<(usize, usize)>);

impl<'de> Deserialize<'de> for JointKey {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct KeyVisitor;
        impl Visitor<'_> for KeyVisitor {
            type Value = JointKey;
            fn expecting(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
                f.write_str("a joint name")
            }
            fn visit_str<E: de::Error>(self, v: &str) -> Result<JointKey, E> {
                Ok(JointKey(hand_joint_index(v)))
            }
        }
        d.deserialize_str(KeyVisitor)
    }
}

#[derive(Deserialize)]
struct Joint {
    #[serde(default)]
    position: Option<Vec3>,
    #[serde(default)]
    rotation: Option<Quat>,
}

#[derive(Deserialize)]
struct Vec3 {
    x: Num,
    y: Num,
    z: Num,
}

#[derive(Deserialize)]
struct Quat {
    x: Num,
    y: Num,
    z: Num,
    w: Num,
}

/// A number, or one of the strings .NET serialisers write for non-finite values (`"NaN"`,
/// `"Infinity"`, `"-Infinity"`), so that those are rejected as `non_finite` rather than as
/// malformed JSON.
struct Num(f64);

impl<'de> Deserialize<'de> for Num {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct NumVisitor;
        impl Visitor<'_> for NumVisitor {
            type Value = Num;
            fn expecting(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
                f.write_str("a number")
            }
            fn visit_f64<E: de::Error>(self, v: f64) -> Result<Num, E> {
                Ok(Num(v))
            }
            fn visit_i64<E: de::Error>(self, v: i64) -> Result<Num, E> {
                Ok(Num(v as f64))
            }
            fn visit_u64<E: de::Error>(self, v: u64) -> Result<Num, E> {
                Ok(Num(v as f64))
            }
            fn visit_str<E: de::Error>(self, v: &str) -> Result<Num, E> {
                match v {
                    "NaN" | "nan" => Ok(Num(f64::NAN)),
                    "Infinity" | "inf" | "+Infinity" => Ok(Num(f64::INFINITY)),
                    "-Infinity" | "-inf" => Ok(Num(f64::NEG_INFINITY)),
                    _ => Err(E::invalid_value(de::Unexpected::Str(v), &self)),
                }
            }
        }
        d.deserialize_any(NumVisitor)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hand_joint_keys_resolve_in_hand_joints_order() {
        assert_eq!(hand_joint_index("leftHand"), Some((0, 0)));
        assert_eq!(hand_joint_index("leftThumbProximal"), Some((0, 1)));
        assert_eq!(hand_joint_index("rightIndexTip"), Some((1, 8)));
        assert_eq!(hand_joint_index("rightLittleTip"), Some((1, 20)));
        assert_eq!(hand_joint_index("hip"), None);
        assert_eq!(hand_joint_index("leftUpperArm"), None);
        assert_eq!(hand_joint_index("left"), None);
    }
}
