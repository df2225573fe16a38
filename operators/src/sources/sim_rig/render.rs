//! The simulated L515: colour and aligned depth rendered by casting one ray per pixel into the
//! scene. The table is intersected analytically at every pixel; the object and the hands
//! (capsules along the 20 bones and a palm box, placed by the published joints) are cast with
//! parry3d, each only at the pixels inside its projected [`Footprint`], nearest shapes first.
//! Depth and colour come from the same hit, so they agree pixel for pixel.
//!
//! Rays: pixel `(u, v)` (column, row; centres at integer coordinates) looks along
//! `((u - cx) / fx, (v - cy) / fy, 1)` in the camera's optical frame, so a ray's parameter at a
//! hit is the depth along the optical axis. Depth is that z in millimetres, rounded, 0 where
//! nothing is hit within the range. Colour is albedo x (ambient + diffuse Lambert) under one
//! light fixed in the room.

use dexflow_schemas::{Intrinsics, Side};
use glam::{DVec3, Mat3, Vec3};
use parry3d::query::{Ray, RayCast};
use parry3d::shape::{Capsule, Cuboid};

use super::footprint::Footprint;
use super::hand_model::{BONE_RADII, BONES, PALM_HALF_EXTENTS, WRIST, palm_box};
use super::rigid::Rigid;
use super::scene::{Scene, SceneState};

/// Colour of pixels where nothing is hit (they have no depth either).
pub const BACKGROUND: [u8; 3] = [12, 14, 20];
/// Albedo of skin, 0..1 (a pixel is albedo x shade x 255, shade in [`AMBIENT`, 1]).
pub const SKIN: [f32; 3] = [0.90, 0.70, 0.58];
/// Albedo of the object.
pub const OBJECT: [f32; 3] = [0.80, 0.16, 0.12];
/// Albedos of the table's light and dark squares.
pub const TABLE: [[f32; 3]; 2] = [[0.58, 0.62, 0.68], [0.44, 0.48, 0.55]];
/// Side of the table's checker squares, metres.
pub const TABLE_SQUARE_M: f32 = 0.05;
/// Shade of a surface facing away from the light.
pub const AMBIENT: f32 = 0.35;
/// Direction towards the light, room frame (above, to the right of and behind the person).
pub const LIGHT_ROOM: [f64; 3] = [0.3, 1.0, 0.5];
/// Nothing closer than this to the camera is drawn, metres.
const NEAR: f32 = 0.02;
/// Pixels at each end of a row's table interval that get the full hit test.
const EDGE: usize = 4;
/// Length of a finger's wrist-to-knuckle capsule that is cast, from the wrist, metres.
const METACARPAL_SHOWN: f32 = 0.012;
/// Shapes of a frame: the object, and per hand 20 bones and the palm.
const SHAPES: usize = 1 + 2 * 21;

/// `x` rounded to the nearest integer (ties to even), as the low bits of the result, for `|x|`
/// below 2^22. Adding 1.5 x 2^23 leaves the integer part in the mantissa's low bits; unlike an
/// `as` cast this is one add and a bit cast, so the per-pixel loops vectorise.
#[inline]
fn round_bits(x: f32) -> u32 {
    (x + 12_582_912.0).to_bits()
}

/// Writes depths (metres, infinite where nothing was hit) as little-endian u16 millimetres, 0
/// beyond `max`.
fn depth_to_mm(zbuf: &[f32], out: &mut [u8], max: f32) {
    for (o, &z) in out.chunks_exact_mut(2).zip(zbuf) {
        let mm = if z <= max {
            round_bits(z * 1000.0) as u16
        } else {
            0
        };
        o[0] = mm as u8;
        o[1] = (mm >> 8) as u8;
    }
}

