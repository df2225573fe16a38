//! Closing a hand on a box: each finger curls joint after joint until it touches, the way a
//! grasping hand wraps an object, so the fingertips end on the object's surface.

use dexflow_schemas::Side;
use glam::DVec3;
use parry3d::math::Pose;
use parry3d::query;
use parry3d::shape::{Capsule, Cuboid};

use super::hand_model::{BONE_RADII, FINGERS, FingerAngles, HandAngles, finger_chain};
use super::rigid::Rigid;

/// Largest flexion tried per joint (proximal, medial, distal), rad.
const MAX_FLEX: [f64; 3] = [1.6, 1.9, 1.4];
/// Largest thumb flexion per joint, rad.
const MAX_THUMB_FLEX: [f64; 3] = [0.9, 1.0, 1.2];
/// Largest thumb opposition, rad.
const MAX_OPPOSITION: f64 = 2.5;
/// How much the distal joint flexes per radian of the medial joint.
const DISTAL_COUPLING: f64 = 0.6;
/// Gap below which a finger counts as touching, metres.
const TOUCH: f64 = 2e-4;

/// Distance from the skin of finger `finger` (its three phalanx capsules) to a box of half
/// extents `half` centred at the origin of the object frame; `hand_in_object` places the hand.
pub fn finger_clearance(
    side: Side,
    finger: usize,
    angles: &FingerAngles,
    hand_in_object: &Rigid,
    half: DVec3,
) -> f64 {
    let (p, _) = finger_chain(side, finger, angles);
    let cuboid = Cuboid::new(half.as_vec3());
    let mut d = f64::INFINITY;
    for k in 0..3 {
        let a = hand_in_object.apply(p[k]).as_vec3();
        let b = hand_in_object.apply(p[k + 1]).as_vec3();
        let capsule = Capsule::new(a, b, BONE_RADII[4 * finger + k + 1] as f32);
        let dist = query::distance(&Pose::IDENTITY, &capsule, &Pose::IDENTITY, &cuboid)
            .map(|r| f64::from(r.distance))
            .unwrap_or(f64::INFINITY);
        d = d.min(dist);
    }
    d
}

/// The smallest value in `[lo, hi]` at which `touches` first holds, scanning then bisecting;
/// `hi` when it never does.
fn first_touch(lo: f64, hi: f64, mut touches: impl FnMut(f64) -> bool) -> f64 {
    if hi <= lo || touches(lo) {
        return lo;
    }
    const SCAN: usize = 48;
    let mut prev = lo;
    for i in 1..=SCAN {
        let x = lo + (hi - lo) * i as f64 / SCAN as f64;
        if touches(x) {
            let (mut a, mut b) = (prev, x);
            for _ in 0..30 {
                let m = 0.5 * (a + b);
                if touches(m) {
                    b = m;
                } else {
                    a = m;
                }
            }
            return a;
        }
        prev = x;
    }
    hi
}

/// Curls the proximal, medial and distal joints of a finger in turn, each until some part of the
/// finger meets the box (the distal joint follows the medial one, as tendons couple them).
fn curl_until_touch(
    side: Side,
    finger: usize,
    from: FingerAngles,
    hand_in_object: &Rigid,
    half: DVec3,
) -> FingerAngles {
    let touches =
        |a: &FingerAngles| finger_clearance(side, finger, a, hand_in_object, half) <= TOUCH;
    let max = if finger == 0 {
        MAX_THUMB_FLEX
    } else {
        MAX_FLEX
    };
    let mut a = from;
    for (k, &max) in max.iter().enumerate() {
        let base = a;
        let pose = |x: f64| {
            let mut t = base;
            t.flex[k] = x;
            if k == 1 {
                t.flex[2] = base.flex[2] + DISTAL_COUPLING * (x - base.flex[1]);
            }
            t
        };
        a = pose(first_touch(base.flex[k], max, |x| touches(&pose(x))));
    }
    a
}

/// Distance from the fingertip's skin to the box, metres (negative inside).
fn tip_gap(
    side: Side,
    finger: usize,
    a: &FingerAngles,
    hand_in_object: &Rigid,
    half: DVec3,
) -> f64 {
    let (p, _) = finger_chain(side, finger, a);
    let tip = hand_in_object.apply(p[3]);
    let q = tip.abs() - half;
    q.max(DVec3::ZERO).length() + q.max_element().min(0.0) - BONE_RADII[4 * finger + 3]
}

/// Closes every finger of `open` on the box until it touches. The fingers curl joint after joint
/// until they meet the box. The thumb first turns under the palm (opposition) by the angle, among
/// those that leave it clear of the box, from which curling brings its tip onto the surface of
/// the box's back face (+z), nearest its middle.
pub fn close_on_box(
    side: Side,
    open: &HandAngles,
    hand_in_object: &Rigid,
    half: DVec3,
) -> HandAngles {
    let mut out = *open;
    for f in 1..FINGERS {
        out.fingers[f] = curl_until_touch(side, f, open.fingers[f], hand_in_object, half);
    }
    let thumb = open.fingers[0];
    let clear = |a: &FingerAngles| finger_clearance(side, 0, a, hand_in_object, half) > TOUCH;
    let mut best: Option<(f64, FingerAngles)> = None;
    let consider = |opposition: f64, best: &mut Option<(f64, FingerAngles)>| {
        let start = FingerAngles {
            opposition,
            ..thumb
        };
        if !clear(&start) {
            return;
        }
        let a = curl_until_touch(side, 0, start, hand_in_object, half);
        // Touching, and wrapped round to the middle of the back face (+z, towards the person).
        let (p, _) = finger_chain(side, 0, &a);
        let tip = hand_in_object.apply(p[3]);
        let off_centre = (tip.x * tip.x + tip.y * tip.y).sqrt();
        let score = tip_gap(side, 0, &a, hand_in_object, half).abs() + 0.25 * off_centre;
        if best.is_none_or(|(g, _)| score < g) {
            *best = Some((score, a));
        }
    };
    const COARSE: usize = 24;
    let step = (MAX_OPPOSITION - thumb.opposition) / COARSE as f64;
    for i in 0..=COARSE {
        consider(thumb.opposition + step * i as f64, &mut best);
    }
    if let Some((_, a)) = best {
        let centre = a.opposition;
        for i in 0..=8 {
            let x = centre + step * (i as f64 / 8.0 - 0.5);
            if x >= thumb.opposition && x <= MAX_OPPOSITION {
                consider(x, &mut best);
            }
        }
    }
    out.fingers[0] = best.map_or(thumb, |(_, a)| a);
    out
}
