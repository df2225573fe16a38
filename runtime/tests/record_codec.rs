//! The MCAP codec (`dexflow_runtime::record::codec`): exact round trips of every kind, the Foxglove
//! view of each message decoded independently with Foxglove's prost types, the schemas checked
//! against the prost structs, bad input, and an MCAP file read back by the mcap crate and by the
//! independent Python decoder (`tools/python/decode_mcap.py`, needs `bash tools/setup.sh`).

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::process::Command;

use dexflow_runtime::record::codec::{self, DecodeError, Decoder, Encoded, Kind, Role, Sample};
use dexflow_runtime::record::proto;
use dexflow_schemas::*;
use foxglove::messages as fx;
use prost::Message as _;
use prost_types::field_descriptor_proto::{Label, Type};
use prost_types::{DescriptorProto, EnumDescriptorProto, FileDescriptorSet};

// ---------------------------------------------------------------------------------------------
// A small seeded PRNG and random samples.

/// splitmix64: seeded, reproducible, no dependencies.
struct Rng {
    state: u64,
    /// Every float it makes is -0.0 (see `negative_zero_round_trips_as_equal`).
    negative_zero: bool,
}

impl Rng {
    fn new(seed: u64) -> Self {
        Self {
            state: seed,
            negative_zero: false,
        }
    }

    fn next(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in `0..n`.
    fn below(&mut self, n: u64) -> u64 {
        self.next() % n
    }

    fn u32(&mut self) -> u32 {
        match self.below(6) {
            0 => 0,
            1 => u32::MAX,
            2 => self.below(100) as u32,
            _ => self.next() as u32,
        }
    }

    fn u64(&mut self) -> u64 {
        match self.below(7) {
            0 => 0,
            1 => u64::MAX,
            2 => u64::MAX - self.below(1000),
            3 => 1_700_000_000_000_000_000 + self.below(1 << 50),
            4 => self.next() >> self.below(64),
            _ => self.next(),
        }
    }

    fn i64(&mut self) -> i64 {
        match self.below(7) {
            0 => 0,
            1 => i64::MIN,
            2 => i64::MAX,
            3 => -(self.below(1_000_000_000) as i64),
            4 => self.below(1_000_000_000) as i64,
            _ => self.next() as i64,
        }
    }

    /// Any finite value: zero, extremes, subnormals, random bit patterns, random magnitudes.
    fn f64(&mut self) -> f64 {
        if self.negative_zero {
            return -0.0;
        }
        let v = match self.below(10) {
            0 => 0.0,
            1 => {
                const SPECIAL: [f64; 8] = [
                    f64::MAX,
                    f64::MIN,
                    f64::MIN_POSITIVE,
                    f64::EPSILON,
                    5e-324,
                    -5e-324,
                    1.0,
                    -1.0,
                ];
                SPECIAL[self.below(8) as usize]
            }
            2 | 3 => loop {
                let v = f64::from_bits(self.next());
                if v.is_finite() {
                    break v;
                }
            },
            _ => {
                let unit = (self.next() >> 11) as f64 / (1u64 << 53) as f64;
                (unit * 2.0 - 1.0) * 10f64.powi(self.below(13) as i32 - 6)
            }
        };
        // -0.0 == 0.0, so it is no different for `==`; it has a test of its own.
        if v == 0.0 { 0.0 } else { v }
    }

    fn f32(&mut self) -> f32 {
        if self.negative_zero {
            return -0.0;
        }
        let v = match self.below(10) {
            0 => 0.0,
            1 => {
                const SPECIAL: [f32; 6] =
                    [f32::MAX, f32::MIN, f32::MIN_POSITIVE, 1e-45, -1e-45, 1.0];
                SPECIAL[self.below(6) as usize]
            }
            2 | 3 => loop {
                let v = f32::from_bits(self.next() as u32);
                if v.is_finite() {
                    break v;
                }
            },
            _ => {
                let unit = (self.next() >> 40) as f32 / (1u32 << 24) as f32;
                (unit * 2.0 - 1.0) * 10f32.powi(self.below(9) as i32 - 4)
            }
        };
        if v == 0.0 { 0.0 } else { v }
    }

    fn bytes(&mut self, n: usize) -> Vec<u8> {
        (0..n).map(|_| self.next() as u8).collect()
    }

    /// Printable ASCII, 0 to 31 characters.
    fn name(&mut self) -> FrameName {
        let n = self.below(32);
        let s: String = (0..n)
            .map(|_| char::from(b' ' + self.below(95) as u8))
            .collect();
        let name = FrameName::new(&s);
        assert_eq!(name.as_str(), s);
        name
    }

    fn header(&mut self) -> Header {
        Header {
            seq: self.u64(),
            capture_ns: self.u64(),
            origin_ns: self.u64(),
            publish_ns: self.u64(),
        }
    }

    fn array<const N: usize, T>(&mut self, mut f: impl FnMut(&mut Self) -> T) -> [T; N] {
        std::array::from_fn(|_| f(self))
    }
}

fn random_pose(r: &mut Rng) -> Sample {
    Sample::Pose(Pose {
        header: r.header(),
        frame_id: r.name(),
        child_frame_id: r.name(),
        position: r.array(Rng::f64),
        orientation: r.array(Rng::f64),
    })
}

fn random_hand(r: &mut Rng) -> Sample {
    Sample::HandJoints(Box::new(HandJoints {
        header: r.header(),
        frame_id: r.name(),
        side: r.u32(),
        reserved: r.u32(),
        positions: r.array(|r| r.array(Rng::f32)),
        orientations: r.array(|r| r.array(Rng::f32)),
    }))
}

/// Image sizes: the brief's, degenerate ones, and random small ones.
fn image_size(r: &mut Rng) -> (u32, u32) {
    const SIZES: [(u32, u32); 6] = [(7, 5), (64, 36), (1, 1), (0, 0), (3, 0), (17, 3)];
    match r.below(8) {
        i @ 0..6 => SIZES[i as usize],
        _ => (1 + r.below(40) as u32, 1 + r.below(40) as u32),
    }
}

fn random_rgbd(r: &mut Rng, depth: bool) -> Sample {
    let (width, height) = image_size(r);
    let has_depth = match (depth, r.below(4)) {
        (true, _) => 1,
        (false, 0) => loop {
            // Any value but 1 means "no depth".
            let v = r.u32();
            if v != 1 {
                break v;
            }
        },
        (false, _) => 0,
    };
    let h = RgbdHeader {
        header: r.header(),
        frame_id: r.name(),
        width,
        height,
        color_encoding: r.u32(),
        depth_encoding: r.u32(),
        has_depth,
        reserved: r.u32(),
        depth_capture_ns: r.u64(),
        depth_scale_m: r.f64(),
        intrinsics: Intrinsics {
            fx: r.f64(),
            fy: r.f64(),
            cx: r.f64(),
            cy: r.f64(),
        },
    };
    let bytes = r.bytes(h.color_len() + h.depth_len());
    Sample::Rgbd(h, bytes)
}

fn random_cloud(r: &mut Rng) -> Sample {
    let n = r.below(301) as usize;
    let points: Vec<ColoredPoint> = (0..n)
        .map(|_| ColoredPoint {
            xyz: r.array(Rng::f32),
            rgb: r.array(Rng::f32),
        })
        .collect();
    let count = if r.below(2) == 0 { n as u32 } else { r.u32() };
    Sample::PointCloud(
        PointCloudHeader {
            header: r.header(),
            frame_id: r.name(),
            count,
            reserved: r.u32(),
        },
        points,
    )
}

fn random_robot_state(r: &mut Rng) -> Sample {
    let arm = |r: &mut Rng| ArmState {
        joints: r.array(Rng::f64),
        joint_velocities: r.array(Rng::f64),
        ee_position: r.array(Rng::f64),
        ee_orientation: r.array(Rng::f64),
    };
    Sample::RobotState(Box::new(RobotState {
        header: r.header(),
        arms: r.array(arm),
        hands: r.array(|r| r.array(Rng::f64)),
    }))
}

fn random_robot_command(r: &mut Rng) -> Sample {
    let arm = |r: &mut Rng| ArmTarget {
        ee_position: r.array(Rng::f64),
        ee_orientation: r.array(Rng::f64),
        joints: r.array(Rng::f64),
        use_joints: r.u32(),
        reserved: r.u32(),
    };
    Sample::RobotCommand(Box::new(RobotCommand {
        header: r.header(),
        mode: r.u32(),
        reserved: r.u32(),
        arms: r.array(arm),
        hands: r.array(|r| r.array(Rng::f64)),
    }))
}

fn random_action_chunk(r: &mut Rng) -> Sample {
    let mut a = Box::new(zeroed::<ActionChunk>());
    a.header = r.header();
    a.horizon = r.u32();
    a.execute = r.u32();
    a.observation_ns = r.array(Rng::u64);
    // Every row, used or not.
    a.actions = r.array(|r| r.array(Rng::f32));
    Sample::ActionChunk(a)
}

fn random_stream_skew(r: &mut Rng) -> Sample {
    Sample::StreamSkew(Box::new(StreamSkew {
        header: r.header(),
        count: r.u32(),
        missing: r.u32(),
        spread_ns: r.i64(),
        names: r.array(Rng::name),
        offset_ns: r.array(Rng::i64),
    }))
}

fn random_correction_event(r: &mut Rng) -> Sample {
    use correction_kind::{END, MARK, START};
    use correction_target::{LEFT_ARM, LEFT_HAND, RIGHT_ARM, RIGHT_HAND};
    // The documented kinds and target bits mostly; any u32 goes through the codec unchanged too.
    let kind = match r.below(4) {
        i @ 0..3 => [START, END, MARK][i as usize],
        _ => r.u32(),
    };
    let targets = match r.below(3) {
        0 => r.u32(),
        _ => [LEFT_ARM, RIGHT_ARM, LEFT_HAND, RIGHT_HAND]
            .into_iter()
            .filter(|_| r.below(2) == 0)
            .fold(0, |a, b| a | b),
    };
    Sample::CorrectionEvent(CorrectionEvent {
        header: r.header(),
        kind,
        targets,
        source: r.name(),
        note: r.name(),
    })
}

/// Flag words: the documented bits mostly; any u32 goes through the codec unchanged too.
fn random_flags(r: &mut Rng, bits: &[u32]) -> u32 {
    match r.below(3) {
        0 => r.u32(),
        _ => bits
            .iter()
            .filter(|_| r.below(2) == 0)
            .fold(0, |a, b| a | b),
    }
}

fn random_retarget_status(r: &mut Rng) -> Sample {
    use retarget_arm_flags as arm;
    use retarget_hand_flags as hand;
    let hand_bits = [
        hand::INVALID_TARGET,
        hand::UNREACHED,
        hand::SOLVER_FAILED,
        hand::COLLISION,
    ];
    let arm_bits = [arm::UNREACHABLE, arm::SINGULAR, arm::INVALID_TARGET];
    // Finite floats only (NaN != NaN under `==`): NaN has `retarget_status_nan_round_trips_bit_exactly`.
    Sample::RetargetStatus(RetargetStatus {
        header: r.header(),
        fingertip_error_mm: r.array(|r| r.array(Rng::f32)),
        arm_position_error_mm: r.array(Rng::f32),
        arm_orientation_error_deg: r.array(Rng::f32),
        hand_flags: r.array(|r| random_flags(r, &hand_bits)),
        arm_flags: r.array(|r| random_flags(r, &arm_bits)),
        hand_iterations: r.array(Rng::u32),
        arm_iterations: r.array(Rng::u32),
        solve_us: r.u32(),
        reserved: r.u32(),
    })
}

fn random_sample(kind: Kind, r: &mut Rng) -> Sample {
    let s = match kind {
        Kind::Pose => random_pose(r),
        Kind::HandJoints => random_hand(r),
        Kind::Rgbd => {
            let depth = r.below(2) == 0;
            random_rgbd(r, depth)
        }
        Kind::PointCloud => random_cloud(r),
        Kind::RobotState => random_robot_state(r),
        Kind::RobotCommand => random_robot_command(r),
        Kind::ActionChunk => random_action_chunk(r),
        Kind::StreamSkew => random_stream_skew(r),
        Kind::CorrectionEvent => random_correction_event(r),
        Kind::RetargetStatus => random_retarget_status(r),
    };
    assert_eq!(s.kind(), kind);
    s
}

fn seed_of(kind: Kind) -> u64 {
    Kind::ALL.iter().position(|&k| k == kind).unwrap() as u64 + 1
}

fn encode(sample: &Sample) -> Vec<Encoded> {
    let mut out = Vec::new();
    codec::encode(sample, &mut out);
    out
}

fn has_depth(sample: &Sample) -> bool {
    matches!(sample, Sample::Rgbd(h, _) if h.has_depth == 1)
}

/// Feeds messages to a fresh decoder; returns the samples that came out.
fn decode<'a>(kind: Kind, msgs: impl IntoIterator<Item = &'a Encoded>) -> (Vec<Sample>, Decoder) {
    let mut d = Decoder::new(kind);
    let mut got = Vec::new();
    for e in msgs {
        match d.push(e.role, &e.data) {
            Ok(Some(s)) => got.push(s),
            Ok(None) => {}
            Err(err) => panic!("{kind:?}: the {:?} message does not decode: {err}", e.role),
        }
    }
    (got, d)
}