/// The colour of `albedo` at shade `s`.
fn shade(albedo: [f32; 3], s: f32) -> [u8; 3] {
    let c = |a: f32| round_bits((a * s * 255.0).clamp(0.0, 255.0)) as u8;
    [c(albedo[0]), c(albedo[1]), c(albedo[2])]
}

/// One shape of a frame, camera frame.
#[derive(Debug, Clone, Copy)]
enum Geometry {
    Capsule {
        a: Vec3,
        b: Vec3,
        radius: f32,
    },
    Box {
        rotation: Mat3,
        centre: Vec3,
        half: Vec3,
    },
}

#[derive(Debug, Clone, Copy)]
struct Shape {
    geometry: Geometry,
    albedo: [f32; 3],
    /// Smallest camera z of any of its points: a pixel already nearer is skipped.
    z_near: f32,
}

impl Shape {
    fn capsule(a: Vec3, b: Vec3, radius: f32, albedo: [f32; 3]) -> Self {
        Self {
            geometry: Geometry::Capsule { a, b, radius },
            albedo,
            z_near: a.z.min(b.z) - radius,
        }
    }
    fn cuboid(pose: &Rigid, half: Vec3, albedo: [f32; 3]) -> Self {
        let rotation = Mat3::from_quat(pose.rotation.as_quat());
        let centre = pose.translation.as_vec3();
        let extent_z = rotation.row(2).abs().dot(half);
        Self {
            geometry: Geometry::Box {
                rotation,
                centre,
                half,
            },
            albedo,
            z_near: centre.z - extent_z,
        }
    }
}

/// Renders frames of one size. It owns the per-pixel ray directions (one x per column, one y
/// per row), a depth buffer and two rows of scratch, allocated once: rendering allocates nothing.
///
/// ```
/// use dexflow_operators::sources::sim_rig::{Renderer, Scene, SimRigConfig};
/// let config = SimRigConfig { width: 160, height: 90, ..SimRigConfig::default() };
/// let scene = Scene::new(&config);
/// let mut r = Renderer::new(160, 90, config.resolved_intrinsics(), config.max_depth_m);
/// let mut colour = vec![0u8; r.color_len()];
/// let mut depth = vec![0u8; r.depth_len()];
/// r.render(&scene, &scene.state_at(0.0), &mut colour, Some(&mut depth));
/// let centre = 45 * 160 + 80; // the table, about 0.8 m away
/// let mm = u16::from_le_bytes([depth[2 * centre], depth[2 * centre + 1]]);
/// assert!((600..1000).contains(&mm), "{mm}");
/// ```
#[derive(Debug)]
pub struct Renderer {
    width: usize,
    height: usize,
    ray_x: Vec<f32>,
    ray_y: Vec<f32>,
    zbuf: Vec<f32>,
    background: Vec<u8>,
    row_rgb: Vec<u32>,
    intrinsics: [f32; 4],
    max_depth: f32,
    light: Vec3,
    exhaustive: bool,
}

impl Renderer {
    /// A renderer for `width` x `height` frames seen with `intrinsics`; returns beyond
    /// `max_depth_m` read as none.
    pub fn new(width: u32, height: u32, intrinsics: Intrinsics, max_depth_m: f64) -> Self {
        let (w, h) = (width as usize, height as usize);
        let ray_x = (0..w)
            .map(|u| ((u as f64 - intrinsics.cx) / intrinsics.fx) as f32)
            .collect();
        let ray_y = (0..h)
            .map(|v| ((v as f64 - intrinsics.cy) / intrinsics.fy) as f32)
            .collect();
        Self {
            width: w,
            height: h,
            ray_x,
            ray_y,
            zbuf: vec![f32::INFINITY; w * h],
            background: BACKGROUND.repeat(w),
            row_rgb: vec![0; w],
            intrinsics: [
                intrinsics.fx as f32,
                intrinsics.fy as f32,
                intrinsics.cx as f32,
                intrinsics.cy as f32,
            ],
            max_depth: max_depth_m as f32,
            light: Vec3::Y,
            exhaustive: false,
        }
    }

