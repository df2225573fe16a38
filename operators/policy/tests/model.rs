//! The shipped model directory against its onnxruntime goldens, and the loader's refusals.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use dexflow_policy::model::{Model, ModelError, Observation};

fn small() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("models/small")
}

struct Golden {
    arrays: HashMap<String, (Vec<usize>, Vec<f32>)>,
}

impl Golden {
    fn load(dir: &Path) -> Golden {
        let index: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("golden.json")).unwrap())
                .unwrap();
        let bytes = std::fs::read(dir.join("golden.bin")).unwrap();
        let all: Vec<f32> = bytes
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        let mut arrays = HashMap::new();
        for (name, entry) in index["arrays"].as_object().unwrap() {
            let offset = entry["offset"].as_u64().unwrap() as usize;
            let shape: Vec<usize> = entry["shape"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_u64().unwrap() as usize)
                .collect();
            let n: usize = shape.iter().product();
            arrays.insert(name.clone(), (shape, all[offset..offset + n].to_vec()));
        }
        Golden { arrays }
    }

    fn get(&self, name: &str) -> &[f32] {
        &self.arrays[name].1
    }
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

#[test]
fn the_small_model_matches_onnxruntime_through_a_full_query() {
    let model = Model::load(small()).unwrap();
    let g = Golden::load(&small());
    let meta = model.metadata();
    assert_eq!(
        (meta.obs_horizon, meta.pred_horizon, meta.action_dim),
        (3, 20, 46)
    );

    // Normalisation, as the exporter did it.
    let mut low = g.get("low_dim_raw").to_vec();
    model.normalize_low_dim(&mut low).unwrap();
    let d = max_diff(&low, g.get("low_dim"));
    assert!(d < 1e-6, "low_dim normalisation differs by {d}");

    // The encoder on the golden inputs.
    let cond = model.encode(g.get("points"), g.get("low_dim")).unwrap();
    let d = max_diff(&cond, g.get("global_cond"));
    assert!(d < 1e-5, "global_cond differs from onnxruntime by {d}");

    // One noise-net call at the first timestep.
    let mut eps = vec![0.0; model.chunk_len()];
    model
        .predict_noise(g.get("noise"), 90, g.get("global_cond"), &mut eps)
        .unwrap();
    let d = max_diff(&eps, g.get("eps_first"));
    assert!(d < 2e-5, "eps at t = 90 differs from onnxruntime by {d}");

    // Every DDIM step, each from the golden previous sample, so an error does not compound.
    let ddim = model.ddim();
    let samples = g.get("samples");
    let n = model.chunk_len();
    let mut x = g.get("noise").to_vec();
    for (k, &t) in ddim.timesteps().iter().enumerate() {
        let mut out = vec![0.0; n];
        model
            .predict_noise(&x, t, g.get("global_cond"), &mut out)
            .unwrap();
        ddim.step(&out, t, &mut x).unwrap();
        let want = &samples[k * n..(k + 1) * n];
        let d = max_diff(&x, want);
        assert!(d < 5e-5, "DDIM step {k} (t = {t}) differs by {d}");
        x = want.to_vec();
    }

    // The whole query from raw observations, compounding included.
    let obs = Observation {
        points: g.get("points").to_vec(),
        low_dim: g.get("low_dim_raw").to_vec(),
    };
    let action = model.query(&obs, g.get("noise")).unwrap();
    let want = g.get("action");
    let range: Vec<f32> = meta
        .normalization
        .action
        .min
        .iter()
        .zip(&meta.normalization.action.max)
        .map(|(lo, hi)| hi - lo)
        .collect();
    let worst = action
        .iter()
        .zip(want)
        .enumerate()
        .map(|(i, (a, b))| (a - b).abs() / range[i % 46].max(1e-3))
        .fold(0.0, f32::max);
    assert!(
        worst < 5e-5,
        "the 10-step query differs from onnxruntime's by {worst} of the action range"
    );
    // Clipping keeps every action inside the training range.
    for (i, a) in action.iter().enumerate() {
        let (lo, hi) = (
            meta.normalization.action.min[i % 46],
            meta.normalization.action.max[i % 46],
        );
        assert!(
            *a >= lo - 1e-4 * (hi - lo) && *a <= hi + 1e-4 * (hi - lo),
            "{a} at {i} outside [{lo}, {hi}]"
        );
    }
}

