//! What the planner's tests share: the repository's planner settings with their files
//! (model, URDF, scene) found from the test's working directory.

use std::path::{Path, PathBuf};

use planner::config::PlannerConfig;

pub fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// `assets/planner.toml` with its paths made absolute.
pub fn settings() -> PlannerConfig {
    let mut config = PlannerConfig::from_file(repo().join("assets/planner.toml")).unwrap();
    config.model = repo().join(&config.model);
    config.urdf = repo().join(&config.urdf);
    config.scene = repo().join(&config.scene);
    config
}
