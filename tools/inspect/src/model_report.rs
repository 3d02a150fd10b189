//! `vocam model`: everything robot-model computes for one state (FK, Jacobian, frame
//! velocity, gravity, RNEA, mass matrix), as a table for people or JSON for scripts.

use std::fmt::Write as _;

use anyhow::{Context, bail};
use robot_model::{
    Data, Jacobian, Model, crba, forward_kinematics, frame_jacobian, frame_velocity,
    gravity_torques, rnea, rnea_with_damping,
};
use serde::Serialize;

/// What `vocam model` reports; field names are the JSON keys.
#[derive(Debug, Serialize)]
pub struct ModelReport {
    pub robot: String,
    pub joints: Vec<String>,
    pub frame: String,
    pub q: Vec<f64>,
    pub v: Vec<f64>,
    pub a: Vec<f64>,
    /// Frame origin in world (m).
    pub position: [f64; 3],
    /// Frame axes in world, row-major 3x3.
    pub rotation: [[f64; 3]; 3],
    pub rpy: [f64; 3],
    pub quaternion_wxyz: [f64; 4],
    /// World-aligned `[vx, vy, vz, wx, wy, wz]` of the frame for `v`.
    pub frame_velocity: [f64; 6],
    /// World-aligned Jacobian of the frame, 6 rows `[vx vy vz wx wy wz]` of nv columns.
    pub jacobian: Vec<Vec<f64>>,
    pub gravity_torques: Vec<f64>,
    /// RNEA(q, v, a) without joint damping.
    pub rnea: Vec<f64>,
    /// RNEA(q, v, a) + damping * v.
    pub rnea_with_damping: Vec<f64>,
    pub mass_matrix: Vec<Vec<f64>>,
    /// Joints whose q is outside the URDF limits (the values are still evaluated).
    pub outside_limits: Vec<String>,
}

/// Checks a joint vector given on the command line: the right length and finite.
fn check_vector(model: &Model, flag: &str, values: Option<Vec<f64>>) -> anyhow::Result<Vec<f64>> {
    let nv = model.nv();
    let values = values.unwrap_or_else(|| vec![0.0; nv]);
    if values.len() != nv {
        bail!(
            "{flag} has {} values but robot '{}' has {nv} joints ({})",
            values.len(),
            model.name,
            model.joint_names().collect::<Vec<_>>().join(", ")
        );
    }
    if let Some(i) = values.iter().position(|x| !x.is_finite()) {
        bail!(
            "{flag}: value {} (joint {}) is {}, not a finite number",
            i + 1,
            model.bodies[i].joint,
            values[i]
        );
    }
    Ok(values)
}

pub fn model_report(
    model: &Model,
    frame: Option<&str>,
    q: Option<Vec<f64>>,
    v: Option<Vec<f64>>,
    a: Option<Vec<f64>>,
) -> anyhow::Result<ModelReport> {
    let frame_id = match frame {
        None => model.tip_frame(),
        Some(name) => model.frame_id(name).with_context(|| {
            let names: Vec<_> = model.frames.iter().map(|f| f.name.as_str()).collect();
            format!(
                "--frame: robot '{}' has no frame '{name}' (frames: {})",
                model.name,
                names.join(", ")
            )
        })?,
    };
    let q = check_vector(model, "--q", q)?;
    let v = check_vector(model, "--v", v)?;
    let a = check_vector(model, "--a", a)?;
    let outside_limits = model
        .bodies
        .iter()
        .zip(&model.limits)
        .zip(&q)
        .filter(|((_, l), q)| **q < l.lower || **q > l.upper)
        .map(|((b, _), _)| b.joint.clone())
        .collect();

    let mut data = Data::new(model);
    forward_kinematics(model, &mut data, &q);
    let pose = *data.frame_pose(frame_id);
    let mut jac = Jacobian::zeros(model.nv());
    frame_jacobian(model, &data, frame_id, &mut jac);
    let twist = frame_velocity(model, &data, frame_id, &v);
    let gravity = gravity_torques(model, &mut data, &q).to_vec();
    let tau = rnea(model, &mut data, &q, &v, &a).to_vec();
    let tau_damped = rnea_with_damping(model, &mut data, &q, &v, &a).to_vec();
    let mass = crba(model, &mut data, &q);
    let rows = |m: &nalgebra::DMatrix<f64>| -> Vec<Vec<f64>> {
        m.row_iter().map(|r| r.iter().copied().collect()).collect()
    };
    let r = pose.rotation;
    Ok(ModelReport {
        robot: model.name.clone(),
        joints: model.joint_names().map(str::to_string).collect(),
        frame: model.frame(frame_id).name.clone(),
        position: pose.translation.into(),
        rotation: [0, 1, 2].map(|i| [r[(i, 0)], r[(i, 1)], r[(i, 2)]]),
        rpy: pose.rpy(),
        quaternion_wxyz: pose.quaternion_wxyz(),
        frame_velocity: twist.into(),
        jacobian: jac
            .row_iter()
            .map(|r| r.iter().copied().collect())
            .collect(),
        gravity_torques: gravity,
        rnea: tau,
        rnea_with_damping: tau_damped,
        mass_matrix: rows(mass),
        outside_limits,
        q,
        v,
        a,
    })
}