    /// Casts every ray of every shape (whole capsules, every pixel, no footprints and no
    /// pre-tests): far slower, the same image, the reference the fast path is tested against.
    pub fn set_exhaustive(&mut self, yes: bool) {
        self.exhaustive = yes;
    }

    /// Bytes of the colour image (RGB8, row major).
    pub fn color_len(&self) -> usize {
        self.width * self.height * 3
    }

    /// Bytes of the depth image (u16 millimetres, little-endian, row major).
    pub fn depth_len(&self) -> usize {
        self.width * self.height * 2
    }

    /// Renders `state` into `colour` (at least [`Renderer::color_len`] bytes) and, when given,
    /// `depth` (at least [`Renderer::depth_len`] bytes). Every byte of both is written.
    pub fn render(
        &mut self,
        scene: &Scene,
        state: &SceneState,
        colour: &mut [u8],
        depth: Option<&mut [u8]>,
    ) {
        let n = self.width * self.height;
        let colour = &mut colour[..n * 3];
        let camera_from_world = state.camera.inverse();
        let camera_from_room = camera_from_world.then(&scene.world_from_room);
        self.light = camera_from_room
            .apply_vector(DVec3::from_array(LIGHT_ROOM).normalize())
            .as_vec3();

        self.draw_table(scene, &camera_from_room, colour);

        let mut shapes = [Shape::capsule(Vec3::ZERO, Vec3::ZERO, 0.0, SKIN); SHAPES];
        shapes[0] = Shape::cuboid(
            &camera_from_world.then(&state.object),
            scene.object_half_extents.as_vec3(),
            OBJECT,
        );
        let palm_half = Vec3::from_array(PALM_HALF_EXTENTS.map(|v| v as f32));
        let mut k = 1;
        for side in [Side::Left, Side::Right] {
            let hand = state.hand(side);
            let palm = camera_from_world.then(&palm_box(side, &hand.wrist()));
            shapes[k] = Shape::cuboid(&palm, palm_half, SKIN);
            k += 1;
            for (bone, (&(i, j), &radius)) in BONES.iter().zip(&BONE_RADII).enumerate() {
                let a = camera_from_world.apply(hand.positions[i]).as_vec3();
                let mut b = camera_from_world.apply(hand.positions[j]).as_vec3();
                if !self.exhaustive && i == WRIST && bone >= 4 {
                    // A finger's wrist-to-knuckle capsule lies inside the palm box but for its
                    // end spheres, and the knuckle's belongs to the proximal bone too: only the
                    // part by the wrist can show, so only that is cast (the image is the same).
                    let e = b - a;
                    b = a + e * (METACARPAL_SHOWN / e.length().max(METACARPAL_SHOWN));
                }
                shapes[k] = Shape::capsule(a, b, radius as f32, SKIN);
                k += 1;
            }
        }
        // Nearest first, so farther shapes skip the pixels already covered.
        shapes.sort_unstable_by(|a, b| a.z_near.total_cmp(&b.z_near));
        for shape in &shapes {
            self.draw(shape, colour);
        }

        if let Some(depth) = depth {
            depth_to_mm(&self.zbuf, &mut depth[..n * 2], self.max_depth);
        }
    }

