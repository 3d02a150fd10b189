//! The scene MuJoCo builds around the URDF has what the stack relies on, and bad scene
//! files are refused with the file and field named.

use std::path::{Path, PathBuf};

use mujoco_rs::prelude::*;
use plant_sim::scene::{CAMERA, OBSTACLE_BODY, SceneConfig, SceneError, TARGET_BODY, scene_model};
use realtime::settings::SettingsError;

fn asset(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../assets")
        .join(name)
}

fn default_scene() -> String {
    std::fs::read_to_string(asset("scene.toml")).unwrap()
}

#[test]
fn default_scene_has_arm_target_camera_and_physics_settings() {
    let scene = SceneConfig::from_file(asset("scene.toml")).unwrap();
    let model = scene_model(&asset("iiwa14.urdf"), &scene).unwrap();
    assert_eq!(model.nq(), 7);
    assert_eq!(model.opt().timestep, 0.001);
    assert_eq!(
        model.opt().integrator,
        MjtIntegrator::mjINT_IMPLICITFAST as i32
    );
    for body in ["iiwa_link_0", "iiwa_link_7", "iiwa_link_ee", TARGET_BODY] {
        assert!(
            model.name_to_id(MjtObjBase::mjOBJ_BODY, body).is_some(),
            "{body}"
        );
    }
    assert!(
        model
            .name_to_id(MjtObjBase::mjOBJ_BODY, OBSTACLE_BODY)
            .is_none()
    );
    assert!(model.name_to_id(MjtObjBase::mjOBJ_CAMERA, CAMERA).is_some());
    let target = model
        .name_to_id(MjtObjBase::mjOBJ_BODY, TARGET_BODY)
        .unwrap();
    assert_eq!(model.body_mocapid()[target], 0);
    let cube = model
        .name_to_id(MjtObjBase::mjOBJ_GEOM, "target_cube")
        .unwrap();
    assert_eq!(
        (model.geom_contype()[cube], model.geom_conaffinity()[cube]),
        (0, 0)
    );
    // The arm's damping comes from the URDF.
    assert!(model.dof_damping().iter().all(|d| *d == 0.5));
}

#[test]
fn enabled_obstacle_is_a_colliding_body() {
    let text = default_scene().replace("enabled = false", "enabled = true");
    let scene = SceneConfig::from_toml(&text, Path::new("s.toml")).unwrap();
    let model = scene_model(&asset("iiwa14.urdf"), &scene).unwrap();
    let sphere = model
        .name_to_id(MjtObjBase::mjOBJ_GEOM, "obstacle_sphere")
        .unwrap();
    assert_eq!(model.geom_contype()[sphere], 1);
}

#[test]
fn camera_looks_at_its_target() {
    let scene = SceneConfig::from_file(asset("scene.toml")).unwrap();
    let model = scene_model(&asset("iiwa14.urdf"), &scene).unwrap();
    let mut data = model.make_data();
    data.forward();
    let cam = model.name_to_id(MjtObjBase::mjOBJ_CAMERA, CAMERA).unwrap();
    let m = data.cam_xmat()[cam];
    // The camera looks along its -z axis (third column of the row-major matrix).
    let look = [-m[2], -m[5], -m[8]];
    let p = scene.camera.position;
    let t = scene.camera.look_at;
    let d = [t[0] - p[0], t[1] - p[1], t[2] - p[2]];
    let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
    for k in 0..3 {
        assert!((look[k] - d[k] / n).abs() < 1e-9, "{look:?} vs {d:?}");
    }
}

/// The error for the default scene with `from` replaced by `to`.
fn refused(from: &str, to: &str) -> SceneError {
    let text = default_scene();
    assert!(text.contains(from), "the default scene has no '{from}'");
    SceneConfig::from_toml(&text.replace(from, to), Path::new("bad.toml")).unwrap_err()
}

