//! RGB-D frames to coloured point clouds in the world frame, as DexCap's policy consumes them:
//! depth back-projected with the colour intrinsics (depth is aligned to colour), moved into the
//! world frame with the chest pose and the chest-to-camera extrinsic, cut at `max_depth_m`,
//! points below the table plane removed, and uniformly downsampled to K points, written straight
//! into the output slice.
//!
//! Downsampling is uniform over the valid points in image order: point `i` of `K` is valid point
//! `floor(i * N / K)`. It is deterministic (two runs over a frame give the same cloud) and spreads
//! the K points evenly over the visible surface.

use dexflow_runtime::operator::*;
use dexflow_schemas::{ColoredPoint, FrameName, Message, PointCloud, Pose, RgbdFrame, RgbdHeader};
use glam::{DAffine3, DMat3, DQuat, DVec3, Mat3A, Vec3A};
use schemars::JsonSchema;
use serde::Deserialize;

use crate::transforms::resample::interpolate;
use crate::validate::{self, Reasons};

/// Config of [`PointCloudOp`].
#[derive(Debug, Clone, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct PointCloudConfig {
    /// Points per cloud (K): 1000 for the policy, 5000 for datasets.
    #[serde(default = "default_points")]
    pub points: usize,
    /// Depth beyond this is dropped, metres.
    #[serde(default = "default_max_depth")]
    pub max_depth_m: f64,
    /// The table plane in the world frame, `[a, b, c, d]` with `a x + b y + c z + d = 0` and the
    /// normal pointing up; points with `a x + b y + c z + d < table_margin_m` are removed.
    /// `null` keeps everything.
    #[serde(default = "default_table")]
    pub table_plane: Option<[f64; 4]>,
    /// Points this close above the table are removed too (the table surface itself), metres.
    #[serde(default = "default_margin")]
    pub table_margin_m: f64,
    /// The camera's optical frame in the chest frame: rotation matrix, row-major.
    #[serde(default = "default_rotation")]
    pub camera_rotation: [[f64; 3]; 3],
    /// The camera's optical frame in the chest frame: translation, metres.
    #[serde(default = "default_translation")]
    pub camera_translation_m: [f64; 3],
    /// Expected frame width.
    #[serde(default = "default_width")]
    pub width: u32,
    /// Expected frame height.
    #[serde(default = "default_height")]
    pub height: u32,
}
fn default_points() -> usize {
    1000
}
fn default_max_depth() -> f64 {
    1.0
}
fn default_table() -> Option<[f64; 4]> {
    // The world frame is the chest T265's at start (+y up); the table top about 0.45 m below it.
    Some([0.0, 1.0, 0.0, 0.45])
}
fn default_margin() -> f64 {
    0.005
}
fn default_rotation() -> [[f64; 3]; 3] {
    // DOMAIN.md: chest T265 -> L515, R = diag(1, -1, -1).
    [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]]
}
fn default_translation() -> [f64; 3] {
    [0.0, 0.076, 0.0]
}
fn default_width() -> u32 {
    1280
}
fn default_height() -> u32 {
    720
}

/// The fixed parameters of the back-projection, derived from the config once.
#[derive(Debug, Clone)]
pub struct Params {
    /// Points per cloud.
    pub points: usize,
    /// Depth cut, in the frame's depth units (mm).
    pub max_depth_units: u16,
    /// Table plane (unit normal, offset) and margin.
    pub table: Option<(Vec3A, f32)>,
    /// Camera in chest.
    pub camera_in_chest: DAffine3,
}

impl Params {
    /// From a config (the depth scale comes from each frame, assumed 1 mm here).
    pub fn from_config(c: &PointCloudConfig) -> Self {
        let table = c.table_plane.map(|[a, b, cc, d]| {
            let n = DVec3::new(a, b, cc);
            let len = n.length();
            (
                Vec3A::from((n / len).as_vec3()),
                ((d / len) - c.table_margin_m) as f32,
            )
        });
        let r = c.camera_rotation;
        let rot = DMat3::from_cols(
            DVec3::new(r[0][0], r[1][0], r[2][0]),
            DVec3::new(r[0][1], r[1][1], r[2][1]),
            DVec3::new(r[0][2], r[1][2], r[2][2]),
        );
        Self {
            points: c.points,
            max_depth_units: (c.max_depth_m * 1000.0).round().clamp(0.0, 65535.0) as u16,
            table,
            camera_in_chest: DAffine3::from_mat3_translation(
                rot,
                DVec3::from_array(c.camera_translation_m),
            ),
        }
    }
}

