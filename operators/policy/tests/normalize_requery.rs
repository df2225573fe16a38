//! Min/max normalisation (diffusion_policy's `limits` mode) and the requery rule.

use dexflow_policy::normalize::{DEXCAP_OUTPUT, MinMax, MinMaxStats, NormalizeError, RANGE_EPS};
use dexflow_policy::requery::{
    Decision, GoalDistance, Requery, RequeryConfig, RequeryError, Tolerances, joint_distance,
    orientation_distance, position_distance,
};

fn stats(min: Vec<f32>, max: Vec<f32>) -> MinMaxStats {
    MinMaxStats {
        min,
        max,
        out_min: DEXCAP_OUTPUT.0,
        out_max: DEXCAP_OUTPUT.1,
        range_eps: RANGE_EPS,
    }
}

#[test]
fn limits_map_onto_the_output_range_and_back() {
    let n = MinMax::fit(&stats(
        vec![-0.5, 0.0, 2.0, 1.0],
        vec![0.5, 3.0, 2.00005, 4.0],
    ))
    .unwrap();
    assert_eq!(n.dims(), 4);
    // Two rows: the minima, then the maxima.
    let mut rows = vec![-0.5f32, 0.0, 2.0, 1.0, 0.5, 3.0, 2.00005, 4.0];
    let original = rows.clone();
    n.normalize(&mut rows).unwrap();
    for (i, want) in [-0.999999f32, -0.999999, 0.0, -0.999999].iter().enumerate() {
        assert!((rows[i] - want).abs() < 1e-6, "min of dim {i}: {}", rows[i]);
    }
    for (i, want) in [0.999999f32, 0.999999, 5e-5, 0.999999].iter().enumerate() {
        assert!(
            (rows[4 + i] - want).abs() < 1e-6,
            "max of dim {i}: {}",
            rows[4 + i]
        );
    }
    // Dimension 2's range (5e-5) is under range_eps: shifted only, its min to the middle (0), its
    // max 5e-5 above.
    assert!((rows[6] - 5e-5).abs() < 1e-6, "{}", rows[6]);
    n.unnormalize(&mut rows).unwrap();
    for (a, b) in rows.iter().zip(&original) {
        assert!((a - b).abs() < 1e-6, "{rows:?} against {original:?}");
    }
    // The midpoint of a range is 0.
    let mut mid = vec![0.0f32, 1.5, 2.0, 2.5];
    n.normalize(&mut mid).unwrap();
    assert!(
        mid[0].abs() < 1e-6 && mid[1].abs() < 1e-6 && mid[3].abs() < 1e-6,
        "{mid:?}"
    );
}