    /// Every pixel: the table top where the ray meets it within range, the background elsewhere.
    fn draw_table(&mut self, scene: &Scene, camera_from_room: &Rigid, colour: &mut [u8]) {
        let t = &scene.table;
        let r = camera_from_room;
        let normal = r.apply_vector(DVec3::Y).as_vec3();
        let e1 = r.apply_vector(DVec3::X).as_vec3();
        let e2 = r.apply_vector(DVec3::Z).as_vec3();
        let origin = r.apply(DVec3::new(0.0, t.top_y, 0.0)).as_vec3();
        let d = normal.dot(origin);
        let (o1, o2) = (e1.dot(origin), e2.dot(origin));
        let (half_w, near, far) = (t.half_width as f32, t.near_z as f32, t.far_z as f32);
        let s = AMBIENT + (1.0 - AMBIENT) * normal.dot(self.light).max(0.0);
        let palette = [BACKGROUND, shade(TABLE[0], s), shade(TABLE[1], s)];
        let packed = palette.map(|[r, g, b]| u32::from_le_bytes([r, g, b, 0]));
        let inv_square = 1.0 / TABLE_SQUARE_M;
        let max = self.max_depth;
        let w = self.width;
        let [fx, _, cx, _] = self.intrinsics;
        for (v, &y) in self.ray_y.iter().enumerate() {
            let a = normal.y * y + normal.z;
            let b1 = e1.y * y + e1.z;
            let b2 = e2.y * y + e2.z;
            let zrow = &mut self.zbuf[v * w..(v + 1) * w];
            let crow = &mut colour[v * w * 3..(v + 1) * w * 3];
            // On a row the table is one interval of pixels: each condition of a hit is linear in
            // the ray's x once multiplied by the (negative) denominator. The pixels outside it,
            // with one of margin, are background.
            let mut lo = f32::NEG_INFINITY;
            let mut hi = f32::INFINITY;
            let mut empty = false;
            for (alpha, beta) in [
                (normal.x, a),
                (max * normal.x, max * a - d),
                (-NEAR * normal.x, d - NEAR * a),
                (
                    (half_w + o1) * normal.x - d * e1.x,
                    (half_w + o1) * a - d * b1,
                ),
                (
                    d * e1.x - (o1 - half_w) * normal.x,
                    d * b1 - (o1 - half_w) * a,
                ),
                ((near + o2) * normal.x - d * e2.x, (near + o2) * a - d * b2),
                (d * e2.x - (far + o2) * normal.x, d * b2 - (far + o2) * a),
            ] {
                // alpha x + beta <= 0
                if alpha > 0.0 {
                    hi = hi.min(-beta / alpha);
                } else if alpha < 0.0 {
                    lo = lo.max(-beta / alpha);
                } else if beta > 0.0 {
                    empty = true;
                }
            }
            let (c0, c1) = if empty || lo > hi {
                (0, 0)
            } else {
                let c0 = (fx * lo + cx - 1.0).floor().clamp(0.0, w as f32) as usize;
                let c1 = (fx * hi + cx + 2.0).ceil().clamp(0.0, w as f32) as usize;
                (c0, c1.max(c0))
            };
            zrow[..c0].fill(f32::INFINITY);
            zrow[c1..].fill(f32::INFINITY);
            crow[..3 * c0].copy_from_slice(&self.background[..3 * c0]);
            crow[3 * c1..].copy_from_slice(&self.background[3 * c1..]);
            if c0 == c1 {
                continue;
            }
            let xs = &self.ray_x[c0..c1];
            let zs = &mut zrow[c0..c1];
            let cs = &mut crow[3 * c0..3 * c1];
            // The margin pixels at both ends get the full test; between them every pixel lies
            // within the interval (by more than the rounding of its ends), so only the depth and
            // the square are computed, four pixels (twelve bytes, three words) at a time,
            // branch-free so that it vectorises.
            let n = c1 - c0;
            let edge = n.min(EDGE);
            let quads = n.saturating_sub(2 * EDGE) / 4;
            let quad_end = edge + 4 * quads;
            for k in (0..edge).chain(quad_end..n) {
                let x = xs[k];
                let den = normal.x * x + a;
                let zt = d / den;
                let u1 = zt * (e1.x * x + b1) - o1;
                let u2 = zt * (e2.x * x + b2) - o2;
                let hit = (den < 0.0)
                    & (zt > NEAR)
                    & (zt <= max)
                    & (u1.abs() <= half_w)
                    & (u2 <= near)
                    & (u2 >= far);
                let parity = (round_bits(u1 * inv_square) + round_bits(u2 * inv_square)) & 1;
                let code = usize::from(hit) * (1 + parity as usize);
                cs[3 * k..3 * k + 3].copy_from_slice(&palette[code]);
                zs[k] = if hit { zt } else { f32::INFINITY };
            }
            let (light, flip) = (packed[1], packed[1] ^ packed[2]);
            let rgb = &mut self.row_rgb[..quad_end - edge];
            for ((&x, z), c) in xs[edge..quad_end]
                .iter()
                .zip(&mut zs[edge..quad_end])
                .zip(rgb.iter_mut())
            {
                let zt = d / (normal.x * x + a);
                let u1 = zt * (e1.x * x + b1) - o1;
                let u2 = zt * (e2.x * x + b2) - o2;
                let parity = (round_bits(u1 * inv_square) + round_bits(u2 * inv_square)) & 1;
                *c = light ^ (flip & parity.wrapping_neg());
                *z = zt;
            }
            for (p, out) in rgb
                .chunks_exact(4)
                .zip(cs[3 * edge..3 * quad_end].chunks_exact_mut(12))
            {
                out[0..4].copy_from_slice(&(p[0] | p[1] << 24).to_le_bytes());
                out[4..8].copy_from_slice(&(p[1] >> 8 | p[2] << 16).to_le_bytes());
                out[8..12].copy_from_slice(&(p[2] >> 16 | p[3] << 8).to_le_bytes());
            }
        }
    }

