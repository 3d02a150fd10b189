//! The encoder's image sets: they repeat with the seed whatever their size, the labels say
//! where the cube is in the picture and how much of it shows, and an encoder trained on
//! them exports to the perception kernels unchanged.

use std::path::Path;

use imaging::{ImageConfig, Variation, render_images};
use learning::encoder_train::{
    EncoderTrainConfig, PAPER_CHANNELS, PAPER_POOL_AFTER, train_encoder,
};
use learning::image_set::ImageSet;
use perception::encoder::{KEYPOINT_FEATURES, Readout};
use plant_sim::scene::SceneConfig;
use vocam_tests::repo;

fn config(count: usize, seed: u64) -> ImageConfig {
    let scene_path = repo().join("assets/scene.toml");
    let planner =
        planner::config::PlannerConfig::from_file(repo().join("assets/planner.toml")).unwrap();
    let mut surfaces_config = planner.clone();
    surfaces_config.scene = repo().join(&planner.scene);
    ImageConfig {
        count,
        seed,
        scene: SceneConfig::from_file(&scene_path).unwrap(),
        scene_path,
        urdf: repo().join("assets/iiwa14.urdf"),
        surfaces: surfaces_config.support_surfaces().unwrap(),
        variation: Variation::default(),
    }
}

#[test]
fn image_sets_repeat_with_the_seed_whatever_their_size() {
    let small = render_images(&config(5, 3), || ()).unwrap();
    let large = render_images(&config(70, 3), || ()).unwrap();
    let other = render_images(&config(5, 4), || ()).unwrap();
    for i in 0..5 {
        assert_eq!(small.image(i), large.image(i), "image {i}");
        assert_eq!(small.cube_position[i], large.cube_position[i]);
        assert_ne!(
            small.image(i).0,
            other.image(i).0,
            "image {i} of another seed"
        );
    }
    assert_eq!(large.cube_position.len(), 70);
    assert_eq!(large.depth_m.len(), 70 * large.pixels());
}

#[test]
fn the_labels_say_where_the_cube_shows_and_how_much_of_it() {
    let cfg = config(200, 1);
    let set = render_images(&cfg, || ()).unwrap();
    let cam = &cfg.scene.camera;
    let (w, h) = (cam.width as i64, cam.height as i64);
    assert_eq!((set.meta.width, set.meta.height), (w as usize, h as usize));
    let k = plant_sim::camera::Intrinsics::from_fovy(w as usize, h as usize, cam.fovy_deg);
    let axes = plant_sim::scene::camera_xy_axes(cam.position, cam.look_at);
    let x = nalgebra::Vector3::new(axes[0], axes[1], axes[2]);
    let y = nalgebra::Vector3::new(axes[3], axes[4], axes[5]);
    let z = x.cross(&y);
    let (mut checked, mut partly) = (0, 0);
    for i in 0..set.meta.count {
        let f = set.visible_fraction[i];
        if (0.05..0.9).contains(&f) {
            partly += 1;
        }
        if f < 0.99 {
            continue;
        }
        // Where the cube's centre projects (the camera's nominal pose; the jitter moves it
        // by a fraction of a pixel): a red pixel within one pixel of it.
        let d = nalgebra::Vector3::from(set.cube_position[i].map(|v| v as f64))
            - nalgebra::Vector3::from(cam.position);
        let depth = -d.dot(&z);
        let (u, v) = (
            k.cx + k.fx * d.dot(&x) / depth,
            k.cy - k.fy * d.dot(&y) / depth,
        );
        if !(1.0..(w - 1) as f64).contains(&u) || !(1.0..(h - 1) as f64).contains(&v) {
            // The fraction is of the cube inside the frame: one at its edge is not checked.
            continue;
        }
        let (rgb, depths) = set.image(i);
        let red_near = (-1..=1).any(|dv: i64| {
            (-1..=1).any(|du: i64| {
                let (pu, pv) = (u.floor() as i64 + du, v.floor() as i64 + dv);
                if !(0..w).contains(&pu) || !(0..h).contains(&pv) {
                    return false;
                }
                let p = (pv * w + pu) as usize;
                let [r, g, b] = [rgb[3 * p], rgb[3 * p + 1], rgb[3 * p + 2]];
                r as u32 > 2 * g.max(b) as u32 && (depths[p] as f64 - depth).abs() < 0.1
            })
        });
        assert!(
            red_near,
            "image {i}: no red pixel at the cube's projection ({u:.1}, {v:.1})"
        );
        checked += 1;
    }
    assert!(checked > 100, "{checked} images show the whole cube");
    assert!(partly > 0, "no image shows the cube partly hidden");
}