// ---------------------------------------------------------------------------------------------
// Round trips.

/// The roles, in order, that `encode` emits for a sample.
fn expected_roles(sample: &Sample) -> Vec<Role> {
    match sample {
        Sample::Pose(_) => vec![Role::Main, Role::Tf],
        Sample::Rgbd(..) if has_depth(sample) => vec![Role::Color, Role::Depth, Role::Calibration],
        Sample::Rgbd(..) => vec![Role::Color, Role::Calibration],
        _ => vec![Role::Main],
    }
}

fn check_encoded(sample: &Sample, out: &[Encoded]) {
    let roles: Vec<Role> = out.iter().map(|e| e.role).collect();
    assert_eq!(roles, expected_roles(sample), "{:?}", sample.kind());
    let channel_roles: Vec<Role> = sample
        .kind()
        .channels("/t")
        .iter()
        .map(|c| c.role)
        .collect();
    let h = sample.header();
    for e in out {
        assert!(
            channel_roles.contains(&e.role),
            "{:?} has no {:?} channel",
            sample.kind(),
            e.role
        );
        let log_time = match (sample, e.role) {
            (Sample::Rgbd(r, _), Role::Depth) => r.depth_capture_ns,
            _ => h.capture_ns,
        };
        assert_eq!(
            e.log_time,
            log_time,
            "{:?} {:?}: log time",
            sample.kind(),
            e.role
        );
        assert_eq!(
            e.publish_time,
            h.publish_ns,
            "{:?} {:?}: publish time",
            sample.kind(),
            e.role
        );
        assert_eq!(
            e.sequence,
            (h.seq & 0xffff_ffff) as u32,
            "{:?} {:?}: sequence",
            sample.kind(),
            e.role
        );
    }
}

fn check_round_trip(sample: &Sample, out: &[Encoded], reverse: bool) {
    let kind = sample.kind();
    let (got, d) = if reverse {
        decode(kind, out.iter().rev())
    } else {
        decode(kind, out)
    };
    assert_eq!(
        got.len(),
        1,
        "{kind:?} (reverse: {reverse}): {} samples out",
        got.len()
    );
    assert_eq!(got[0], *sample, "{kind:?} (reverse: {reverse})");
    // Bit for bit: `Debug` tells every finite float apart (and frame names print their text).
    assert_eq!(
        format!("{:?}", got[0]),
        format!("{sample:?}"),
        "{kind:?} (reverse: {reverse})"
    );
    assert_eq!(d.pending(), 0, "{kind:?}: halves left waiting");
}

#[test]
fn every_kind_round_trips_exactly() {
    for kind in Kind::ALL {
        let mut r = Rng::new(seed_of(kind));
        let n = if kind == Kind::Rgbd { 400 } else { 200 };
        let mut depth_frames = 0;
        for _ in 0..n {
            let s = random_sample(kind, &mut r);
            depth_frames += usize::from(has_depth(&s));
            let out = encode(&s);
            check_encoded(&s, &out);
            check_round_trip(&s, &out, false);
            // Reverse order: the depth message before the colour one.
            check_round_trip(&s, &out, true);
        }
        if kind == Kind::Rgbd {
            assert!(
                depth_frames > 50 && depth_frames < n - 50,
                "{depth_frames} of {n} with depth"
            );
        }
    }
}

#[test]
fn extreme_headers_and_empty_payloads_round_trip() {
    let headers = [
        Header::default(),
        Header {
            seq: u64::MAX,
            capture_ns: u64::MAX,
            origin_ns: u64::MAX,
            publish_ns: u64::MAX,
        },
        Header {
            seq: 1 << 32,
            capture_ns: (u32::MAX as u64 + 1) * 1_000_000_000,
            origin_ns: 1,
            publish_ns: 999_999_999,
        },
    ];
    let mut r = Rng::new(99);
    for h in headers {
        for kind in Kind::ALL {
            let mut s = random_sample(kind, &mut r);
            *s.header_mut() = h;
            let out = encode(&s);
            check_encoded(&s, &out);
            check_round_trip(&s, &out, false);
            check_round_trip(&s, &out, true);
        }
        // All-zero samples (every field at its protobuf default).
        let zeros = [
            Sample::Pose(zeroed()),
            Sample::HandJoints(Box::new(zeroed())),
            Sample::Rgbd(RgbdHeader::default(), Vec::new()),
            Sample::PointCloud(PointCloudHeader::default(), Vec::new()),
            Sample::RobotState(Box::new(zeroed())),
            Sample::RobotCommand(Box::new(zeroed())),
            Sample::ActionChunk(Box::new(zeroed())),
            Sample::StreamSkew(Box::new(zeroed())),
            Sample::CorrectionEvent(zeroed()),
            Sample::RetargetStatus(zeroed()),
        ];
        for mut s in zeros {
            *s.header_mut() = h;
            let out = encode(&s);
            check_encoded(&s, &out);
            check_round_trip(&s, &out, false);
        }
    }
}

#[test]
fn negative_zero_round_trips_as_equal() {
    // Protobuf (proto3) leaves a plain double out when it equals 0.0, which -0.0 does: such
    // fields come back as +0.0. Equal under `==`, which is what the codec promises here.
    for kind in Kind::ALL {
        let mut r = Rng::new(seed_of(kind) + 1000);
        let mut s = random_sample(kind, &mut r);
        r.negative_zero = true;
        let mut z = random_sample(kind, &mut r);
        *z.header_mut() = *s.header_mut();
        s = z;
        let (got, _) = decode(kind, &encode(&s));
        assert_eq!(got, vec![s], "{kind:?}");
    }
}

#[test]
fn full_length_and_multibyte_names_round_trip() {
    // `Rng::name` makes ASCII names of up to 31 bytes; a FrameName holds 32 bytes of UTF-8.
    let texts = [
        "x".repeat(32),
        "ä".repeat(16),
        "→".repeat(10) + "ab",
        "operator: Zoë".to_owned(),
        String::new(),
    ];
    let names: Vec<FrameName> = texts
        .iter()
        .map(|t| {
            let n = FrameName::new(t);
            assert_eq!(n.as_str(), t, "a FrameName of {} bytes", t.len());
            n
        })
        .collect();
    let mut r = Rng::new(4242);
    for (i, &name) in names.iter().enumerate() {
        let other = names[(i + 1) % names.len()];
        let mut samples = Vec::new();
        if let Sample::CorrectionEvent(mut c) = random_correction_event(&mut r) {
            (c.source, c.note) = (name, other);
            samples.push(Sample::CorrectionEvent(c));
        }
        if let Sample::StreamSkew(mut s) = random_stream_skew(&mut r) {
            s.names = std::array::from_fn(|j| names[(i + j) % names.len()]);
            samples.push(Sample::StreamSkew(s));
        }
        if let Sample::Pose(mut p) = random_pose(&mut r) {
            (p.frame_id, p.child_frame_id) = (name, other);
            samples.push(Sample::Pose(p));
        }
        for s in &samples {
            let out = encode(s);
            check_encoded(s, &out);
            check_round_trip(s, &out, false);
            check_foxglove_view(s, &out);
        }
    }
}

/// Every word of a retargeting status, floats as their bits: compares bit for bit where `==`
/// cannot (NaN != NaN) and `Debug` does not (every NaN prints as `NaN`).
fn retarget_words(s: &RetargetStatus) -> Vec<u64> {
    let h = &s.header;
    let mut w = vec![h.seq, h.capture_ns, h.origin_ns, h.publish_ns];
    let floats = s
        .fingertip_error_mm
        .as_flattened()
        .iter()
        .chain(&s.arm_position_error_mm)
        .chain(&s.arm_orientation_error_deg);
    w.extend(floats.map(|x| u64::from(x.to_bits())));
    let ints = [
        s.hand_flags,
        s.arm_flags,
        s.hand_iterations,
        s.arm_iterations,
    ];
    w.extend(ints.as_flattened().iter().map(|&x| u64::from(x)));
    w.extend([s.solve_us, s.reserved].map(u64::from));
    // Four u64 stamps, then 4-byte words: every byte of the struct (it has no padding).
    assert_eq!(
        4 * 8 + (w.len() - 4) * 4,
        core::mem::size_of::<RetargetStatus>(),
        "retarget_words misses a field"
    );
    w
}

/// A status as the retargeting operator writes it for invalid targets (NaN errors, the flags
/// set), with NaNs of other payloads and signs, a signalling NaN, infinities, -0.0, a subnormal.
fn nan_retarget_status() -> RetargetStatus {
    use retarget_arm_flags as arm;
    use retarget_hand_flags as hand;
    RetargetStatus {
        header: Header {
            seq: (3 << 32) + 41,
            capture_ns: 1_700_000_000_123_456_789,
            origin_ns: 1_700_000_000_100_000_000,
            publish_ns: 1_700_000_000_125_000_000,
        },
        fingertip_error_mm: [
            [f32::NAN; 4],
            [1.5, f32::from_bits(0x7fc0_beef), -0.0, f32::INFINITY],
        ],
        arm_position_error_mm: [f32::from_bits(0xffc0_0001), 1e-45],
        arm_orientation_error_deg: [f32::from_bits(0x7f80_0001), f32::NEG_INFINITY],
        hand_flags: [
            hand::INVALID_TARGET,
            hand::UNREACHED | hand::SOLVER_FAILED | hand::COLLISION,
        ],
        arm_flags: [arm::INVALID_TARGET, arm::UNREACHABLE | arm::SINGULAR],
        hand_iterations: [0, 12],
        arm_iterations: [0, 40],
        solve_us: 850,
        reserved: 0,
    }
}

#[test]
fn retarget_status_nan_round_trips_bit_exactly() {
    let want = nan_retarget_status();
    assert!(want.fingertip_error_mm[0].iter().all(|x| x.is_nan()));
    let mut samples = vec![want];
    // And through every float slot in turn, with the other slots finite.
    let mut r = Rng::new(4711);
    for i in 0..12 {
        let Sample::RetargetStatus(mut s) = random_retarget_status(&mut r) else {
            unreachable!()
        };
        let nan = f32::from_bits(0x7fc0_0000 | i as u32);
        match i {
            0..8 => s.fingertip_error_mm[i / 4][i % 4] = nan,
            8 | 9 => s.arm_position_error_mm[i - 8] = nan,
            _ => s.arm_orientation_error_deg[i - 10] = nan,
        }
        samples.push(s);
    }
    for s in samples {
        let sample = Sample::RetargetStatus(s);
        let out = encode(&sample);
        check_encoded(&sample, &out);
        check_foxglove_view(&sample, &out);
        let (got, d) = decode(Kind::RetargetStatus, &out);
        assert_eq!(d.pending(), 0);
        let [Sample::RetargetStatus(got)] = got.as_slice() else {
            panic!("{got:?}")
        };
        assert_eq!(retarget_words(got), retarget_words(&s), "{s:?}");
    }

    // Through an MCAP file as the recorder writes it, read back by the mcap crate.
    let tmp = TempFile::new("retarget_nan");
    let stream = Stream {
        topic: "/retarget/retarget/status".to_owned(),
        kind: Kind::RetargetStatus,
        samples: vec![Sample::RetargetStatus(want)],
    };
    write_mcap(&tmp.0, &[stream]);
    let bytes = std::fs::read(&tmp.0).unwrap();
    let mut d = Decoder::new(Kind::RetargetStatus);
    let mut got = Vec::new();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        assert_eq!(
            m.channel.schema.as_ref().unwrap().name,
            "dexflow.RetargetStatus"
        );
        let role = Role::parse(&m.channel.metadata["dexflow.role"]).unwrap();
        got.extend(d.push(role, &m.data).unwrap());
    }
    let [Sample::RetargetStatus(got)] = got.as_slice() else {
        panic!("{got:?}")
    };
    assert_eq!(retarget_words(got), retarget_words(&want));
}