    /// The image rectangle of a sphere's projection, as its four corners (`None` if the sphere
    /// is not wholly in front of the camera).
    fn sphere_corners(&self, c: Vec3, r: f32) -> Option<[[f32; 2]; 4]> {
        if c.z - r <= NEAR {
            return None;
        }
        let [fx, fy, cx, cy] = self.intrinsics;
        // Slopes k = x / z of the two planes through the camera's y axis tangent to the sphere.
        let den = c.z * c.z - r * r;
        let tangents = |x: f32| {
            let root = r * (x * x + den).sqrt();
            ((x * c.z - root) / den, (x * c.z + root) / den)
        };
        let (u0, u1) = tangents(c.x);
        let (v0, v1) = tangents(c.y);
        let (u0, u1) = (fx * u0 + cx, fx * u1 + cx);
        let (v0, v1) = (fy * v0 + cy, fy * v1 + cy);
        Some([[u0, v0], [u1, v0], [u1, v1], [u0, v1]])
    }

    fn footprint(&self, g: &Geometry) -> Footprint {
        let [fx, fy, cx, cy] = self.intrinsics;
        let mut points = [[0.0f32; 2]; 8];
        match *g {
            Geometry::Capsule { a, b, radius } => {
                // A capsule is the convex hull of its end spheres.
                let (Some(pa), Some(pb)) = (
                    self.sphere_corners(a, radius),
                    self.sphere_corners(b, radius),
                ) else {
                    return Footprint::EVERYWHERE;
                };
                points[..4].copy_from_slice(&pa);
                points[4..].copy_from_slice(&pb);
            }
            Geometry::Box {
                rotation,
                centre,
                half,
            } => {
                for (i, p) in points.iter_mut().enumerate() {
                    let sign = |bit: usize| if i & bit == 0 { -1.0 } else { 1.0 };
                    let corner = centre
                        + rotation
                            * Vec3::new(sign(1) * half.x, sign(2) * half.y, sign(4) * half.z);
                    if corner.z <= NEAR {
                        return Footprint::EVERYWHERE;
                    }
                    *p = [fx * corner.x / corner.z + cx, fy * corner.y / corner.z + cy];
                }
            }
        }
        Footprint::hull(&mut points)
    }

