//! The `config:` of a `capture.sim_rig` node, and its validation.

use dexflow_runtime::catalog::PathSegment;
use dexflow_runtime::operator::InitError;
use dexflow_schemas::Intrinsics;
use schemars::JsonSchema;
use serde::Deserialize;

/// Colour intrinsics of the DexCap L515 at 1280x720 (DOMAIN.md).
pub const DEXCAP_INTRINSICS: Intrinsics = Intrinsics {
    fx: 898.2010,
    fy: 897.8667,
    cx: 657.4981,
    cy: 364.3095,
};
/// The image size [`DEXCAP_INTRINSICS`] belong to.
pub const DEXCAP_SIZE: (u32, u32) = (1280, 720);
/// Largest accepted image side, pixels.
pub const MAX_SIDE: u32 = 4096;

/// Config of [`SimRig`](super::SimRig): the simulated DexCap human-side rig.
///
/// ```
/// use dexflow_operators::sources::sim_rig::SimRigConfig;
/// let c: SimRigConfig = serde_json::from_value(serde_json::json!({
///     "seed": 7, "width": 640, "height": 360, "cycle_s": 6.0
/// })).unwrap();
/// assert_eq!(c.depth_every, 2);
/// assert!(serde_json::from_value::<SimRigConfig>(serde_json::json!({ "colour": 1 })).is_err());
/// ```
#[derive(Debug, Clone, PartialEq, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct SimRigConfig {
    /// Seed of everything random (jitter, breathing and sway phases); the same seed and the same
    /// tick times give byte-identical output.
    #[serde(default)]
    pub seed: u64,
    /// Image width, pixels.
    #[serde(default = "default_width")]
    pub width: u32,
    /// Image height, pixels.
    #[serde(default = "default_height")]
    pub height: u32,
    /// Depth on every n-th frame (2: 30 fps depth against 60 fps colour, as the L515 delivers).
    #[serde(default = "default_depth_every")]
    pub depth_every: u32,
    /// Colour intrinsics; default DexCap's, scaled when the image is not 1280x720.
    #[serde(default)]
    pub intrinsics: Option<IntrinsicsConfig>,
    /// Length of one reach, grasp, lift, put down and release episode, seconds; then it repeats.
    #[serde(default = "default_cycle")]
    pub cycle_s: f64,
    /// Small deterministic jitter of the chest and wrist poses.
    #[serde(default)]
    pub noise: NoiseConfig,
    /// The object on the table.
    #[serde(default)]
    pub object: ObjectConfig,
    /// The table.
    #[serde(default)]
    pub table: TableConfig,
    /// How far the chest rig (T265 and L515) is pitched down from level, degrees. The world frame
    /// is the chest T265's pose at start, so the level table appears tilted in it.
    #[serde(default = "default_pitch")]
    pub mount_pitch_deg: f64,
    /// Depth returns beyond this range read 0 (no return), metres.
    #[serde(default = "default_max_depth")]
    pub max_depth_m: f64,
}

/// Pinhole intrinsics, pixels (pixel centres at integer coordinates).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct IntrinsicsConfig {
    /// Focal length x.
    pub fx: f64,
    /// Focal length y.
    pub fy: f64,
    /// Principal point x.
    pub cx: f64,
    /// Principal point y.
    pub cy: f64,
}

/// Jitter amplitudes (RMS); zero turns a part off.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct NoiseConfig {
    /// Position jitter, metres.
    #[serde(default = "default_noise_m")]
    pub position_m: f64,
    /// Rotation jitter, degrees.
    #[serde(default = "default_noise_deg")]
    pub rotation_deg: f64,
}

/// The box the hand picks up.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ObjectConfig {
    /// Width (left-right), height and depth (front-back), metres.
    #[serde(default = "default_object_size")]
    pub size_m: [f64; 3],
    /// Where its centre stands on the table: metres to the right of and in front of the chest.
    #[serde(default = "default_object_position")]
    pub position_m: [f64; 2],
    /// How high the hand lifts it, metres.
    #[serde(default = "default_lift")]
    pub lift_m: f64,
}

