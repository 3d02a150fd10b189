//! What the evaluation's integration tests share: the repository's root and the
//! evaluation set-up of its default assets (the robot, the planner's, controller's and
//! scene's settings), as `vocam eval` loads them without arguments.

use std::path::{Path, PathBuf};

use evaluation::eval::EvalSetup;

/// The repository's root.
pub fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// The set-up of `assets/`: `iiwa14.urdf`, `planner.toml`, `controller.toml`, `scene.toml`.
pub fn setup() -> EvalSetup {
    let r = repo();
    EvalSetup::load(
        &r.join("assets/iiwa14.urdf"),
        &r.join("assets/planner.toml"),
        &r.join("assets/controller.toml"),
        &r.join("assets/scene.toml"),
    )
    .unwrap()
}
