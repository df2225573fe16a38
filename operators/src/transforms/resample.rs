//! Resampling every human-side stream onto one grid (60 Hz capture -> 20 Hz, as the paper does to
//! match the robot), by timestamp: poses are interpolated (positions linearly, orientations by
//! slerp), glove frames and RGB-D frames are taken from the nearest sample. The skew between
//! streams at every grid time is measured and published.
//!
//! The grid time of a step is its tick time minus `delay_ms`: the resampler looks back far
//! enough (more than one source period) that samples on both sides of the grid time have
//! arrived. A source that drops or jitters therefore gives a larger skew, or no sample for that
//! stream (counted), never a sample attributed to the wrong time.

use dexflow_runtime::operator::*;
use dexflow_schemas::{
    FrameName, HandJoints, MAX_SKEW_STREAMS, Message, Pose, RgbdFrame, RgbdHeader, StreamSkew,
};
use glam::{DQuat, DVec3};
use schemars::JsonSchema;
use serde::Deserialize;

use crate::validate::{self, Reasons};

/// Config of [`Resample`].
#[derive(Debug, Clone, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ResampleConfig {
    /// How far behind its tick a step's grid time lies, ms (more than one source period).
    #[serde(default = "default_delay")]
    pub delay_ms: f64,
    /// A stream whose nearest sample is further than this from the grid time is left out of
    /// that grid time, ms.
    #[serde(default = "default_max_gap")]
    pub max_gap_ms: f64,
    /// Expected RGB-D frame width (frames of another size are rejected).
    #[serde(default = "default_width")]
    pub width: u32,
    /// Expected RGB-D frame height.
    #[serde(default = "default_height")]
    pub height: u32,
}
fn default_delay() -> f64 {
    20.0
}
fn default_max_gap() -> f64 {
    50.0
}
fn default_width() -> u32 {
    1280
}
fn default_height() -> u32 {
    720
}

const RING: usize = 32;

/// A fixed-capacity ring of the newest accepted samples of one stream, oldest first.
#[derive(Debug)]
struct Ring<T: Copy> {
    items: [Option<T>; RING],
    head: usize,
    len: usize,
}

impl<T: Copy> Ring<T> {
    fn new() -> Self {
        Self {
            items: [None; RING],
            head: 0,
            len: 0,
        }
    }
    fn push(&mut self, v: T) {
        let i = (self.head + self.len) % RING;
        self.items[i] = Some(v);
        if self.len == RING {
            self.head = (self.head + 1) % RING;
        } else {
            self.len += 1;
        }
    }
    fn iter(&self) -> impl DoubleEndedIterator<Item = &T> + '_ {
        (0..self.len).filter_map(move |k| self.items[(self.head + k) % RING].as_ref())
    }
}

/// Samples of a stream near a time: the last at or before it and the first after it.
fn bracket<T: Copy>(ring: &Ring<T>, t: u64, stamp: impl Fn(&T) -> u64) -> (Option<T>, Option<T>) {
    let mut before = None;
    let mut after = None;
    for s in ring.iter() {
        if stamp(s) <= t {
            before = Some(*s);
        } else {
            after = Some(*s);
            break;
        }
    }
    (before, after)
}

fn nearest<T: Copy>(
    before: Option<T>,
    after: Option<T>,
    t: u64,
    stamp: impl Fn(&T) -> u64,
) -> Option<T> {
    match (before, after) {
        (Some(b), Some(a)) => Some(if t - stamp(&b) <= stamp(&a) - t { b } else { a }),
        (b, a) => b.or(a),
    }
}

/// Interpolates two poses at `t` (positions linearly, orientations by slerp on the short arc).
pub fn interpolate(a: &Pose, b: &Pose, t: u64) -> Pose {
    let (ta, tb) = (a.header.capture_ns, b.header.capture_ns);
    let alpha = if tb > ta {
        (t.saturating_sub(ta)) as f64 / (tb - ta) as f64
    } else {
        0.0
    };
    let pa = DVec3::from_array(a.position);
    let pb = DVec3::from_array(b.position);
    let qa = DQuat::from_array(a.orientation);
    let mut qb = DQuat::from_array(b.orientation);
    if qa.dot(qb) < 0.0 {
        qb = -qb;
    }
    let mut out = *a;
    out.position = pa.lerp(pb, alpha).to_array();
    out.orientation = qa.slerp(qb, alpha).normalize().to_array();
    out
}

#[derive(Debug)]
struct PoseStream {
    input: QueuedInput<Pose>,
    out: Output<Pose>,
    ring: Ring<Pose>,
    check: validate::Stream,
}