#[test]
fn bad_scene_files_are_named_with_the_field() {
    let err = refused("timestep = 0.001", "timestep = -1.0");
    let field = |e: &SceneError| match e {
        SceneError::File(SettingsError::Invalid { field, .. }) => field.clone(),
        _ => String::new(),
    };
    assert_eq!(field(&err), "physics.timestep", "{err}");
    assert!(err.to_string().contains("bad.toml"), "{err}");
    let err = refused("radius = 0.08", "radius = 0.08\ncolour = 1");
    assert!(
        matches!(err, SceneError::File(SettingsError::Parse { .. }))
            && err.to_string().contains("colour"),
        "{err}"
    );
    let err = refused("look_at = [0.45, 0.0, 0.35]", "look_at = [1.8, -0.2, 0.2]");
    assert_eq!(field(&err), "camera.look_at", "{err}");
    let err = refused("width = 64", "width = 0");
    assert_eq!(field(&err), "camera.width/height", "{err}");
    for (from, to, name) in [
        ("width = 64", "width = 129", "camera.width/height"),
        ("rate_hz = 30.0", "rate_hz = 0.0", "camera.rate_hz"),
        (
            "max_range_m = 4.0",
            "max_range_m = 0.1",
            "camera.max_range_m",
        ),
        (
            "depth_noise_m = 0.001",
            "depth_noise_m = -0.001",
            "camera.depth_noise_m",
        ),
        (
            "invalid_fraction = 0.005",
            "invalid_fraction = 1.0",
            "camera.invalid_fraction",
        ),
        (
            "grazing_angle_deg = 80.0",
            "grazing_angle_deg = 95.0",
            "camera.grazing_angle_deg",
        ),
        (
            "brake_timeout_s = 0.010",
            "brake_timeout_s = 0.0",
            "plant.brake_timeout_s",
        ),
        (
            "brake_frequency_hz = 10.0",
            "brake_frequency_hz = nan",
            "plant.brake_frequency_hz",
        ),
        (
            "lockstep_timeout_s = 2.0",
            "lockstep_timeout_s = -1.0",
            "plant.lockstep_timeout_s",
        ),
        (
            "joint_limit_margin_rad = 0.01",
            "joint_limit_margin_rad = nan",
            "plant.joint_limit_margin_rad",
        ),
        ("rate_hz = 200.0", "rate_hz = 0.0", "motion_capture.rate_hz"),
        (
            "latency_s = 0.0",
            "latency_s = inf",
            "motion_capture.latency_s",
        ),
        (
            "position_noise_m = 0.0",
            "position_noise_m = -1.0",
            "motion_capture.position_noise_m",
        ),
    ] {
        let err = refused(from, to);
        assert_eq!(field(&err), name, "{err}");
    }
    // Sections the plant adds have defaults: a scene file without them still loads.
    let text = default_scene();
    let without = &text[..text.find("# How the plant protects the arm.").unwrap()];
    let scene = SceneConfig::from_toml(without, Path::new("old.toml")).unwrap();
    assert_eq!(scene.plant.brake_timeout_s, 0.010);
    assert_eq!(scene.motion_capture.rate_hz, 200.0);
    let err = SceneConfig::from_file("/no/such/scene.toml").unwrap_err();
    assert!(
        matches!(err, SceneError::File(SettingsError::Read { .. })),
        "{err}"
    );
}

#[test]
fn a_urdf_mujoco_cannot_load_is_reported_not_panicked() {
    let dir = std::env::temp_dir().join(format!("vocam-scene-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let bad = dir.join("broken.urdf");
    std::fs::write(&bad, "<robot name='x'><link name='a'>").unwrap();
    let scene = SceneConfig::from_file(asset("scene.toml")).unwrap();
    let err = scene_model(&bad, &scene).unwrap_err();
    assert!(
        matches!(err, SceneError::LoadRobot { .. }) && err.to_string().contains("broken.urdf"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}