#[test]
fn rgbd_depth_arriving_late_still_joins() {
    // Colour frames at 60 Hz, depth at 30 Hz, each depth image written after the next colour.
    let mut r = Rng::new(7);
    let frames: Vec<Sample> = (0..40u64)
        .map(|i| {
            let Sample::Rgbd(mut h, _) = random_rgbd(&mut r, i % 2 == 0) else {
                unreachable!()
            };
            h.header.seq = i;
            Sample::Rgbd(h, r.bytes(h.color_len() + h.depth_len()))
        })
        .collect();
    let mut msgs = Vec::new();
    let mut late: Option<Encoded> = None;
    for f in &frames {
        for e in encode(f) {
            match e.role {
                // Held back until the next frame's colour message.
                Role::Depth => late = Some(e),
                Role::Color => {
                    msgs.push(e);
                    msgs.extend(late.take());
                }
                _ => msgs.push(e),
            }
        }
    }
    msgs.extend(late);
    let (got, d) = decode(Kind::Rgbd, &msgs);
    assert_eq!(d.pending(), 0);
    let mut got_by_seq: Vec<Sample> = got;
    got_by_seq.sort_by_key(|s| s.header().seq);
    assert_eq!(got_by_seq, frames);
}

// ---------------------------------------------------------------------------------------------
// The Foxglove view of each message, decoded with Foxglove's own prost types.

fn foxglove_timestamp(ns: u64) -> (u32, u32) {
    (
        (ns / 1_000_000_000).min(u32::MAX as u64) as u32,
        (ns % 1_000_000_000) as u32,
    )
}

fn check_timestamp(t: &Option<fx::Timestamp>, ns: u64, what: &str) {
    let t = t.unwrap_or_else(|| panic!("{what}: no timestamp"));
    let (sec, nsec) = foxglove_timestamp(ns);
    assert_eq!(t.sec(), sec, "{what}: timestamp seconds of {ns}");
    if ns / 1_000_000_000 <= u32::MAX as u64 {
        assert_eq!(t.nsec(), nsec, "{what}: timestamp nanoseconds of {ns}");
        assert_eq!(t.total_nanos(), ns, "{what}: timestamp of {ns}");
    }
}

fn check_pose(p: &Option<fx::Pose>, position: [f64; 3], orientation: [f64; 4], what: &str) {
    let p = p.unwrap_or_else(|| panic!("{what}: no pose"));
    let v = p.position.unwrap_or_else(|| panic!("{what}: no position"));
    let q = p
        .orientation
        .unwrap_or_else(|| panic!("{what}: no orientation"));
    assert_eq!([v.x, v.y, v.z], position, "{what}: position");
    assert_eq!([q.x, q.y, q.z, q.w], orientation, "{what}: orientation");
}

fn extension_of(data: &[u8]) -> proto::Extension {
    proto::Extension::decode(data).expect("the extension decodes")
}

fn check_extension(sample: &Sample, data: &[u8]) -> proto::Extension {
    let e = extension_of(data);
    let h = sample.header();
    assert_eq!(
        e.header,
        Some(proto::Header {
            seq: h.seq,
            capture_ns: h.capture_ns,
            origin_ns: h.origin_ns,
            publish_ns: h.publish_ns,
        }),
        "{:?}: extension header",
        sample.kind()
    );
    assert_eq!(
        e.type_name,
        sample.kind().type_name(),
        "{:?}: extension type name",
        sample.kind()
    );
    e
}

fn check_joint_states(m: &fx::JointStates, ns: u64, positions: &[f64], velocities: Option<&[f64]>) {
    check_timestamp(&m.timestamp, ns, "JointStates");
    let names: Vec<&str> = m.joints.iter().map(|j| j.name.as_str()).collect();
    assert_eq!(names, codec::joint_names());
    for (i, j) in m.joints.iter().enumerate() {
        assert_eq!(j.position, Some(positions[i]), "joint {}", j.name);
        let v = velocities.and_then(|v| v.get(i).copied());
        assert_eq!(j.velocity, v, "joint {} velocity", j.name);
        assert_eq!((j.acceleration, j.effort), (None, None), "joint {}", j.name);
    }
}

fn check_foxglove_view(sample: &Sample, out: &[Encoded]) {
    let h = sample.header();
    let ns = h.capture_ns;
    match sample {
        Sample::Pose(p) => {
            let m = fx::PoseInFrame::decode(out[0].data.as_slice()).unwrap();
            check_timestamp(&m.timestamp, ns, "PoseInFrame");
            assert_eq!(m.frame_id, p.frame_id.as_str());
            check_pose(&m.pose, p.position, p.orientation, "PoseInFrame");
            let e = check_extension(sample, &out[0].data);
            assert_eq!(e.child_frame_id, p.child_frame_id.as_str());
            let tf = fx::FrameTransforms::decode(out[1].data.as_slice()).unwrap();
            assert_eq!(tf.transforms.len(), 1);
            let t = &tf.transforms[0];
            check_timestamp(&t.timestamp, ns, "FrameTransform");
            assert_eq!(t.parent_frame_id, p.frame_id.as_str());
            assert_eq!(t.child_frame_id, p.child_frame_id.as_str());
            let v = t.translation.unwrap();
            let q = t.rotation.unwrap();
            assert_eq!([v.x, v.y, v.z], p.position);
            assert_eq!([q.x, q.y, q.z, q.w], p.orientation);
        }
        Sample::HandJoints(j) => {
            let m = fx::PosesInFrame::decode(out[0].data.as_slice()).unwrap();
            check_timestamp(&m.timestamp, ns, "PosesInFrame");
            assert_eq!(m.frame_id, j.frame_id.as_str());
            assert_eq!(m.poses.len(), HAND_JOINTS);
            for (i, p) in m.poses.iter().enumerate() {
                check_pose(
                    &Some(*p),
                    j.positions[i].map(f64::from),
                    j.orientations[i].map(f64::from),
                    &format!("hand joint {i}"),
                );
            }
            let e = check_extension(sample, &out[0].data);
            assert_eq!(
                (e.side, e.reserved.as_slice()),
                (j.side, [j.reserved].as_slice())
            );
        }
        Sample::Rgbd(r, bytes) => {
            let colour_len = r.color_len();
            let m = fx::RawImage::decode(out[0].data.as_slice()).unwrap();
            check_timestamp(&m.timestamp, ns, "colour RawImage");
            assert_eq!(m.frame_id, r.frame_id.as_str());
            assert_eq!(
                (m.width, m.height, m.step),
                (r.width, r.height, r.width * 3)
            );
            assert_eq!(m.encoding, "rgb8");
            assert_eq!(m.data.as_ref(), &bytes[..colour_len]);
            let e = check_extension(sample, &out[0].data);
            let info = e.rgbd.expect("the RGB-D fields");
            assert_eq!(info.has_depth, r.has_depth);
            assert_eq!(info.depth_capture_ns, r.depth_capture_ns);
            let mut next = 1;
            if has_depth(sample) {
                let d = fx::RawImage::decode(out[1].data.as_slice()).unwrap();
                check_timestamp(&d.timestamp, r.depth_capture_ns, "depth RawImage");
                assert_eq!(d.frame_id, r.frame_id.as_str());
                assert_eq!(
                    (d.width, d.height, d.step),
                    (r.width, r.height, r.width * 2)
                );
                assert_eq!(d.encoding, "16UC1");
                assert_eq!(d.data.as_ref(), &bytes[colour_len..]);
                // Little-endian u16 per pixel, as in the sample.
                let px = |b: &[u8]| -> Vec<u16> {
                    b.chunks_exact(2)
                        .map(|c| u16::from_le_bytes([c[0], c[1]]))
                        .collect()
                };
                assert_eq!(px(&d.data), px(&bytes[colour_len..]));
                assert_eq!(px(&d.data).len(), (r.width * r.height) as usize);
                check_extension(sample, &out[1].data);
                next = 2;
            }
            let c = fx::CameraCalibration::decode(out[next].data.as_slice()).unwrap();
            check_timestamp(&c.timestamp, ns, "CameraCalibration");
            let k = &r.intrinsics;
            assert_eq!(c.frame_id, r.frame_id.as_str());
            assert_eq!((c.width, c.height), (r.width, r.height));
            assert_eq!(c.k, [k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0]);
            assert_eq!(
                c.p,
                [
                    k.fx, 0.0, k.cx, 0.0, 0.0, k.fy, k.cy, 0.0, 0.0, 0.0, 1.0, 0.0
                ]
            );
            assert_eq!(c.r, [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]);
            assert_eq!(c.distortion_model, "plumb_bob");
            assert!(c.d.iter().all(|&x| x == 0.0));
        }
        Sample::PointCloud(c, points) => {
            let m = fx::PointCloud::decode(out[0].data.as_slice()).unwrap();
            check_timestamp(&m.timestamp, ns, "PointCloud");
            assert_eq!(m.frame_id, c.frame_id.as_str());
            assert_eq!(m.point_stride, 24);
            let fields: Vec<(&str, u32, i32)> = m
                .fields
                .iter()
                .map(|f| (f.name.as_str(), f.offset, f.r#type))
                .collect();
            let f32 = fx::packed_element_field::NumericType::Float32 as i32;
            assert_eq!(
                fields,
                [
                    ("x", 0, f32),
                    ("y", 4, f32),
                    ("z", 8, f32),
                    ("red", 12, f32),
                    ("green", 16, f32),
                    ("blue", 20, f32)
                ]
            );
            let expected: Vec<u8> = points
                .iter()
                .flat_map(|p| p.xyz.iter().chain(&p.rgb).flat_map(|v| v.to_le_bytes()))
                .collect();
            assert_eq!(m.data.as_ref(), expected.as_slice());
            check_pose(&m.pose, [0.0; 3], [0.0, 0.0, 0.0, 1.0], "PointCloud");
            let e = check_extension(sample, &out[0].data);
            assert_eq!(e.count, c.count);
        }
        Sample::RobotState(s) => {
            let m = fx::JointStates::decode(out[0].data.as_slice()).unwrap();
            let mut pos: Vec<f64> = s.arms.iter().flat_map(|a| a.joints).collect();
            pos.extend(s.hands.iter().flatten());
            let vel: Vec<f64> = s.arms.iter().flat_map(|a| a.joint_velocities).collect();
            check_joint_states(&m, ns, &pos, Some(&vel));
            check_extension(sample, &out[0].data);
        }
        Sample::RobotCommand(c) => {
            let m = fx::JointStates::decode(out[0].data.as_slice()).unwrap();
            let mut pos: Vec<f64> = c.arms.iter().flat_map(|a| a.joints).collect();
            pos.extend(c.hands.iter().flatten());
            check_joint_states(&m, ns, &pos, None);
            let e = check_extension(sample, &out[0].data);
            assert_eq!(e.mode, c.mode);
        }
        Sample::ActionChunk(a) => {
            let m = proto::ActionChunk::decode(out[0].data.as_slice()).unwrap();
            assert_eq!(m.header.map(|h| h.seq), Some(h.seq));
            assert_eq!(m.action_dim as usize, ACTION_DIM);
            assert_eq!(
                m.actions,
                a.actions.iter().flatten().copied().collect::<Vec<f32>>()
            );
        }
        Sample::StreamSkew(s) => {
            let m = proto::StreamSkew::decode(out[0].data.as_slice()).unwrap();
            assert_eq!(m.header.map(|h| h.seq), Some(h.seq));
            let names: Vec<&str> = s.names.iter().map(|n| n.as_str()).collect();
            assert_eq!(m.names, names);
            assert_eq!(m.offset_ns, s.offset_ns);
        }
        Sample::CorrectionEvent(c) => {
            assert_eq!(out.len(), 1);
            let m = proto::CorrectionEvent::decode(out[0].data.as_slice()).unwrap();
            assert_eq!(
                m.header,
                Some(proto::Header {
                    seq: h.seq,
                    capture_ns: h.capture_ns,
                    origin_ns: h.origin_ns,
                    publish_ns: h.publish_ns,
                }),
                "CorrectionEvent header"
            );
            assert_eq!((m.kind, m.targets), (c.kind, c.targets));
            assert_eq!(m.source, c.source.as_str());
            assert_eq!(m.note, c.note.as_str());
            // Nothing but the schema's fields (no extension on a dexflow message).
            assert_eq!(
                m.encode_to_vec(),
                out[0].data,
                "CorrectionEvent: extra bytes"
            );
            let e = &out[0];
            assert_eq!(
                (e.log_time, e.publish_time, e.sequence),
                (h.capture_ns, h.publish_ns, (h.seq & 0xffff_ffff) as u32),
                "CorrectionEvent: log time, publish time, sequence"
            );
        }
        Sample::RetargetStatus(st) => {
            assert_eq!(out.len(), 1);
            let m = proto::RetargetStatus::decode(out[0].data.as_slice()).unwrap();
            assert_eq!(
                m.header,
                Some(proto::Header {
                    seq: h.seq,
                    capture_ns: h.capture_ns,
                    origin_ns: h.origin_ns,
                    publish_ns: h.publish_ns,
                }),
                "RetargetStatus header"
            );
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<u32>>();
            let tips: Vec<f32> = st.fingertip_error_mm.iter().flatten().copied().collect();
            assert_eq!(bits(&m.fingertip_error_mm), bits(&tips), "fingertip errors");
            assert_eq!(
                bits(&m.arm_position_error_mm),
                bits(&st.arm_position_error_mm)
            );
            assert_eq!(
                bits(&m.arm_orientation_error_deg),
                bits(&st.arm_orientation_error_deg)
            );
            assert_eq!(
                (
                    m.hand_flags.as_slice(),
                    m.arm_flags.as_slice(),
                    m.hand_iterations.as_slice(),
                    m.arm_iterations.as_slice()
                ),
                (
                    st.hand_flags.as_slice(),
                    st.arm_flags.as_slice(),
                    st.hand_iterations.as_slice(),
                    st.arm_iterations.as_slice()
                )
            );
            assert_eq!((m.solve_us, m.reserved), (st.solve_us, st.reserved));
            assert_eq!(m.type_name, "dexflow.RetargetStatus.v1");
            // Nothing but the schema's fields (no extension on a dexflow message).
            assert_eq!(
                m.encode_to_vec(),
                out[0].data,
                "RetargetStatus: extra bytes"
            );
            let e = &out[0];
            assert_eq!(
                (e.log_time, e.publish_time, e.sequence),
                (h.capture_ns, h.publish_ns, (h.seq & 0xffff_ffff) as u32),
                "RetargetStatus: log time, publish time, sequence"
            );
        }
    }
}

#[test]
fn foxglove_view_is_right() {
    for kind in Kind::ALL {
        let mut r = Rng::new(seed_of(kind) + 100);
        for _ in 0..60 {
            let s = random_sample(kind, &mut r);
            check_foxglove_view(&s, &encode(&s));
        }
    }
}

#[test]
fn joint_names_are_the_documented_ones() {
    let names = codec::joint_names();
    assert_eq!(names.len(), 2 * ARM_JOINTS + 2 * LEAP_JOINTS);
    assert_eq!(names[0], "left_arm_joint1");
    assert_eq!(names[ARM_JOINTS - 1], "left_arm_joint7");
    assert_eq!(names[ARM_JOINTS], "right_arm_joint1");
    assert_eq!(names[2 * ARM_JOINTS], "left_hand_joint0");
    assert_eq!(names[2 * ARM_JOINTS + LEAP_JOINTS - 1], "left_hand_joint15");
    assert_eq!(names[2 * ARM_JOINTS + LEAP_JOINTS], "right_hand_joint0");
    assert_eq!(names.last().unwrap(), "right_hand_joint15");
    let mut unique = names.clone();
    unique.sort();
    unique.dedup();
    assert_eq!(unique.len(), names.len());
}

// ---------------------------------------------------------------------------------------------
// Schemas.

/// Every message and enum of a descriptor set, by full name (`foxglove.Pose`, no leading dot).
fn descriptor_types(
    set: &FileDescriptorSet,
) -> (
    HashMap<String, &DescriptorProto>,
    HashMap<String, &EnumDescriptorProto>,
) {
    fn walk<'a>(
        prefix: &str,
        m: &'a DescriptorProto,
        msgs: &mut HashMap<String, &'a DescriptorProto>,
        enums: &mut HashMap<String, &'a EnumDescriptorProto>,
    ) {
        let name = format!("{prefix}.{}", m.name());
        for e in &m.enum_type {
            enums.insert(format!("{name}.{}", e.name()), e);
        }
        for n in &m.nested_type {
            walk(&name, n, msgs, enums);
        }
        msgs.insert(name, m);
    }
    let (mut msgs, mut enums) = (HashMap::new(), HashMap::new());
    for f in &set.file {
        let pkg = f.package();
        for e in &f.enum_type {
            enums.insert(format!("{pkg}.{}", e.name()), e);
        }
        for m in &f.message_type {
            walk(pkg, m, &mut msgs, &mut enums);
        }
    }
    (msgs, enums)
}

#[test]
fn every_channel_schema_is_a_complete_descriptor_set() {
    for kind in Kind::ALL {
        let channels = kind.channels("/cam");
        let topics: Vec<(Role, &str)> = channels
            .iter()
            .map(|c| (c.role, c.topic.as_str()))
            .collect();
        let expected: Vec<(Role, &str)> = match kind {
            Kind::Pose => vec![(Role::Main, "/cam"), (Role::Tf, "/cam/tf")],
            Kind::Rgbd => vec![
                (Role::Color, "/cam/color"),
                (Role::Depth, "/cam/depth"),
                (Role::Calibration, "/cam/calibration"),
            ],
            _ => vec![(Role::Main, "/cam")],
        };
        assert_eq!(topics, expected, "{kind:?}");
        for c in &channels {
            let what = format!("{kind:?} {}", c.topic);
            assert_eq!(c.schema.encoding, "protobuf", "{what}");
            let set = FileDescriptorSet::decode(c.schema.data.as_ref())
                .unwrap_or_else(|e| panic!("{what}: schema data is not a FileDescriptorSet: {e}"));
            let (msgs, enums) = descriptor_types(&set);
            assert!(
                msgs.contains_key(&c.schema.name),
                "{what}: no message {} in {:?}",
                c.schema.name,
                msgs.keys()
            );
            let expected_schema = match (kind, c.role) {
                (Kind::Pose, Role::Main) => "foxglove.PoseInFrame",
                (Kind::Pose, _) => "foxglove.FrameTransforms",
                (Kind::HandJoints, _) => "foxglove.PosesInFrame",
                (Kind::Rgbd, Role::Calibration) => "foxglove.CameraCalibration",
                (Kind::Rgbd, _) => "foxglove.RawImage",
                (Kind::PointCloud, _) => "foxglove.PointCloud",
                (Kind::RobotState | Kind::RobotCommand, _) => "foxglove.JointStates",
                (Kind::ActionChunk, _) => "dexflow.ActionChunk",
                (Kind::StreamSkew, _) => "dexflow.StreamSkew",
                (Kind::CorrectionEvent, _) => "dexflow.CorrectionEvent",
                (Kind::RetargetStatus, _) => "dexflow.RetargetStatus",
            };
            assert_eq!(c.schema.name, expected_schema, "{what}");
            // Self-contained: every file it imports and every type it names are in the set
            // (a reader builds the classes from this set alone).
            let files: Vec<&str> = set.file.iter().map(|f| f.name()).collect();
            for f in &set.file {
                for dep in &f.dependency {
                    assert!(
                        files.contains(&dep.as_str()),
                        "{what}: {} imports {dep}, not in the set",
                        f.name()
                    );
                }
            }
            for (name, m) in &msgs {
                for fd in &m.field {
                    if fd.type_name.is_some() {
                        let t = fd.type_name().trim_start_matches('.');
                        assert!(
                            msgs.contains_key(t) || enums.contains_key(t),
                            "{what}: {name}.{} has type {t}, not in the set",
                            fd.name()
                        );
                    }
                }
            }
        }
    }
    // The dexflow set holds every message of proto.rs.
    let set = FileDescriptorSet::decode(proto::file_descriptor_set().as_slice()).unwrap();
    let (msgs, _) = descriptor_types(&set);
    let mut names: Vec<&str> = msgs.keys().map(String::as_str).collect();
    names.sort();
    assert_eq!(
        names,
        [
            "dexflow.ActionChunk",
            "dexflow.CorrectionEvent",
            "dexflow.Extension",
            "dexflow.Header",
            "dexflow.RetargetStatus",
            "dexflow.RgbdInfo",
            "dexflow.StreamSkew"
        ]
    );
}

/// A field value, read from the wire by what the descriptor says the field is.
#[derive(Debug, Clone, PartialEq)]
enum Value {
    U(u64),
    I(i64),
    F64(f64),
    F32(f32),
    S(String),
    Msg(Fields),
}

/// Field number -> every value it had, in order.
type Fields = BTreeMap<i32, Vec<Value>>;

fn read_varint(buf: &mut &[u8]) -> u64 {
    let mut v = 0u64;
    for shift in (0..64).step_by(7) {
        let (&b, rest) = buf.split_first().expect("a varint runs past the end");
        *buf = rest;
        v |= u64::from(b & 0x7f) << shift;
        if b & 0x80 == 0 {
            return v;
        }
    }
    panic!("a varint of more than 10 bytes");
}

fn take<'a>(buf: &mut &'a [u8], n: usize) -> &'a [u8] {
    assert!(buf.len() >= n, "a field runs past the end");
    let (head, rest) = buf.split_at(n);
    *buf = rest;
    head
}