fn row(out: &mut String, label: &str, values: &[f64]) {
    let _ = write!(out, "  {label:<22}");
    for x in values {
        // Print rounding noise (-1e-17) as 0, not -0.00000.
        let x = if x.abs() < 5e-6 { 0.0 } else { *x };
        let _ = write!(out, " {x:>10.5}");
    }
    out.push('\n');
}

impl ModelReport {
    /// The report as aligned text for a terminal.
    pub fn to_text(&self) -> String {
        let mut out = String::new();
        let _ = writeln!(
            out,
            "robot {} ({} joints), frame {}",
            self.robot,
            self.joints.len(),
            self.frame
        );
        row(&mut out, "q (rad)", &self.q);
        row(&mut out, "v (rad/s)", &self.v);
        row(&mut out, "a (rad/s^2)", &self.a);
        let _ = writeln!(out, "pose of {} in world:", self.frame);
        row(&mut out, "position (m)", &self.position);
        for (i, r) in self.rotation.iter().enumerate() {
            row(&mut out, if i == 0 { "rotation" } else { "" }, r);
        }
        row(&mut out, "rpy (rad)", &self.rpy);
        row(&mut out, "quaternion (w x y z)", &self.quaternion_wxyz);
        row(&mut out, "velocity (m/s, rad/s)", &self.frame_velocity);
        let _ = writeln!(
            out,
            "world-aligned Jacobian of {} (rows vx vy vz wx wy wz):",
            self.frame
        );
        for (name, r) in ["vx", "vy", "vz", "wx", "wy", "wz"]
            .iter()
            .zip(&self.jacobian)
        {
            row(&mut out, name, r);
        }
        let _ = writeln!(out, "joint torques (N m):");
        row(&mut out, "gravity", &self.gravity_torques);
        row(&mut out, "rnea(q, v, a)", &self.rnea);
        row(&mut out, "rnea + damping * v", &self.rnea_with_damping);
        let _ = writeln!(out, "mass matrix M(q) (kg m^2):");
        for r in &self.mass_matrix {
            row(&mut out, "", r);
        }
        if !self.outside_limits.is_empty() {
            let _ = writeln!(
                out,
                "warning: q is outside the URDF limits of {}",
                self.outside_limits.join(", ")
            );
        }
        out
    }
}

/// Print FK, Jacobian, gravity, RNEA and mass matrix of the robot at one state.
#[derive(Debug, clap::Args)]
pub struct ModelArgs {
    /// Robot description.
    #[arg(long, default_value = "assets/iiwa14.urdf")]
    urdf: std::path::PathBuf,
    /// Joint positions (rad), comma separated, e.g. --q=0,0.5,0,-1.2,0,0.8,0 (default zeros).
    #[arg(long, value_delimiter = ',', allow_negative_numbers = true)]
    q: Option<Vec<f64>>,
    /// Joint velocities (rad/s), comma separated (default zeros).
    #[arg(long, value_delimiter = ',', allow_negative_numbers = true)]
    v: Option<Vec<f64>>,
    /// Joint accelerations (rad/s^2), comma separated (default zeros).
    #[arg(long, value_delimiter = ',', allow_negative_numbers = true)]
    a: Option<Vec<f64>>,
    /// Frame to report (a URDF link name); default: the last link (the flange).
    #[arg(long)]
    frame: Option<String>,
    /// Print JSON instead of a table.
    #[arg(long)]
    json: bool,
}

impl ModelArgs {
    pub fn run(self) -> anyhow::Result<()> {
        let model = Model::from_urdf_file(&self.urdf)?;
        let report = model_report(&model, self.frame.as_deref(), self.q, self.v, self.a)?;
        if self.json {
            println!("{}", serde_json::to_string_pretty(&report)?);
        } else {
            print!("{}", report.to_text());
        }
        Ok(())
    }
}
