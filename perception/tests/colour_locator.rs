//! The classical baseline on frames drawn by hand through the same camera model: the camera
//! projects and back-projects consistently, a cube face seen head-on is placed at the
//! cube's centre (half a side behind the face), the largest blob of the colour wins, other
//! colours and pixels without depth are ignored.

use glam::Vec3;
use perception::colour_locator::{CameraModel, ColourLocator, ColourTarget};

const W: usize = 64;
const H: usize = 48;

/// A camera 2 m in front of the origin, looking along -x at it (x right = world y, y up =
/// world z, so its z, backwards, is world x).
fn camera() -> CameraModel {
    CameraModel::from_axes(
        [2.0, 0.0, 0.0],
        [0.0, 1.0, 0.0],
        [0.0, 0.0, 1.0],
        [60.0, 60.0, 32.0, 24.0],
    )
}

const RED: [f32; 3] = [0.9, 0.15, 0.1];

/// A frame of grey wall 3 m away, with the pixels in `squares` (x0, y0, side, depth,
/// colour) painted.
fn frame(squares: &[(usize, usize, usize, f32, [u8; 3])]) -> (Vec<u8>, Vec<f32>) {
    let (mut rgb, mut depth) = (vec![100u8; 3 * W * H], vec![3.0f32; W * H]);
    for &(x0, y0, side, d, colour) in squares {
        for y in y0..y0 + side {
            for x in x0..x0 + side {
                rgb[3 * (y * W + x)..3 * (y * W + x) + 3].copy_from_slice(&colour);
                depth[y * W + x] = d;
            }
        }
    }
    (rgb, depth)
}

#[test]
fn projection_and_back_projection_agree() {
    let c = camera();
    for p in [
        Vec3::new(0.0, 0.0, 0.0),
        Vec3::new(0.3, -0.2, 0.1),
        Vec3::new(-0.5, 0.4, -0.3),
    ] {
        let [u, v] = c.project(p).expect("in front of the camera");
        let depth = 2.0 - p.x; // planar depth along the camera's view (-x)
        let back = c.back_project(u, v, depth);
        assert!((back - p).length() < 1e-5, "{p} -> ({u}, {v}) -> {back}");
    }
    assert_eq!(
        c.project(Vec3::new(3.0, 0.0, 0.0)),
        None,
        "behind the camera"
    );
}

#[test]
fn a_face_seen_head_on_places_the_cube_half_a_side_behind_it() {
    let c = camera();
    // A 5 cm cube centred 1 m in front of the camera: its face towards the camera is at
    // planar depth 0.975 m, where a pixel is 1.6 cm, so the face is 3 px wide.
    let centre = Vec3::new(1.0, 0.0, 0.0);
    let [u, v] = c.project(centre).unwrap();
    let (x0, y0) = (u as usize - 1, v as usize - 1);
    let (rgb, depth) = frame(&[(x0, y0, 3, 0.975, [230, 38, 25])]);
    let mut locator = ColourLocator::new(ColourTarget::new(RED, 0.025), W * H);
    let found = locator.locate(&c, W, H, &rgb, &depth).expect("the cube");
    assert_eq!(found.pixels, 9);
    let p = Vec3::from_array(found.position.map(|v| v as f32));
    // Within the pixel grid's resolution at that depth (1 px = 1.6 cm) of the centre, and
    // half a side behind the face along the view.
    assert!(
        (p - centre).length() < 0.02,
        "placed at {p}, centre {centre}"
    );
    assert!(
        (p.x - centre.x).abs() < 0.002,
        "depth: placed at x = {}",
        p.x
    );
}

#[test]
fn the_largest_blob_of_the_colour_wins_and_other_colours_do_not_count() {
    let c = camera();
    let (rgb, depth) = frame(&[
        // A small red thing, a large red thing, a large green one.
        (5, 5, 2, 2.0, [220, 40, 30]),
        (30, 20, 5, 1.5, [200, 30, 20]),
        (50, 30, 8, 1.0, [30, 200, 40]),
    ]);
    let mut locator = ColourLocator::new(ColourTarget::new(RED, 0.025), W * H);
    let found = locator.locate(&c, W, H, &rgb, &depth).expect("a red blob");
    assert_eq!(found.pixels, 25);
    let [u, v] = c
        .project(Vec3::from_array(found.position.map(|v| v as f32)))
        .unwrap();
    assert!(
        (30.0..35.0).contains(&u) && (20.0..25.0).contains(&v),
        "({u}, {v})"
    );
}

#[test]
fn nothing_of_the_colour_with_depth_is_none() {
    let c = camera();
    let mut locator = ColourLocator::new(ColourTarget::new(RED, 0.025), W * H);
    let (rgb, depth) = frame(&[(10, 10, 4, 1.0, [30, 200, 40])]);
    assert_eq!(locator.locate(&c, W, H, &rgb, &depth), None, "only green");
    // Red but no depth return (0): nothing to place it by.
    let (rgb, depth) = frame(&[(10, 10, 4, 0.0, [220, 40, 30])]);
    assert_eq!(locator.locate(&c, W, H, &rgb, &depth), None, "no depth");
    // Too dark to have a colour.
    let (rgb, depth) = frame(&[(10, 10, 4, 1.0, [15, 3, 2])]);
    assert_eq!(locator.locate(&c, W, H, &rgb, &depth), None, "too dark");
    // A frame larger than the buffers finds nothing rather than panicking.
    let (rgb, depth) = frame(&[(10, 10, 4, 1.0, [220, 40, 30])]);
    let mut small = ColourLocator::new(ColourTarget::new(RED, 0.025), 100);
    assert_eq!(small.locate(&c, W, H, &rgb, &depth), None);
}