#[derive(Debug)]
struct HandStream {
    input: QueuedInput<HandJoints>,
    out: Output<HandJoints>,
    ring: Ring<HandJoints>,
    check: validate::Stream,
}

/// The resampler: poses, glove frames and RGB-D frames onto the node's own periodic grid.
#[derive(Debug)]
pub struct Resample {
    poses: [PoseStream; 3],
    hands: [HandStream; 2],
    rgbd: SliceInput<RgbdFrame>,
    rgbd_out: SliceOutput<RgbdFrame>,
    skew: Output<StreamSkew>,
    reasons: Reasons,
    rgbd_check: validate::Stream,
    /// The last two frames checked: (seq, passed).
    checked: [(u64, bool); 2],
    delay_ns: u64,
    max_gap_ns: u64,
    size: (u32, u32),
    names: [FrameName; MAX_SKEW_STREAMS],
    missing_total: u64,
}

const POSES: [&str; 3] = ["chest", "left_wrist", "right_wrist"];
const HANDS: [&str; 2] = ["left_hand", "right_hand"];

impl Operator for Resample {
    const KIND: &'static str = "transform.resample";
    type Config = ResampleConfig;
    type State = ();

    fn new(c: ResampleConfig, ports: &mut PortDecl) -> Result<Self, InitError> {
        if !(c.delay_ms.is_finite() && c.delay_ms >= 0.0) {
            return Err(InitError::config(
                "delay_ms",
                "must be a finite number >= 0",
            ));
        }
        if !(c.max_gap_ms.is_finite() && c.max_gap_ms > 0.0) {
            return Err(InitError::config(
                "max_gap_ms",
                "must be a finite number > 0",
            ));
        }
        if c.width == 0 || c.height == 0 || c.width > 8192 || c.height > 8192 {
            return Err(InitError::config(
                "width",
                "width and height must be 1..=8192",
            ));
        }
        let pose = |ports: &mut PortDecl, n: &str| PoseStream {
            input: ports.optional_queued_input(n),
            out: ports.output(n),
            ring: Ring::new(),
            check: validate::Stream::default(),
        };
        let hand = |ports: &mut PortDecl, n: &str| HandStream {
            input: ports.optional_queued_input(n),
            out: ports.output(n),
            ring: Ring::new(),
            check: validate::Stream::default(),
        };
        let poses = [
            pose(ports, POSES[0]),
            pose(ports, POSES[1]),
            pose(ports, POSES[2]),
        ];
        let hands = [hand(ports, HANDS[0]), hand(ports, HANDS[1])];
        let rgbd = ports.optional_slice_input("rgbd");
        let rgbd_out = ports.slice_output("rgbd", RgbdHeader::max_len(c.width, c.height));
        let skew = ports.output("skew");
        let reasons = Reasons::declare(ports);
        let mut names = [FrameName::default(); MAX_SKEW_STREAMS];
        for (dst, n) in names
            .iter_mut()
            .zip(POSES.iter().chain(&HANDS).chain(&["rgbd"]))
        {
            *dst = FrameName::new(n);
        }
        Ok(Self {
            poses,
            hands,
            rgbd,
            rgbd_out,
            skew,
            reasons,
            rgbd_check: validate::Stream::default(),
            checked: [(u64::MAX, false); 2],
            delay_ns: (c.delay_ms * 1e6) as u64,
            max_gap_ns: (c.max_gap_ms * 1e6) as u64,
            size: (c.width, c.height),
            names,
            missing_total: 0,
        })
    }

