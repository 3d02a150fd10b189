//! URDF -> [`Model`]: checks the description (tree shape, joint types, finite values,
//! physical inertias) and folds fixed-joint links into the moving body they ride on.

use std::collections::HashMap;
use std::path::Path;

use nalgebra::{Matrix3, Vector3};
use urdf_rs::{JointType, Robot};

use crate::error::ModelError;
use crate::model::{Body, Collision, Frame, FrameId, JointLimits, Model, Shape};
use crate::pose::Pose;

impl Model {
    /// Parses and checks a URDF file.
    pub fn from_urdf_file(path: impl AsRef<Path>) -> Result<Model, ModelError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|source| ModelError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_urdf_str(&text, &path.display().to_string())
    }

    /// Parses and checks URDF text; `origin` names it in error messages (e.g. the file path).
    pub fn from_urdf_str(text: &str, origin: &str) -> Result<Model, ModelError> {
        let robot = urdf_rs::read_from_string(text).map_err(|e| ModelError::Parse {
            origin: origin.to_string(),
            message: e.to_string(),
        })?;
        Builder::new(origin, &robot).build()
    }
}

/// Mass properties being accumulated for one body, about the body origin in body axes.
#[derive(Clone, Copy)]
struct MassAccumulator {
    mass: f64,
    first_moment: Vector3<f64>,
    inertia_origin: Matrix3<f64>,
}

impl MassAccumulator {
    const ZERO: Self = Self {
        mass: 0.0,
        first_moment: Vector3::new(0.0, 0.0, 0.0),
        inertia_origin: Matrix3::new(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
    };

    /// Adds a body of `mass` with COM `com` and inertia `inertia_com` (about the COM), all in
    /// the accumulator's axes.
    fn add(&mut self, mass: f64, com: Vector3<f64>, inertia_com: Matrix3<f64>) {
        self.mass += mass;
        self.first_moment += mass * com;
        self.inertia_origin += inertia_com + mass * parallel_axis(&com);
    }
}

/// `|c|^2 I - c c^T`: the parallel-axis term per unit mass.
pub(crate) fn parallel_axis(c: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::identity() * c.norm_squared() - c * c.transpose()
}

struct Builder<'a> {
    origin: &'a str,
    robot: &'a Robot,
    model: Model,
    mass: Vec<MassAccumulator>,
    /// Joints (indices into robot.joints) whose parent is each link.
    children: HashMap<&'a str, Vec<usize>>,
    visited: usize,
}

impl<'a> Builder<'a> {
    fn new(origin: &'a str, robot: &'a Robot) -> Self {
        Self {
            origin,
            robot,
            model: Model {
                name: robot.name.clone(),
                bodies: Vec::new(),
                frames: Vec::new(),
                limits: Vec::new(),
                damping: Vec::new(),
                gravity: Vector3::new(0.0, 0.0, -9.81),
                collisions: Vec::new(),
            },
            mass: Vec::new(),
            children: HashMap::new(),
            visited: 0,
        }
    }

    fn origin(&self) -> String {
        self.origin.to_string()
    }

