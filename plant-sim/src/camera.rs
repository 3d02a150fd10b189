//! The RGB-D camera, rendered by ray casting (mj_multiRay, no OpenGL): one ray per pixel
//! from the fixed scene camera. Depth is planar z in metres with the faults of a real depth
//! sensor: range limits, noise growing with the square of the distance, no return at
//! grazing angles, and random dropouts; invalid pixels read 0. Colour is the hit geom's
//! colour under a headlight. Buffers are sized once; a frame allocates nothing.
//!
//! Renders read a [`SceneSnapshot`] into the renderer's own `MjData`, so a frame can be
//! rendered on another thread than the physics without touching the plant's data.

use mujoco_rs::mujoco_c;
use mujoco_rs::prelude::*;
use shm_schema::messages::{CameraFrame, IMAGE_MAX_HEIGHT, IMAGE_MAX_WIDTH, JOINTS};

use crate::scenario::SplitMix64;
use crate::scene::{CAMERA, Camera};

/// Most mocap bodies a snapshot carries (the scene has the target and maybe an obstacle).
pub const SNAPSHOT_MOCAP_MAX: usize = 4;

/// What a render needs of the simulated world at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SceneSnapshot {
    pub sim_time_ns: u64,
    pub qpos: [f64; JOINTS],
    pub mocap_pos: [[f64; 3]; SNAPSHOT_MOCAP_MAX],
    pub mocap_quat: [[f64; 4]; SNAPSHOT_MOCAP_MAX],
}

impl SceneSnapshot {
    pub fn capture(data: &MjData<&MjModel>, sim_time_ns: u64) -> Self {
        let mut snapshot = Self {
            sim_time_ns,
            qpos: [0.0; JOINTS],
            mocap_pos: [[0.0; 3]; SNAPSHOT_MOCAP_MAX],
            mocap_quat: [[1.0, 0.0, 0.0, 0.0]; SNAPSHOT_MOCAP_MAX],
        };
        snapshot.qpos.copy_from_slice(&data.qpos()[..JOINTS]);
        for (i, (p, q)) in data
            .mocap_pos()
            .iter()
            .zip(data.mocap_quat())
            .enumerate()
            .take(SNAPSHOT_MOCAP_MAX)
        {
            snapshot.mocap_pos[i] = *p;
            snapshot.mocap_quat[i] = *q;
        }
        snapshot
    }
}

#[derive(Debug, thiserror::Error)]
pub enum CameraError {
    #[error("the MuJoCo model has no camera '{CAMERA}'")]
    MissingCamera,
    #[error("the MuJoCo model has {0} mocap bodies; snapshots carry at most {SNAPSHOT_MOCAP_MAX}")]
    TooManyMocapBodies(usize),
    #[error("camera image {0}x{1}: must be between 1x1 and {IMAGE_MAX_WIDTH}x{IMAGE_MAX_HEIGHT}")]
    BadSize(u32, u32),
}

/// Pinhole intrinsics of the rendered image (pixels; pixel (u, v) covers [u, u+1) x [v, v+1)).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intrinsics {
    pub width: usize,
    pub height: usize,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl Intrinsics {
    /// Square pixels, vertical field of view `fovy_deg`, principal point at the centre.
    pub fn from_fovy(width: usize, height: usize, fovy_deg: f64) -> Self {
        let fy = 0.5 * height as f64 / (0.5 * fovy_deg.to_radians()).tan();
        Self {
            width,
            height,
            fx: fy,
            fy,
            cx: 0.5 * width as f64,
            cy: 0.5 * height as f64,
        }
    }
}

pub struct RgbdCamera<'m> {
    model: &'m MjModel,
    data: MjData<&'m MjModel>,
    camera_id: usize,
    intrinsics: Intrinsics,
    settings: Camera,
    seed: u64,
    cos_grazing: f64,
    /// Unit ray directions in camera coordinates, and their planar-depth factor |z|.
    rays_camera: Vec<[f64; 3]>,
    rays_world: Vec<f64>,
    geom_ids: Vec<i32>,
    distances: Vec<f64>,
    normals: Vec<f64>,
}

impl<'m> RgbdCamera<'m> {
    pub fn new(model: &'m MjModel, settings: &Camera, seed: u64) -> Result<Self, CameraError> {
        let camera_id = model
            .name_to_id(MjtObjBase::mjOBJ_CAMERA, CAMERA)
            .ok_or(CameraError::MissingCamera)?;
        if model.nmocap() as usize > SNAPSHOT_MOCAP_MAX {
            return Err(CameraError::TooManyMocapBodies(model.nmocap() as usize));
        }
        let (width, height) = (settings.width as usize, settings.height as usize);
        if width == 0 || height == 0 || width > IMAGE_MAX_WIDTH || height > IMAGE_MAX_HEIGHT {
            return Err(CameraError::BadSize(settings.width, settings.height));
        }
        let intrinsics = Intrinsics::from_fovy(width, height, settings.fovy_deg);
        let mut rays_camera = Vec::with_capacity(width * height);
        for v in 0..height {
            for u in 0..width {
                let x = (u as f64 + 0.5 - intrinsics.cx) / intrinsics.fx;
                let y = -(v as f64 + 0.5 - intrinsics.cy) / intrinsics.fy;
                let n = (x * x + y * y + 1.0).sqrt();
                rays_camera.push([x / n, y / n, -1.0 / n]);
            }
        }
        let n = width * height;
        Ok(Self {
            model,
            data: model.make_data(),
            camera_id,
            intrinsics,
            settings: settings.clone(),
            seed,
            cos_grazing: settings.grazing_angle_deg.to_radians().cos(),
            rays_camera,
            rays_world: vec![0.0; 3 * n],
            geom_ids: vec![-1; n],
            distances: vec![0.0; n],
            normals: vec![0.0; 3 * n],
        })
    }