    fn step(&mut self, ctx: &mut Ctx<'_>) -> Result<Step, StepError> {
        let Some(t) = ctx.now_ns().checked_sub(self.delay_ns) else {
            return Ok(Step::Continue);
        };
        let mut skew = StreamSkew::zeroed();
        skew.header.capture_ns = t;
        skew.names = self.names;
        skew.count = 6;
        let reasons = self.reasons;
        let gap = self.max_gap_ns;

        for (i, s) in self.poses.iter_mut().enumerate() {
            let (ring, check) = (&mut s.ring, &mut s.check);
            ctx.for_each(&s.input, |p| {
                if let Some(p) = check.pose(ctx, &reasons, p) {
                    ring.push(p);
                }
            });
            let stamp = |p: &Pose| p.header.capture_ns;
            let (before, after) = bracket(&s.ring, t, stamp);
            let out = match (before, after) {
                (Some(b), Some(a)) if stamp(&a) - stamp(&b) <= gap => {
                    let mut p = interpolate(&b, &a, t);
                    p.header.capture_ns = t;
                    p.header.origin_ns = b.header.origin_ns.min(a.header.origin_ns);
                    Some((
                        p,
                        nearest(before, after, t, stamp).map_or(0, |n| stamp(&n) as i64 - t as i64),
                    ))
                }
                _ => nearest(before, after, t, stamp)
                    .filter(|n| stamp(n).abs_diff(t) <= gap)
                    .map(|n| (n, stamp(&n) as i64 - t as i64)),
            };
            skew.offset_ns[i] = match out {
                Some((p, off)) => {
                    ctx.send(&s.out, &p)?;
                    off
                }
                None => i64::MIN,
            };
        }

        for (i, s) in self.hands.iter_mut().enumerate() {
            let (ring, check) = (&mut s.ring, &mut s.check);
            ctx.for_each(&s.input, |h| {
                if let Some(h) = check.hand(ctx, &reasons, h) {
                    ring.push(h);
                }
            });
            let stamp = |h: &HandJoints| h.header.capture_ns;
            let (before, after) = bracket(&s.ring, t, stamp);
            let chosen = nearest(before, after, t, stamp).filter(|n| stamp(n).abs_diff(t) <= gap);
            skew.offset_ns[3 + i] = match chosen {
                Some(h) => {
                    ctx.send(&s.out, &h)?;
                    stamp(&h) as i64 - t as i64
                }
                None => i64::MIN,
            };
        }

        skew.offset_ns[5] = self.resample_rgbd(ctx, t)?;

        let (mut lo, mut hi) = (i64::MAX, i64::MIN);
        for &o in &skew.offset_ns[..6] {
            if o == i64::MIN {
                skew.missing += 1;
            } else {
                lo = lo.min(o);
                hi = hi.max(o);
            }
        }
        skew.spread_ns = if hi >= lo { hi - lo } else { 0 };
        self.missing_total += u64::from(skew.missing);
        ctx.send(&self.skew, &skew)?;
        Ok(Step::Continue)
    }
}

impl Resample {
    /// Publishes the colour of the frame nearest to `t` and the depth of the nearest frame that
    /// has depth (the L515 gives depth on every other colour frame), among the last two frames,
    /// held zero-copy. Returns the colour frame's offset from `t`.
    fn resample_rgbd(&mut self, ctx: &Ctx<'_>, t: u64) -> Result<i64, StepError> {
        let latest = ctx.slice(&self.rgbd);
        let previous = ctx.previous_slice(&self.rgbd);
        // Check each held frame once, oldest first, the first time it is seen (several frames
        // arrive between two steps, so a frame may be seen first as the previous one).
        for (h, bytes) in [previous, latest].into_iter().flatten() {
            if self.checked.iter().any(|c| c.0 == h.header.seq) {
                continue;
            }
            let ok = self
                .rgbd_check
                .rgbd(ctx, &self.reasons, h, bytes.len(), Some(self.size));
            self.checked = [self.checked[1], (h.header.seq, ok)];
        }
        let checked = self.checked;
        let is_valid = |h: &RgbdHeader| checked.iter().any(|&(seq, ok)| ok && seq == h.header.seq);
        let candidates = [previous, latest];
        let near = |h: &RgbdHeader| h.header.capture_ns.abs_diff(t);
        let colour = candidates
            .iter()
            .flatten()
            .filter(|(h, _)| is_valid(h) && near(h) <= self.max_gap_ns)
            .min_by_key(|(h, _)| near(h));
        let Some(&(ch, cbytes)) = colour else {
            return Ok(i64::MIN);
        };
        let depth = candidates
            .iter()
            .flatten()
            .filter(|(h, _)| {
                is_valid(h) && h.has_depth == 1 && h.depth_capture_ns.abs_diff(t) <= self.max_gap_ns
            })
            .min_by_key(|(h, _)| h.depth_capture_ns.abs_diff(t))
            .copied();
        let (clen, dlen) = (ch.color_len(), ch.width as usize * ch.height as usize * 2);
        let len = clen + if depth.is_some() { dlen } else { 0 };
        ctx.send_slice(&self.rgbd_out, len, |h, out| {
            *h = *ch;
            out[..clen].copy_from_slice(&cbytes[..clen]);
            match depth {
                Some((dh, dbytes)) => {
                    h.has_depth = 1;
                    h.depth_encoding = dh.depth_encoding;
                    h.depth_capture_ns = dh.depth_capture_ns;
                    let from = dh.color_len();
                    out[clen..clen + dlen].copy_from_slice(&dbytes[from..from + dlen]);
                    h.header.origin_ns = ch.header.origin_ns.min(dh.header.origin_ns);
                }
                None => {
                    h.has_depth = 0;
                    h.depth_capture_ns = 0;
                }
            }
            h.header.seq = 0;
            h.header.publish_ns = 0;
        })?;
        Ok(ch.header.capture_ns as i64 - t as i64)
    }
}