/// Reads one scalar of type `ty` whose wire type is `wire`.
fn read_scalar(ty: Type, buf: &mut &[u8]) -> Value {
    match ty {
        Type::Uint64 | Type::Uint32 => Value::U(read_varint(buf)),
        Type::Int64 | Type::Int32 => Value::I(read_varint(buf) as i64),
        Type::Sint64 | Type::Sint32 => {
            let v = read_varint(buf);
            Value::I((v >> 1) as i64 ^ -((v & 1) as i64))
        }
        Type::Double => Value::F64(f64::from_le_bytes(take(buf, 8).try_into().unwrap())),
        Type::Float => Value::F32(f32::from_le_bytes(take(buf, 4).try_into().unwrap())),
        t => panic!("no scalar reader for {t:?}"),
    }
}

/// The wire type protobuf uses for a non-packed value of `ty`.
fn wire_type_of(ty: Type) -> u64 {
    match ty {
        Type::Uint64
        | Type::Uint32
        | Type::Int64
        | Type::Int32
        | Type::Sint64
        | Type::Sint32
        | Type::Bool
        | Type::Enum => 0,
        Type::Double | Type::Fixed64 | Type::Sfixed64 => 1,
        Type::String | Type::Bytes | Type::Message => 2,
        Type::Float | Type::Fixed32 | Type::Sfixed32 => 5,
        Type::Group => panic!("groups are not used"),
    }
}

/// Walks `data` by hand (tags, wire types) and reads every field the way the descriptor of
/// `message` declares it; panics on a field the descriptor lacks, on a wire type it forbids and
/// on a non-repeated field that occurs twice.
fn read_by_descriptor(
    msgs: &HashMap<String, &DescriptorProto>,
    message: &str,
    data: &[u8],
) -> Fields {
    let d = msgs
        .get(message)
        .unwrap_or_else(|| panic!("no message {message} in the descriptor"));
    let mut out = Fields::new();
    let mut buf = data;
    while !buf.is_empty() {
        let tag = read_varint(&mut buf);
        let (number, wire) = ((tag >> 3) as i32, tag & 7);
        let fd = d
            .field
            .iter()
            .find(|f| f.number() == number)
            .unwrap_or_else(|| {
                panic!("{message}: field {number} (wire type {wire}) is not in the descriptor")
            });
        let what = format!("{message}.{} = {number}", fd.name());
        let ty = fd.r#type();
        let repeated = fd.label() == Label::Repeated;
        let scalar_wire = wire_type_of(ty);
        let values = out.entry(number).or_default();
        if wire == 2 && scalar_wire != 2 {
            // Packed repeated scalars.
            assert!(
                repeated,
                "{what}: a packed run, but the descriptor says {:?} {ty:?}",
                fd.label()
            );
            let n = read_varint(&mut buf) as usize;
            let mut run = take(&mut buf, n);
            while !run.is_empty() {
                values.push(read_scalar(ty, &mut run));
            }
            continue;
        }
        assert_eq!(
            wire, scalar_wire,
            "{what}: wire type {wire} for a {ty:?} field"
        );
        let v = match ty {
            Type::String => {
                let n = read_varint(&mut buf) as usize;
                Value::S(
                    String::from_utf8(take(&mut buf, n).to_vec())
                        .unwrap_or_else(|_| panic!("{what}: not UTF-8")),
                )
            }
            Type::Message => {
                let n = read_varint(&mut buf) as usize;
                let inner = take(&mut buf, n);
                Value::Msg(read_by_descriptor(
                    msgs,
                    fd.type_name().trim_start_matches('.'),
                    inner,
                ))
            }
            _ => read_scalar(ty, &mut buf),
        };
        values.push(v);
        assert!(
            repeated || values.len() == 1,
            "{what}: occurs {} times but is not repeated",
            values.len()
        );
    }
    out
}

/// One field of a prost struct: its name, the struct with only that field set, encoded, and the
/// values it holds.
struct OneField {
    name: &'static str,
    alone: Vec<u8>,
    values: Vec<Value>,
}

