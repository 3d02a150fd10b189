//! QPNet inference gives the same bits in either compiled kernel (AVX2, chosen at load
//! where the CPU has it, and the baseline x86-64 one): the kernel is a matter of speed, so
//! a closed-loop evaluation does not depend on the machine it ran on. Warming the weights
//! changes nothing either. The bf16 weights (`network_weights = "bf16"`) do move the
//! outputs, a little.

mod common;

use common::{repo, settings};

use planner::config::{NetworkWeights, PlannerConfig};
use planner::qpnet::QpNet;

/// The planner's settings and the committed reaching network loaded for them.
fn reach_net() -> (PlannerConfig, QpNet) {
    let config = settings();
    let robot = robot_model::Model::from_urdf_file(&config.urdf).unwrap();
    let spec = config.qp_spec(&robot).unwrap();
    let net = QpNet::load_any_task(&repo().join("models/qpnet-reach.safetensors"), &spec).unwrap();
    (config, net)
}

/// 200 deterministic, varied inputs of the network's scale.
fn inputs(width: usize, seed: f64) -> Vec<Vec<f64>> {
    let mut x = seed;
    (0..200)
        .map(|_| {
            (0..width)
                .map(|_| {
                    x = (x * 7.919 + 0.31).fract();
                    2.0 * x - 1.0
                })
                .collect()
        })
        .collect()
}

#[test]
fn both_kernels_and_a_warmed_network_give_the_same_bits() {
    let (_, mut fast) = reach_net();
    #[cfg(target_arch = "x86_64")]
    if is_x86_feature_detected!("avx2") {
        assert_eq!(fast.kernel_name(), "AVX2", "chosen at load");
    }
    let (_, mut baseline) = reach_net();
    baseline.use_baseline_kernel();
    assert_eq!(baseline.kernel_name(), "baseline x86-64");
    let n = fast.meta.output_width;
    let (mut a, mut b) = (vec![0.0; n], vec![0.0; n]);
    for (k, input) in inputs(fast.meta.input_width, 0.123).iter().enumerate() {
        if k % 2 == 0 {
            fast.warm();
        }
        fast.predict(input, &mut a);
        baseline.predict(input, &mut b);
        assert!(
            a.iter().zip(&b).all(|(p, q)| p.to_bits() == q.to_bits()),
            "input {k}: {} and the baseline differ",
            fast.kernel_name()
        );
    }
}

#[test]
fn bf16_weights_move_the_outputs_a_little_and_only_a_little() {
    let (mut config, mut f32_net) = reach_net();
    let (_, mut bf16_net) = reach_net();
    config.network_weights = NetworkWeights::Bf16;
    config.hold_weights(&mut bf16_net);
    let n = f32_net.meta.output_width;
    let (mut a, mut b) = (vec![0.0; n], vec![0.0; n]);
    let (mut largest_change, mut largest_output) = (0.0f64, 0.0f64);
    for input in inputs(f32_net.meta.input_width, 0.77) {
        f32_net.predict(&input, &mut a);
        bf16_net.predict(&input, &mut b);
        for (p, q) in a.iter().zip(&b) {
            largest_change = largest_change.max((p - q).abs());
            largest_output = largest_output.max(p.abs());
        }
    }
    // Rounded weights (8 bits of mantissa) do change the outputs, by well under 2% of the
    // largest one (0.5% measured: 0.07 of 14.2 in `vocam bench qpnet`).
    assert!(largest_change > 0.0, "the bf16 weights are not in use");
    assert!(
        largest_change < 0.02 * largest_output,
        "bf16 moved an output by {largest_change} (largest output {largest_output})"
    );
}
