//! The obstacle check's geometry: the spheres that stand for the links contain their URDF
//! collision shapes, and an obstacle touching a link between two link frames, far from
//! both origins, is seen.

use nalgebra::Vector3;
use planner::obstacle::{ObstacleClearance, WATCHED_FRAMES, covering_spheres};
use robot_model::{Data, Model, Shape, forward_kinematics};

fn iiwa() -> Model {
    Model::from_urdf_file(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../assets/iiwa14.urdf"
    ))
    .unwrap()
}

#[test]
fn the_spheres_contain_every_watched_links_collision_cylinder() {
    let model = iiwa();
    let frames: Vec<_> = WATCHED_FRAMES
        .iter()
        .map(|n| model.frame_id(n).unwrap())
        .collect();
    let spheres = covering_spheres(&model, &frames);
    let mut checked = 0;
    for c in model
        .collisions
        .iter()
        .filter(|c| frames.contains(&c.frame))
    {
        let Shape::Cylinder { radius, length } = c.shape else {
            panic!("the iiwa's links are cylinders: {:?}", c.shape);
        };
        // Points on the cylinder's surface, ends included, in the link's frame.
        for i in 0..=20 {
            for k in 0..16 {
                let z = -0.5 * length + length * i as f64 / 20.0;
                let angle = std::f64::consts::TAU * k as f64 / 16.0;
                let p = c.placement.transform_point(&Vector3::new(
                    radius * angle.cos(),
                    radius * angle.sin(),
                    z,
                ));
                assert!(
                    spheres
                        .iter()
                        .any(|s| s.frame == c.frame && (p - s.centre).norm() <= s.radius + 1e-12),
                    "{}: a point of its cylinder outside every sphere",
                    model.frame(c.frame).name
                );
                checked += 1;
            }
        }
    }
    assert!(checked >= 5 * 21 * 16, "{checked} points checked");
    // The flange frame has no shape of its own: its origin is watched.
    let flange = model.frame_id("iiwa_link_ee").unwrap();
    assert!(
        spheres
            .iter()
            .any(|s| s.frame == flange && s.radius == 0.0 && s.centre == Vector3::zeros())
    );
}

#[test]
fn an_obstacle_touching_a_link_between_its_frames_is_seen() {
    let model = iiwa();
    let q = [0.0, 0.5, 0.0, -1.2, 0.0, 0.8, 0.0];
    let mut data = Data::new(&model);
    forward_kinematics(&model, &mut data, &q);
    let at = |name: &str| data.frame_in_world[model.frame_id(name).unwrap().0].translation;
    // Beside the middle of the link between the frames of links 4 and 5, 5 cm from its axis
    // (inside the 6 cm link), 0.1 m sphere; both frames' origins are well outside it.
    let (a, b) = (at("iiwa_link_4"), at("iiwa_link_5"));
    let axis = (b - a).normalize();
    let side = axis.cross(&Vector3::z()).normalize();
    let radius = 0.1;
    let centre = 0.5 * (a + b) + side * (radius + 0.05);
    for p in [a, b] {
        assert!(
            (p - centre).norm() > radius + 0.05,
            "a frame origin near the sphere"
        );
    }
    let mut check = ObstacleClearance::new(&model, vec![(centre.into(), [radius; 3])]).unwrap();
    let clearance = check.clearance(&model, &q);
    assert!(clearance < 0.0, "clearance {clearance} m");
    // Moved 10 cm further out, the sphere is clear.
    check.obstacles[0].0 = (centre + side * 0.1).into();
    assert!(check.clearance(&model, &q) > 0.0);
}