fn one(name: &'static str, alone: impl prost::Message, values: Vec<Value>) -> OneField {
    OneField {
        name,
        alone: alone.encode_to_vec(),
        values,
    }
}

/// Checks a prost struct against the descriptor of `message`, field by field and by name: each
/// field alone is on the wire under the number the descriptor gives that name, with a wire type
/// the declared type allows, and reads back as the value written; with every field set, every
/// field of the descriptor occurs; and the names are the same on both sides.
fn check_against_descriptor(
    msgs: &HashMap<String, &DescriptorProto>,
    message: &str,
    all_set: &impl prost::Message,
    each: &[OneField],
) {
    let d = msgs[message];
    for f in each {
        let fd = d
            .field
            .iter()
            .find(|fd| fd.name() == f.name)
            .unwrap_or_else(|| {
                panic!(
                    "{message}: the prost field `{}` is not in the descriptor",
                    f.name
                )
            });
        let got = read_by_descriptor(msgs, message, &f.alone);
        let numbers: Vec<i32> = got.keys().copied().collect();
        assert_eq!(
            numbers,
            [fd.number()],
            "{message}.{}: the prost struct writes it as field {numbers:?}, the descriptor says {}",
            f.name,
            fd.number()
        );
        assert_eq!(
            got[&fd.number()],
            f.values,
            "{message}.{}: read as the descriptor's {:?} {:?}, not the value written",
            f.name,
            fd.label(),
            fd.r#type()
        );
    }
    let all = read_by_descriptor(msgs, message, &all_set.encode_to_vec());
    for fd in &d.field {
        assert!(
            all.contains_key(&fd.number()),
            "{message}.{} = {}: declared, but not on the wire with every prost field set",
            fd.name(),
            fd.number()
        );
    }
    let mut ours: Vec<&str> = each.iter().map(|f| f.name).collect();
    let mut theirs: Vec<&str> = d.field.iter().map(|f| f.name()).collect();
    ours.sort();
    theirs.sort();
    assert_eq!(
        ours, theirs,
        "{message}: the fields checked are not the descriptor's"
    );
}

#[test]
fn dexflow_descriptor_matches_the_prost_structs() {
    use Value::{F32, F64, I, Msg, S, U};
    let set = FileDescriptorSet::decode(proto::file_descriptor_set().as_slice()).unwrap();
    let (msgs, _) = descriptor_types(&set);
    // Every field non-default, with values that tell the types apart (u32 vs u64, sint64 vs int64).
    let header = proto::Header {
        seq: u64::MAX - 1,
        capture_ns: 1 << 40,
        origin_ns: 3,
        publish_ns: (1 << 63) + 5,
    };
    let h0 = proto::Header::default();
    check_against_descriptor(
        &msgs,
        "dexflow.Header",
        &header,
        &[
            one(
                "seq",
                proto::Header {
                    seq: header.seq,
                    ..h0
                },
                vec![U(header.seq)],
            ),
            one(
                "capture_ns",
                proto::Header {
                    capture_ns: 1 << 40,
                    ..h0
                },
                vec![U(1 << 40)],
            ),
            one(
                "origin_ns",
                proto::Header { origin_ns: 3, ..h0 },
                vec![U(3)],
            ),
            one(
                "publish_ns",
                proto::Header {
                    publish_ns: header.publish_ns,
                    ..h0
                },
                vec![U(header.publish_ns)],
            ),
        ],
    );
    let header_value = Msg(read_by_descriptor(
        &msgs,
        "dexflow.Header",
        &header.encode_to_vec(),
    ));

    let rgbd = proto::RgbdInfo {
        color_encoding: u32::MAX,
        depth_encoding: 2,
        has_depth: 1,
        reserved: 4,
        depth_capture_ns: u64::MAX,
        depth_scale_m: 0.001,
        fx: 600.5,
        fy: -601.25,
        cx: 320.125,
        cy: 1e300,
    };
    let r0 = proto::RgbdInfo::default();
    check_against_descriptor(
        &msgs,
        "dexflow.RgbdInfo",
        &rgbd,
        &[
            one(
                "color_encoding",
                proto::RgbdInfo {
                    color_encoding: u32::MAX,
                    ..r0
                },
                vec![U(u32::MAX.into())],
            ),
            one(
                "depth_encoding",
                proto::RgbdInfo {
                    depth_encoding: 2,
                    ..r0
                },
                vec![U(2)],
            ),
            one(
                "has_depth",
                proto::RgbdInfo { has_depth: 1, ..r0 },
                vec![U(1)],
            ),
            one(
                "reserved",
                proto::RgbdInfo { reserved: 4, ..r0 },
                vec![U(4)],
            ),
            one(
                "depth_capture_ns",
                proto::RgbdInfo {
                    depth_capture_ns: u64::MAX,
                    ..r0
                },
                vec![U(u64::MAX)],
            ),
            one(
                "depth_scale_m",
                proto::RgbdInfo {
                    depth_scale_m: 0.001,
                    ..r0
                },
                vec![F64(0.001)],
            ),
            one("fx", proto::RgbdInfo { fx: 600.5, ..r0 }, vec![F64(600.5)]),
            one(
                "fy",
                proto::RgbdInfo { fy: -601.25, ..r0 },
                vec![F64(-601.25)],
            ),
            one(
                "cx",
                proto::RgbdInfo { cx: 320.125, ..r0 },
                vec![F64(320.125)],
            ),
            one("cy", proto::RgbdInfo { cy: 1e300, ..r0 }, vec![F64(1e300)]),
        ],
    );
    let rgbd_value = Msg(read_by_descriptor(
        &msgs,
        "dexflow.RgbdInfo",
        &rgbd.encode_to_vec(),
    ));

    let ext = proto::Extension {
        header: Some(header),
        type_name: "dexflow.Pose.v1".into(),
        child_frame_id: "left_wrist".into(),
        side: 1,
        reserved: vec![7, u32::MAX, 0],
        rgbd: Some(rgbd),
        count: 300,
        ee: vec![1.5, -2.5, f64::MAX],
        mode: 2,
        flags: vec![1, 0],
    };
    let e0 = proto::Extension::default;
    check_against_descriptor(
        &msgs,
        "dexflow.Extension",
        &ext,
        &[
            one(
                "header",
                proto::Extension {
                    header: Some(header),
                    ..e0()
                },
                vec![header_value.clone()],
            ),
            one(
                "type_name",
                proto::Extension {
                    type_name: "dexflow.Pose.v1".into(),
                    ..e0()
                },
                vec![S("dexflow.Pose.v1".into())],
            ),
            one(
                "child_frame_id",
                proto::Extension {
                    child_frame_id: "left_wrist".into(),
                    ..e0()
                },
                vec![S("left_wrist".into())],
            ),
            one("side", proto::Extension { side: 1, ..e0() }, vec![U(1)]),
            one(
                "reserved",
                proto::Extension {
                    reserved: vec![7, u32::MAX, 0],
                    ..e0()
                },
                vec![U(7), U(u32::MAX.into()), U(0)],
            ),
            one(
                "rgbd",
                proto::Extension {
                    rgbd: Some(rgbd),
                    ..e0()
                },
                vec![rgbd_value],
            ),
            one(
                "count",
                proto::Extension { count: 300, ..e0() },
                vec![U(300)],
            ),
            one(
                "ee",
                proto::Extension {
                    ee: vec![1.5, -2.5, f64::MAX],
                    ..e0()
                },
                vec![F64(1.5), F64(-2.5), F64(f64::MAX)],
            ),
            one("mode", proto::Extension { mode: 2, ..e0() }, vec![U(2)]),
            one(
                "flags",
                proto::Extension {
                    flags: vec![1, 0],
                    ..e0()
                },
                vec![U(1), U(0)],
            ),
        ],
    );

    let chunk = proto::ActionChunk {
        header: Some(header),
        horizon: 20,
        execute: 10,
        observation_ns: vec![1, u64::MAX, 3, 4],
        action_dim: 46,
        actions: vec![0.5, -1.25, f32::MAX],
    };
    let c0 = proto::ActionChunk::default;
    check_against_descriptor(
        &msgs,
        "dexflow.ActionChunk",
        &chunk,
        &[
            one(
                "header",
                proto::ActionChunk {
                    header: Some(header),
                    ..c0()
                },
                vec![header_value.clone()],
            ),
            one(
                "horizon",
                proto::ActionChunk {
                    horizon: 20,
                    ..c0()
                },
                vec![U(20)],
            ),
            one(
                "execute",
                proto::ActionChunk {
                    execute: 10,
                    ..c0()
                },
                vec![U(10)],
            ),
            one(
                "observation_ns",
                proto::ActionChunk {
                    observation_ns: vec![1, u64::MAX, 3, 4],
                    ..c0()
                },
                vec![U(1), U(u64::MAX), U(3), U(4)],
            ),
            one(
                "action_dim",
                proto::ActionChunk {
                    action_dim: 46,
                    ..c0()
                },
                vec![U(46)],
            ),
            one(
                "actions",
                proto::ActionChunk {
                    actions: vec![0.5, -1.25, f32::MAX],
                    ..c0()
                },
                vec![F32(0.5), F32(-1.25), F32(f32::MAX)],
            ),
        ],
    );

    let skew = proto::StreamSkew {
        header: Some(header),
        count: 3,
        missing: 1,
        spread_ns: -5,
        names: vec!["chest".into(), "".into(), "cam".into()],
        offset_ns: vec![i64::MIN, -1, i64::MAX],
    };
    let s0 = proto::StreamSkew::default;
    check_against_descriptor(
        &msgs,
        "dexflow.StreamSkew",
        &skew,
        &[
            one(
                "header",
                proto::StreamSkew {
                    header: Some(header),
                    ..s0()
                },
                vec![header_value.clone()],
            ),
            one("count", proto::StreamSkew { count: 3, ..s0() }, vec![U(3)]),
            one(
                "missing",
                proto::StreamSkew { missing: 1, ..s0() },
                vec![U(1)],
            ),
            one(
                "spread_ns",
                proto::StreamSkew {
                    spread_ns: -5,
                    ..s0()
                },
                vec![I(-5)],
            ),
            one(
                "names",
                proto::StreamSkew {
                    names: vec!["chest".into(), "".into(), "cam".into()],
                    ..s0()
                },
                vec![S("chest".into()), S("".into()), S("cam".into())],
            ),
            one(
                "offset_ns",
                proto::StreamSkew {
                    offset_ns: vec![i64::MIN, -1, i64::MAX],
                    ..s0()
                },
                vec![I(i64::MIN), I(-1), I(i64::MAX)],
            ),
        ],
    );

    let correction = proto::CorrectionEvent {
        header: Some(header),
        kind: correction_kind::MARK,
        targets: u32::MAX,
        source: "pedal".into(),
        note: "grasp slipped, ä".into(),
        type_name: "dexflow.CorrectionEvent.v1".into(),
    };
    let k0 = proto::CorrectionEvent::default;
    check_against_descriptor(
        &msgs,
        "dexflow.CorrectionEvent",
        &correction,
        &[
            one(
                "header",
                proto::CorrectionEvent {
                    header: Some(header),
                    ..k0()
                },
                vec![header_value.clone()],
            ),
            one(
                "kind",
                proto::CorrectionEvent {
                    kind: correction_kind::MARK,
                    ..k0()
                },
                vec![U(correction_kind::MARK.into())],
            ),
            one(
                "targets",
                proto::CorrectionEvent {
                    targets: u32::MAX,
                    ..k0()
                },
                vec![U(u32::MAX.into())],
            ),
            one(
                "source",
                proto::CorrectionEvent {
                    source: "pedal".into(),
                    ..k0()
                },
                vec![S("pedal".into())],
            ),
            one(
                "note",
                proto::CorrectionEvent {
                    note: "grasp slipped, ä".into(),
                    ..k0()
                },
                vec![S("grasp slipped, ä".into())],
            ),
            one(
                "type_name",
                proto::CorrectionEvent {
                    type_name: "dexflow.CorrectionEvent.v1".into(),
                    ..k0()
                },
                vec![S("dexflow.CorrectionEvent.v1".into())],
            ),
        ],
    );

    // Floats that tell float from double and keep their bits on the wire (NaN with a payload).
    let nan = f32::from_bits(0x7fc0_1234);
    let status = proto::RetargetStatus {
        header: Some(header),
        fingertip_error_mm: vec![0.5, -1.25, f32::MAX],
        arm_position_error_mm: vec![2.5, 1e-45],
        arm_orientation_error_deg: vec![-0.75, 90.0],
        hand_flags: vec![retarget_hand_flags::COLLISION, u32::MAX],
        arm_flags: vec![retarget_arm_flags::SINGULAR, 0],
        hand_iterations: vec![3, 1 << 20],
        arm_iterations: vec![u32::MAX, 7],
        solve_us: 1234,
        reserved: u32::MAX,
        type_name: "dexflow.RetargetStatus.v1".into(),
    };
    let t0 = proto::RetargetStatus::default;
    check_against_descriptor(
        &msgs,
        "dexflow.RetargetStatus",
        &status,
        &[
            one(
                "header",
                proto::RetargetStatus {
                    header: Some(header),
                    ..t0()
                },
                vec![header_value],
            ),
            one(
                "fingertip_error_mm",
                proto::RetargetStatus {
                    fingertip_error_mm: vec![0.5, -1.25, f32::MAX],
                    ..t0()
                },
                vec![F32(0.5), F32(-1.25), F32(f32::MAX)],
            ),
            one(
                "arm_position_error_mm",
                proto::RetargetStatus {
                    arm_position_error_mm: vec![2.5, 1e-45],
                    ..t0()
                },
                vec![F32(2.5), F32(1e-45)],
            ),
            one(
                "arm_orientation_error_deg",
                proto::RetargetStatus {
                    arm_orientation_error_deg: vec![-0.75, 90.0],
                    ..t0()
                },
                vec![F32(-0.75), F32(90.0)],
            ),
            one(
                "hand_flags",
                proto::RetargetStatus {
                    hand_flags: vec![retarget_hand_flags::COLLISION, u32::MAX],
                    ..t0()
                },
                vec![U(retarget_hand_flags::COLLISION.into()), U(u32::MAX.into())],
            ),
            one(
                "arm_flags",
                proto::RetargetStatus {
                    arm_flags: vec![retarget_arm_flags::SINGULAR, 0],
                    ..t0()
                },
                vec![U(retarget_arm_flags::SINGULAR.into()), U(0)],
            ),
            one(
                "hand_iterations",
                proto::RetargetStatus {
                    hand_iterations: vec![3, 1 << 20],
                    ..t0()
                },
                vec![U(3), U(1 << 20)],
            ),
            one(
                "arm_iterations",
                proto::RetargetStatus {
                    arm_iterations: vec![u32::MAX, 7],
                    ..t0()
                },
                vec![U(u32::MAX.into()), U(7)],
            ),
            one(
                "solve_us",
                proto::RetargetStatus {
                    solve_us: 1234,
                    ..t0()
                },
                vec![U(1234)],
            ),
            one(
                "reserved",
                proto::RetargetStatus {
                    reserved: u32::MAX,
                    ..t0()
                },
                vec![U(u32::MAX.into())],
            ),
            one(
                "type_name",
                proto::RetargetStatus {
                    type_name: "dexflow.RetargetStatus.v1".into(),
                    ..t0()
                },
                vec![S("dexflow.RetargetStatus.v1".into())],
            ),
        ],
    );
    // A NaN read back by the descriptor has the bits written (`Value` compares NaN unequal).
    let alone = proto::RetargetStatus {
        fingertip_error_mm: vec![nan, -0.0],
        ..t0()
    };
    let got = read_by_descriptor(&msgs, "dexflow.RetargetStatus", &alone.encode_to_vec());
    let bits: Vec<u32> = got[&2]
        .iter()
        .map(|v| match v {
            F32(x) => x.to_bits(),
            v => panic!("fingertip_error_mm read as {v:?}"),
        })
        .collect();
    assert_eq!(bits, [nan.to_bits(), (-0.0f32).to_bits()]);

    // The extension stays clear of Foxglove's field numbers.
    let e = msgs["dexflow.Extension"];
    assert!(
        e.field.iter().all(|f| f.number() >= 1000),
        "extension fields below 1000"
    );
    let foxglove =
        FileDescriptorSet::decode(Kind::PointCloud.channels("/x")[0].schema.data.as_ref()).unwrap();
    let (fmsgs, _) = descriptor_types(&foxglove);
    assert!(
        fmsgs
            .values()
            .all(|m| m.field.iter().all(|f| f.number() < 1000))
    );
}

