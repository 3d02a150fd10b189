//! What the learning tests share: the planner's QP (the robot's joint limits less the
//! planner's margins, from `assets/planner.toml`) and the scene's support surfaces with the
//! planner's margin, as `vocam datagen` builds them.

#![allow(dead_code)]

use std::path::{Path, PathBuf};

use planner::config::PlannerConfig;
use planner::surfaces::SupportSurfaces;
use trajectory_qp::qp::QpSpec;

pub fn asset(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../assets")
        .join(name)
}

pub fn planner_config() -> PlannerConfig {
    PlannerConfig::from_file(asset("planner.toml")).unwrap()
}

/// The planner's trajectory QP for `model`.
pub fn planner_spec(model: &robot_model::Model) -> QpSpec {
    planner_config().qp_spec(model).unwrap()
}

/// The table top and the floor of `assets/scene.toml`, with the planner's margin.
pub fn surfaces() -> SupportSurfaces {
    let mut config = planner_config();
    config.scene = asset("scene.toml");
    config.support_surfaces().unwrap()
}

/// The bi-level expert on the planner's QP (its Cartesian rows with the default margins)
/// in the scene of [`surfaces`], with the reference settings.
pub fn expert(model: &robot_model::Model) -> learning::bilevel::BilevelSolver {
    learning::bilevel::BilevelSolver::new(
        model,
        planner_spec(model),
        surfaces(),
        learning::bilevel::BilevelConfig::default(),
    )
    .unwrap()
}
