//! Point clouds from RGB-D: the fast path agrees with the plain reference, the table plane, the
//! depth cut and the downsampling behave as configured, colour is carried, the chest pose moves
//! the cloud into the world frame, and bad frames are rejected.

use dexflow_operators::transforms::pointcloud::*;
use dexflow_schemas::{ColoredPoint, Message, Pose};

fn config(points: usize, table: Option<[f64; 4]>) -> PointCloudConfig {
    serde_json::from_value(
        serde_json::json!({ "points": points, "table_plane": table, "width": 320, "height": 180 }),
    )
    .unwrap()
}

fn identity() -> Pose {
    let mut p = Pose::zeroed();
    p.orientation = [0.0, 0.0, 0.0, 1.0];
    p
}

fn fast(
    h: &dexflow_schemas::RgbdHeader,
    b: &[u8],
    chest: &Pose,
    params: &Params,
) -> Vec<ColoredPoint> {
    let cam = camera_in_world(chest, params);
    let (rx, ry) = rays(h);
    let mut valid = Vec::new();
    let mut out = vec![ColoredPoint::default(); params.points];
    let n = cloud_into(h, b, &cam, params, (&rx, &ry), &mut valid, &mut out);
    out.truncate(n);
    out
}

#[test]
fn the_fast_path_matches_the_reference_point_for_point() {
    // The table 0.3 m below the camera, which is 0.076 m above the chest: 0.224 m below the
    // chest. Compare with and without a plane that cuts it.
    let (h, b) = synthetic_frame(320, 180, 0.3, 0.6);
    for table in [None, Some([0.0, 1.0, 0.0, 0.22])] {
        let params = Params::from_config(&config(1000, table));
        let a = fast(&h, &b, &identity(), &params);
        let r = reference_cloud(&h, &b, &camera_in_world(&identity(), &params), &params);
        assert_eq!(a.len(), r.len());
        assert_eq!(a.len(), 1000);
        for (p, q) in a.iter().zip(&r) {
            for k in 0..3 {
                assert!((p.xyz[k] - q.xyz[k]).abs() < 1e-4, "{p:?} vs {q:?}");
            }
            assert_eq!(p.rgb, q.rgb);
        }
    }
}

#[test]
fn table_points_are_removed_and_the_object_stays() {
    // The camera is 0.076 m above the chest; the table 0.3 m below the camera = 0.224 m below the
    // chest. A plane 0.235 m below the chest keeps the table (it is more than the 5 mm margin
    // above it); one 0.22 m below removes it.
    let (h, b) = synthetic_frame(320, 180, 0.3, 0.6);
    let keep = fast(
        &h,
        &b,
        &identity(),
        &Params::from_config(&config(5000, Some([0.0, 1.0, 0.0, 0.235]))),
    );
    let cut = fast(
        &h,
        &b,
        &identity(),
        &Params::from_config(&config(5000, Some([0.0, 1.0, 0.0, 0.22]))),
    );
    let grey = |p: &&ColoredPoint| p.rgb[0] == p.rgb[1];
    assert!(keep.iter().filter(grey).count() > 1000, "table kept");
    assert_eq!(
        cut.iter().filter(grey).count(),
        0,
        "no table point survives the plane"
    );
    assert!(
        cut.iter()
            .all(|p| p.rgb == [200.0 / 255.0, 30.0 / 255.0, 30.0 / 255.0]),
        "only the red box remains"
    );
    assert!(
        cut.iter().all(|p| p.xyz[1] >= -0.22 + 0.005 - 1e-4),
        "nothing below the plane + margin"
    );
    // The box face is 0.6 m in front of the camera, which looks along chest -z.
    assert!(
        cut.iter().all(|p| (p.xyz[2] + 0.6).abs() < 1e-3),
        "{:?}",
        cut[0]
    );
}

#[test]
fn depth_beyond_the_cut_is_dropped() {
    let (h, b) = synthetic_frame(320, 180, 0.3, 0.6);
    let mut c = config(100_000, None);
    c.max_depth_m = 0.8;
    let params = Params::from_config(&c);
    let pts = fast(&h, &b, &identity(), &params);
    // Depth is along the optical axis: chest -z here.
    assert!(pts.iter().all(|p| -p.xyz[2] <= 0.8 + 1e-4));
    let far = fast(
        &h,
        &b,
        &identity(),
        &Params::from_config(&config(100_000, None)),
    );
    assert!(
        far.len() > pts.len(),
        "the 1 m cut keeps more than the 0.8 m cut"
    );
}

#[test]
fn downsampling_is_uniform_and_exactly_k() {
    let (h, b) = synthetic_frame(320, 180, 0.3, 0.6);
    for k in [1, 7, 1000, 5000] {
        let pts = fast(&h, &b, &identity(), &Params::from_config(&config(k, None)));
        assert_eq!(pts.len(), k);
    }
    // Fewer valid points than K: all of them, once each.
    let (h, b) = synthetic_frame(16, 9, 0.3, 0.6);
    let all = fast(
        &h,
        &b,
        &identity(),
        &Params::from_config(&config(100_000, None)),
    );
    assert!(all.len() < 16 * 9);
    let mut seen: Vec<[u32; 3]> = all.iter().map(|p| p.xyz.map(f32::to_bits)).collect();
    seen.sort_unstable();
    seen.dedup();
    assert_eq!(seen.len(), all.len());
}

#[test]
fn the_chest_pose_moves_the_cloud_into_the_world() {
    let (h, b) = synthetic_frame(320, 180, 0.3, 0.6);
    let params = Params::from_config(&config(500, None));
    let base = fast(&h, &b, &identity(), &params);
    // Chest turned 90 degrees about +y (up) and moved by (1, 2, 3).
    let mut chest = identity();
    let a = core::f64::consts::FRAC_PI_4;
    chest.orientation = [0.0, a.sin(), 0.0, a.cos()];
    chest.position = [1.0, 2.0, 3.0];
    let moved = fast(&h, &b, &chest, &params);
    for (p, q) in base.iter().zip(&moved) {
        // Rotating (x, y, z) by +90 deg about y gives (z, y, -x).
        let expect = [p.xyz[2] + 1.0, p.xyz[1] + 2.0, -p.xyz[0] + 3.0];
        for k in 0..3 {
            assert!((q.xyz[k] - expect[k]).abs() < 1e-4, "{q:?} vs {expect:?}");
        }
    }
}

#[test]
fn bad_configs_are_refused_with_the_field() {
    let bad = |v: serde_json::Value| {
        let c: PointCloudConfig = serde_json::from_value(v).unwrap();
        let mut d = dexflow_runtime::operator::PortDecl::new();
        <PointCloudOp as dexflow_runtime::operator::Operator>::new(c, &mut d)
            .unwrap_err()
            .to_string()
    };
    assert!(bad(serde_json::json!({ "points": 0 })).contains("config.points"));
    assert!(bad(serde_json::json!({ "max_depth_m": -1.0 })).contains("config.max_depth_m"));
    assert!(bad(serde_json::json!({ "camera_rotation": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]] })).contains("rotation matrix"));
    assert!(
        bad(serde_json::json!({ "table_plane": [0.0, 0.0, 0.0, 1.0] })).contains("non-zero normal")
    );
}