/// The camera's pose in the world for a chest pose.
pub fn camera_in_world(chest: &Pose, params: &Params) -> DAffine3 {
    let world_chest = DAffine3::from_rotation_translation(
        DQuat::from_array(chest.orientation).normalize(),
        DVec3::from_array(chest.position),
    );
    world_chest * params.camera_in_chest
}

fn depth_at(bytes: &[u8], offset: usize, i: usize) -> u16 {
    u16::from_le_bytes([bytes[offset + 2 * i], bytes[offset + 2 * i + 1]])
}

/// Builds the cloud of one frame into `out` (at most `params.points` points); returns how many
/// points were written. `valid` is scratch space, reused across frames (no allocation once it
/// has grown to a frame's size). `rays_x[u]`, `rays_y[v]` are the normalised image coordinates.
pub fn cloud_into(
    h: &RgbdHeader,
    bytes: &[u8],
    camera: &DAffine3,
    params: &Params,
    rays: (&[f32], &[f32]),
    valid: &mut Vec<u32>,
    out: &mut [ColoredPoint],
) -> usize {
    let (w, ht) = (h.width as usize, h.height as usize);
    let depth_off = h.color_len();
    let scale = h.depth_scale_m as f32;
    let rot = Mat3A::from(camera.matrix3.as_mat3());
    let trans = Vec3A::from(camera.translation.as_vec3());
    // The plane test in camera coordinates: n_w . (R p + t) + d = (R^T n_w) . p + (n_w . t + d).
    let plane = params
        .table
        .map(|(n, d)| (rot.transpose() * n, n.dot(trans) + d));
    let (rx, ry) = rays;
    valid.clear();
    for (v, &y) in ry.iter().enumerate().take(ht) {
        let row = v * w;
        for (u, &x) in rx.iter().enumerate().take(w) {
            let d = depth_at(bytes, depth_off, row + u);
            if d == 0 || d > params.max_depth_units {
                continue;
            }
            let z = f32::from(d) * scale;
            let p = Vec3A::new(x * z, y * z, z);
            if let Some((n, c)) = plane
                && n.dot(p) + c < 0.0
            {
                continue;
            }
            valid.push((row + u) as u32);
        }
    }
    let n = valid.len();
    let k = params.points.min(n).min(out.len());
    for (i, dst) in out.iter_mut().take(k).enumerate() {
        let pix = valid[i * n / k] as usize;
        let (u, v) = (pix % w, pix / w);
        let z = f32::from(depth_at(bytes, depth_off, pix)) * scale;
        let p = rot * Vec3A::new(rx[u] * z, ry[v] * z, z) + trans;
        let c = &bytes[pix * 3..pix * 3 + 3];
        *dst = ColoredPoint {
            xyz: p.to_array(),
            rgb: [
                f32::from(c[0]) / 255.0,
                f32::from(c[1]) / 255.0,
                f32::from(c[2]) / 255.0,
            ],
        };
    }
    k
}

/// The same cloud computed plainly: every pixel back-projected into the world in f64, filtered,
/// then sampled. The correctness oracle of the tests and the baseline of the benchmark.
pub fn reference_cloud(
    h: &RgbdHeader,
    bytes: &[u8],
    camera: &DAffine3,
    params: &Params,
) -> Vec<ColoredPoint> {
    let (w, ht) = (h.width as usize, h.height as usize);
    let k = &h.intrinsics;
    let mut all = Vec::new();
    for v in 0..ht {
        for u in 0..w {
            let i = v * w + u;
            let d = depth_at(bytes, h.color_len(), i);
            if d == 0 || d > params.max_depth_units {
                continue;
            }
            let z = f64::from(d) * h.depth_scale_m;
            let cam = DVec3::new(
                (u as f64 - k.cx) / k.fx * z,
                (v as f64 - k.cy) / k.fy * z,
                z,
            );
            let world = camera.transform_point3(cam);
            if let Some((n, c)) = params.table
                && f64::from(n.dot(Vec3A::from(world.as_vec3()))) + f64::from(c) < 0.0
            {
                continue;
            }
            let c = &bytes[i * 3..i * 3 + 3];
            all.push(ColoredPoint {
                xyz: world.as_vec3().to_array(),
                rgb: [
                    f32::from(c[0]) / 255.0,
                    f32::from(c[1]) / 255.0,
                    f32::from(c[2]) / 255.0,
                ],
            });
        }
    }
    let n = all.len();
    let k = params.points.min(n);
    (0..k).map(|i| all[i * n / k]).collect()
}