/// The table top, level, in front of the person.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct TableConfig {
    /// Height of the chest T265 above the table top, metres.
    #[serde(default = "default_table_below")]
    pub below_chest_m: f64,
    /// Distance in front of the chest of the near and far edges, metres.
    #[serde(default = "default_table_edges")]
    pub edges_m: [f64; 2],
    /// Width, metres (centred on the chest).
    #[serde(default = "default_table_width")]
    pub width_m: f64,
}

fn default_width() -> u32 {
    DEXCAP_SIZE.0
}
fn default_height() -> u32 {
    DEXCAP_SIZE.1
}
fn default_depth_every() -> u32 {
    2
}
fn default_cycle() -> f64 {
    8.0
}
fn default_pitch() -> f64 {
    40.0
}
fn default_max_depth() -> f64 {
    3.0
}
fn default_noise_m() -> f64 {
    0.0005
}
fn default_noise_deg() -> f64 {
    0.1
}
fn default_object_size() -> [f64; 3] {
    [0.07, 0.12, 0.05]
}
fn default_object_position() -> [f64; 2] {
    [0.06, 0.60]
}
fn default_lift() -> f64 {
    0.15
}
fn default_table_below() -> f64 {
    0.55
}
fn default_table_edges() -> [f64; 2] {
    [0.15, 1.05]
}
fn default_table_width() -> f64 {
    1.2
}

impl Default for NoiseConfig {
    fn default() -> Self {
        Self {
            position_m: default_noise_m(),
            rotation_deg: default_noise_deg(),
        }
    }
}

impl Default for ObjectConfig {
    fn default() -> Self {
        Self {
            size_m: default_object_size(),
            position_m: default_object_position(),
            lift_m: default_lift(),
        }
    }
}

impl Default for TableConfig {
    fn default() -> Self {
        Self {
            below_chest_m: default_table_below(),
            edges_m: default_table_edges(),
            width_m: default_table_width(),
        }
    }
}

impl Default for SimRigConfig {
    fn default() -> Self {
        Self {
            seed: 0,
            width: default_width(),
            height: default_height(),
            depth_every: default_depth_every(),
            intrinsics: None,
            cycle_s: default_cycle(),
            noise: NoiseConfig::default(),
            object: ObjectConfig::default(),
            table: TableConfig::default(),
            mount_pitch_deg: default_pitch(),
            max_depth_m: default_max_depth(),
        }
    }
}

/// A config error at `path` (keys, and indices given as numbers).
fn error_at(path: &[&str], message: String) -> InitError {
    let path = path
        .iter()
        .map(|k| match k.parse::<usize>() {
            Ok(i) => PathSegment::Index(i),
            Err(_) => PathSegment::Key((*k).to_owned()),
        })
        .collect();
    InitError::Config { path, message }
}

/// `v` must be a finite number in `[lo, hi]`.
fn in_range(path: &[&str], what: &str, v: f64, lo: f64, hi: f64) -> Result<(), InitError> {
    if v.is_finite() && v >= lo && v <= hi {
        Ok(())
    } else {
        Err(error_at(
            path,
            format!("{what} {v} is out of range: expected a number from {lo} to {hi}"),
        ))
    }
}