    fn build(mut self) -> Result<Model, ModelError> {
        let robot = self.robot;
        if robot.links.is_empty() {
            return Err(ModelError::NoLinks {
                origin: self.origin(),
            });
        }
        let mut links: HashMap<&str, usize> = HashMap::new();
        for (i, link) in robot.links.iter().enumerate() {
            if links.insert(&link.name, i).is_some() {
                return Err(ModelError::DuplicateLink {
                    origin: self.origin(),
                    link: link.name.clone(),
                });
            }
        }
        let mut parent_joint: HashMap<&str, &str> = HashMap::new();
        let mut joint_names: HashMap<&str, ()> = HashMap::new();
        for (j, joint) in robot.joints.iter().enumerate() {
            if joint_names.insert(&joint.name, ()).is_some() {
                return Err(ModelError::DuplicateJoint {
                    origin: self.origin(),
                    joint: joint.name.clone(),
                });
            }
            for (role, link) in [("parent", &joint.parent.link), ("child", &joint.child.link)] {
                if !links.contains_key(link.as_str()) {
                    return Err(ModelError::MissingLink {
                        origin: self.origin(),
                        joint: joint.name.clone(),
                        role,
                        link: link.clone(),
                    });
                }
            }
            if let Some(first) = parent_joint.insert(&joint.child.link, &joint.name) {
                return Err(ModelError::TwoParents {
                    origin: self.origin(),
                    link: joint.child.link.clone(),
                    first: first.to_string(),
                    second: joint.name.clone(),
                });
            }
            self.children.entry(&joint.parent.link).or_default().push(j);
        }
        let roots: Vec<&str> = robot
            .links
            .iter()
            .map(|l| l.name.as_str())
            .filter(|l| !parent_joint.contains_key(l))
            .collect();
        match roots.len() {
            0 => {
                return Err(ModelError::NoRoot {
                    origin: self.origin(),
                });
            }
            1 => {}
            _ => {
                return Err(ModelError::MultipleRoots {
                    origin: self.origin(),
                    roots: roots.iter().map(|s| s.to_string()).collect(),
                });
            }
        }
        self.visit(links[roots[0]], None, Pose::IDENTITY)?;
        if self.visited < robot.links.len() {
            let seen: Vec<&str> = self.model.frames.iter().map(|f| f.name.as_str()).collect();
            let links = robot
                .links
                .iter()
                .map(|l| l.name.clone())
                .filter(|l| !seen.contains(&l.as_str()))
                .collect();
            return Err(ModelError::Loop {
                origin: self.origin(),
                links,
            });
        }
        if self.model.bodies.is_empty() {
            return Err(ModelError::NoJoints {
                origin: self.origin(),
            });
        }
        for (body, acc) in self.model.bodies.iter_mut().zip(&self.mass) {
            if acc.mass <= 0.0 {
                return Err(ModelError::MasslessBody {
                    origin: self.origin.to_string(),
                    link: body.link.clone(),
                });
            }
            body.mass = acc.mass;
            body.com = acc.first_moment / acc.mass;
            body.inertia_com = acc.inertia_origin - acc.mass * parallel_axis(&body.com);
        }
        Ok(self.model)
    }

    /// Depth-first walk: adds `link` as a frame of `body` at `placement`, folds its inertia
    /// into that body, then walks its child joints in file order.
    fn visit(
        &mut self,
        link_index: usize,
        body: Option<usize>,
        placement: Pose,
    ) -> Result<(), ModelError> {
        let robot = self.robot;
        let link = &robot.links[link_index];
        self.visited += 1;
        self.model.frames.push(Frame {
            name: link.name.clone(),
            parent: body,
            placement,
        });
        self.link_collisions(link, FrameId(self.model.frames.len() - 1))?;
        // Checked even for the root, whose mass the fixed base carries and is then dropped.
        if let Some((mass, com, inertia)) = self.link_inertia(link)?
            && let Some(b) = body
        {
            self.mass[b].add(
                mass,
                placement.transform_point(&com),
                placement.rotation * inertia * placement.rotation.transpose(),
            );
        }
        let children = self
            .children
            .get(link.name.as_str())
            .cloned()
            .unwrap_or_default();
        for j in children {
            let joint = &robot.joints[j];
            let element = format!("joint '{}'", joint.name);
            self.check_finite(&element, "origin xyz", &joint.origin.xyz.0)?;
            self.check_finite(&element, "origin rpy", &joint.origin.rpy.0)?;
            let origin = Pose::from_xyz_rpy(joint.origin.xyz.0, joint.origin.rpy.0);
            let joint_placement = placement.compose(&origin);
            let child = robot
                .links
                .iter()
                .position(|l| l.name == joint.child.link)
                .expect("child link existence checked above");
            match joint.joint_type {
                JointType::Fixed => self.visit(child, body, joint_placement)?,
                JointType::Revolute | JointType::Continuous => {
                    let axis = self.joint_axis(&element, joint)?;
                    let limits = self.joint_limits(&element, joint)?;
                    let damping = joint.dynamics.as_ref().map_or(0.0, |d| d.damping);
                    self.check_finite(&element, "dynamics damping", &[damping])?;
                    if damping < 0.0 {
                        return Err(self.invalid(
                            &element,
                            "dynamics damping",
                            damping,
                            "must be >= 0",
                        ));
                    }
                    let index = self.model.bodies.len();
                    self.model.bodies.push(Body {
                        link: joint.child.link.clone(),
                        joint: joint.name.clone(),
                        parent: body,
                        placement: joint_placement,
                        axis,
                        mass: 0.0,
                        com: Vector3::zeros(),
                        inertia_com: Matrix3::zeros(),
                    });
                    self.model.limits.push(limits);
                    self.model.damping.push(damping);
                    self.mass.push(MassAccumulator::ZERO);
                    self.visit(child, Some(index), Pose::IDENTITY)?;
                }
                ref other => {
                    return Err(ModelError::UnsupportedJointType {
                        origin: self.origin(),
                        joint: joint.name.clone(),
                        kind: format!("{other:?}").to_lowercase(),
                    });
                }
            }
        }
        Ok(())
    }

