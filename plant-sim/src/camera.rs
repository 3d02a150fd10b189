//! The RGB-D camera, rendered by ray casting (mj_multiRay, no OpenGL): one ray per pixel
//! from the fixed scene camera. Depth is planar z in metres with the faults of a real depth
//! sensor: range limits, noise growing with the square of the distance, no return at
//! grazing angles, and random dropouts; invalid pixels read 0. Colour is the hit geom's
//! colour under a headlight. Buffers are sized once; a frame allocates nothing.
//!
//! Renders read a [`SceneSnapshot`] into the renderer's own `MjData`, so a frame can be
//! rendered on another thread than the physics without touching the plant's data.
//!
//! The live camera renders with [`Appearance::NOMINAL`]; the encoder's training images go
//! through the same code with a varied [`Appearance`] (light, colour, a jittered camera
//! pose), and [`RgbdCamera::target_pixels`] tells how much of the target cube a frame shows.

use mujoco_rs::mujoco_c;
use mujoco_rs::prelude::*;
use shm_schema::messages::{
    CAMERA_NAME_MAX, CameraFrame, IMAGE_MAX_HEIGHT, IMAGE_MAX_WIDTH, JOINTS, pixel_format,
};

use crate::scenario::SplitMix64;
use crate::scene::{CAMERA, Camera, TARGET_GEOM, TARGET_GEOM_GROUP};

/// Most mocap bodies a snapshot carries (the scene has the target and maybe an obstacle;
/// the encoder's training scenes add distractor objects).
pub const SNAPSHOT_MOCAP_MAX: usize = 8;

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
    #[error("the MuJoCo model has no target geom '{TARGET_GEOM}'")]
    MissingTarget,
}

/// How a frame looks beyond the geometry: the light and the camera's exact pose. Real
/// cameras are never mounted exactly where the calibration says, nor is the light the same
/// from one day to the next; the encoder's training images vary both.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Appearance {
    /// Offset of the camera's position from the scene's (world, m).
    pub camera_offset_m: [f64; 3],
    /// Small rotation of the camera about its own x, y, z axes (rad).
    pub camera_rotation_rad: [f64; 3],
    /// Share of the light that reaches every surface whatever its orientation.
    pub ambient: f32,
    /// Colour of the light (gain per channel).
    pub light_rgb: [f32; 3],
    /// Colour of pixels with no surface (the background).
    pub background_rgb: [f32; 3],
}

impl Appearance {
    /// The live camera: where the scene puts it, white headlight.
    pub const NOMINAL: Appearance = Appearance {
        camera_offset_m: [0.0; 3],
        camera_rotation_rad: [0.0; 3],
        ambient: 0.3,
        light_rgb: [1.0; 3],
        background_rgb: [0.12, 0.12, 0.16],
    };
}

/// How much of the target cube the last frame shows: pixels that see it, and pixels that
/// would see it if nothing stood in between (0: outside the image).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TargetPixels {
    pub visible: usize,
    pub unoccluded: usize,
}

impl TargetPixels {
    /// Visible share of the cube's unoccluded image (0 when it is outside the image).
    pub fn visible_fraction(&self) -> f64 {
        if self.unoccluded == 0 {
            0.0
        } else {
            self.visible as f64 / self.unoccluded as f64
        }
    }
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
    target_geom: i32,
    camera_name: [u8; CAMERA_NAME_MAX],
    intrinsics: Intrinsics,
    settings: Camera,
    seed: u64,
    cos_grazing: f64,
    /// Unit ray directions in camera coordinates, and their planar-depth factor |z|.
    rays_camera: Vec<[f64; 3]>,
    rays_world: Vec<f64>,
    /// Origin and range of the last render's rays (for [`Self::target_pixels`]).
    last_origin: [f64; 3],
    last_cutoff: f64,
    geom_ids: Vec<i32>,
    distances: Vec<f64>,
    normals: Vec<f64>,
}

