//! The stack's messages as Foxglove's well-known types, so a recording opens as a scene in
//! Foxglove, Lichtblick or Rerun: every link's frame transform from the robot model (and
//! the camera's), the joint states, the target's pose, the obstacles as ellipsoids, the
//! current plan's flange path as a line, and the camera's RGB and depth images.
//!
//! Frames: `world` is the robot model's (and plant's) world; each URDF link is a frame of
//! its name; the camera is `camera`, in the optical convention Foxglove's image panels
//! expect (x right, y down, z forward; the frame carries MuJoCo's x right, y up, z back).
//! Every timestamp is the message's publication time (the monotonic clock the processes
//! share), as the recording's log times are.

use foxglove::messages::{
    Color, FrameTransform, FrameTransforms, JointState, JointStates, LinePrimitive, Point3, Pose,
    PoseInFrame, Quaternion, RawImage, SceneEntity, SceneUpdate, SpherePrimitive, Timestamp,
    Vector3, line_primitive,
};
use glam::{DMat3, DQuat, DVec3};
use robot_model::{Data, Model, forward_kinematics};
use shm_schema::messages::{
    CameraFrame, JOINTS, ObstacleDescription, Plan, RobotState, TargetMeasurement,
};

/// The world frame's name.
pub const WORLD: &str = "world";
/// The camera's (optical) frame.
pub const CAMERA: &str = "camera";

/// Topics of the Foxglove-typed channels.
pub mod topic {
    pub const TRANSFORMS: &str = "/tf";
    pub const JOINT_STATES: &str = "/joint_states";
    pub const TARGET: &str = "/target";
    pub const OBSTACLES: &str = "/obstacles";
    pub const FLANGE_PATH: &str = "/plan/flange_path";
    pub const RGB: &str = "/camera/rgb";
    pub const DEPTH: &str = "/camera/depth";
}

pub fn timestamp(ns: u64) -> Timestamp {
    Timestamp::new((ns / 1_000_000_000) as u32, (ns % 1_000_000_000) as u32)
}

fn vector([x, y, z]: [f64; 3]) -> Vector3 {
    Vector3 { x, y, z }
}

fn quaternion(r: DMat3) -> Quaternion {
    let q = DQuat::from_mat3(&r);
    Quaternion {
        x: q.x,
        y: q.y,
        z: q.z,
        w: q.w,
    }
}

/// Converts messages to Foxglove's types with the robot model's kinematics.
pub struct Views {
    model: Model,
    data: Data,
    joint_names: Vec<String>,
}

impl Views {
    pub fn new(model: Model) -> Self {
        let data = Data::new(&model);
        let joint_names = model.joint_names().map(str::to_string).collect();
        Self {
            model,
            data,
            joint_names,
        }
    }

    pub fn joint_states(&self, state: &RobotState) -> JointStates {
        JointStates {
            timestamp: Some(timestamp(state.publish_time_ns)),
            joints: (0..JOINTS)
                .map(|j| JointState {
                    name: self.joint_names.get(j).cloned().unwrap_or_default(),
                    position: Some(state.q[j]),
                    velocity: Some(state.v[j]),
                    acceleration: None,
                    effort: Some(state.tau_measured[j]),
                })
                .collect(),
        }
    }

    /// `world` -> every frame of the model (its links, the flange), at the state's q.
    pub fn transforms(&mut self, state: &RobotState) -> FrameTransforms {
        forward_kinematics(&self.model, &mut self.data, &state.q);
        let stamp = timestamp(state.publish_time_ns);
        FrameTransforms {
            transforms: self
                .model
                .frames
                .iter()
                .zip(&self.data.frame_in_world)
                .map(|(frame, pose)| FrameTransform {
                    timestamp: Some(stamp),
                    parent_frame_id: WORLD.into(),
                    child_frame_id: frame.name.clone(),
                    translation: Some(vector(pose.translation.into())),
                    // Column-major, as the kinematics store it.
                    rotation: Some(quaternion(DMat3::from_cols_slice(pose.rotation.as_slice()))),
                })
                .collect(),
        }
    }