    /// The colour of a surface of `albedo` facing `normal` (camera frame).
    fn lit(&self, albedo: [f32; 3], normal: Vec3) -> [u8; 3] {
        shade(
            albedo,
            AMBIENT + (1.0 - AMBIENT) * normal.dot(self.light).max(0.0),
        )
    }

    /// Casts the shape's rays inside its footprint and keeps the hits nearer than what is there.
    fn draw(&mut self, shape: &Shape, colour: &mut [u8]) {
        let (footprint, z_near) = if self.exhaustive {
            (Footprint::EVERYWHERE, f32::NEG_INFINITY)
        } else {
            (self.footprint(&shape.geometry), shape.z_near)
        };
        let exhaustive = self.exhaustive;
        let albedo = shape.albedo;
        match shape.geometry {
            Geometry::Capsule { a, b, radius } => {
                let capsule = Capsule::new(a, b, radius);
                let line = LineTest::new(a, b, radius);
                let e = b - a;
                let inv_ee = 1.0 / e.length_squared().max(f32::MIN_POSITIVE);
                let light = self.light;
                self.fill(&footprint, z_near, colour, |dir, zmax| {
                    // Most rays inside the footprint that miss, or would hit behind what is already
                    // there, are rejected here, cheaply.
                    if !exhaustive && !line.may_hit(dir, zmax) {
                        return None;
                    }
                    let z = capsule.cast_local_ray(&Ray::new(Vec3::ZERO, dir), zmax, true)?;
                    // The normal points away from the nearest point of the axis.
                    let p = dir * z;
                    let s = ((p - a).dot(e) * inv_ee).clamp(0.0, 1.0);
                    let normal = (p - (a + e * s)).normalize_or_zero();
                    let lit = AMBIENT + (1.0 - AMBIENT) * normal.dot(light).max(0.0);
                    Some((z, shade(albedo, lit)))
                });
            }
            Geometry::Box {
                rotation,
                centre,
                half,
            } => {
                // Rays in the box's frame: a fixed origin, a direction linear in the pixel's x, y.
                let inv = rotation.transpose();
                let origin = inv * -centre;
                let cuboid = Cuboid::new(half);
                // A flat face has one colour: -x, +x, -y, +y, -z, +z.
                let faces = [
                    self.lit(albedo, -rotation.x_axis),
                    self.lit(albedo, rotation.x_axis),
                    self.lit(albedo, -rotation.y_axis),
                    self.lit(albedo, rotation.y_axis),
                    self.lit(albedo, -rotation.z_axis),
                    self.lit(albedo, rotation.z_axis),
                ];
                self.fill(&footprint, z_near, colour, |dir, zmax| {
                    let ray = Ray::new(origin, inv * dir);
                    let z = cuboid.cast_local_ray(&ray, zmax, true)?;
                    // The face hit is the one the local point lies furthest out on.
                    let p = (ray.origin + ray.dir * z) / half;
                    let (ax, ay, az) = (p.x.abs(), p.y.abs(), p.z.abs());
                    let (axis, positive) = if ax >= ay && ax >= az {
                        (0, p.x > 0.0)
                    } else if ay >= az {
                        (1, p.y > 0.0)
                    } else {
                        (2, p.z > 0.0)
                    };
                    Some((z, faces[2 * axis + usize::from(positive)]))
                });
            }
        }
    }

