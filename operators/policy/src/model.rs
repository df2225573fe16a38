//! A point-cloud diffusion policy from a model directory (`operators/policy/MODEL_FORMAT.md`): its
//! metadata checked, its ONNX files' checksums and shapes verified, the networks run in pure Rust by
//! `tract-onnx`, and a whole query (normalise, encode, 10 DDIM steps, unnormalise) in
//! [`Model::query`].
//!
//! A query allocates (tract's tensors): it runs on the policy operator's inference thread, never in
//! a control step.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use tract_onnx::prelude::{
    DatumType, Framework, InferenceModelExt, IntoRunnable, Tensor, TypedFact, TypedModel,
    TypedRunnableModel, tvec,
};

use crate::ddim::{Ddim, DdimConfig, DdimError, SampleError};
use crate::normalize::{MinMax, MinMaxStats, NormalizeError};

/// The `format` value of `policy.json`.
pub const FORMAT: &str = "dexflow-policy";
/// The format version this loader reads.
pub const VERSION: u32 = 1;
/// The metadata file's name.
pub const METADATA: &str = "policy.json";

/// One network file of the directory.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FileEntry {
    /// Path relative to the directory.
    pub path: String,
    /// SHA-256 of the file's bytes, lower-case hex.
    pub sha256: String,
}

/// The two networks.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Files {
    /// Observation encoder.
    pub encoder: FileEntry,
    /// Noise-prediction network.
    pub noise_net: FileEntry,
}

/// Per-dimension minimum and maximum of the training data.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Range {
    /// Minimum per dimension.
    pub min: Vec<f32>,
    /// Maximum per dimension.
    pub max: Vec<f32>,
}

/// Normalisation of actions and low-dimensional observations.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Normalization {
    /// Of the action (the network's output space).
    pub action: Range,
    /// Of the low-dimensional observation.
    pub obs_low_dim: Range,
}

/// `policy.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Metadata {
    /// Always [`FORMAT`].
    pub format: String,
    /// Always [`VERSION`].
    pub version: u32,
    /// A short name.
    pub name: String,
    /// Free text.
    #[serde(default)]
    pub description: String,
    /// Observation steps per query.
    pub obs_horizon: usize,
    /// Predicted action steps.
    pub pred_horizon: usize,
    /// Steps meant to be executed.
    pub action_horizon: usize,
    /// Values per action step.
    pub action_dim: usize,
    /// Low-dimensional observation values per step.
    pub low_dim: usize,
    /// Points per cloud.
    pub num_points: usize,
    /// Values per point.
    pub point_dim: usize,
    /// Point-cloud feature size per step.
    pub obs_feature_dim: usize,
    /// Conditioning size: `obs_horizon * (obs_feature_dim + low_dim)`.
    pub cond_dim: usize,
    /// Descriptive (not checked beyond being an object).
    #[serde(default)]
    pub network: serde_json::Value,
    /// The scheduler.
    #[serde(default)]
    pub scheduler: DdimConfig,
    /// Normalisation.
    pub normalization: Normalization,
    /// The networks.
    pub files: Files,
}

