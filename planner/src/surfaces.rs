//! The scene's support surfaces as the planner sees them: the table top over the table's
//! footprint and the floor (z = 0) everywhere else, read from the plant's scene file
//! (`[table]` center and half-size), so the numbers exist once. Goals must lie, and every
//! knot of a plan must keep the watched link frames, above them by a margin.

use std::path::Path;

use nalgebra::Vector3;
use realtime::settings::{SettingsError, SettingsFile};
use serde::Deserialize;

/// The table (an axis-aligned box resting on the floor) and the floor plane, with the
/// margin points must keep above them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SupportSurfaces {
    table_min_xy: [f64; 2],
    table_max_xy: [f64; 2],
    table_top_z: f64,
    table_bottom_z: f64,
    margin_m: f64,
}

/// Why the scene file's surfaces could not be read.
pub type SurfacesError = SettingsError;

/// The part of the scene file the planner reads (the plant checks the rest).
#[derive(Deserialize)]
struct SceneTable {
    table: TableBox,
}

#[derive(Deserialize)]
struct TableBox {
    center: [f64; 3],
    half_size: [f64; 3],
}

impl SupportSurfaces {
    /// The surfaces of the scene file `path`; points must stay `margin_m` above them.
    pub fn from_scene_file(path: &Path, margin_m: f64) -> Result<Self, SurfacesError> {
        let file = SettingsFile::new("scene file", path);
        let scene: SceneTable = file.parse(&file.read()?)?;
        let TableBox { center, half_size } = scene.table;
        let invalid = |field: &str, value: &[f64; 3], why| {
            file.invalid(format!("table.{field}"), format!("{value:?}"), why)
        };
        if !center.iter().all(|x| x.is_finite()) {
            return Err(invalid("center", &center, "must be finite"));
        }
        if !half_size.iter().all(|x| x.is_finite() && *x > 0.0) {
            return Err(invalid("half_size", &half_size, "must be finite and > 0"));
        }
        Ok(Self {
            table_min_xy: [center[0] - half_size[0], center[1] - half_size[1]],
            table_max_xy: [center[0] + half_size[0], center[1] + half_size[1]],
            table_top_z: center[2] + half_size[2],
            table_bottom_z: center[2] - half_size[2],
            margin_m,
        })
    }

    /// The table as a box: its lowest and highest corners (m).
    pub fn table_box(&self) -> ([f64; 3], [f64; 3]) {
        (
            [
                self.table_min_xy[0],
                self.table_min_xy[1],
                self.table_bottom_z,
            ],
            [self.table_max_xy[0], self.table_max_xy[1], self.table_top_z],
        )
    }

    /// The table top's height (m).
    pub fn table_top_z(&self) -> f64 {
        self.table_top_z
    }

    /// Height of `p` above the surface under it: the table top over the table's footprint
    /// widened by the margin (a link beside the edge still overhangs it), else the floor.
    pub fn clearance(&self, p: &Vector3<f64>) -> f64 {
        let m = self.margin_m;
        let over_table =
            (0..2).all(|k| p[k] >= self.table_min_xy[k] - m && p[k] <= self.table_max_xy[k] + m);
        if over_table {
            p.z - self.table_top_z
        } else {
            p.z
        }
    }

    pub fn margin_m(&self) -> f64 {
        self.margin_m
    }

    /// Whether a knot whose lowest watched frame is `knot_clearance` above the surfaces
    /// breaks the margin, for a plan that starts `start_clearance` above them: it may not
    /// go below the margin, nor (for an arm already below it, e.g. pushed there) lower
    /// than it starts, so a plan back up is still allowed.
    pub fn knot_goes_below(&self, start_clearance: f64, knot_clearance: f64) -> bool {
        knot_clearance < self.margin_m.min(start_clearance) - 1e-9
    }

    /// Whether `p` keeps the margin above the surface under it.
    pub fn is_clear(&self, p: &Vector3<f64>) -> bool {
        self.clearance(p) >= self.margin_m
    }
}