/// A copy of the small model in a fresh directory, to break.
fn copy_small(tag: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("dexflow-model-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    for f in ["policy.json", "encoder.onnx", "noise_net.onnx"] {
        std::fs::copy(small().join(f), dir.join(f)).unwrap();
    }
    dir
}

fn edit_meta(dir: &Path, f: impl FnOnce(&mut serde_json::Value)) {
    let path = dir.join("policy.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    f(&mut v);
    std::fs::write(&path, serde_json::to_string_pretty(&v).unwrap()).unwrap();
}

#[test]
fn a_missing_file_is_named() {
    let dir = copy_small("missing");
    std::fs::remove_file(dir.join("noise_net.onnx")).unwrap();
    let e = Model::load(&dir).unwrap_err();
    assert!(matches!(e, ModelError::Read { .. }), "{e}");
    assert!(e.to_string().contains("noise_net.onnx"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();

    let e = Model::load(std::env::temp_dir().join("dexflow-no-such-model")).unwrap_err();
    assert!(e.to_string().contains("policy.json"), "{e}");
}

#[test]
fn a_changed_file_fails_its_checksum() {
    let dir = copy_small("checksum");
    let path = dir.join("encoder.onnx");
    let mut bytes = std::fs::read(&path).unwrap();
    let last = bytes.len() - 1;
    bytes[last] ^= 1;
    std::fs::write(&path, bytes).unwrap();
    let e = Model::load(&dir).unwrap_err();
    assert!(matches!(e, ModelError::Checksum { .. }), "{e}");
    assert!(e.to_string().contains("encoder.onnx"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_shape_that_disagrees_with_the_networks_is_refused() {
    // 2000 points declared, 1000 in the encoder.
    let dir = copy_small("shape");
    edit_meta(&dir, |v| v["num_points"] = 2000.into());
    let e = Model::load(&dir).unwrap_err();
    assert!(matches!(e, ModelError::Shape { .. }), "{e}");
    let msg = e.to_string();
    assert!(
        msg.contains("encoder.onnx") && msg.contains("points") && msg.contains("2000"),
        "{msg}"
    );

    // A prediction horizon of 16 against a network of 20.
    edit_meta(&dir, |v| {
        v["num_points"] = 1000.into();
        v["pred_horizon"] = 16.into();
    });
    let e = Model::load(&dir).unwrap_err();
    let msg = e.to_string();
    assert!(
        msg.contains("noise_net.onnx") && msg.contains("sample"),
        "{msg}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bad_metadata_names_its_field() {
    let dir = copy_small("meta");
    edit_meta(&dir, |v| v["cond_dim"] = 331.into());
    let e = Model::load(&dir).unwrap_err().to_string();
    assert!(e.contains("cond_dim") && e.contains("330"), "{e}");

    edit_meta(&dir, |v| {
        v["cond_dim"] = 330.into();
        v["normalization"]["action"]["min"]
            .as_array_mut()
            .unwrap()
            .pop();
    });
    let e = Model::load(&dir).unwrap_err().to_string();
    assert!(
        e.contains("normalization.action") && e.contains("45"),
        "{e}"
    );

    std::fs::write(
        dir.join("policy.json"),
        "{\"format\": \"dexflow-policy\", \"version\": 1,\n \"name\": 3}",
    )
    .unwrap();
    let e = Model::load(&dir).unwrap_err().to_string();
    assert!(e.contains("name") && e.contains("line 2"), "{e}");

    edit_meta_raw(
        &dir,
        &std::fs::read_to_string(small().join("policy.json")).unwrap(),
    );
    edit_meta(&dir, |v| v["version"] = 2.into());
    let e = Model::load(&dir).unwrap_err().to_string();
    assert!(e.contains("version"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

fn edit_meta_raw(dir: &Path, text: &str) {
    std::fs::write(dir.join("policy.json"), text).unwrap();
}

#[test]
fn a_query_refuses_non_finite_or_missized_inputs() {
    let model = Model::load(small()).unwrap();
    let g = Golden::load(&small());
    let mut obs = Observation {
        points: g.get("points").to_vec(),
        low_dim: g.get("low_dim_raw").to_vec(),
    };
    obs.low_dim[50] = f32::NAN;
    let e = model.query(&obs, g.get("noise")).unwrap_err().to_string();
    assert!(e.contains("step 1") && e.contains("dimension 4"), "{e}");
    obs.low_dim[50] = 0.0;
    obs.points.pop();
    let e = model.query(&obs, g.get("noise")).unwrap_err().to_string();
    assert!(e.contains("17999"), "{e}");
}
