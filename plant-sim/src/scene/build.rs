//! The MuJoCo model of the robot in its scene: the URDF loaded as it is, the scene's
//! floor, table, mocap target, obstacle, distractors and camera added through MuJoCo's
//! model editing.

use std::path::Path;

use mujoco_rs::prelude::*;
use mujoco_rs::wrappers::mj_editing::MjsBody;

use super::*;

/// The robot URDF as a MuJoCo spec, with the options every vocam model uses: fixed-joint
/// links kept as bodies (so the flange frame keeps its name), radians, and the physics
/// settings of `physics`.
pub fn robot_spec(urdf: &Path, physics: &Physics) -> Result<MjSpec, SceneError> {
    let mut spec = MjSpec::from_xml(urdf).map_err(|e| SceneError::LoadRobot {
        path: urdf.to_path_buf(),
        message: e.to_string(),
    })?;
    // MuJoCo's URDF reader turns fusestatic on; off keeps every URDF link as a named body.
    spec.compiler_mut().set_fusestatic(false);
    // Keep geoms that do not collide (the target cube): MuJoCo's URDF reader would drop them.
    spec.compiler_mut().set_discardvisual(false);
    let option = spec.option_mut();
    option.timestep = physics.timestep;
    option.gravity = [0.0, 0.0, -9.81];
    option.integrator = match physics.integrator {
        Integrator::Euler => MjtIntegrator::mjINT_EULER,
        Integrator::Implicit => MjtIntegrator::mjINT_IMPLICIT,
        Integrator::Implicitfast => MjtIntegrator::mjINT_IMPLICITFAST,
        Integrator::Rk4 => MjtIntegrator::mjINT_RK4,
    } as i32;
    Ok(spec)
}

/// The robot alone (no scene), as MuJoCo compiles it from the URDF.
pub fn robot_model(urdf: &Path, physics: &Physics) -> Result<MjModel, SceneError> {
    let mut spec = robot_spec(urdf, physics)?;
    compile(&mut spec, urdf)
}

/// The robot in its scene.
pub fn scene_model(urdf: &Path, scene: &SceneConfig) -> Result<MjModel, SceneError> {
    scene_model_with_distractors(urdf, scene, &[])
}

/// The robot in its scene with `distractors` added (parked where the scene's own
/// position for the target is, until a snapshot moves them).
pub fn scene_model_with_distractors(
    urdf: &Path,
    scene: &SceneConfig,
    distractors: &[Distractor],
) -> Result<MjModel, SceneError> {
    let mut spec = robot_spec(urdf, &scene.physics)?;
    let world = spec.world_body_mut();
    add_scene(world, scene);
    for (i, d) in distractors.iter().enumerate() {
        let shape = match d.shape {
            DistractorShape::Box => MjtGeomBase::mjGEOM_BOX,
            DistractorShape::Sphere => MjtGeomBase::mjGEOM_SPHERE,
            DistractorShape::Cylinder => MjtGeomBase::mjGEOM_CYLINDER,
        };
        world
            .add_body()
            .with_name(&distractor_body(i))
            .with_mocap(true)
            .with_pos(scene.target.position)
            .add_geom()
            .with_type(shape)
            .with_size(d.size)
            .with_rgba(d.rgba)
            .with_contype(0)
            .with_conaffinity(0);
    }
    compile(&mut spec, urdf)
}

fn compile(spec: &mut MjSpec, urdf: &Path) -> Result<MjModel, SceneError> {
    spec.compile().map_err(|e| SceneError::Compile {
        path: urdf.to_path_buf(),
        message: e.to_string(),
    })
}

fn add_scene(world: &mut MjsBody, scene: &SceneConfig) {
    let [fx, fy] = scene.floor.half_size;
    world
        .add_geom()
        .with_name(FLOOR_GEOM)
        .with_type(MjtGeomBase::mjGEOM_PLANE)
        .with_size([fx, fy, 0.05])
        .with_rgba(scene.floor.rgba);
    world
        .add_geom()
        .with_name(TABLE_GEOM)
        .with_type(MjtGeomBase::mjGEOM_BOX)
        .with_pos(scene.table.center)
        .with_size(scene.table.half_size)
        .with_rgba(scene.table.rgba);

    let target = world
        .add_body()
        .with_name(TARGET_BODY)
        .with_mocap(true)
        .with_pos(scene.target.position);
    let h = scene.target.half_size;
    target
        .add_geom()
        .with_name(TARGET_GEOM)
        .with_type(MjtGeomBase::mjGEOM_BOX)
        .with_size([h, h, h])
        .with_rgba(scene.target.rgba)
        .with_group(TARGET_GEOM_GROUP as i32)
        .with_contype(0)
        .with_conaffinity(0);

    if scene.obstacle.enabled {
        let obstacle = world
            .add_body()
            .with_name(OBSTACLE_BODY)
            .with_mocap(true)
            .with_pos(scene.obstacle.position);
        obstacle
            .add_geom()
            .with_name("obstacle_sphere")
            .with_type(MjtGeomBase::mjGEOM_SPHERE)
            .with_size([scene.obstacle.radius, 0.0, 0.0])
            .with_rgba(scene.obstacle.rgba);
    }

    let c = &scene.camera;
    let camera = world
        .add_camera()
        .with_name(CAMERA)
        .with_pos(c.position)
        .with_fovy(c.fovy_deg);
    camera
        .alt_mut()
        .set_xy_axis(&camera_xy_axes(c.position, c.look_at));
}
