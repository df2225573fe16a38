//! The DDIM sampler against DexCap's numbers (alphabar at the inference timesteps, from
//! `shared/reference/DOMAIN.md`), an exact denoiser (the sampler must give back the clean sample
//! it was built from), one step against the formula in f64, clipping, and the errors.

use dexflow_policy::ddim::{BetaSchedule, Ddim, DdimConfig, DdimError, PredictionType};

/// alphabar at t = 90, 80, ..., 0 for 100 training steps, squaredcos_cap_v2 (DOMAIN.md, 5 decimals).
const DEXCAP_ALPHABAR: [f32; 10] = [
    0.01954, 0.08515, 0.19073, 0.32612, 0.47826, 0.63252, 0.77401, 0.88910, 0.96672, 0.99937,
];

fn dexcap() -> Ddim {
    Ddim::new(DdimConfig::default()).expect("DexCap's settings")
}

#[test]
fn dexcap_timesteps_and_alphabar() {
    let d = dexcap();
    assert_eq!(d.timesteps(), &[90, 80, 70, 60, 50, 40, 30, 20, 10, 0]);
    for (&t, want) in d.timesteps().iter().zip(DEXCAP_ALPHABAR) {
        let got = d.alpha_cumprod(t);
        assert!(
            (got - want).abs() <= 5e-6,
            "alphabar({t}) = {got}, DexCap's {want}"
        );
    }
    // set_alpha_to_one: the step past t = 0 ends at alphabar 1; without it, at alphabar(0).
    assert_eq!(d.alpha_cumprod_prev(0), 1.0);
    assert_eq!(d.alpha_cumprod_prev(90), d.alpha_cumprod(80));
    let no_one = Ddim::new(DdimConfig {
        set_alpha_to_one: false,
        ..DdimConfig::default()
    })
    .unwrap();
    assert_eq!(no_one.alpha_cumprod_prev(0), no_one.alpha_cumprod(0));
    // The cosine schedule's betas are capped at 0.999: alphabar is positive and decreasing.
    let all: Vec<f32> = (0..100).map(|t| d.alpha_cumprod(t)).collect();
    assert!(
        all.windows(2).all(|w| w[1] < w[0]) && all[99] > 0.0,
        "{all:?}"
    );
}

/// The exact denoiser for a point mass at `x0`: eps = (x_t - sqrt(a_t) x0) / sqrt(1 - a_t).
fn exact_denoiser<'a>(
    d: &'a Ddim,
    x0: &'a [f32],
    calls: &'a mut Vec<u32>,
) -> impl FnMut(&[f32], u32, &mut [f32]) -> Result<(), String> + 'a {
    move |x, t, out| {
        calls.push(t);
        let a = d.alpha_cumprod(t);
        for ((o, xt), c) in out.iter_mut().zip(x).zip(x0) {
            *o = (xt - a.sqrt() * c) / (1.0 - a).sqrt();
        }
        Ok(())
    }
}

fn noise(n: usize, seed: u64) -> Vec<f32> {
    // Box-Muller on splitmix64.
    let mut s = seed;
    let mut next = || {
        s = s.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = s;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    };
    (0..n)
        .map(|_| {
            let (u, v) = (next().max(1e-12), next());
            ((-2.0 * u.ln()).sqrt() * (2.0 * std::f64::consts::PI * v).cos()) as f32
        })
        .collect()
}

#[test]
fn an_exact_denoiser_gives_back_its_clean_sample() {
    let d = dexcap();
    // One action chunk: prediction horizon 20 x 46 values, within [-1, 1].
    let x0: Vec<f32> = noise(20 * 46, 7).iter().map(|v| (v * 0.4).tanh()).collect();
    let mut x = noise(20 * 46, 8);
    let mut out = vec![0.0; x.len()];
    let mut calls = Vec::new();
    d.sample(&mut x, &mut out, exact_denoiser(&d, &x0, &mut calls))
        .unwrap();
    assert_eq!(
        calls,
        d.timesteps(),
        "the network is called once per timestep"
    );
    let worst = x
        .iter()
        .zip(&x0)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f32::max);
    assert!(
        worst < 1e-5,
        "largest difference from the clean sample {worst}"
    );
}

#[test]
fn sample_prediction_gives_back_its_clean_sample() {
    let d = Ddim::new(DdimConfig {
        prediction_type: PredictionType::Sample,
        ..DdimConfig::default()
    })
    .unwrap();
    let x0: Vec<f32> = noise(46, 11).iter().map(|v| (v * 0.4).tanh()).collect();
    let mut x = noise(46, 12);
    let mut out = vec![0.0; 46];
    d.sample(&mut x, &mut out, |_, _, o| {
        o.copy_from_slice(&x0);
        Ok::<(), String>(())
    })
    .unwrap();
    let worst = x
        .iter()
        .zip(&x0)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f32::max);
    assert!(worst < 1e-5, "{worst}");
}