/// Normalised image coordinates per column and per row.
pub fn rays(h: &RgbdHeader) -> (Vec<f32>, Vec<f32>) {
    let k = &h.intrinsics;
    let rx = (0..h.width)
        .map(|u| ((f64::from(u) - k.cx) / k.fx) as f32)
        .collect();
    let ry = (0..h.height)
        .map(|v| ((f64::from(v) - k.cy) / k.fy) as f32)
        .collect();
    (rx, ry)
}

const CHEST_RING: usize = 16;

/// The point-cloud operator.
#[derive(Debug)]
pub struct PointCloudOp {
    rgbd: SliceInput<RgbdFrame>,
    chest: Input<Pose>,
    out: SliceOutput<PointCloud>,
    params: Params,
    size: (u32, u32),
    reasons: Reasons,
    check: validate::Stream,
    chest_check: validate::Stream,
    chest_ring: [Option<Pose>; CHEST_RING],
    chest_next: usize,
    rays: (Vec<f32>, Vec<f32>),
    rays_for: Option<(u64, u64, u64, u64)>,
    valid: Vec<u32>,
    no_pose: RejectReason,
    last_seq: Option<u64>,
}

impl Operator for PointCloudOp {
    const KIND: &'static str = "transform.pointcloud";
    type Config = PointCloudConfig;
    type State = ();

    fn new(c: PointCloudConfig, ports: &mut PortDecl) -> Result<Self, InitError> {
        if c.points == 0 || c.points > 1 << 20 {
            return Err(InitError::config("points", "must be 1..=1048576"));
        }
        if !(c.max_depth_m.is_finite() && c.max_depth_m > 0.0 && c.max_depth_m <= 65.0) {
            return Err(InitError::config(
                "max_depth_m",
                "must be a finite number in (0, 65]",
            ));
        }
        if let Some(p) = c.table_plane
            && (p.iter().any(|v| !v.is_finite()) || p[..3].iter().all(|v| *v == 0.0))
        {
            return Err(InitError::config(
                "table_plane",
                "must be four finite numbers with a non-zero normal",
            ));
        }
        let r = DMat3::from_cols_array_2d(&c.camera_rotation);
        if (r * r.transpose() - DMat3::IDENTITY)
            .to_cols_array()
            .iter()
            .any(|v| v.abs() > 1e-6)
            || (r.determinant() - 1.0).abs() > 1e-6
        {
            return Err(InitError::config(
                "camera_rotation",
                "must be a rotation matrix (orthonormal, determinant +1)",
            ));
        }
        if c.width == 0 || c.height == 0 || c.width > 8192 || c.height > 8192 {
            return Err(InitError::config(
                "width",
                "width and height must be 1..=8192",
            ));
        }
        let reasons = Reasons::declare(ports);
        Ok(Self {
            rgbd: ports.slice_input("rgbd"),
            chest: ports.optional_input("chest"),
            out: ports.slice_output("points", c.points),
            params: Params::from_config(&c),
            size: (c.width, c.height),
            reasons,
            check: validate::Stream::default(),
            chest_check: validate::Stream::default(),
            chest_ring: [None; CHEST_RING],
            chest_next: 0,
            rays: (Vec::new(), Vec::new()),
            rays_for: None,
            valid: Vec::new(),
            no_pose: ports.reject_reason("no_chest_pose_near_frame"),
            last_seq: None,
        })
    }

    fn start(&mut self) -> Result<(), InitError> {
        // Scratch for a whole frame, so steps never allocate.
        self.valid = Vec::with_capacity(self.size.0 as usize * self.size.1 as usize);
        Ok(())
    }