// ---------------------------------------------------------------------------------------------
// Bad input.

fn expect_err(kind: Kind, role: Role, data: &[u8], what: &str) -> DecodeError {
    let mut d = Decoder::new(kind);
    match d.push(role, data) {
        Err(e) => {
            assert!(!e.to_string().is_empty());
            e
        }
        Ok(s) => panic!("{kind:?} {role:?}: {what} decoded as {s:?}"),
    }
}

/// The data roles of a kind (its tf and calibration channels are ignored by design).
fn data_roles(kind: Kind) -> Vec<Role> {
    match kind {
        Kind::Rgbd => vec![Role::Color, Role::Depth],
        _ => vec![Role::Main],
    }
}

#[test]
fn garbage_is_an_error() {
    let mut r = Rng::new(1234);
    let fixed: [&[u8]; 6] = [
        &[0xff; 16],
        &[0x80; 12],                 // an unterminated varint
        &[0x0a, 0xff, 0xff, 0x03],   // field 1, length 65535, no bytes
        &[0x07],                     // wire type 7
        &[0x00, 0x00],               // field 0
        b"not protobuf at all, no!", // text
    ];
    for kind in Kind::ALL {
        for role in data_roles(kind) {
            for data in fixed {
                let e = expect_err(kind, role, data, "garbage");
                assert!(
                    matches!(e, DecodeError::Protobuf { .. }),
                    "{kind:?} {role:?}: {data:?} gave {e:?}"
                );
                let text = e.to_string();
                assert!(
                    text.contains("not a valid") && text.contains("message"),
                    "{text}"
                );
            }
            for _ in 0..300 {
                let n = 1 + r.below(200) as usize;
                let data = r.bytes(n);
                expect_err(kind, role, &data, "random bytes");
            }
        }
        // The roles a kind does not have.
        for role in [Role::Main, Role::Color, Role::Depth] {
            if !data_roles(kind).contains(&role) {
                let s = random_sample(kind, &mut r);
                let e = expect_err(
                    kind,
                    role,
                    &encode(&s)[0].data,
                    "a message on the wrong channel",
                );
                assert!(e.to_string().contains(role.as_str()), "{e}");
            }
        }
    }
}

#[test]
fn every_truncation_is_an_error() {
    let mut r = Rng::new(555);
    let mut accepted = Vec::new();
    let samples = [
        random_pose(&mut r),
        random_rgbd(&mut r, true),
        random_rgbd(&mut r, false),
        random_hand(&mut r),
        random_cloud(&mut r),
        random_robot_state(&mut r),
        random_robot_command(&mut r),
        random_action_chunk(&mut r),
        random_stream_skew(&mut r),
        random_correction_event(&mut r),
        random_retarget_status(&mut r),
    ];
    for s in &samples {
        let kind = s.kind();
        for e in encode(s) {
            if !data_roles(kind).contains(&e.role) {
                continue;
            }
            for n in 0..e.data.len() {
                let mut d = Decoder::new(kind);
                match d.push(e.role, &e.data[..n]) {
                    Err(err) => assert!(!err.to_string().is_empty()),
                    Ok(out) => accepted.push(format!(
                        "{kind:?} {:?}: the first {n} of {} bytes give {}",
                        e.role,
                        e.data.len(),
                        match out {
                            Some(s) => format!("a sample: {s:?}"),
                            None => "a pending half".to_owned(),
                        }
                    )),
                }
            }
        }
    }
    assert!(
        accepted.is_empty(),
        "truncated messages accepted:\n{}",
        accepted.join("\n")
    );
}

#[test]
fn truncated_pose_and_colour_messages_name_what_is_wrong() {
    let mut r = Rng::new(556);
    let pose = random_pose(&mut r);
    let data = &encode(&pose)[0].data;
    // Cut inside the Foxglove message: not valid protobuf.
    let e = expect_err(
        Kind::Pose,
        Role::Main,
        &data[..data.len() / 3],
        "a cut pose",
    );
    assert!(
        e.to_string().contains("foxglove.PoseInFrame") || e.to_string().contains("header"),
        "{e}"
    );
    // Nothing: the header is missing.
    let e = expect_err(Kind::Pose, Role::Main, &[], "an empty pose");
    assert!(e.to_string().contains("header"), "{e}");

    let Sample::Rgbd(h, bytes) = random_rgbd(&mut r, true) else {
        unreachable!()
    };
    let h = RgbdHeader {
        width: 64,
        height: 36,
        ..h
    };
    let frame = Sample::Rgbd(h, {
        let mut b = bytes;
        b.resize(h.color_len() + h.depth_len(), 9);
        b
    });
    let data = &encode(&frame)[0].data;
    let e = expect_err(
        Kind::Rgbd,
        Role::Color,
        &data[..data.len() / 2],
        "a cut colour image",
    );
    assert!(e.to_string().contains("foxglove.RawImage"), "{e}");
}

/// A Foxglove message with `ext` appended, the way the codec writes them.
fn with_extension(m: &impl prost::Message, ext: &proto::Extension) -> Vec<u8> {
    let mut v = m.encode_to_vec();
    v.extend(ext.encode_to_vec());
    v
}

#[test]
fn inconsistent_images_are_errors() {
    let mut r = Rng::new(77);
    let Sample::Rgbd(h, _) = random_rgbd(&mut r, true) else {
        unreachable!()
    };
    let h = RgbdHeader {
        width: 7,
        height: 5,
        ..h
    };
    let frame = Sample::Rgbd(h, r.bytes(h.color_len() + h.depth_len()));
    let out = encode(&frame);
    let colour = fx::RawImage::decode(out[0].data.as_slice()).unwrap();
    let ext = extension_of(&out[0].data);

    // Colour data one byte short, one byte long.
    for delta in [-1i64, 1] {
        let mut m = colour.clone();
        let n = (m.data.len() as i64 + delta) as usize;
        let mut data = m.data.to_vec();
        data.resize(n, 0);
        m.data = data.into();
        let e = expect_err(
            Kind::Rgbd,
            Role::Color,
            &with_extension(&m, &ext),
            "a short colour image",
        );
        assert!(matches!(e, DecodeError::Invalid(_)), "{e:?}");
        assert!(
            e.to_string().contains("bytes") && e.to_string().contains(&n.to_string()),
            "{e}"
        );
    }

    // Sizes whose byte counts overflow: an error, not a panic.
    for (w, hgt) in [
        (u32::MAX, u32::MAX),
        (u32::MAX, 1 << 31),
        (1 << 31, 1 << 31),
        (65536, 65536),
    ] {
        let mut m = colour.clone();
        m.width = w;
        m.height = hgt;
        let e = expect_err(
            Kind::Rgbd,
            Role::Color,
            &with_extension(&m, &ext),
            "a huge colour image",
        );
        assert!(e.to_string().contains("bytes"), "{e}");
    }

    // Depth data of the wrong size: the frame is refused when the halves meet.
    let depth = fx::RawImage::decode(out[1].data.as_slice()).unwrap();
    let dext = extension_of(&out[1].data);
    let mut short = depth.clone();
    short.data = depth.data.slice(..depth.data.len() - 2);
    let mut d = Decoder::new(Kind::Rgbd);
    assert_eq!(
        d.push(Role::Depth, &with_extension(&short, &dext)),
        Ok(None)
    );
    let e = d
        .push(Role::Color, &out[0].data)
        .expect_err("a short depth image");
    assert!(
        e.to_string().contains("depth") && e.to_string().contains("bytes"),
        "{e}"
    );
    // Colour first, then the bad depth.
    let mut d = Decoder::new(Kind::Rgbd);
    assert_eq!(d.push(Role::Color, &out[0].data), Ok(None));
    let e = d
        .push(Role::Depth, &with_extension(&short, &dext))
        .expect_err("a short depth image");
    assert!(
        e.to_string().contains("depth") && e.to_string().contains("bytes"),
        "{e}"
    );

    // Point clouds of another layout.
    let cloud = random_cloud(&mut r);
    let out = encode(&cloud);
    let m = fx::PointCloud::decode(out[0].data.as_slice()).unwrap();
    let ext = extension_of(&out[0].data);
    let mut bad = m.clone();
    bad.point_stride = 16;
    let e = expect_err(
        Kind::PointCloud,
        Role::Main,
        &with_extension(&bad, &ext),
        "stride 16",
    );
    assert!(e.to_string().contains("stride 16"), "{e}");
    let mut bad = m.clone();
    bad.data = vec![0u8; 25].into();
    let e = expect_err(
        Kind::PointCloud,
        Role::Main,
        &with_extension(&bad, &ext),
        "25 bytes of points",
    );
    assert!(e.to_string().contains("25 bytes"), "{e}");
}