#[test]
fn one_step_is_the_formula() {
    let d = dexcap();
    let x: Vec<f32> = vec![0.3, -1.7, 2.5, 0.0, -0.2];
    let eps: Vec<f32> = vec![0.5, -0.1, -2.0, 1.0, 0.05];
    for &t in d.timesteps() {
        let (a, ap) = (d.alpha_cumprod(t) as f64, d.alpha_cumprod_prev(t) as f64);
        let mut got = x.clone();
        d.step(&eps, t, &mut got).unwrap();
        for i in 0..x.len() {
            let x0 = ((x[i] as f64 - (1.0 - a).sqrt() * eps[i] as f64) / a.sqrt()).clamp(-1.0, 1.0);
            let want = ap.sqrt() * x0 + (1.0 - ap).sqrt() * eps[i] as f64;
            assert!(
                (got[i] as f64 - want).abs() <= 2e-5 * want.abs().max(1.0),
                "t {t}, value {i}: {} against {want}",
                got[i]
            );
        }
    }
}

#[test]
fn clipping_bounds_the_clean_sample() {
    let d = dexcap();
    // The exact denoiser of a sample outside [-1, 1]: the last step (to alphabar 1) returns the
    // clipped prediction itself.
    let x0 = vec![1.5f32, -3.0, 0.25];
    let mut x = noise(3, 3);
    let mut out = vec![0.0; 3];
    let mut calls = Vec::new();
    d.sample(&mut x, &mut out, exact_denoiser(&d, &x0, &mut calls))
        .unwrap();
    assert_eq!(x[0], 1.0);
    assert_eq!(x[1], -1.0);
    assert!((x[2] - 0.25).abs() < 0.05, "{}", x[2]);
    // Unclipped, the same denoiser gives the sample back.
    let free = Ddim::new(DdimConfig {
        clip_sample: false,
        ..DdimConfig::default()
    })
    .unwrap();
    let mut x = noise(3, 3);
    let mut calls = Vec::new();
    free.sample(&mut x, &mut out, exact_denoiser(&free, &x0, &mut calls))
        .unwrap();
    for (a, b) in x.iter().zip(&x0) {
        assert!((a - b).abs() < 1e-4, "{x:?}");
    }
}

#[test]
fn linear_schedule_and_other_step_counts() {
    let d = Ddim::new(DdimConfig {
        num_train_timesteps: 1000,
        num_inference_steps: 50,
        beta_schedule: BetaSchedule::Linear,
        steps_offset: 1,
        ..DdimConfig::default()
    })
    .unwrap();
    assert_eq!(d.timesteps().len(), 50);
    assert_eq!(d.timesteps()[0], 981);
    assert_eq!(*d.timesteps().last().unwrap(), 1);
    // alphabar(0) = 1 - beta_start.
    assert!((d.alpha_cumprod(0) - (1.0 - 1e-4)).abs() < 1e-7);
}

#[test]
fn bad_settings_and_buffers_are_named() {
    let bad = |c: DdimConfig| Ddim::new(c).unwrap_err().to_string();
    let e = bad(DdimConfig {
        num_inference_steps: 101,
        ..DdimConfig::default()
    });
    assert!(
        e.contains("num_inference_steps") && e.contains("101"),
        "{e}"
    );
    let e = bad(DdimConfig {
        eta: 0.5,
        ..DdimConfig::default()
    });
    assert!(e.contains("eta"), "{e}");
    let e = bad(DdimConfig {
        steps_offset: 10,
        ..DdimConfig::default()
    });
    assert!(e.contains("steps_offset"), "{e}");
    let e = bad(DdimConfig {
        num_train_timesteps: 0,
        ..DdimConfig::default()
    });
    assert!(e.contains("num_train_timesteps"), "{e}");
    let d = dexcap();
    let mut x = vec![0.0; 4];
    assert_eq!(
        d.step(&[0.0; 3], 90, &mut x),
        Err(DdimError::Length {
            what: "the model output",
            got: 3,
            expected: 4
        })
    );
    assert_eq!(d.step(&[0.0; 4], 95, &mut x), Err(DdimError::Timestep(95)));
    // A network error stops the loop at once and is returned.
    let mut out = vec![0.0; 4];
    let mut calls = 0;
    let r = d.sample(&mut x, &mut out, |_, _, _| {
        calls += 1;
        Err("tract: shape mismatch")
    });
    assert!(r.unwrap_err().to_string().contains("shape mismatch"));
    assert_eq!(calls, 1);
    // The config reads from JSON with DexCap's defaults and refuses unknown fields.
    let c: DdimConfig = serde_json::from_str(r#"{"beta_schedule": "squaredcos_cap_v2"}"#).unwrap();
    assert_eq!(c, DdimConfig::default());
    assert!(serde_json::from_str::<DdimConfig>(r#"{"eta_": 0}"#).is_err());
}