#[test]
fn a_trained_encoder_exports_to_the_perception_kernels_unchanged() {
    let set: ImageSet = render_images(&config(48, 2), || ()).unwrap();
    // Both readouts: keypoints (the default) and the paper's layers flattened, each on
    // the default camera's frames folded to the 64x64 map the architectures are made for.
    let keypoints = EncoderTrainConfig {
        epochs: 1,
        batch_size: 16,
        input_block: set.meta.width / 64,
        ..Default::default()
    };
    let flatten = EncoderTrainConfig {
        readout: Readout::Flatten,
        channels: PAPER_CHANNELS.to_vec(),
        pool_after: PAPER_POOL_AFTER.to_vec(),
        ..keypoints.clone()
    };
    for (cfg, embedding) in [(keypoints, KEYPOINT_FEATURES * 32), (flatten, 256)] {
        let (encoder, figures) = train_encoder(&set, &cfg, Path::new("test"), |_| ()).unwrap();
        assert_eq!(encoder.meta.embedding_len(), embedding);
        assert!(
            figures.export_error < 1e-4,
            "{:?}: exported head differs from candle's by {}",
            cfg.readout,
            figures.export_error
        );
        assert!(figures.unoccluded.images + figures.partly_hidden.images > 0);
    }
    // The keypoint channel learns from where the cube projects: a set without its camera
    // is refused by name.
    let mut no_camera = set.clone();
    no_camera.meta.generation["camera"] = serde_json::Value::Null;
    let cfg = EncoderTrainConfig {
        epochs: 1,
        ..Default::default()
    };
    let e = train_encoder(
        &no_camera,
        &cfg,
        Path::new("old-images.safetensors"),
        |_| (),
    )
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("old-images.safetensors") && e.contains("no camera"),
        "{e}"
    );
}

#[test]
fn near_hand_images_put_the_cube_by_the_flange_where_the_hand_hides_it_more_often() {
    let count = 200;
    let anywhere = render_images(&config(count, 5), || ()).unwrap();
    let mut cfg = config(count, 5);
    cfg.variation.near_hand_fraction = 1.0;
    let near = render_images(&cfg, || ()).unwrap();
    let robot = robot_model::Model::from_urdf_file(repo().join("assets/iiwa14.urdf")).unwrap();
    let mut data = robot_model::Data::new(&robot);
    for i in 0..count {
        let q = near.qpos[i].map(|x| x as f64);
        robot_model::forward_kinematics(&robot, &mut data, &q);
        let flange = data.frame_in_world[robot.tip_frame().0].translation;
        let cube = nalgebra::Vector3::from(near.cube_position[i].map(|x| x as f64));
        // f32 labels: a few micrometres of rounding.
        assert!(
            (cube - flange).norm() <= imaging::NEAR_HAND_MAX_M + 1e-5,
            "image {i}: the cube is {:.3} m from the flange",
            (cube - flange).norm()
        );
        assert!(learning::datagen::in_training_region(&cube), "image {i}");
    }
    let hidden = |set: &ImageSet| set.visible_fraction.iter().filter(|&&f| f < 0.9).count();
    assert!(
        hidden(&near) > 2 * hidden(&anywhere),
        "the hand hides a near-hand cube in {} of {count} images, a cube anywhere in {}",
        hidden(&near),
        hidden(&anywhere)
    );
}
