//! The classical baseline to the learned encoder: the target cube found by its colour and
//! placed by back-projecting its pixels' depths through the camera model. It tells what the
//! encoder must beat: where nothing else shares the cube's colour it is as precise as the
//! depth sensor and the pixel grid allow; a red distractor or the arm in front of the cube
//! is what it cannot tell apart.
//!
//! A pixel is the cube's colour when its chromaticity (each channel's share of the sum) is
//! within [`ColourTarget::tolerance`] of the target's and it is bright enough to have a
//! colour; the matching pixels are grouped into 4-connected blobs, and the largest with
//! depth is the cube. Its position is the mean of the blob's back-projected pixels moved
//! half a side farther along the viewing ray: the camera sees the cube's near faces, its
//! centre lies behind them.
//!
//! The camera geometry is f32 (glam): a frame's pixels are f32 and a millimetre at 2 m is
//! well within f32's precision. Buffers are sized once; [`ColourLocator::locate`]
//! allocates nothing.

use glam::{Mat3, Vec3};
use shm_schema::messages::CameraFrame;

/// A pinhole camera: pixel (u, v) covers [u, u+1) x [v, v+1), v down; the camera looks
/// along its -z axis with x right and y up (MuJoCo's convention, as the plant renders and
/// `CameraFrame` carries it); depth is planar (along -z), in metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraModel {
    pub position: Vec3,
    /// Columns: the camera's x, y and z axes in world.
    pub rotation: Mat3,
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
}

impl CameraModel {
    /// The camera a frame was taken with.
    pub fn of_frame(frame: &CameraFrame) -> Self {
        let r = frame.camera_rotation.map(|v| v as f32);
        // Row-major in the frame: row i holds the i-th world coordinate of each axis.
        let axis = |c: usize| Vec3::new(r[c], r[3 + c], r[6 + c]);
        Self {
            position: Vec3::from_array(frame.camera_position.map(|v| v as f32)),
            rotation: Mat3::from_cols(axis(0), axis(1), axis(2)),
            fx: frame.fx as f32,
            fy: frame.fy as f32,
            cx: frame.cx as f32,
            cy: frame.cy as f32,
        }
    }

    /// From the camera's position and its x (right) and y (up) axes in world.
    pub fn from_axes(
        position: [f64; 3],
        x_axis: [f64; 3],
        y_axis: [f64; 3],
        [fx, fy, cx, cy]: [f64; 4],
    ) -> Self {
        let (x, y) = (
            Vec3::from_array(x_axis.map(|v| v as f32)),
            Vec3::from_array(y_axis.map(|v| v as f32)),
        );
        Self {
            position: Vec3::from_array(position.map(|v| v as f32)),
            rotation: Mat3::from_cols(x, y, x.cross(y)),
            fx: fx as f32,
            fy: fy as f32,
            cx: cx as f32,
            cy: cy as f32,
        }
    }

    /// The world point seen at continuous pixel coordinates (u, v) at planar depth `depth`.
    pub fn back_project(&self, u: f32, v: f32, depth: f32) -> Vec3 {
        let camera = Vec3::new(
            (u - self.cx) * depth / self.fx,
            -(v - self.cy) * depth / self.fy,
            -depth,
        );
        self.position + self.rotation * camera
    }

    /// Where world point `p` falls in the image (continuous pixel coordinates), if in front
    /// of the camera.
    pub fn project(&self, p: Vec3) -> Option<[f32; 2]> {
        let c = self.rotation.transpose() * (p - self.position);
        let depth = -c.z;
        (depth > 1e-6).then(|| {
            [
                self.cx + self.fx * c.x / depth,
                self.cy - self.fy * c.y / depth,
            ]
        })
    }
}

/// What the locator looks for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ColourTarget {
    /// The cube's colour (0-1; the scene's `target.rgba`).
    pub rgb: [f32; 3],
    /// Half the cube's side (m).
    pub half_size: f32,
    /// Largest difference of any channel's share of the pixel's sum from the target's.
    pub tolerance: f32,
    /// Darkest pixel (sum of its 0-255 channels) whose colour counts.
    pub min_brightness: u32,
}