impl SimRigConfig {
    /// Checks every field, naming the first one out of range and what would be accepted.
    ///
    /// ```
    /// use dexflow_operators::sources::sim_rig::SimRigConfig;
    /// let mut c = SimRigConfig::default();
    /// assert!(c.validate().is_ok());
    /// c.object.size_m[1] = 0.5;
    /// let e = c.validate().unwrap_err().to_string();
    /// assert!(e.contains("config.object.size_m[1]"), "{e}");
    /// ```
    pub fn validate(&self) -> Result<(), InitError> {
        for (field, v) in [("width", self.width), ("height", self.height)] {
            if v == 0 || v > MAX_SIDE {
                return Err(error_at(
                    &[field],
                    format!("{v} is out of range: expected 1 to {MAX_SIDE} pixels"),
                ));
            }
        }
        if self.depth_every == 0 {
            return Err(error_at(
                &["depth_every"],
                "0 is out of range: expected 1 (depth on every frame) or more".into(),
            ));
        }
        if let Some(k) = &self.intrinsics {
            for (name, v) in [("fx", k.fx), ("fy", k.fy)] {
                if !(v.is_finite() && v > 0.0) {
                    return Err(error_at(
                        &["intrinsics", name],
                        format!("focal length {v}: expected a finite number > 0"),
                    ));
                }
            }
            for (name, v) in [("cx", k.cx), ("cy", k.cy)] {
                if !v.is_finite() {
                    return Err(error_at(
                        &["intrinsics", name],
                        format!("principal point {v}: expected a finite number"),
                    ));
                }
            }
        }
        in_range(&["cycle_s"], "episode length", self.cycle_s, 2.0, 3600.0)?;
        let n = &self.noise;
        in_range(
            &["noise", "position_m"],
            "position jitter",
            n.position_m,
            0.0,
            0.01,
        )?;
        in_range(
            &["noise", "rotation_deg"],
            "rotation jitter",
            n.rotation_deg,
            0.0,
            2.0,
        )?;
        in_range(
            &["mount_pitch_deg"],
            "pitch",
            self.mount_pitch_deg,
            20.0,
            70.0,
        )?;
        in_range(&["max_depth_m"], "depth range", self.max_depth_m, 0.3, 60.0)?;
        let o = &self.object;
        let [w, h, d] = o.size_m;
        in_range(&["object", "size_m", "0"], "object width", w, 0.03, 0.10)?;
        in_range(&["object", "size_m", "1"], "object height", h, 0.07, 0.25)?;
        in_range(&["object", "size_m", "2"], "object depth", d, 0.03, 0.06)?;
        in_range(&["object", "lift_m"], "lift", o.lift_m, 0.0, 0.3)?;
        let t = &self.table;
        in_range(
            &["table", "below_chest_m"],
            "table height",
            t.below_chest_m,
            0.3,
            0.9,
        )?;
        in_range(&["table", "width_m"], "table width", t.width_m, 0.5, 3.0)?;
        let [near, far] = t.edges_m;
        in_range(&["table", "edges_m", "0"], "near edge", near, 0.0, 1.0)?;
        in_range(&["table", "edges_m", "1"], "far edge", far, near + 0.4, 3.0)?;
        // The object stands on the table, away from its edges, where the right hand reaches it
        // and from where it rests.
        let [ox, oz] = o.position_m;
        let right = (0.5 * t.width_m - 0.5 * w - 0.12).min(0.25);
        in_range(
            &["object", "position_m", "0"],
            "object position",
            ox,
            -0.1,
            right,
        )?;
        let (front, back) = ((near + 0.25).max(0.45), (far - 0.1).min(0.75));
        in_range(
            &["object", "position_m", "1"],
            "object distance",
            oz,
            front,
            back,
        )?;
        Ok(())
    }

    /// The intrinsics in use: the configured ones, or DexCap's scaled to the image size (pixel
    /// centres at integer coordinates, so the principal point scales about -0.5).
    pub fn resolved_intrinsics(&self) -> Intrinsics {
        match self.intrinsics {
            Some(k) => Intrinsics {
                fx: k.fx,
                fy: k.fy,
                cx: k.cx,
                cy: k.cy,
            },
            None => {
                let sx = f64::from(self.width) / f64::from(DEXCAP_SIZE.0);
                let sy = f64::from(self.height) / f64::from(DEXCAP_SIZE.1);
                let k = DEXCAP_INTRINSICS;
                Intrinsics {
                    fx: k.fx * sx,
                    fy: k.fy * sy,
                    cx: (k.cx + 0.5) * sx - 0.5,
                    cy: (k.cy + 0.5) * sy - 0.5,
                }
            }
        }
    }
}