/// Why a model directory was refused or a query failed.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// A file could not be read.
    #[error("policy model: cannot read {path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// `policy.json` is not valid.
    #[error("policy model: {path}: {message}")]
    Metadata {
        /// The metadata file.
        path: PathBuf,
        /// What is wrong, with the field.
        message: String,
    },
    /// A network file's checksum differs from the metadata's.
    #[error(
        "policy model: checksum mismatch for {path}: policy.json says sha256 {expected}, the file has {actual}"
    )]
    Checksum {
        /// The file.
        path: PathBuf,
        /// From the metadata.
        expected: String,
        /// Of the file.
        actual: String,
    },
    /// tract could not load or optimise a network.
    #[error("policy model: {path}: not a loadable ONNX network: {message}")]
    Onnx {
        /// The file.
        path: PathBuf,
        /// tract's error chain.
        message: String,
    },
    /// A network's inputs or outputs disagree with the metadata.
    #[error("policy model: {path}: {what} is {actual}, the metadata implies {expected}")]
    Shape {
        /// The file.
        path: PathBuf,
        /// Which input or output, by name.
        what: String,
        /// What the file has.
        actual: String,
        /// What the metadata implies.
        expected: String,
    },
    /// A query's input has the wrong size or a non-finite value.
    #[error("policy query: {0}")]
    Input(String),
    /// A network failed while running.
    #[error("policy query: the {network} failed: {message}")]
    Run {
        /// `encoder` or `noise net`.
        network: &'static str,
        /// tract's error chain.
        message: String,
    },
    /// The scheduler refused its settings or buffers.
    #[error("policy model: scheduler: {0}")]
    Ddim(#[from] DdimError),
    /// Normalisation refused its statistics.
    #[error("policy model: normalization: {0}")]
    Normalize(#[from] NormalizeError),
}

/// One observation step's inputs, as the caller gathered them.
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    /// `obs_horizon * num_points * point_dim` values, oldest step first.
    pub points: Vec<f32>,
    /// `obs_horizon * low_dim` values, not normalised, oldest step first.
    pub low_dim: Vec<f32>,
}

/// A loaded, verified policy.
pub struct Model {
    dir: PathBuf,
    meta: Metadata,
    encoder: Arc<TypedRunnableModel>,
    noise_net: Arc<TypedRunnableModel>,
    ddim: Ddim,
    action_norm: MinMax,
    obs_norm: MinMax,
}

impl std::fmt::Debug for Model {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Model")
            .field("dir", &self.dir)
            .field("name", &self.meta.name)
            .finish_non_exhaustive()
    }
}

fn sha256_hex(bytes: &[u8]) -> String {
    let digest = Sha256::digest(bytes);
    let mut hex = String::with_capacity(64);
    for b in digest {
        let _ = write!(hex, "{b:02x}");
    }
    hex
}

fn describe(fact: &TypedFact) -> String {
    format!("{:?} {:?}", fact.datum_type, fact.shape.as_concrete())
}

/// A network's port as the metadata implies it.
struct Port<'a> {
    name: &'a str,
    datum: DatumType,
    shape: Vec<usize>,
}