    /// Runs `hit(ray direction, depth so far)` at every pixel of the footprint not already
    /// nearer than `z_near`, and keeps the hits it returns (depth, colour) that are nearer than
    /// what is there.
    fn fill(
        &mut self,
        footprint: &Footprint,
        z_near: f32,
        colour: &mut [u8],
        hit: impl Fn(Vec3, f32) -> Option<(f32, [u8; 3])>,
    ) {
        let (vmin, vmax) = footprint.v_range();
        // A pixel of margin against rounding.
        let v0 = (vmin - 1.0).ceil().clamp(0.0, self.height as f32) as usize;
        let v1 = ((vmax + 1.0).floor() + 1.0).clamp(0.0, self.height as f32) as usize;
        let w = self.width;
        for v in v0..v1 {
            let Some((lo, hi)) = footprint.row_span((v as f32).clamp(vmin, vmax)) else {
                continue;
            };
            let u0 = (lo - 1.0).ceil().clamp(0.0, w as f32) as usize;
            let u1 = ((hi + 1.0).floor() + 1.0).clamp(0.0, w as f32) as usize;
            let y = self.ray_y[v];
            let row = v * w;
            let zrow = &mut self.zbuf[row + u0..row + u1];
            let crow = &mut colour[3 * (row + u0)..3 * (row + u1)];
            for ((&x, z), px) in self.ray_x[u0..u1]
                .iter()
                .zip(zrow)
                .zip(crow.chunks_exact_mut(3))
            {
                let zmax = *z;
                if z_near >= zmax {
                    continue;
                }
                if let Some((zhit, c)) = hit(Vec3::new(x, y, 1.0), zmax)
                    && zhit > NEAR
                    && zhit < zmax
                {
                    *z = zhit;
                    px.copy_from_slice(&c);
                }
            }
        }
    }
}

/// Whether a camera ray can hit a capsule nearer than a depth: its line passes within the radius
/// of the axis segment, and the entry cannot lie beyond the depth. Conservative (it never rejects
/// a hit) and a fraction of the cost of the full cast.
#[derive(Debug, Clone, Copy)]
struct LineTest {
    a: Vec3,
    e: Vec3,
    ee: f32,
    ea: f32,
    r: f32,
    r2: f32,
}

impl LineTest {
    fn new(a: Vec3, b: Vec3, radius: f32) -> Self {
        let e = b - a;
        Self {
            a,
            e,
            ee: e.dot(e),
            ea: e.dot(a),
            r: radius,
            r2: radius * radius,
        }
    }