#[test]
fn wrong_joints_are_errors() {
    let mut r = Rng::new(78);
    for kind in [Kind::RobotState, Kind::RobotCommand] {
        let s = random_sample(kind, &mut r);
        let out = encode(&s);
        let m = fx::JointStates::decode(out[0].data.as_slice()).unwrap();
        let ext = extension_of(&out[0].data);

        let mut bad = m.clone();
        bad.joints[3].name = "bogus_joint".into();
        let e = expect_err(
            kind,
            Role::Main,
            &with_extension(&bad, &ext),
            "a wrong joint name",
        );
        assert!(matches!(e, DecodeError::Invalid(_)), "{e:?}");
        assert!(
            e.to_string().contains("bogus_joint") && e.to_string().contains("left_arm_joint4"),
            "{e}"
        );

        let mut bad = m.clone();
        bad.joints.swap(0, 1);
        let e = expect_err(
            kind,
            Role::Main,
            &with_extension(&bad, &ext),
            "joints out of order",
        );
        assert!(e.to_string().contains("left_arm_joint2"), "{e}");

        let mut bad = m.clone();
        bad.joints.pop();
        let e = expect_err(
            kind,
            Role::Main,
            &with_extension(&bad, &ext),
            "a joint short",
        );
        assert!(e.to_string().contains("45 joints"), "{e}");

        let mut bad = ext.clone();
        bad.ee.pop();
        let e = expect_err(
            kind,
            Role::Main,
            &with_extension(&m, &bad),
            "13 end-effector values",
        );
        assert!(e.to_string().contains("13"), "{e}");
    }
}

#[test]
fn foxglove_messages_without_the_extension_are_errors() {
    let mut r = Rng::new(79);
    // A plain Foxglove PoseInFrame, as any other tool writes it.
    let plain = fx::PoseInFrame {
        timestamp: Some(fx::Timestamp::new(1, 2)),
        frame_id: "world".into(),
        pose: Some(fx::Pose {
            position: Some(fx::Vector3 {
                x: 1.0,
                y: 2.0,
                z: 3.0,
            }),
            orientation: Some(fx::Quaternion {
                x: 0.0,
                y: 0.0,
                z: 0.0,
                w: 1.0,
            }),
        }),
    };
    let e = expect_err(
        Kind::Pose,
        Role::Main,
        &plain.encode_to_vec(),
        "a plain PoseInFrame",
    );
    assert!(matches!(e, DecodeError::Missing(_)), "{e:?}");
    assert!(e.to_string().contains("header"), "{e}");

    // Every kind's Foxglove message with its extension cut off.
    for kind in Kind::ALL {
        let s = random_sample(kind, &mut r);
        for e in encode(&s) {
            if !data_roles(kind).contains(&e.role)
                || matches!(
                    kind,
                    Kind::ActionChunk
                        | Kind::StreamSkew
                        | Kind::CorrectionEvent
                        | Kind::RetargetStatus
                )
            {
                continue;
            }
            let ext_len = extension_of(&e.data).encoded_len();
            let bare = &e.data[..e.data.len() - ext_len];
            let err = expect_err(kind, e.role, bare, "a message without its extension");
            assert!(
                matches!(err, DecodeError::Missing(_) | DecodeError::Invalid(_)),
                "{kind:?}: {err:?}"
            );
        }
    }
    // dexflow messages without their header.
    let Sample::ActionChunk(a) = random_action_chunk(&mut r) else {
        unreachable!()
    };
    let m = proto::ActionChunk {
        header: None,
        horizon: a.horizon,
        execute: a.execute,
        observation_ns: a.observation_ns.to_vec(),
        action_dim: ACTION_DIM as u32,
        actions: a.actions.iter().flatten().copied().collect(),
    };
    let e = expect_err(
        Kind::ActionChunk,
        Role::Main,
        &m.encode_to_vec(),
        "a chunk without a header",
    );
    assert!(e.to_string().contains("header"), "{e}");
    let m = proto::ActionChunk {
        action_dim: 45,
        ..m
    };
    let e = expect_err(
        Kind::ActionChunk,
        Role::Main,
        &m.encode_to_vec(),
        "a chunk of dimension 45",
    );
    assert!(e.to_string().contains("45"), "{e}");
    let m = proto::StreamSkew {
        header: Some(proto::Header::default()),
        names: vec!["a".into(); 7],
        offset_ns: vec![0; 8],
        ..Default::default()
    };
    let e = expect_err(
        Kind::StreamSkew,
        Role::Main,
        &m.encode_to_vec(),
        "7 stream names",
    );
    assert!(e.to_string().contains("7 stream names"), "{e}");
    let c = encode(&random_correction_event(&mut r));
    let m = proto::CorrectionEvent {
        header: None,
        ..proto::CorrectionEvent::decode(c[0].data.as_slice()).unwrap()
    };
    let e = expect_err(
        Kind::CorrectionEvent,
        Role::Main,
        &m.encode_to_vec(),
        "a correction event without a header",
    );
    assert!(matches!(e, DecodeError::Missing(_)), "{e:?}");
    assert!(e.to_string().contains("header"), "{e}");
    let t = encode(&random_retarget_status(&mut r));
    let full = proto::RetargetStatus::decode(t[0].data.as_slice()).unwrap();
    let m = proto::RetargetStatus {
        header: None,
        ..full.clone()
    };
    let e = expect_err(
        Kind::RetargetStatus,
        Role::Main,
        &m.encode_to_vec(),
        "a retargeting status without a header",
    );
    assert!(matches!(e, DecodeError::Missing(_)), "{e:?}");
    assert!(e.to_string().contains("header"), "{e}");
    // Arrays of another length than the sample's.
    let mut m = full.clone();
    m.fingertip_error_mm.pop();
    let e = expect_err(
        Kind::RetargetStatus,
        Role::Main,
        &m.encode_to_vec(),
        "7 fingertip errors",
    );
    assert!(
        e.to_string().contains("fingertip errors has 7 values"),
        "{e}"
    );
    let mut m = full.clone();
    m.arm_flags.push(0);
    let e = expect_err(
        Kind::RetargetStatus,
        Role::Main,
        &m.encode_to_vec(),
        "3 arm flags",
    );
    assert!(e.to_string().contains("arm flags has 3 values"), "{e}");
    let m = proto::RetargetStatus {
        type_name: String::new(),
        ..full
    };
    let e = expect_err(
        Kind::RetargetStatus,
        Role::Main,
        &m.encode_to_vec(),
        "a retargeting status without its type name",
    );
    assert!(e.to_string().contains("type name"), "{e}");
}

/// Ordinary samples whose messages leave out fields a decoder of another kind might trip over
/// (proto3 omits zeros and empty strings): an image of width 0, streams in step, empty names.
fn edge_samples(r: &mut Rng) -> Vec<Sample> {
    let mut out = Vec::new();
    for (width, height) in [(0, 0), (0, 4)] {
        let Sample::Rgbd(h, _) = random_rgbd(r, false) else {
            unreachable!()
        };
        out.push(Sample::Rgbd(RgbdHeader { width, height, ..h }, Vec::new()));
    }
    let Sample::StreamSkew(mut s) = random_stream_skew(r) else {
        unreachable!()
    };
    s.spread_ns = 0;
    s.offset_ns = [0; MAX_SKEW_STREAMS];
    out.push(Sample::StreamSkew(s));
    let Sample::PointCloud(mut c, points) = random_cloud(r) else {
        unreachable!()
    };
    c.frame_id = FrameName::new("");
    out.push(Sample::PointCloud(c, points));
    let Sample::CorrectionEvent(mut c) = random_correction_event(r) else {
        unreachable!()
    };
    (c.source, c.note) = (FrameName::new(""), FrameName::new(""));
    out.push(Sample::CorrectionEvent(c));
    out.push(Sample::CorrectionEvent(zeroed()));
    out.push(Sample::RetargetStatus(zeroed()));
    out
}

#[test]
fn messages_of_another_kind_are_errors() {
    let mut r = Rng::new(80);
    let mut accepted = Vec::new();
    let mut samples: Vec<Sample> = Kind::ALL
        .into_iter()
        .map(|k| random_sample(k, &mut r))
        .collect();
    samples.extend(edge_samples(&mut r));
    for s in &samples {
        let from = s.kind();
        let out = encode(s);
        for to in Kind::ALL {
            if to == from {
                continue;
            }
            for e in &out {
                if !data_roles(to).contains(&e.role) {
                    continue;
                }
                let mut d = Decoder::new(to);
                if let Ok(got) = d.push(e.role, &e.data) {
                    accepted.push(format!(
                        "a {from:?} {:?} message on a {to:?} stream gives {}",
                        e.role,
                        if got.is_some() {
                            "a sample"
                        } else {
                            "a pending half"
                        }
                    ));
                }
            }
        }
    }
    assert!(accepted.is_empty(), "{}", accepted.join("\n"));
}

// ---------------------------------------------------------------------------------------------
// An MCAP file, read back by the mcap crate and by the Python tools.

struct Stream {
    topic: String,
    kind: Kind,
    samples: Vec<Sample>,
}

fn test_streams() -> Vec<Stream> {
    const T0: u64 = 1_700_000_000_000_000_000;
    let mut r = Rng::new(2024);
    let topic = |k: Kind| match k {
        Kind::Pose => "/rig/chest",
        Kind::HandJoints => "/rig/left_hand",
        Kind::Rgbd => "/rig/rgbd",
        Kind::PointCloud => "/cloud/points",
        Kind::RobotState => "/robot/state",
        Kind::RobotCommand => "/robot/command",
        Kind::ActionChunk => "/policy/actions",
        Kind::StreamSkew => "/resampler/skew",
        Kind::CorrectionEvent => "/operator/correction",
        Kind::RetargetStatus => "/retarget/status",
    };
    Kind::ALL
        .into_iter()
        .enumerate()
        .map(|(k, kind)| {
            let samples = (0..5 + k as u64)
                .map(|i| {
                    let mut s = if kind == Kind::Rgbd {
                        let Sample::Rgbd(h, _) = random_rgbd(&mut r, i % 2 == 0) else {
                            unreachable!()
                        };
                        let (width, height) = [(64, 36), (7, 5)][(i as usize / 2) % 2];
                        let h = RgbdHeader { width, height, ..h };
                        Sample::Rgbd(h, r.bytes(h.color_len() + h.depth_len()))
                    } else {
                        random_sample(kind, &mut r)
                    };
                    let capture_ns = T0 + i * 16_666_667 + k as u64;
                    *s.header_mut() = Header {
                        seq: (7 << 32) + i,
                        capture_ns,
                        origin_ns: capture_ns - 1_000_000,
                        publish_ns: capture_ns + 2_000_000,
                    };
                    if let Sample::Rgbd(h, _) = &mut s {
                        h.depth_capture_ns = capture_ns - 3_000_000;
                    }
                    s
                })
                .collect();
            Stream {
                topic: topic(kind).to_owned(),
                kind,
                samples,
            }
        })
        .collect()
}

/// Writes the streams to an MCAP file the way a recorder would; returns message counts per topic.
fn write_mcap(path: &Path, streams: &[Stream]) -> BTreeMap<String, u64> {
    let file = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
    let mut w = mcap::WriteOptions::new().profile("").create(file).unwrap();
    let mut counts = BTreeMap::new();
    for s in streams {
        let mut ids = HashMap::new();
        for c in s.kind.channels(&s.topic) {
            let schema = w
                .add_schema(&c.schema.name, c.schema.encoding, &c.schema.data)
                .unwrap();
            let metadata = BTreeMap::from([
                ("dexflow.role".to_owned(), c.role.as_str().to_owned()),
                ("dexflow.type".to_owned(), s.kind.type_name()),
            ]);
            let id = w
                .add_channel(schema, &c.topic, "protobuf", &metadata)
                .unwrap();
            ids.insert(c.role, (id, c.topic));
        }
        for sample in &s.samples {
            for e in encode(sample) {
                let (id, topic) = &ids[&e.role];
                let header = mcap::records::MessageHeader {
                    channel_id: *id,
                    sequence: e.sequence,
                    log_time: e.log_time,
                    publish_time: e.publish_time,
                };
                w.write_to_known_channel(&header, &e.data).unwrap();
                *counts.entry(topic.clone()).or_insert(0) += 1;
            }
        }
    }
    w.finish().unwrap();
    counts
}

/// A file in the temporary directory, removed when dropped (also when a test fails).
struct TempFile(PathBuf);

impl TempFile {
    fn new(name: &str) -> Self {
        Self(std::env::temp_dir().join(format!(
            "dexflow_record_codec_{name}_{}.mcap",
            std::process::id()
        )))
    }
}

impl Drop for TempFile {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_owned()
}