    fn step(&mut self, ctx: &mut Ctx<'_>) -> Result<Step, StepError> {
        if let Some(p) = ctx.fresh(&self.chest)
            && let Some(p) = self.chest_check.pose(ctx, &self.reasons, p)
        {
            self.chest_ring[self.chest_next % CHEST_RING] = Some(p);
            self.chest_next += 1;
        }
        let Some((h, bytes)) = ctx.fresh_slice(&self.rgbd) else {
            return Ok(Step::Continue);
        };
        if self.last_seq == Some(h.header.seq) {
            return Ok(Step::Continue);
        }
        self.last_seq = Some(h.header.seq);
        if !self
            .check
            .rgbd(ctx, &self.reasons, h, bytes.len(), Some(self.size))
            || h.has_depth != 1
        {
            return Ok(Step::Continue);
        }
        let chest = if ctx.is_connected(&self.chest) {
            match self.chest_at(h.depth_capture_ns) {
                Some(p) => p,
                None => {
                    ctx.reject(self.no_pose);
                    return Ok(Step::Continue);
                }
            }
        } else {
            let mut p = Pose::zeroed();
            p.orientation = [0.0, 0.0, 0.0, 1.0];
            p
        };
        let k = &h.intrinsics;
        let key = (
            k.fx.to_bits(),
            k.fy.to_bits(),
            k.cx.to_bits(),
            k.cy.to_bits(),
        );
        if self.rays_for != Some(key) || self.rays.0.len() != h.width as usize {
            // Only when the intrinsics change (the first frame): not a per-step allocation.
            self.rays = rays(h);
            self.rays_for = Some(key);
        }
        let camera = camera_in_world(&chest, &self.params);
        let (params, rays, valid) = (
            &self.params,
            (&self.rays.0[..], &self.rays.1[..]),
            &mut self.valid,
        );
        let mut written = 0;
        let capture = h.depth_capture_ns.max(1);
        let origin = h.header.origin_ns.min(chest.header.origin_ns.max(1)).max(1);
        ctx.send_slice(&self.out, params.points, |ph, pts| {
            written = cloud_into(h, bytes, &camera, params, rays, valid, pts);
            ph.frame_id = FrameName::new("world");
            ph.count = written as u32;
            ph.header.capture_ns = capture;
            ph.header.origin_ns = origin;
        })?;
        Ok(Step::Continue)
    }
}

impl PointCloudOp {
    /// The chest pose at `t`, interpolated between the held poses that bracket it (or the
    /// nearest within 50 ms).
    fn chest_at(&self, t: u64) -> Option<Pose> {
        let mut before: Option<Pose> = None;
        let mut after: Option<Pose> = None;
        for p in self.chest_ring.iter().flatten() {
            let c = p.header.capture_ns;
            if c <= t && before.is_none_or(|b| c > b.header.capture_ns) {
                before = Some(*p);
            }
            if c > t && after.is_none_or(|a| c < a.header.capture_ns) {
                after = Some(*p);
            }
        }
        const NEAR: u64 = 50_000_000;
        match (before, after) {
            (Some(b), Some(a)) if a.header.capture_ns - b.header.capture_ns <= 2 * NEAR => {
                Some(interpolate(&b, &a, t))
            }
            (b, a) => [b, a]
                .into_iter()
                .flatten()
                .filter(|p| p.header.capture_ns.abs_diff(t) <= NEAR)
                .min_by_key(|p| p.header.capture_ns.abs_diff(t)),
        }
    }
}

/// A synthetic RGB-D frame of known geometry, for tests and benchmarks: a horizontal table
/// `table_below_camera_m` below the optical centre (grey), and a box face `box_depth_m` in front
/// of the camera covering the centre fifth of the image (red), with default intrinsics scaled to
/// the size. Returns the header and the bytes (colour, then depth in mm).
pub fn synthetic_frame(
    width: u32,
    height: u32,
    table_below_camera_m: f64,
    box_depth_m: f64,
) -> (RgbdHeader, Vec<u8>) {
    let sx = f64::from(width) / 1280.0;
    let sy = f64::from(height) / 720.0;
    let h = RgbdHeader {
        width,
        height,
        color_encoding: dexflow_schemas::COLOR_RGB8,
        depth_encoding: dexflow_schemas::DEPTH_U16_MM,
        has_depth: 1,
        depth_scale_m: 0.001,
        intrinsics: dexflow_schemas::Intrinsics {
            fx: 898.2010 * sx,
            fy: 897.8667 * sy,
            cx: 657.4981 * sx,
            cy: 364.3095 * sy,
        },
        frame_id: FrameName::new("camera"),
        ..Default::default()
    };
    let (w, ht) = (width as usize, height as usize);
    let mut bytes = vec![0u8; h.color_len() + w * ht * 2];
    let k = h.intrinsics;
    for v in 0..ht {
        let yn = (v as f64 - k.cy) / k.fy;
        for u in 0..w {
            let i = v * w + u;
            let in_box = u > 2 * w / 5 && u < 3 * w / 5 && v > 2 * ht / 5 && v < 3 * ht / 5;
            let (depth_m, rgb) = if in_box {
                (box_depth_m, [200u8, 30, 30])
            } else if yn > 1e-6 {
                (table_below_camera_m / yn, [120u8, 120, 120])
            } else {
                (0.0, [0u8, 0, 0])
            };
            let mm = if depth_m > 0.0 && depth_m < 65.0 {
                (depth_m * 1000.0).round() as u16
            } else {
                0
            };
            bytes[i * 3..i * 3 + 3].copy_from_slice(&rgb);
            let d = h.color_len() + 2 * i;
            bytes[d..d + 2].copy_from_slice(&mm.to_le_bytes());
        }
    }
    (h, bytes)
}
