//! The algorithms do not touch the heap once a `Data` exists: a counting global allocator
//! sees zero allocations over many calls of each (this is what lets the 1 kHz controller
//! and the planner call them in their hot loops).

use realtime::alloc_count::{CountingAllocator, allocations};
use robot_model::{
    Data, Jacobian, Model, crba, forward_kinematics, frame_jacobian, frame_velocity,
    gravity_torques, pose_error, rnea, rnea_with_damping,
};

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

#[test]
fn kinematics_and_dynamics_allocate_nothing() {
    let model = Model::from_urdf_file(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../assets/iiwa14.urdf"
    ))
    .unwrap();
    let mut data = Data::new(&model);
    let mut jac = Jacobian::zeros(model.nv());
    let tip = model.tip_frame();
    let mut q = [0.1, 0.5, -0.2, -1.2, 0.3, 0.8, 0.0];
    let v = [0.2; 7];
    let a = [-0.5; 7];
    let mut checksum = 0.0;
    let before = allocations();
    for k in 0..10_000 {
        q[0] = 1e-4 * k as f64;
        forward_kinematics(&model, &mut data, &q);
        frame_jacobian(&model, &data, tip, &mut jac);
        checksum += frame_velocity(&model, &data, tip, &v)[0];
        let goal = *data.frame_pose(model.frame_id("iiwa_link_3").unwrap());
        checksum += pose_error(data.frame_pose(tip), &goal)[5];
        checksum += rnea(&model, &mut data, &q, &v, &a)[1];
        checksum += rnea_with_damping(&model, &mut data, &q, &v, &a)[2];
        checksum += gravity_torques(&model, &mut data, &q)[3];
        checksum += crba(&model, &mut data, &q)[(0, 0)];
    }
    let after = allocations();
    assert!(checksum.is_finite());
    assert_eq!(after - before, 0, "the hot-path algorithms allocated");
}