impl ColourTarget {
    /// The scene cube's colour and size with the tolerances the baseline is evaluated with:
    /// the training images' light gains (0.75-1.15 per channel) move a channel's share by
    /// up to about 0.1.
    pub fn new(rgb: [f32; 3], half_size: f32) -> Self {
        Self {
            rgb,
            half_size,
            tolerance: 0.12,
            min_brightness: 60,
        }
    }

    fn matches(&self, r: u8, g: u8, b: u8) -> bool {
        let sum = r as u32 + g as u32 + b as u32;
        if sum < self.min_brightness {
            return false;
        }
        let target_sum = self.rgb[0] + self.rgb[1] + self.rgb[2];
        [r, g, b]
            .iter()
            .zip(self.rgb)
            .all(|(&c, t)| (c as f32 / sum as f32 - t / target_sum).abs() <= self.tolerance)
    }
}

/// The cube as the locator found it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Located {
    /// The cube's centre in world (m).
    pub position: [f64; 3],
    /// Pixels of the blob it was found in (with depth).
    pub pixels: usize,
}

/// The classical baseline's buffers, sized for frames of at most `capacity` pixels.
#[derive(Debug, Clone)]
pub struct ColourLocator {
    target: ColourTarget,
    /// Per pixel: 0 not the colour, 1 the colour and not yet visited, 2 visited.
    marks: Vec<u8>,
    stack: Vec<u32>,
}

impl ColourLocator {
    pub fn new(target: ColourTarget, capacity: usize) -> Self {
        Self {
            target,
            marks: vec![0; capacity],
            stack: Vec::with_capacity(capacity),
        }
    }

    /// The cube in one frame (`rgb` 3 bytes per pixel, `depth_m` planar metres, 0 where the
    /// sensor had no return), or None where no pixel of its colour has depth. Frames larger
    /// than the capacity find nothing.
    pub fn locate(
        &mut self,
        camera: &CameraModel,
        width: usize,
        height: usize,
        rgb: &[u8],
        depth_m: &[f32],
    ) -> Option<Located> {
        let n = width * height;
        if n > self.marks.len() || rgb.len() < 3 * n || depth_m.len() < n {
            return None;
        }
        let marks = &mut self.marks[..n];
        for (p, mark) in marks.iter_mut().enumerate() {
            *mark = self
                .target
                .matches(rgb[3 * p], rgb[3 * p + 1], rgb[3 * p + 2]) as u8;
        }
        let mut best: Option<(usize, Vec3)> = None;
        for start in 0..n {
            if marks[start] != 1 {
                continue;
            }
            // Flood fill of one blob: its pixels with depth, summed.
            marks[start] = 2;
            self.stack.clear();
            self.stack.push(start as u32);
            let (mut count, mut sum) = (0usize, Vec3::ZERO);
            while let Some(p) = self.stack.pop() {
                let p = p as usize;
                let (x, y) = (p % width, p / width);
                let d = depth_m[p];
                if d > 0.0 && d.is_finite() {
                    count += 1;
                    sum += camera.back_project(x as f32 + 0.5, y as f32 + 0.5, d);
                }
                let neighbours = [
                    (x > 0).then(|| p - 1),
                    (x + 1 < width).then(|| p + 1),
                    (y > 0).then(|| p - width),
                    (y + 1 < height).then(|| p + width),
                ];
                for q in neighbours.into_iter().flatten() {
                    if marks[q] == 1 {
                        marks[q] = 2;
                        self.stack.push(q as u32);
                    }
                }
            }
            if count > 0 && best.is_none_or(|(c, _)| count > c) {
                best = Some((count, sum));
            }
        }
        let (count, sum) = best?;
        let surface = sum / count as f32;
        let ray = (surface - camera.position).normalize_or_zero();
        let centre = surface + self.target.half_size * ray;
        Some(Located {
            position: centre.to_array().map(f64::from),
            pixels: count,
        })
    }
}
