//! The immutable robot [`Model`] (tree of moving bodies, named frames, joint limits, the
//! links' primitive collision shapes) and the preallocated [`Data`] workspace that the
//! algorithms write into.

use nalgebra::{DMatrix, Matrix3, Vector3};

use crate::pose::Pose;

/// Index of a named frame of the model (see [`Model::frame_id`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct FrameId(pub usize);

/// Limits of one joint as the URDF states them (SI units: rad, rad/s, N m).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointLimits {
    pub lower: f64,
    pub upper: f64,
    pub velocity: f64,
    pub effort: f64,
}

/// A moving rigid body: one link driven by one 1-DoF revolute joint, with the inertia of
/// everything rigidly attached to it (fixed-joint children) folded in.
#[derive(Debug, Clone)]
pub struct Body {
    /// Name of the URDF link this body starts at.
    pub link: String,
    /// Name of the URDF joint that moves it.
    pub joint: String,
    /// Index of the parent body, `None` when attached to the (fixed) root.
    pub parent: Option<usize>,
    /// Placement of the joint frame in the parent body frame (or in world) at q = 0.
    pub placement: Pose,
    /// Unit joint axis in the body frame.
    pub axis: Vector3<f64>,
    pub mass: f64,
    /// Centre of mass in the body frame.
    pub com: Vector3<f64>,
    /// Rotational inertia about the centre of mass, in body axes.
    pub inertia_com: Matrix3<f64>,
}

/// A named frame rigidly attached to a body (every URDF link is one, the flange among them).
#[derive(Debug, Clone)]
pub struct Frame {
    pub name: String,
    /// Body the frame moves with; `None` for frames fixed to the world (root).
    pub parent: Option<usize>,
    /// Placement of the frame in its body's frame (or in world).
    pub placement: Pose,
}

/// A primitive collision shape of the URDF (`<collision>`), fixed to the frame of its link.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Collision {
    /// The frame of the link the shape belongs to.
    pub frame: FrameId,
    /// Placement of the shape in that frame (a cylinder's or capsule's axis is its z).
    pub placement: Pose,
    pub shape: Shape,
}

/// The URDF's primitive shapes (m). Meshes are not kept: checks built on these shapes see
/// only the primitives.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Shape {
    Sphere { radius: f64 },
    Cylinder { radius: f64, length: f64 },
    Capsule { radius: f64, length: f64 },
    Box { size: [f64; 3] },
}

/// Immutable description of a fixed-base robot: build it once with
/// [`Model::from_urdf_file`] or [`Model::from_urdf_str`].
#[derive(Debug, Clone)]
pub struct Model {
    pub name: String,
    /// Moving bodies in topological order (a parent comes before its children); body `i`
    /// is driven by joint `i`.
    pub bodies: Vec<Body>,
    pub frames: Vec<Frame>,
    pub limits: Vec<JointLimits>,
    /// Viscous joint damping (N m s/rad), from URDF `<dynamics damping>`.
    pub damping: Vec<f64>,
    /// Gravity in world coordinates (m/s^2).
    pub gravity: Vector3<f64>,
    /// The links' primitive collision shapes, in file order.
    pub collisions: Vec<Collision>,
}

impl Model {
    /// Number of degrees of freedom (= length of q, v, a, tau).
    pub fn nv(&self) -> usize {
        self.bodies.len()
    }

    pub fn joint_names(&self) -> impl Iterator<Item = &str> {
        self.bodies.iter().map(|b| b.joint.as_str())
    }

    pub fn frame_id(&self, name: &str) -> Option<FrameId> {
        self.frames.iter().position(|f| f.name == name).map(FrameId)
    }

    pub fn frame(&self, id: FrameId) -> &Frame {
        &self.frames[id.0]
    }

    /// The frame of the last link of the tree as the URDF lists it (for an arm, the
    /// end-effector or flange frame).
    pub fn tip_frame(&self) -> FrameId {
        FrameId(self.frames.len() - 1)
    }

    /// Ancestors of body `i`, from `i` itself up to the body attached to the root.
    pub(crate) fn support(&self, i: usize) -> impl Iterator<Item = usize> + '_ {
        std::iter::successors(Some(i), move |&j| self.bodies[j].parent)
    }

    /// First joint whose position is outside its limits, if any.
    pub fn position_limit_violation(&self, q: &[f64]) -> Option<usize> {
        q.iter()
            .zip(&self.limits)
            .position(|(q, l)| *q < l.lower || *q > l.upper)
    }

    /// A configuration drawn uniformly within the joint limits (continuous joints: in
    /// [-pi, pi]), for tests, data generation and benchmarks.
    pub fn random_configuration<R: rand::Rng + ?Sized>(&self, rng: &mut R) -> Vec<f64> {
        self.limits
            .iter()
            .map(|l| {
                if l.lower.is_finite() && l.upper.is_finite() {
                    rng.random_range(l.lower..=l.upper)
                } else {
                    let pi = std::f64::consts::PI;
                    rng.random_range(-pi..=pi)
                }
            })
            .collect()
    }

    pub(crate) fn check_len(&self, what: &str, len: usize) {
        assert_eq!(
            len,
            self.nv(),
            "{what} has {len} entries but the model has {} joints",
            self.nv()
        );
    }
}

/// Preallocated workspace of one [`Model`]: the algorithms write every intermediate and
/// result here, so after [`Data::new`] nothing allocates.
#[derive(Debug, Clone)]
pub struct Data {
    /// Placement of each body in its parent (after the joint moved), from the last kinematics call.
    pub body_in_parent: Vec<Pose>,
    /// Placement of each body in world.
    pub body_in_world: Vec<Pose>,
    /// Placement of each frame in world.
    pub frame_in_world: Vec<Pose>,
    /// Joint torques from the last [`crate::rnea`] / [`crate::gravity_torques`] call.
    pub tau: Vec<f64>,
    /// Joint-space mass matrix from the last [`crate::crba`] call (full, symmetric).
    pub mass_matrix: DMatrix<f64>,
    // Recursion scratch, per body, in body coordinates.
    pub(crate) omega: Vec<Vector3<f64>>,
    pub(crate) omega_dot: Vec<Vector3<f64>>,
    pub(crate) origin_acc: Vec<Vector3<f64>>,
    pub(crate) force: Vec<Vector3<f64>>,
    pub(crate) moment: Vec<Vector3<f64>>,
    pub(crate) composite_mass: Vec<f64>,
    pub(crate) composite_first_moment: Vec<Vector3<f64>>,
    pub(crate) composite_inertia: Vec<Matrix3<f64>>,
}

impl Data {
    pub fn new(model: &Model) -> Self {
        let n = model.nv();
        let z = Vector3::zeros();
        Self {
            body_in_parent: vec![Pose::IDENTITY; n],
            body_in_world: vec![Pose::IDENTITY; n],
            frame_in_world: vec![Pose::IDENTITY; model.frames.len()],
            tau: vec![0.0; n],
            mass_matrix: DMatrix::zeros(n, n),
            omega: vec![z; n],
            omega_dot: vec![z; n],
            origin_acc: vec![z; n],
            force: vec![z; n],
            moment: vec![z; n],
            composite_mass: vec![0.0; n],
            composite_first_moment: vec![z; n],
            composite_inertia: vec![Matrix3::zeros(); n],
        }
    }

    pub fn frame_pose(&self, id: FrameId) -> &Pose {
        &self.frame_in_world[id.0]
    }
}