fn check_ports(
    path: &Path,
    model: &TypedModel,
    inputs: &[Port<'_>],
    outputs: &[Port<'_>],
) -> Result<(), ModelError> {
    let shape_err = |what: String, actual: String, expected: String| ModelError::Shape {
        path: path.to_path_buf(),
        what,
        actual,
        expected,
    };
    let onnx_err = |e: tract_onnx::prelude::TractError| ModelError::Onnx {
        path: path.to_path_buf(),
        message: format!("{e:#}"),
    };
    let in_outlets = model.input_outlets().map_err(onnx_err)?;
    let names: Vec<&str> = in_outlets
        .iter()
        .map(|o| model.node(o.node).name.as_str())
        .collect();
    let expected: Vec<&str> = inputs.iter().map(|p| p.name).collect();
    if names != expected {
        return Err(shape_err(
            "the list of inputs".into(),
            format!("{names:?}"),
            format!("{expected:?}"),
        ));
    }
    for (i, port) in inputs.iter().enumerate() {
        let fact = model.input_fact(i).map_err(onnx_err)?;
        if fact.datum_type != port.datum || fact.shape.as_concrete() != Some(&port.shape[..]) {
            return Err(shape_err(
                format!("input `{}`", port.name),
                describe(fact),
                format!("{:?} Some({:?})", port.datum, port.shape),
            ));
        }
    }
    let out_count = model.output_outlets().map_err(onnx_err)?.len();
    if out_count != outputs.len() {
        return Err(shape_err(
            "the number of outputs".into(),
            out_count.to_string(),
            outputs.len().to_string(),
        ));
    }
    for (i, port) in outputs.iter().enumerate() {
        let fact = model.output_fact(i).map_err(onnx_err)?;
        if fact.datum_type != port.datum || fact.shape.as_concrete() != Some(&port.shape[..]) {
            return Err(shape_err(
                format!("output {i} (`{}`)", port.name),
                describe(fact),
                format!("{:?} Some({:?})", port.datum, port.shape),
            ));
        }
    }
    Ok(())
}

fn load_network(
    dir: &Path,
    entry: &FileEntry,
    inputs: &[Port<'_>],
    outputs: &[Port<'_>],
) -> Result<Arc<TypedRunnableModel>, ModelError> {
    let path = dir.join(&entry.path);
    let bytes = std::fs::read(&path).map_err(|source| ModelError::Read {
        path: path.clone(),
        source,
    })?;
    let actual = sha256_hex(&bytes);
    if actual != entry.sha256.to_ascii_lowercase() {
        return Err(ModelError::Checksum {
            path,
            expected: entry.sha256.clone(),
            actual,
        });
    }
    let onnx_err = |e: tract_onnx::prelude::TractError| ModelError::Onnx {
        path: path.clone(),
        message: format!("{e:#}"),
    };
    let typed = tract_onnx::onnx()
        .model_for_read(&mut &bytes[..])
        .and_then(|m| m.into_optimized())
        .map_err(onnx_err)?;
    check_ports(&path, &typed, inputs, outputs)?;
    typed.into_runnable().map_err(onnx_err)
}

impl Metadata {
    /// Reads and checks `dir/policy.json` (without touching the networks).
    pub fn load(dir: &Path) -> Result<Metadata, ModelError> {
        let path = dir.join(METADATA);
        let text = std::fs::read_to_string(&path).map_err(|source| ModelError::Read {
            path: path.clone(),
            source,
        })?;
        let bad = |message: String| ModelError::Metadata {
            path: path.clone(),
            message,
        };
        let de = &mut serde_json::Deserializer::from_str(&text);
        let meta: Metadata = serde_path_to_error::deserialize(de).map_err(|e| {
            let inner = e.inner();
            bad(format!(
                "at `{}` (line {}, column {}): {inner}",
                e.path(),
                inner.line(),
                inner.column()
            ))
        })?;
        if meta.format != FORMAT {
            return Err(bad(format!(
                "`format` is {:?}, expected {FORMAT:?}",
                meta.format
            )));
        }
        if meta.version != VERSION {
            return Err(bad(format!(
                "`version` is {}, this dexflow reads version {VERSION}",
                meta.version
            )));
        }
        for (field, value) in [
            ("obs_horizon", meta.obs_horizon),
            ("pred_horizon", meta.pred_horizon),
            ("action_horizon", meta.action_horizon),
            ("action_dim", meta.action_dim),
            ("low_dim", meta.low_dim),
            ("num_points", meta.num_points),
            ("point_dim", meta.point_dim),
        ] {
            if value == 0 {
                return Err(bad(format!("`{field}` must be at least 1")));
            }
        }
        if meta.action_horizon + meta.obs_horizon - 1 > meta.pred_horizon {
            return Err(bad(format!(
                "`action_horizon` {} does not fit: the executed steps start at step obs_horizon - 1 = {} of the {} predicted",
                meta.action_horizon,
                meta.obs_horizon - 1,
                meta.pred_horizon
            )));
        }
        let cond = meta.obs_horizon * (meta.obs_feature_dim + meta.low_dim);
        if meta.cond_dim != cond {
            return Err(bad(format!(
                "`cond_dim` is {}, but obs_horizon * (obs_feature_dim + low_dim) = {cond}",
                meta.cond_dim
            )));
        }
        for (field, range, dims) in [
            (
                "normalization.action",
                &meta.normalization.action,
                meta.action_dim,
            ),
            (
                "normalization.obs_low_dim",
                &meta.normalization.obs_low_dim,
                meta.low_dim,
            ),
        ] {
            if range.min.len() != dims || range.max.len() != dims {
                return Err(bad(format!(
                    "`{field}` has {} minima and {} maxima, expected {dims} each",
                    range.min.len(),
                    range.max.len()
                )));
            }
        }
        for (field, entry) in [
            ("files.encoder", &meta.files.encoder),
            ("files.noise_net", &meta.files.noise_net),
        ] {
            if entry.sha256.len() != 64 || !entry.sha256.chars().all(|c| c.is_ascii_hexdigit()) {
                return Err(bad(format!(
                    "`{field}.sha256` must be 64 hex digits, got {:?}",
                    entry.sha256
                )));
            }
            if Path::new(&entry.path).is_absolute() || entry.path.contains("..") {
                return Err(bad(format!(
                    "`{field}.path` must be relative to the model directory, got {:?}",
                    entry.path
                )));
            }
        }
        Ok(meta)
    }
}

fn fit(range: &Range) -> Result<MinMax, NormalizeError> {
    MinMax::fit(&MinMaxStats {
        min: range.min.clone(),
        max: range.max.clone(),
        out_min: crate::normalize::DEXCAP_OUTPUT.0,
        out_max: crate::normalize::DEXCAP_OUTPUT.1,
        range_eps: crate::normalize::RANGE_EPS,
    })
}

impl Model {
    /// Loads `dir`: metadata, checksums, networks, their shapes.
    pub fn load(dir: impl AsRef<Path>) -> Result<Model, ModelError> {
        let dir = dir.as_ref().to_path_buf();
        let meta = Metadata::load(&dir)?;
        let ddim = Ddim::new(meta.scheduler)?;
        let action_norm = fit(&meta.normalization.action)?;
        let obs_norm = fit(&meta.normalization.obs_low_dim)?;
        let f32_port = |name, shape| Port {
            name,
            datum: DatumType::F32,
            shape,
        };
        let encoder = load_network(
            &dir,
            &meta.files.encoder,
            &[
                f32_port(
                    "points",
                    vec![meta.obs_horizon, meta.num_points, meta.point_dim],
                ),
                f32_port("low_dim", vec![meta.obs_horizon, meta.low_dim]),
            ],
            &[f32_port("global_cond", vec![1, meta.cond_dim])],
        )?;
        let chunk = vec![1, meta.pred_horizon, meta.action_dim];
        let noise_net = load_network(
            &dir,
            &meta.files.noise_net,
            &[
                f32_port("sample", chunk.clone()),
                Port {
                    name: "timestep",
                    datum: DatumType::I64,
                    shape: vec![1],
                },
                f32_port("global_cond", vec![1, meta.cond_dim]),
            ],
            &[f32_port("noise_pred", chunk)],
        )?;
        Ok(Model {
            dir,
            meta,
            encoder,
            noise_net,
            ddim,
            action_norm,
            obs_norm,
        })
    }

    /// The metadata.
    pub fn metadata(&self) -> &Metadata {
        &self.meta
    }

    /// The directory it was loaded from.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The scheduler.
    pub fn ddim(&self) -> &Ddim {
        &self.ddim
    }

    /// Values in one predicted chunk (`pred_horizon * action_dim`).
    pub fn chunk_len(&self) -> usize {
        self.meta.pred_horizon * self.meta.action_dim
    }

    /// Normalises a low-dimensional observation (whole rows of `low_dim`).
    pub fn normalize_low_dim(&self, low_dim: &mut [f32]) -> Result<(), ModelError> {
        Ok(self.obs_norm.normalize(low_dim)?)
    }

    /// Runs the encoder on already-normalised inputs: the conditioning vector.
    pub fn encode(
        &self,
        points: &[f32],
        low_dim_normalized: &[f32],
    ) -> Result<Vec<f32>, ModelError> {
        let m = &self.meta;
        let run_err = |e: tract_onnx::prelude::TractError| ModelError::Run {
            network: "encoder",
            message: format!("{e:#}"),
        };
        let points = Tensor::from_shape(&[m.obs_horizon, m.num_points, m.point_dim], points)
            .map_err(run_err)?;
        let low =
            Tensor::from_shape(&[m.obs_horizon, m.low_dim], low_dim_normalized).map_err(run_err)?;
        let out = self
            .encoder
            .run(tvec!(points.into(), low.into()))
            .map_err(run_err)?;
        let view = out[0].to_plain_array_view::<f32>().map_err(run_err)?;
        Ok(view.iter().copied().collect())
    }

    /// One call of the noise-prediction network: `output` = net(`sample`, `t`, `cond`).
    pub fn predict_noise(
        &self,
        sample: &[f32],
        t: u32,
        cond: &[f32],
        output: &mut [f32],
    ) -> Result<(), ModelError> {
        let m = &self.meta;
        let run_err = |e: tract_onnx::prelude::TractError| ModelError::Run {
            network: "noise net",
            message: format!("{e:#}"),
        };
        let x = Tensor::from_shape(&[1, m.pred_horizon, m.action_dim], sample).map_err(run_err)?;
        let t = Tensor::from_shape(&[1], &[i64::from(t)]).map_err(run_err)?;
        let c = Tensor::from_shape(&[1, m.cond_dim], cond).map_err(run_err)?;
        let out = self
            .noise_net
            .run(tvec!(x.into(), t.into(), c.into()))
            .map_err(run_err)?;
        let view = out[0].to_plain_array_view::<f32>().map_err(run_err)?;
        if view.len() != output.len() {
            return Err(ModelError::Run {
                network: "noise net",
                message: format!("returned {} values, expected {}", view.len(), output.len()),
            });
        }
        for (o, v) in output.iter_mut().zip(view.iter()) {
            *o = *v;
        }
        Ok(())
    }

    /// A whole query: the low-dimensional observation normalised, encoded with the point clouds,
    /// the DDIM loop from `noise` (the initial sample x_T, `chunk_len` values), the result
    /// unnormalised. Returns the predicted chunk, `pred_horizon` rows of `action_dim`.
    pub fn query(&self, obs: &Observation, noise: &[f32]) -> Result<Vec<f32>, ModelError> {
        let m = &self.meta;
        let points_len = m.obs_horizon * m.num_points * m.point_dim;
        let low_len = m.obs_horizon * m.low_dim;
        if obs.points.len() != points_len {
            return Err(ModelError::Input(format!(
                "{} point values, expected obs_horizon * num_points * point_dim = {points_len}",
                obs.points.len()
            )));
        }
        if obs.low_dim.len() != low_len {
            return Err(ModelError::Input(format!(
                "{} low-dimensional values, expected obs_horizon * low_dim = {low_len}",
                obs.low_dim.len()
            )));
        }
        if noise.len() != self.chunk_len() {
            return Err(ModelError::Input(format!(
                "{} noise values, expected pred_horizon * action_dim = {}",
                noise.len(),
                self.chunk_len()
            )));
        }
        if let Some(i) = obs.low_dim.iter().position(|v| !v.is_finite()) {
            return Err(ModelError::Input(format!(
                "low-dimensional value {} (step {}, dimension {}) is not finite",
                i,
                i / m.low_dim,
                i % m.low_dim
            )));
        }
        if let Some(i) = obs.points.iter().position(|v| !v.is_finite()) {
            return Err(ModelError::Input(format!(
                "point value {i} (step {}) is not finite",
                i / (m.num_points * m.point_dim)
            )));
        }
        let mut low = obs.low_dim.clone();
        self.normalize_low_dim(&mut low)?;
        let cond = self.encode(&obs.points, &low)?;
        let mut sample = noise.to_vec();
        let mut output = vec![0.0; sample.len()];
        self.ddim
            .sample(&mut sample, &mut output, |x, t, out| {
                self.predict_noise(x, t, &cond, out)
            })
            .map_err(|e| match e {
                SampleError::Ddim(d) => ModelError::Ddim(d),
                SampleError::Model(m) => m,
            })?;
        self.action_norm.unnormalize(&mut sample)?;
        Ok(sample)
    }
}