    /// Adds the primitive collision shapes of `link` (on its `frame`), each checked finite
    /// and positive.
    fn link_collisions(&mut self, link: &urdf_rs::Link, frame: FrameId) -> Result<(), ModelError> {
        for (i, collision) in link.collision.iter().enumerate() {
            let element = format!("link '{}' collision {}", link.name, i + 1);
            self.check_finite(&element, "origin xyz", &collision.origin.xyz.0)?;
            self.check_finite(&element, "origin rpy", &collision.origin.rpy.0)?;
            let (shape, sizes): (Shape, Vec<f64>) = match &collision.geometry {
                urdf_rs::Geometry::Sphere { radius } => {
                    (Shape::Sphere { radius: *radius }, vec![*radius])
                }
                urdf_rs::Geometry::Cylinder { radius, length } => (
                    Shape::Cylinder {
                        radius: *radius,
                        length: *length,
                    },
                    vec![*radius, *length],
                ),
                urdf_rs::Geometry::Capsule { radius, length } => (
                    Shape::Capsule {
                        radius: *radius,
                        length: *length,
                    },
                    vec![*radius, *length],
                ),
                urdf_rs::Geometry::Box { size } => (Shape::Box { size: size.0 }, size.0.to_vec()),
                urdf_rs::Geometry::Mesh { .. } => continue,
            };
            self.check_finite(&element, "geometry", &sizes)?;
            if sizes.iter().any(|s| *s < 0.0) {
                return Err(self.invalid(
                    &element,
                    "geometry",
                    format!("{sizes:?}"),
                    "must be >= 0",
                ));
            }
            self.model.collisions.push(Collision {
                frame,
                placement: Pose::from_xyz_rpy(collision.origin.xyz.0, collision.origin.rpy.0),
                shape,
            });
        }
        Ok(())
    }

