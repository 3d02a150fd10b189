//! `vocam model` as a user meets it: numbers consistent with robot-model, and bad input
//! refused with a message naming the flag, the value or the frame.

use inspect::model_report::model_report;
use robot_model::Model;

fn iiwa() -> Model {
    Model::from_urdf_file(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../assets/iiwa14.urdf"
    ))
    .unwrap()
}

#[test]
fn reports_the_reference_posture() {
    let m = iiwa();
    let q = vec![0.0, 0.5, 0.0, -1.2, 0.0, 0.8, 0.0];
    let r = model_report(&m, None, Some(q), Some(vec![0.1; 7]), None).unwrap();
    assert_eq!(r.frame, "iiwa_link_ee");
    assert!((r.gravity_torques[1] - -50.548).abs() < 1e-3);
    // Damping adds 0.5 N m s/rad * 0.1 rad/s on every joint.
    for (d, u) in r.rnea_with_damping.iter().zip(&r.rnea) {
        assert!((d - u - 0.05).abs() < 1e-12);
    }
    assert_eq!(r.jacobian.len(), 6);
    assert_eq!(r.mass_matrix.len(), 7);
    assert!(r.outside_limits.is_empty());
    let text = r.to_text();
    assert!(text.contains("iiwa_link_ee") && text.contains("mass matrix"));
    let json = serde_json::to_value(&r).unwrap();
    assert_eq!(json["joints"][0], "iiwa_joint_1");
}

#[test]
fn other_frames_and_out_of_limit_states() {
    let m = iiwa();
    let mut q = vec![0.0; 7];
    q[1] = 2.5; // joint 2 limit is 2.0944
    let r = model_report(&m, Some("iiwa_link_0"), Some(q), None, None).unwrap();
    assert_eq!(r.position, [0.0, 0.0, 0.0]);
    assert_eq!(r.outside_limits, vec!["iiwa_joint_2".to_string()]);
    assert!(
        r.jacobian.iter().flatten().all(|x| *x == 0.0),
        "the base does not move"
    );
}

#[test]
fn bad_input_is_named() {
    let m = iiwa();
    let err = model_report(&m, None, Some(vec![0.0; 6]), None, None)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("--q has 6 values") && err.contains("7 joints"),
        "{err}"
    );
    let mut v = vec![0.0; 7];
    v[3] = f64::NAN;
    let err = model_report(&m, None, None, Some(v), None)
        .unwrap_err()
        .to_string();
    assert!(err.contains("--v") && err.contains("iiwa_joint_4"), "{err}");
    let err = model_report(&m, Some("hand"), None, None, None)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("no frame 'hand'") && err.contains("iiwa_link_ee"),
        "{err}"
    );
}
