//! The ray-cast RGB-D camera sees the cube where it is (projected with the frame's own
//! intrinsics and pose), and its sensor faults behave as configured and repeat with a seed.

use std::path::{Path, PathBuf};

use mujoco_rs::prelude::*;
use plant_sim::camera::{RgbdCamera, SceneSnapshot};
use plant_sim::plant::Plant;
use plant_sim::scenario::Scenario;
use plant_sim::scene::{SceneConfig, scene_model};
use shm_schema::messages::CameraFrame;

fn asset(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../assets")
        .join(name)
}

fn clean_scene() -> SceneConfig {
    let mut scene = SceneConfig::from_file(asset("scene.toml")).unwrap();
    scene.camera.depth_noise_m = 0.0;
    scene.camera.depth_noise_quadratic = 0.0;
    scene.camera.invalid_fraction = 0.0;
    scene
}

/// A snapshot of the plant at rest with the cube at `cube`.
fn snapshot(model: &MjModel, scene: &SceneConfig, cube: [f64; 3]) -> SceneSnapshot {
    let mut scenario = Scenario::hold(scene);
    scenario.targets[0].position = cube;
    let robot = robot_model::Model::from_urdf_file(asset("iiwa14.urdf")).unwrap();
    let plant = Plant::new(model, &scene.plant, scenario, &robot.limits).unwrap();
    SceneSnapshot::capture(plant.data(), 0)
}

/// Camera coordinates of a world point, using the pose the frame carries.
fn to_camera(frame: &CameraFrame, p: [f64; 3]) -> [f64; 3] {
    let d: [f64; 3] = std::array::from_fn(|i| p[i] - frame.camera_position[i]);
    std::array::from_fn(|k| {
        (0..3)
            .map(|i| frame.camera_rotation[3 * i + k] * d[i])
            .sum()
    })
}

#[test]
fn the_camera_sees_the_cube_where_it_is() {
    let scene = clean_scene();
    let model = scene_model(&asset("iiwa14.urdf"), &scene).unwrap();
    let mut camera = RgbdCamera::new(&model, &scene.camera, 1).unwrap();
    let mut frame = CameraFrame::boxed();
    let h = scene.target.half_size;
    // Positions in front of the arm as the camera sees it (the arm may hide others).
    for cube in [[0.75, 0.0, 0.4], [0.7, 0.3, 0.45], [0.6, -0.35, 0.7]] {
        camera.render(&snapshot(&model, &scene, cube), 3, &mut frame);
        assert_eq!((frame.width, frame.height), (64, 64));
        assert_eq!(frame.seq, 3);
        let c = to_camera(&frame, cube);
        let z = -c[2];
        let u = frame.cx + frame.fx * c[0] / z;
        let v = frame.cy - frame.fy * c[1] / z;
        let (pu, pv) = (u.floor() as usize, v.floor() as usize);
        assert!(pu < 64 && pv < 64, "cube {cube:?} projects to ({u}, {v})");
        let i = pv * 64 + pu;
        let depth = frame.depth_m[i] as f64;
        // The visible face is nearer than the centre by at most the half-diagonal.
        assert!(
            depth <= z + 1e-6 && depth >= z - h * 3f64.sqrt(),
            "cube {cube:?}: depth {depth} at ({pu}, {pv}), centre at {z}"
        );
        let [r, g, b] = [frame.rgb[3 * i], frame.rgb[3 * i + 1], frame.rgb[3 * i + 2]];
        assert!(r > 2 * g.max(b), "cube pixel colour {r} {g} {b}");
        // Ten pixels to the side there is no cube: the depth is of something else.
        let j = pv * 64 + (pu + 10).min(63);
        assert!((frame.depth_m[j] as f64 - z).abs() > h || frame.depth_m[j] == 0.0);
    }
}

#[test]
fn depth_faults_follow_the_settings_and_repeat_with_the_seed() {
    let clean = clean_scene();
    let model = scene_model(&asset("iiwa14.urdf"), &clean).unwrap();
    let mut noisy = clean.clone();
    noisy.camera.depth_noise_m = 0.002;
    noisy.camera.depth_noise_quadratic = 0.002;
    noisy.camera.invalid_fraction = 0.05;
    let snap = snapshot(&model, &clean, [0.55, 0.0, 0.55]);
    let mut truth = CameraFrame::boxed();
    RgbdCamera::new(&model, &clean.camera, 1)
        .unwrap()
        .render(&snap, 0, &mut truth);
    let mut camera = RgbdCamera::new(&model, &noisy.camera, 1).unwrap();
    let mut a = CameraFrame::boxed();
    let mut b = CameraFrame::boxed();
    camera.render(&snap, 5, &mut a);
    camera.render(&snap, 5, &mut b);
    assert!(
        a.depth_m[..4096] == b.depth_m[..4096],
        "same seed and frame: same noise"
    );
    camera.render(&snap, 6, &mut b);
    assert!(
        a.depth_m[..4096] != b.depth_m[..4096],
        "next frame: new noise"
    );

    let (mut valid, mut dropped, mut z_sum, mut sq_sum, mut sigma_sq_sum) = (0, 0, 0.0, 0.0, 0.0);
    for i in 0..4096 {
        let z = truth.depth_m[i] as f64;
        if z == 0.0 {
            continue;
        }
        valid += 1;
        if a.depth_m[i] == 0.0 {
            dropped += 1;
            continue;
        }
        let e = a.depth_m[i] as f64 - z;
        z_sum += e;
        sq_sum += e * e;
        let sigma = 0.002 + 0.002 * z * z;
        sigma_sq_sum += sigma * sigma;
    }
    let kept = (valid - dropped) as f64;
    let fraction = dropped as f64 / valid as f64;
    assert!(valid > 2000, "{valid} valid pixels in the clean image");
    assert!(
        (fraction - 0.05).abs() < 0.02,
        "dropout fraction {fraction}"
    );
    let rms = (sq_sum / kept).sqrt();
    let expected = (sigma_sq_sum / kept).sqrt();
    assert!(
        (z_sum / kept).abs() < 0.3 * expected,
        "bias {}",
        z_sum / kept
    );
    assert!(
        (rms / expected - 1.0).abs() < 0.15,
        "rms {rms} vs {expected}"
    );
}

#[test]
fn out_of_range_returns_are_invalid() {
    let mut scene = clean_scene();
    scene.camera.max_range_m = 1.0; // the workspace is about 1.2 m away
    let model = scene_model(&asset("iiwa14.urdf"), &scene).unwrap();
    let mut frame = CameraFrame::boxed();
    RgbdCamera::new(&model, &scene.camera, 1).unwrap().render(
        &snapshot(&model, &scene, [0.55, 0.0, 0.55]),
        0,
        &mut frame,
    );
    let valid = frame.depth_m[..4096].iter().filter(|d| **d > 0.0).count();
    assert!(frame.depth_m[..4096].iter().all(|d| *d <= 1.0));
    assert!(valid < 4096 / 4, "{valid} pixels nearer than 1 m");
}