    /// Mass, COM and inertia about the COM (in link axes) of a link; `None` for a link
    /// without inertial data (mass and inertia all zero: a pure frame).
    #[allow(clippy::type_complexity)]
    fn link_inertia(
        &self,
        link: &urdf_rs::Link,
    ) -> Result<Option<(f64, Vector3<f64>, Matrix3<f64>)>, ModelError> {
        let element = format!("link '{}' inertial", link.name);
        let inertial = &link.inertial;
        let i = &inertial.inertia;
        let raw = [i.ixx, i.ixy, i.ixz, i.iyy, i.iyz, i.izz];
        let mass = inertial.mass.value;
        self.check_finite(&element, "mass", &[mass])?;
        self.check_finite(&element, "inertia", &raw)?;
        self.check_finite(&element, "origin xyz", &inertial.origin.xyz.0)?;
        self.check_finite(&element, "origin rpy", &inertial.origin.rpy.0)?;
        if mass == 0.0 && raw.iter().all(|x| *x == 0.0) {
            return Ok(None);
        }
        if mass <= 0.0 {
            return Err(ModelError::NonPositiveMass {
                origin: self.origin(),
                link: link.name.clone(),
                mass,
            });
        }
        let inertia = Matrix3::new(
            i.ixx, i.ixy, i.ixz, //
            i.ixy, i.iyy, i.iyz, //
            i.ixz, i.iyz, i.izz,
        );
        if !is_physical_inertia(&inertia) {
            return Err(ModelError::InvalidInertia {
                origin: self.origin(),
                link: link.name.clone(),
                inertia: raw,
            });
        }
        let frame = Pose::from_xyz_rpy(inertial.origin.xyz.0, inertial.origin.rpy.0);
        let rotated = frame.rotation * inertia * frame.rotation.transpose();
        Ok(Some((mass, frame.translation, rotated)))
    }

    fn joint_axis(
        &self,
        element: &str,
        joint: &urdf_rs::Joint,
    ) -> Result<Vector3<f64>, ModelError> {
        let xyz = joint.axis.xyz.0;
        self.check_finite(element, "axis xyz", &xyz)?;
        let axis = Vector3::from(xyz);
        let norm = axis.norm();
        if norm < 1e-9 {
            return Err(self.invalid(element, "axis xyz", format!("{xyz:?}"), "must not be zero"));
        }
        Ok(axis / norm)
    }

    fn joint_limits(
        &self,
        element: &str,
        joint: &urdf_rs::Joint,
    ) -> Result<JointLimits, ModelError> {
        let l = &joint.limit;
        self.check_finite(element, "limit velocity", &[l.velocity])?;
        self.check_finite(element, "limit effort", &[l.effort])?;
        if l.velocity < 0.0 {
            return Err(self.invalid(element, "limit velocity", l.velocity, "must be >= 0"));
        }
        if l.effort < 0.0 {
            return Err(self.invalid(element, "limit effort", l.effort, "must be >= 0"));
        }
        let (lower, upper) = if joint.joint_type == JointType::Continuous {
            (f64::NEG_INFINITY, f64::INFINITY)
        } else {
            self.check_finite(element, "limit lower/upper", &[l.lower, l.upper])?;
            if l.lower > l.upper {
                return Err(self.invalid(
                    element,
                    "limit lower/upper",
                    format!("{} > {}", l.lower, l.upper),
                    "lower must not exceed upper",
                ));
            }
            (l.lower, l.upper)
        };
        Ok(JointLimits {
            lower,
            upper,
            velocity: l.velocity,
            effort: l.effort,
        })
    }

    fn check_finite(
        &self,
        element: &str,
        field: &'static str,
        values: &[f64],
    ) -> Result<(), ModelError> {
        if values.iter().all(|v| v.is_finite()) {
            Ok(())
        } else {
            Err(self.invalid(element, field, format!("{values:?}"), "must be finite"))
        }
    }

    fn invalid(
        &self,
        element: &str,
        field: &'static str,
        value: impl ToString,
        why: &'static str,
    ) -> ModelError {
        ModelError::InvalidValue {
            origin: self.origin(),
            element: element.to_string(),
            field,
            value: value.to_string(),
            why,
        }
    }
}

/// Symmetric positive definite, and principal moments satisfying the triangle inequality
/// (which every real mass distribution does, and which MuJoCo also requires).
fn is_physical_inertia(inertia: &Matrix3<f64>) -> bool {
    let Some(eig) = inertia.try_symmetric_eigen(1e-14, 100) else {
        return false;
    };
    let e = eig.eigenvalues;
    let scale = e.abs().max();
    let tol = 1e-12 * scale;
    e.iter().all(|x| *x > 0.0)
        && e[0] + e[1] >= e[2] - tol
        && e[1] + e[2] >= e[0] - tol
        && e[0] + e[2] >= e[1] - tol
}