impl<'m> RgbdCamera<'m> {
    pub fn new(model: &'m MjModel, settings: &Camera, seed: u64) -> Result<Self, CameraError> {
        let camera_id = model
            .name_to_id(MjtObjBase::mjOBJ_CAMERA, CAMERA)
            .ok_or(CameraError::MissingCamera)?;
        let target_geom = model
            .name_to_id(MjtObjBase::mjOBJ_GEOM, TARGET_GEOM)
            .ok_or(CameraError::MissingTarget)? as i32;
        let mut camera_name = [0u8; CAMERA_NAME_MAX];
        camera_name[..CAMERA.len()].copy_from_slice(CAMERA.as_bytes());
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
            target_geom,
            camera_name,
            intrinsics,
            settings: settings.clone(),
            seed,
            cos_grazing: settings.grazing_angle_deg.to_radians().cos(),
            rays_camera,
            rays_world: vec![0.0; 3 * n],
            last_origin: [0.0; 3],
            last_cutoff: settings.max_range_m,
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
    /// frame number `seq`, as the live camera sees it. Allocation-free.
    pub fn render(&mut self, snapshot: &SceneSnapshot, seq: u64, frame: &mut CameraFrame) {
        self.render_with(snapshot, seq, &Appearance::NOMINAL, frame);
    }

    /// [`Self::render`] under `appearance`. The frame carries the pose the camera really
    /// had (the jittered one). Allocation-free.
    pub fn render_with(
        &mut self,
        snapshot: &SceneSnapshot,
        seq: u64,
        appearance: &Appearance,
        frame: &mut CameraFrame,
    ) {
        self.data.qpos_mut().copy_from_slice(&snapshot.qpos);
        let nmocap = self.model.nmocap() as usize;
        self.data.mocap_pos_mut()[..nmocap].copy_from_slice(&snapshot.mocap_pos[..nmocap]);
        self.data.mocap_quat_mut()[..nmocap].copy_from_slice(&snapshot.mocap_quat[..nmocap]);
        self.data.kinematics();
        self.data.camlight(); // camera poses are not part of mj_kinematics

        let (scene_origin, scene_rotation) = self.pose();
        let origin: [f64; 3] =
            std::array::from_fn(|i| scene_origin[i] + appearance.camera_offset_m[i]);
        let rotation = rotate_camera(&scene_rotation, appearance.camera_rotation_rad);
        for (i, ray) in self.rays_camera.iter().enumerate() {
            for row in 0..3 {
                self.rays_world[3 * i + row] = rotation[3 * row] * ray[0]
                    + rotation[3 * row + 1] * ray[1]
                    + rotation[3 * row + 2] * ray[2];
            }
        }
        let n = self.rays_camera.len();
        let min_cos_z = self.rays_camera.iter().map(|r| -r[2]).fold(1.0, f64::min);
        self.last_origin = origin;
        self.last_cutoff = self.settings.max_range_m / min_cos_z;
        self.cast_rays(None);

        let mut rng = SplitMix64::new(self.seed ^ seq.wrapping_mul(0x9e37_79b9_7f4a_7c15));
        let rgba = self.model.geom_rgba();
        let s = &self.settings;
        let a = appearance;
        for i in 0..n {
            let geom = self.geom_ids[i];
            let (color, depth) = if geom < 0 {
                (a.background_rgb, 0.0f32)
            } else {
                let normal = &self.normals[3 * i..3 * i + 3];
                let ray = &self.rays_world[3 * i..3 * i + 3];
                let facing = -(normal[0] * ray[0] + normal[1] * ray[1] + normal[2] * ray[2]);
                let c = rgba[geom as usize];
                let light = a.ambient + (1.0 - a.ambient) * facing.clamp(0.0, 1.0) as f32;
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
                let lit: [f32; 3] = std::array::from_fn(|k| c[k] * light * a.light_rgb[k]);
                (lit, depth)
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
        frame.pixel_format = pixel_format::RGB8_DEPTH_F32;
        frame.camera = self.camera_name;
        frame.fx = k.fx;
        frame.fy = k.fy;
        frame.cx = k.cx;
        frame.cy = k.cy;
        frame.camera_position = origin;
        frame.camera_rotation = rotation;
    }
}

impl RgbdCamera<'_> {
    /// Casts the rays of `rays_world` from `last_origin` out to `last_cutoff` against the
    /// geoms of `groups` (MuJoCo's mjNGROUP flags; none: every group), into `geom_ids`,
    /// `distances` and `normals`.
    fn cast_rays(&mut self, groups: Option<&[u8; 6]>) {
        let n = self.rays_camera.len();
        // SAFETY: every buffer holds n rays (3 values each for vectors); the model and data
        // belong together; `groups` has mjNGROUP (6) entries, and null means all groups.
        unsafe {
            mujoco_c::mj_multiRay(
                self.model.ffi(),
                self.data.ffi_mut(),
                &self.last_origin,
                self.rays_world.as_ptr(),
                groups.map_or(std::ptr::null(), |g| g.as_ptr()),
                true,
                -1,
                self.geom_ids.as_mut_ptr(),
                self.distances.as_mut_ptr(),
                self.normals.as_mut_ptr(),
                n as i32,
                self.last_cutoff,
            );
        }
    }

    /// How much of the target cube the last rendered frame shows: its pixels, against a
    /// second ray cast along the same rays that sees only the cube's geom group.
    /// Allocation-free; it reuses the render's buffers, so call it after [`Self::render`].
    pub fn target_pixels(&mut self) -> TargetPixels {
        let visible = self
            .geom_ids
            .iter()
            .filter(|&&g| g == self.target_geom)
            .count();
        let mut groups = [0u8; 6];
        groups[TARGET_GEOM_GROUP] = 1;
        self.cast_rays(Some(&groups));
        let unoccluded = self
            .geom_ids
            .iter()
            .filter(|&&g| g == self.target_geom)
            .count();
        TargetPixels {
            visible,
            unoccluded,
        }
    }
}

/// `rotation` (row-major, columns the camera axes) turned by the small angles `angles`
/// (rad) about the camera's own x, y and z axes, in that order.
fn rotate_camera(rotation: &[f64; 9], angles: [f64; 3]) -> [f64; 9] {
    let axis_rotation = |axis: usize, angle: f64| {
        let (s, c) = angle.sin_cos();
        let (i, j) = ((axis + 1) % 3, (axis + 2) % 3);
        let mut m = [[0.0; 3]; 3];
        m[axis][axis] = 1.0;
        m[i][i] = c;
        m[j][j] = c;
        m[i][j] = -s;
        m[j][i] = s;
        m
    };
    let mut r: [[f64; 3]; 3] =
        std::array::from_fn(|i| std::array::from_fn(|j| rotation[3 * i + j]));
    for (axis, &angle) in angles.iter().enumerate() {
        let m = axis_rotation(axis, angle);
        r = std::array::from_fn(|i| {
            std::array::from_fn(|j| (0..3).map(|k| r[i][k] * m[k][j]).sum())
        });
    }
    std::array::from_fn(|k| r[k / 3][k % 3])
}
