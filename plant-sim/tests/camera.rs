//! The ray-cast RGB-D camera sees the cube where it is (projected with the frame's own
//! intrinsics and pose), and its sensor faults behave as configured and repeat with a seed.

use std::path::{Path, PathBuf};

use mujoco_rs::prelude::*;
use plant_sim::camera::{Appearance, RgbdCamera, SceneSnapshot};
use plant_sim::plant::Plant;
use plant_sim::scenario::Scenario;
use plant_sim::scene::{CAMERA, SceneConfig, scene_model};
use shm_schema::messages::{CameraFrame, pixel_format};

fn asset(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../assets")
        .join(name)
}

fn clean_scene() -> SceneConfig {
    let mut scene = SceneConfig::from_file(asset("scene.toml")).unwrap();
    // The checks below count pixels of a 64x64 frame; the renderer is the same at any
    // size (the default scene's is 128x128).
    (scene.camera.width, scene.camera.height) = (64, 64);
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

#[test]
fn the_frame_tells_how_much_of_the_cube_the_arm_hides() {
    let scene = clean_scene();
    let model = scene_model(&asset("iiwa14.urdf"), &scene).unwrap();
    let mut camera = RgbdCamera::new(&model, &scene.camera, 1).unwrap();
    let mut frame = CameraFrame::boxed();

    camera.render(&snapshot(&model, &scene, [0.75, 0.0, 0.4]), 0, &mut frame);
    let clear = camera.target_pixels();
    assert!(clear.unoccluded > 0, "{clear:?}");
    assert_eq!(
        clear.visible, clear.unoccluded,
        "nothing in front of the cube"
    );
    assert_eq!(frame.pixel_format, pixel_format::RGB8_DEPTH_F32);
    assert_eq!(&frame.camera[..CAMERA.len()], CAMERA.as_bytes());

    // Behind the arm's elbow as the camera sees it: on the ray from the camera through
    // the link-4 frame, 40 cm farther.
    let snap = snapshot(&model, &scene, [0.75, 0.0, 0.4]);
    let robot = robot_model::Model::from_urdf_file(asset("iiwa14.urdf")).unwrap();
    let mut data = robot_model::Data::new(&robot);
    robot_model::forward_kinematics(&robot, &mut data, &snap.qpos);
    let elbow = data
        .frame_pose(robot.frame_id("iiwa_link_4").unwrap())
        .translation;
    let eye = nalgebra::Vector3::from(frame.camera_position);
    let behind = elbow + (elbow - eye).normalize() * 0.4;
    camera.render(&snapshot(&model, &scene, behind.into()), 0, &mut frame);
    let hidden = camera.target_pixels();
    assert!(hidden.unoccluded > 0, "{hidden:?}");
    assert!(
        hidden.visible_fraction() < 0.5,
        "the arm hides the cube behind it: {hidden:?}"
    );
}

#[test]
fn a_varied_appearance_moves_the_camera_and_changes_the_light() {
    let scene = clean_scene();
    let model = scene_model(&asset("iiwa14.urdf"), &scene).unwrap();
    let mut camera = RgbdCamera::new(&model, &scene.camera, 1).unwrap();
    let snap = snapshot(&model, &scene, [0.75, 0.0, 0.4]);
    let (mut nominal, mut varied) = (CameraFrame::boxed(), CameraFrame::boxed());
    camera.render(&snap, 0, &mut nominal);
    let appearance = Appearance {
        camera_offset_m: [0.004, -0.003, 0.002],
        camera_rotation_rad: [0.003, 0.0, -0.002],
        ambient: 0.6,
        light_rgb: [1.2, 0.8, 1.0],
        background_rgb: [0.2, 0.1, 0.1],
    };
    camera.render_with(&snap, 0, &appearance, &mut varied);
    for k in 0..3 {
        let moved = varied.camera_position[k] - nominal.camera_position[k];
        assert!(
            (moved - appearance.camera_offset_m[k]).abs() < 1e-12,
            "axis {k}: {moved}"
        );
    }
    // Still a rotation, turned by about the angles asked for.
    let r = &varied.camera_rotation;
    let column = |c: usize| nalgebra::Vector3::new(r[c], r[3 + c], r[6 + c]);
    assert!((column(0).norm() - 1.0).abs() < 1e-12 && column(0).dot(&column(1)).abs() < 1e-12);
    let turned = (0..9)
        .map(|k| (r[k] - nominal.camera_rotation[k]).abs())
        .fold(0.0, f64::max);
    assert!(
        (0.001..0.01).contains(&turned),
        "rotation moved by {turned}"
    );
    // Background pixels take the background colour; lit surfaces the light's colour.
    // (The top rows look past the floor's edge at nothing.)
    let background = (0..4096)
        .find(|&i| nominal.depth_m[i] == 0.0 && nominal.rgb[3 * i] == 31)
        .expect("background pixels in the nominal frame");
    assert_eq!(varied.rgb[3 * background], 51);
    let (mut red, mut green) = (0i64, 0i64);
    for i in 0..4096 {
        red += varied.rgb[3 * i] as i64 - nominal.rgb[3 * i] as i64;
        green += varied.rgb[3 * i + 1] as i64 - nominal.rgb[3 * i + 1] as i64;
    }
    assert!(
        red > 0 && green < red,
        "red gain 1.2, green 0.8: sums {red}, {green}"
    );
}