fn python_ready() -> Result<(), String> {
    match Command::new("python3")
        .args(["-c", "import mcap, google.protobuf"])
        .output()
    {
        Ok(o) if o.status.success() => Ok(()),
        Ok(o) => Err(String::from_utf8_lossy(&o.stderr).into_owned()),
        Err(e) => Err(format!("python3: {e}")),
    }
}

fn run_python(args: &[&str]) -> (bool, String) {
    let o = Command::new("python3")
        .args(args)
        .output()
        .expect("python3 runs");
    let stdout = String::from_utf8_lossy(&o.stdout).into_owned();
    let stderr = String::from_utf8_lossy(&o.stderr);
    println!("$ python3 {}\n{stdout}{stderr}", args.join(" "));
    (o.status.success(), stdout)
}

fn require_python() {
    if let Err(why) = python_ready() {
        panic!(
            "the Python packages `mcap` and `protobuf` are missing ({}): run `bash tools/setup.sh` first",
            why.trim()
        );
    }
}

/// The shared checker through `tools/python/run_check_mcap.py` (which finds the workplace's
/// `shared/tools/check_mcap.py`, or the repository's copy of it).
fn check_mcap_script() -> PathBuf {
    workspace().join("tools/python/run_check_mcap.py")
}

const DECODE_MCAP: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../tools/python/decode_mcap.py"
);

#[test]
fn mcap_file_reads_back_here_and_in_python() {
    let streams = test_streams();
    let tmp = TempFile::new("all");
    let path = tmp.0.clone();
    let counts = write_mcap(&path, &streams);

    // The mcap crate and the codec: every sample back, per stream in order.
    let bytes = std::fs::read(&path).unwrap();
    let mut decoders: HashMap<String, Decoder> = HashMap::new();
    let mut got: HashMap<String, Vec<Sample>> = HashMap::new();
    let mut by_topic = HashMap::new();
    for s in &streams {
        for c in s.kind.channels(&s.topic) {
            by_topic.insert(c.topic, (s.topic.clone(), s.kind));
        }
    }
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        let (stream, kind) = &by_topic[&m.channel.topic];
        let role = Role::parse(&m.channel.metadata["dexflow.role"]).unwrap();
        assert_eq!(m.channel.schema.as_ref().unwrap().encoding, "protobuf");
        let d = decoders
            .entry(stream.clone())
            .or_insert_with(|| Decoder::new(*kind));
        if let Some(s) = d.push(role, &m.data).unwrap() {
            assert_eq!(m.sequence as u64, s.header().seq & 0xffff_ffff);
            got.entry(stream.clone()).or_default().push(s);
        }
    }
    for s in &streams {
        assert_eq!(got[&s.topic], s.samples, "{}", s.topic);
    }

    require_python();
    let file = path.to_str().unwrap();
    let (ok, out) = run_python(&[DECODE_MCAP, file, "--json"]);
    assert!(ok, "decode_mcap.py failed:\n{out}");
    let summary: serde_json::Value =
        serde_json::from_str(&out).expect("decode_mcap.py --json prints JSON");
    let total: u64 = counts.values().sum();
    assert_eq!(summary["messages"], total);
    assert_eq!(summary["channels"], counts.len());
    for (topic, n) in &counts {
        assert_eq!(
            summary["topics"][topic]["count"], *n,
            "{topic}: {}",
            summary["topics"][topic]
        );
    }
    assert_eq!(summary["topics"].as_object().unwrap().len(), counts.len());
    assert_eq!(summary["problems"].as_array().map(Vec::len), Some(0));
    assert_eq!(
        summary["notes"].as_array().map(Vec::len),
        Some(0),
        "{}",
        summary["notes"]
    );

    let (ok, out) = run_python(&[DECODE_MCAP, file]);
    assert!(ok, "decode_mcap.py failed:\n{out}");
    let last = out.lines().last().unwrap_or_default();
    assert_eq!(
        last,
        format!("OK: {total} messages on {} channels decoded", counts.len())
    );

    let (ok, out) = run_python(&[check_mcap_script().to_str().unwrap(), file]);
    assert!(ok && out.starts_with("OK"), "check_mcap.py:\n{out}");
}

#[test]
fn python_decoder_reports_bad_messages() {
    let tmp = TempFile::new("bad");
    let path = tmp.0.clone();
    let file = std::io::BufWriter::new(std::fs::File::create(&path).unwrap());
    let mut w = mcap::WriteOptions::new().profile("").create(file).unwrap();
    let mut r = Rng::new(31);
    let channel = |w: &mut mcap::Writer<_>, kind: Kind, role: Role, topic: &str| {
        let c = kind
            .channels(topic)
            .into_iter()
            .find(|c| c.role == role)
            .unwrap();
        let schema = w
            .add_schema(&c.schema.name, c.schema.encoding, &c.schema.data)
            .unwrap();
        w.add_channel(schema, &c.topic, "protobuf", &BTreeMap::new())
            .unwrap()
    };
    let write = |w: &mut mcap::Writer<_>, id: u16, e: &Encoded, sequence: u32, data: &[u8]| {
        let header = mcap::records::MessageHeader {
            channel_id: id,
            sequence,
            log_time: e.log_time,
            publish_time: e.publish_time,
        };
        w.write_to_known_channel(&header, data).unwrap();
    };
    let sample = |kind: Kind, r: &mut Rng| {
        let mut s = random_sample(kind, r);
        *s.header_mut() = Header {
            seq: 5,
            capture_ns: 1_700_000_000_000_000_000,
            origin_ns: 0,
            publish_ns: 1_700_000_000_000_000_001,
        };
        encode(&s)
    };

    // A pose whose MCAP sequence is not its seq; a pose without its extension; garbage.
    let pose = channel(&mut w, Kind::Pose, Role::Main, "/bad/pose");
    let e = &sample(Kind::Pose, &mut r)[0];
    write(&mut w, pose, e, 6, &e.data);
    let bare = fx::PoseInFrame::decode(e.data.as_slice())
        .unwrap()
        .encode_to_vec();
    write(&mut w, pose, e, 5, &bare);
    write(&mut w, pose, e, 5, &[0xff; 9]);
    // A colour image whose data is not step * height bytes.
    let Sample::Rgbd(h, _) = random_rgbd(&mut r, false) else {
        unreachable!()
    };
    let h = RgbdHeader {
        width: 7,
        height: 5,
        ..h
    };
    let e = &encode(&Sample::Rgbd(h, vec![1; h.color_len()]))[0];
    let mut m = fx::RawImage::decode(e.data.as_slice()).unwrap();
    m.data = vec![0u8; 100].into();
    let colour = channel(&mut w, Kind::Rgbd, Role::Color, "/bad/rgbd");
    write(
        &mut w,
        colour,
        e,
        e.sequence,
        &with_extension(&m, &extension_of(&e.data)),
    );
    // A point cloud of 25 bytes of 24-byte points.
    let e = &sample(Kind::PointCloud, &mut r)[0];
    let mut m = fx::PointCloud::decode(e.data.as_slice()).unwrap();
    m.data = vec![0u8; 25].into();
    let cloud = channel(&mut w, Kind::PointCloud, Role::Main, "/bad/cloud");
    write(
        &mut w,
        cloud,
        e,
        e.sequence,
        &with_extension(&m, &extension_of(&e.data)),
    );
    // An action chunk logged at another time than its capture stamp.
    let e = &sample(Kind::ActionChunk, &mut r)[0];
    let chunk = channel(&mut w, Kind::ActionChunk, Role::Main, "/bad/chunk");
    let late = Encoded {
        log_time: e.log_time + 1,
        ..e.clone()
    };
    write(&mut w, chunk, &late, e.sequence, &e.data);
    // A correction event without its header; one with a field dexflow.CorrectionEvent lacks; one
    // published at another time than its stamp.
    let e = &sample(Kind::CorrectionEvent, &mut r)[0];
    let m = proto::CorrectionEvent::decode(e.data.as_slice()).unwrap();
    let correction = channel(&mut w, Kind::CorrectionEvent, Role::Main, "/bad/correction");
    let headerless = proto::CorrectionEvent {
        header: None,
        ..m.clone()
    };
    write(
        &mut w,
        correction,
        e,
        e.sequence,
        &headerless.encode_to_vec(),
    );
    let mut extra = e.data.clone();
    extra.extend([0x30, 0x01]); // field 6, varint 1
    write(&mut w, correction, e, e.sequence, &extra);
    let early = Encoded {
        publish_time: e.publish_time - 1,
        ..e.clone()
    };
    write(&mut w, correction, &early, e.sequence, &e.data);
    // A note longer than a FrameName (dexflow would cut it).
    let long = proto::CorrectionEvent {
        note: "n".repeat(40),
        ..m.clone()
    };
    write(&mut w, correction, e, e.sequence, &long.encode_to_vec());
    w.finish().unwrap();

    require_python();
    let (ok, out) = run_python(&[DECODE_MCAP, path.to_str().unwrap()]);
    assert!(!ok, "decode_mcap.py passed a bad file:\n{out}");
    for needle in [
        "/bad/pose",
        "sequence 6",
        "no dexflow.Extension",
        "does not parse",
        "/bad/rgbd",
        "step*height",
        "/bad/cloud",
        "point_stride",
        "/bad/chunk",
        "log_time",
        "/bad/correction #0: dexflow.CorrectionEvent without a header",
        "/bad/correction #1: fields [6] unknown to dexflow.CorrectionEvent",
        "/bad/correction #2: header.publish_ns",
        "/bad/correction #3: note of 40 bytes",
    ] {
        assert!(
            out.contains(needle),
            "decode_mcap.py does not mention `{needle}`:\n{out}"
        );
    }
}

#[test]
fn python_decoder_reads_nan_retarget_status() {
    // The independent decoder on a status with NaN errors (what an invalid target gives).
    let mut r = Rng::new(32);
    let mut samples = vec![Sample::RetargetStatus(nan_retarget_status())];
    samples.extend((0..3).map(|_| {
        let mut s = random_retarget_status(&mut r);
        *s.header_mut() = Header {
            capture_ns: 1_700_000_000_200_000_000,
            ..nan_retarget_status().header
        };
        s
    }));
    let tmp = TempFile::new("retarget_python");
    let topic = "/retarget/retarget/status";
    let counts = write_mcap(
        &tmp.0,
        &[Stream {
            topic: topic.to_owned(),
            kind: Kind::RetargetStatus,
            samples,
        }],
    );
    assert_eq!(counts[topic], 4);
    require_python();
    let (ok, out) = run_python(&[DECODE_MCAP, tmp.0.to_str().unwrap(), "--json"]);
    assert!(ok, "decode_mcap.py failed:\n{out}");
    let summary: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(summary["problems"].as_array().map(Vec::len), Some(0));
    assert_eq!(
        summary["notes"].as_array().map(Vec::len),
        Some(0),
        "{}",
        summary["notes"]
    );
    let t = &summary["topics"][topic];
    assert_eq!(t["schema"], "dexflow.RetargetStatus", "{t}");
    assert_eq!(t["count"], 4, "{t}");
    let sample = &t["sample"];
    assert_eq!(sample["fingertip_error_mm"][0], "nan", "{sample}");
    assert_eq!(sample["hand_flags"], serde_json::json!([1, 14]), "{sample}");
    assert_eq!(sample["type_name"], "dexflow.RetargetStatus.v1", "{sample}");
}

#[test]
fn python_decoder_without_dexflow_channels() {
    // No dexflow.* schema in the file: the script builds dexflow.Extension on its own.
    let streams: Vec<Stream> = test_streams()
        .into_iter()
        .filter(|s| {
            s.kind
                .channels(&s.topic)
                .iter()
                .all(|c| !c.schema.name.starts_with("dexflow."))
        })
        .collect();
    assert_eq!(streams.len(), Kind::ALL.len() - 4, "the Foxglove kinds");
    let tmp = TempFile::new("foxglove");
    let path = tmp.0.clone();
    let counts = write_mcap(&path, &streams);
    require_python();
    let (ok, out) = run_python(&[DECODE_MCAP, path.to_str().unwrap(), "--json"]);
    assert!(ok, "decode_mcap.py failed:\n{out}");
    let summary: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert!(
        summary["extension_schema"]
            .as_str()
            .unwrap()
            .contains("no dexflow.* channel"),
        "{}",
        summary["extension_schema"]
    );
    assert_eq!(
        summary["notes"].as_array().map(Vec::len),
        Some(0),
        "{}",
        summary["notes"]
    );
    for (topic, n) in &counts {
        assert_eq!(summary["topics"][topic]["count"], *n, "{topic}");
        let extended = !topic.ends_with("/tf") && !topic.ends_with("/calibration");
        let with_extension = if extended { *n } else { 0 };
        assert_eq!(
            summary["topics"][topic]["extension"], with_extension,
            "{topic}"
        );
    }
}