    pub fn intrinsics(&self) -> Intrinsics {
        self.intrinsics
    }

    /// Camera pose in world: position and row-major rotation (columns are the camera axes).
    pub fn pose(&self) -> ([f64; 3], [f64; 9]) {
        (
            self.data.cam_xpos()[self.camera_id],
            self.data.cam_xmat()[self.camera_id],
        )
    }

    /// Renders the world as `snapshot` describes it into `frame` (header, RGB, depth) with
    /// frame number `seq`. Allocation-free.
    pub fn render(&mut self, snapshot: &SceneSnapshot, seq: u64, frame: &mut CameraFrame) {
        self.data.qpos_mut().copy_from_slice(&snapshot.qpos);
        let nmocap = self.model.nmocap() as usize;
        self.data.mocap_pos_mut()[..nmocap].copy_from_slice(&snapshot.mocap_pos[..nmocap]);
        self.data.mocap_quat_mut()[..nmocap].copy_from_slice(&snapshot.mocap_quat[..nmocap]);
        self.data.kinematics();
        self.data.camlight(); // camera poses are not part of mj_kinematics

        let (origin, rotation) = self.pose();
        for (i, ray) in self.rays_camera.iter().enumerate() {
            for row in 0..3 {
                self.rays_world[3 * i + row] = rotation[3 * row] * ray[0]
                    + rotation[3 * row + 1] * ray[1]
                    + rotation[3 * row + 2] * ray[2];
            }
        }
        let n = self.rays_camera.len();
        let min_cos_z = self.rays_camera.iter().map(|r| -r[2]).fold(1.0, f64::min);
        // SAFETY: every buffer holds n rays (3 values each for vectors); the model and data
        // belong together; null geomgroup means all groups.
        unsafe {
            mujoco_c::mj_multiRay(
                self.model.ffi(),
                self.data.ffi_mut(),
                &origin,
                self.rays_world.as_ptr(),
                std::ptr::null(),
                true,
                -1,
                self.geom_ids.as_mut_ptr(),
                self.distances.as_mut_ptr(),
                self.normals.as_mut_ptr(),
                n as i32,
                self.settings.max_range_m / min_cos_z,
            );
        }

        let mut rng = SplitMix64::new(self.seed ^ seq.wrapping_mul(0x9e37_79b9_7f4a_7c15));
        let rgba = self.model.geom_rgba();
        let s = &self.settings;
        for i in 0..n {
            let geom = self.geom_ids[i];
            let (color, depth) = if geom < 0 {
                ([0.12f32, 0.12, 0.16], 0.0f32)
            } else {
                let normal = &self.normals[3 * i..3 * i + 3];
                let ray = &self.rays_world[3 * i..3 * i + 3];
                let facing = -(normal[0] * ray[0] + normal[1] * ray[1] + normal[2] * ray[2]);
                let c = rgba[geom as usize];
                let light = (0.3 + 0.7 * facing.clamp(0.0, 1.0)) as f32;
                let z = self.distances[i] * -self.rays_camera[i][2];
                let dropout = rng.next_f64() < s.invalid_fraction;
                let noise = rng.next_gaussian();
                let depth = if z < s.min_range_m
                    || z > s.max_range_m
                    || facing.abs() < self.cos_grazing
                    || dropout
                {
                    0.0
                } else {
                    let sigma = s.depth_noise_m + s.depth_noise_quadratic * z * z;
                    (z + sigma * noise).max(0.0) as f32
                };
                ([c[0] * light, c[1] * light, c[2] * light], depth)
            };
            frame.depth_m[i] = depth;
            for (byte, c) in frame.rgb[3 * i..3 * i + 3].iter_mut().zip(color) {
                *byte = (c.clamp(0.0, 1.0) * 255.0).round() as u8;
            }
        }
        let k = self.intrinsics;
        frame.seq = seq;
        frame.sim_time_ns = snapshot.sim_time_ns;
        frame.width = k.width as u32;
        frame.height = k.height as u32;
        frame.fx = k.fx;
        frame.fy = k.fy;
        frame.cx = k.cx;
        frame.cy = k.cy;
        frame.camera_position = origin;
        frame.camera_rotation = rotation;
    }
}