    #[inline]
    fn may_hit(&self, d: Vec3, zmax: f32) -> bool {
        let dd = d.dot(d);
        let de = d.dot(self.e);
        let da = d.dot(self.a);
        let den = dd * self.ee - de * de;
        if den <= 1e-6 * dd * self.ee {
            // Nearly along the axis: leave it to the full cast.
            return true;
        }
        // The axis point nearest the line: the unconstrained minimiser, clamped (the distance is
        // convex along the segment).
        let s = ((de * da - dd * self.ea) / den).clamp(0.0, 1.0);
        let q = self.a + self.e * s;
        // Its squared distance from the line, times |d|^2, by a cross product (a difference of
        // dot products would cancel), with slack for rounding: a miss here is a miss.
        if q.cross(d).length_squared() > self.r2 * dd * 1.001 {
            return false;
        }
        // Along the ray the distance to the axis line grows at least at the rate k from its
        // minimum at t_line, so the entry lies at or after t_line - r / k.
        let t_line = (self.ee * da - de * self.ea) / den;
        let k = (den / self.ee).sqrt();
        t_line - self.r * 1.01 / k - 1e-3 < zmax
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sources::sim_rig::SimRigConfig;

    /// The table pass, the plain way: the full test at every pixel.
    fn reference_table(
        r: &Renderer,
        scene: &Scene,
        camera_from_room: &Rigid,
    ) -> (Vec<u8>, Vec<f32>) {
        let t = &scene.table;
        let normal = camera_from_room.apply_vector(DVec3::Y).as_vec3();
        let e1 = camera_from_room.apply_vector(DVec3::X).as_vec3();
        let e2 = camera_from_room.apply_vector(DVec3::Z).as_vec3();
        let origin = camera_from_room
            .apply(DVec3::new(0.0, t.top_y, 0.0))
            .as_vec3();
        let d = normal.dot(origin);
        let s = AMBIENT + (1.0 - AMBIENT) * normal.dot(r.light).max(0.0);
        let palette = [BACKGROUND, shade(TABLE[0], s), shade(TABLE[1], s)];
        let mut colour = vec![0u8; r.color_len()];
        let mut z = vec![f32::INFINITY; r.width * r.height];
        for v in 0..r.height {
            for u in 0..r.width {
                let (x, y) = (r.ray_x[u], r.ray_y[v]);
                // The same arithmetic as the pass, so only its interval logic is on trial.
                let den = normal.x * x + (normal.y * y + normal.z);
                let zt = d / den;
                let u1 = zt * (e1.x * x + (e1.y * y + e1.z)) - e1.dot(origin);
                let u2 = zt * (e2.x * x + (e2.y * y + e2.z)) - e2.dot(origin);
                let hit = den < 0.0
                    && zt > NEAR
                    && zt <= r.max_depth
                    && u1.abs() <= t.half_width as f32
                    && u2 <= t.near_z as f32
                    && u2 >= t.far_z as f32;
                let i = v * r.width + u;
                let inv = 1.0 / TABLE_SQUARE_M;
                let parity = (round_bits(u1 * inv) + round_bits(u2 * inv)) & 1;
                let code = if hit { 1 + parity as usize } else { 0 };
                colour[3 * i..3 * i + 3].copy_from_slice(&palette[code]);
                if hit {
                    z[i] = zt;
                }
            }
        }
        (colour, z)
    }

    #[test]
    fn the_fast_table_pass_matches_the_plain_one() {
        for (pitch, far) in [(40.0, 1.05), (25.0, 2.5), (65.0, 0.8)] {
            let mut c = SimRigConfig {
                width: 320,
                height: 180,
                mount_pitch_deg: pitch,
                ..SimRigConfig::default()
            };
            c.table.edges_m[1] = far;
            let scene = Scene::new(&c);
            let mut r = Renderer::new(c.width, c.height, c.resolved_intrinsics(), c.max_depth_m);
            for t in [0.0, 1.3, 4.1] {
                let state = scene.state_at(t);
                let camera_from_room = state.camera.inverse().then(&scene.world_from_room);
                let mut colour = vec![0u8; r.color_len()];
                r.draw_table(&scene, &camera_from_room, &mut colour);
                let (want_colour, want_z) = reference_table(&r, &scene, &camera_from_room);
                let mismatched = (0..r.width * r.height)
                    .filter(|&i| {
                        colour[3 * i..3 * i + 3] != want_colour[3 * i..3 * i + 3]
                            || r.zbuf[i].to_bits() != want_z[i].to_bits()
                    })
                    .count();
                assert_eq!(mismatched, 0, "pitch {pitch}, far edge {far}, t {t}");
            }
        }
    }

    #[test]
    fn culling_changes_no_pixel() {
        let c = SimRigConfig {
            width: 320,
            height: 180,
            ..SimRigConfig::default()
        };
        let scene = Scene::new(&c);
        let mut r = Renderer::new(c.width, c.height, c.resolved_intrinsics(), c.max_depth_m);
        let (mut a, mut b) = (vec![0u8; r.color_len()], vec![0u8; r.color_len()]);
        let (mut da, mut db) = (vec![0u8; r.depth_len()], vec![0u8; r.depth_len()]);
        for k in 0..16 {
            let t = k as f64 * 0.5;
            let state = scene.state_at(t);
            r.set_exhaustive(false);
            r.render(&scene, &state, &mut a, Some(&mut da));
            r.set_exhaustive(true);
            r.render(&scene, &state, &mut b, Some(&mut db));
            let differ = (0..r.width * r.height)
                .filter(|&i| {
                    a[3 * i..3 * i + 3] != b[3 * i..3 * i + 3]
                        || da[2 * i..2 * i + 2] != db[2 * i..2 * i + 2]
                })
                .count();
            assert_eq!(differ, 0, "t = {t}");
        }
    }
}