    /// The plan's flange positions, knot by knot, as a line in `world`.
    pub fn flange_path(&mut self, plan: &Plan) -> SceneUpdate {
        let tip = self.model.tip_frame();
        let knots = (plan.knots as usize).min(plan.q.len());
        let points = plan.q[..knots]
            .iter()
            .map(|q| {
                forward_kinematics(&self.model, &mut self.data, q);
                let p = self.data.frame_pose(tip).translation;
                Point3 {
                    x: p.x,
                    y: p.y,
                    z: p.z,
                }
            })
            .collect();
        SceneUpdate {
            deletions: vec![],
            entities: vec![SceneEntity {
                timestamp: Some(timestamp(plan.publish_time_ns)),
                frame_id: WORLD.into(),
                id: "plan".into(),
                lines: vec![LinePrimitive {
                    r#type: line_primitive::Type::LineStrip as i32,
                    thickness: 0.005,
                    points,
                    color: Some(Color {
                        r: 0.1,
                        g: 0.6,
                        b: 1.0,
                        a: 1.0,
                    }),
                    ..Default::default()
                }],
                ..Default::default()
            }],
        }
    }
}

pub fn target_pose(target: &TargetMeasurement) -> PoseInFrame {
    let [w, x, y, z] = target.orientation_wxyz;
    PoseInFrame {
        timestamp: Some(timestamp(target.publish_time_ns)),
        frame_id: WORLD.into(),
        pose: Some(Pose {
            position: Some(vector(target.position)),
            orientation: Some(Quaternion { x, y, z, w }),
        }),
    }
}

/// The obstacles as ellipsoids (spheres scaled to their diameters).
pub fn obstacles(obstacles: &ObstacleDescription) -> SceneUpdate {
    let count = (obstacles.count as usize).min(obstacles.centers.len());
    SceneUpdate {
        deletions: vec![],
        entities: vec![SceneEntity {
            timestamp: Some(timestamp(obstacles.publish_time_ns)),
            frame_id: WORLD.into(),
            id: "obstacles".into(),
            spheres: (0..count)
                .map(|i| SpherePrimitive {
                    pose: Some(Pose {
                        position: Some(vector(obstacles.centers[i])),
                        orientation: Some(Quaternion {
                            x: 0.0,
                            y: 0.0,
                            z: 0.0,
                            w: 1.0,
                        }),
                    }),
                    size: Some(vector(
                        (2.0 * DVec3::from_array(obstacles.semi_axes[i])).to_array(),
                    )),
                    color: Some(Color {
                        r: 1.0,
                        g: 0.5,
                        b: 0.0,
                        a: 0.6,
                    }),
                })
                .collect(),
            ..Default::default()
        }],
    }
}

/// The camera frame's images (RGB8 and 32FC1 depth in metres, 0 = no return) and the
/// camera's optical frame in `world`.
pub fn camera(frame: &CameraFrame) -> (RawImage, RawImage, FrameTransform) {
    let stamp = Some(timestamp(frame.publish_time_ns));
    let n = frame.pixels();
    let rgb = RawImage {
        timestamp: stamp,
        frame_id: CAMERA.into(),
        width: frame.width,
        height: frame.height,
        encoding: "rgb8".into(),
        step: 3 * frame.width,
        data: frame.rgb[..3 * n].to_vec().into(),
    };
    let depth = RawImage {
        timestamp: stamp,
        frame_id: CAMERA.into(),
        width: frame.width,
        height: frame.height,
        encoding: "32FC1".into(),
        step: 4 * frame.width,
        data: frame.depth_m[..n]
            .iter()
            .flat_map(|d| d.to_le_bytes())
            .collect::<Vec<u8>>()
            .into(),
    };
    // MuJoCo's camera axes (y up, z back) to the optical ones (y down, z forward).
    let r = DMat3::from_cols_array(&frame.camera_rotation).transpose()
        * DMat3::from_diagonal(DVec3::new(1.0, -1.0, -1.0));
    let pose = FrameTransform {
        timestamp: stamp,
        parent_frame_id: WORLD.into(),
        child_frame_id: CAMERA.into(),
        translation: Some(vector(frame.camera_position)),
        rotation: Some(quaternion(r)),
    };
    (rgb, depth, pose)
}