#[test]
fn bad_statistics_and_shapes_are_named() {
    assert_eq!(
        MinMax::fit(&stats(vec![0.0, 1.0], vec![1.0])),
        Err(NormalizeError::Lengths { min: 2, max: 1 })
    );
    assert_eq!(
        MinMax::fit(&stats(vec![0.0, 2.0], vec![1.0, 1.0])),
        Err(NormalizeError::Bounds {
            dim: 1,
            min: 2.0,
            max: 1.0
        })
    );
    let e = MinMax::fit(&stats(vec![0.0, f32::NAN], vec![1.0, 1.0])).unwrap_err();
    assert!(e.to_string().contains("dimension 1"), "{e}");
    let mut s = stats(vec![0.0], vec![1.0]);
    s.out_min = 1.0;
    assert!(matches!(
        MinMax::fit(&s),
        Err(NormalizeError::Output { .. })
    ));
    let n = MinMax::fit(&stats(vec![0.0; 46], vec![1.0; 46])).unwrap();
    let mut chunk = vec![0.5f32; 20 * 46 + 1];
    assert_eq!(
        n.normalize(&mut chunk),
        Err(NormalizeError::Shape { got: 921, dims: 46 })
    );
    // A metadata file's statistics, with the output range defaulted to DexCap's.
    let s: MinMaxStats = serde_json::from_str(r#"{"min": [0, 1], "max": [2, 3]}"#).unwrap();
    assert_eq!((s.out_min, s.out_max), DEXCAP_OUTPUT);
}

fn far() -> GoalDistance {
    GoalDistance {
        position_m: 0.05,
        orientation_rad: 0.0,
        joint_rad: 0.0,
    }
}

#[test]
fn a_goal_reached_at_tick_k_queries_at_k() {
    let config = RequeryConfig::default();
    assert_eq!(config.h, 10);
    for k in 1..=config.h {
        let mut rule = Requery::new(config).unwrap();
        rule.new_goal();
        for tick in 1..k {
            assert_eq!(
                rule.after_tick(&far()),
                Decision::Continue,
                "k {k}, tick {tick}"
            );
        }
        assert_eq!(
            rule.after_tick(&GoalDistance::default()),
            Decision::Reached { tick: k }
        );
    }
}

#[test]
fn a_goal_never_reached_queries_at_exactly_h() {
    for h in [1, 3, 10] {
        let mut rule = Requery::new(RequeryConfig {
            h,
            ..RequeryConfig::default()
        })
        .unwrap();
        for goal in 0..3 {
            rule.new_goal();
            let decisions: Vec<Decision> = (0..h).map(|_| rule.after_tick(&far())).collect();
            let first_query = decisions.iter().position(|d| d.query()).map(|i| i + 1);
            assert_eq!(
                first_query,
                Some(h as usize),
                "h {h}, goal {goal}: {decisions:?}"
            );
            assert_eq!(decisions.last(), Some(&Decision::TimedOut { tick: h }));
        }
    }
}

#[test]
fn each_tolerance_counts_and_nan_is_never_reached() {
    let tol = Tolerances::default();
    let at = GoalDistance {
        position_m: tol.position_m,
        orientation_rad: tol.orientation_rad,
        joint_rad: tol.joint_rad,
    };
    assert!(at.within(&tol));
    for over in [
        GoalDistance {
            position_m: tol.position_m * 1.01,
            ..at
        },
        GoalDistance {
            orientation_rad: tol.orientation_rad * 1.01,
            ..at
        },
        GoalDistance {
            joint_rad: tol.joint_rad * 1.01,
            ..at
        },
        GoalDistance {
            joint_rad: f64::NAN,
            ..at
        },
    ] {
        assert!(!over.within(&tol), "{over:?}");
    }
    assert!(
        at.worst(GoalDistance {
            position_m: f64::NAN,
            ..at
        })
        .position_m
        .is_nan()
    );
    assert_eq!(
        Requery::new(RequeryConfig {
            h: 0,
            ..RequeryConfig::default()
        })
        .unwrap_err(),
        RequeryError::ZeroH
    );
    let mut bad = RequeryConfig::default();
    bad.tolerances.joint_rad = -1.0;
    assert_eq!(bad.validate(), Err(RequeryError::Tolerance("joint_rad")));
}

#[test]
fn distances() {
    assert!((position_distance([0.0, 0.0, 0.0], [0.3, 0.4, 0.0]) - 0.5).abs() < 1e-12);
    let id = [1.0, 0.0, 0.0, 0.0];
    // q and -q are the same rotation.
    assert!(orientation_distance(id, [-1.0, 0.0, 0.0, 0.0]).abs() < 1e-12);
    // 90 degrees about z (w, x, y, z), unnormalised input.
    let h = std::f64::consts::FRAC_1_SQRT_2;
    let q = [2.0 * h, 0.0, 0.0, 2.0 * h];
    assert!((orientation_distance(id, q) - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
    // A microradian is resolved (acos of the dot product would lose it).
    let e = 1e-6f64;
    let small = [(e / 2.0).cos(), (e / 2.0).sin(), 0.0, 0.0];
    assert!((orientation_distance(id, small) - e).abs() < 1e-12);
    assert_eq!(joint_distance(&[0.0, 1.0, 2.0], &[0.1, 1.0, 1.5]), 0.5);
    assert!(joint_distance(&[0.0, f64::NAN], &[0.0, 0.0]).is_nan());
}
