//! The planner in vision mode, on real iceoryx2 channels through
//! [`PlanningLoop::step`] (the process's loop body): a valid embedding from the network's
//! encoder is planned from (the plan says vision, and its measurement time is the camera
//! frame's publication); embeddings that are not valid, from another encoder, of the wrong
//! size, not finite or stale are refused, each counted under its reason and answered with
//! a refusal. An estimate the goal plausibility check refuses (a jump, under the table) is
//! counted and the plans go on to the last accepted goal until a jump persists. A
//! motion-capture network is refused in vision mode and a vision network in
//! motion-capture mode, with the model named.
//!
//! The vision network here is made in the test: every weight zero, so it predicts its
//! output mean, a cost that holds the arm where it is (the checks pass); what is tested is
//! the loop's handling of embeddings, not a trained network.

use std::path::{Path, PathBuf};

use std::sync::atomic::Ordering;

use planner::config::{GoalSource, PlannerConfig};
use planner::planning_loop::{
    PlannerLink, PlannerPorts, PlannerReceivers, PlanningLoop, SKIP_REASONS,
};
use planner::plausibility;
use planner::process::{PlannerProcessError, load_step};
use planner::qpnet::{
    Dense, EmbeddingInput, MODEL_FORMAT, ModelMeta, Normalisation, QPNET_IO_VERSION, QpNet,
};
use realtime::clock::monotonic_ns;
use shm_schema::messages::{
    EMBEDDING_MAX, ImageEmbedding, Plan, PlanRefusal, RobotState, embedding_flags, source,
};
use shm_schema::{Channel, StackNames, publisher, subscriber};

const WIDTH: usize = 256;
const ENCODER_HASH: u64 = 0x5eed_cafe;
const Q: [f64; 7] = [0.0, 0.5, 0.0, -1.2, 0.0, 0.8, 0.0];

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn config(goal_source: GoalSource, model: PathBuf) -> PlannerConfig {
    let mut config = PlannerConfig::from_file(repo().join("assets/planner.toml")).unwrap();
    config.goal_source = goal_source;
    config.model = model;
    config.urdf = repo().join(&config.urdf);
    config.scene = repo().join(&config.scene);
    config.timing.rate_hz = 0.0; // one plan per new embedding
    config.limits.budget_ms = 60_000.0;
    config.limits.max_state_age_ms = 60_000.0;
    config.limits.max_measurement_age_ms = 1_000.0;
    config
}

/// A vision network of zero weights whose output mean holds the arm at `Q`, at rest.
fn holding_vision_model(path: &Path) {
    let base = config(
        GoalSource::MotionCapture,
        repo().join("models/qpnet-reach.safetensors"),
    );
    let robot = robot_model::Model::from_urdf_file(&base.urdf).unwrap();
    let spec = base.qp_spec(&robot).unwrap();
    let n = spec.vars();
    let (iw, hidden) = (14 + WIDTH, 8);
    let mut target_mean = vec![0.0f32; 2 * n];
    for t in 0..=spec.steps {
        for (j, q) in Q.iter().enumerate() {
            target_mean[spec.q(t, j)] = 100.0; // w: a stiff pull ...
            target_mean[n + spec.q(t, j)] = *q as f32; // ... to Q
            target_mean[spec.v(t, j)] = 100.0; // and to rest
        }
    }
    let layer = |rows: usize, cols: usize| Dense {
        weight: vec![0.0; rows * cols],
        bias: vec![0.0; rows],
        rows,
        cols,
    };
    let meta = ModelMeta {
        format: MODEL_FORMAT.into(),
        schema_version: QPNET_IO_VERSION.into(),
        task: "reach".into(),
        qp: spec.clone(),
        input_width: iw,
        output_width: 2 * n,
        hidden: vec![hidden],
        epochs: 0,
        train_samples: 0,
        validation_samples: 0,
        validation_l1: 0.0,
        fold_error: 0.0,
        seed: 0,
        refinements: vec!["made by planner/tests/vision.rs: zero weights".into()],
        embedding: Some(EmbeddingInput {
            width: WIDTH,
            encoder_hash: ENCODER_HASH,
        }),
    };
    let net = QpNet::from_parts(
        meta,
        vec![layer(hidden, iw), layer(2 * n, hidden)],
        Normalisation {
            input_mean: vec![0.0; iw],
            input_std: vec![1.0; iw],
            target_mean,
            target_std: vec![1.0; 2 * n],
        },
    );
    net.save(path).unwrap();
}

/// What a spoiled embedding changes in a good one.
type Spoil = dyn Fn(&mut ImageEmbedding);

fn embedding(seq: u64, frame_publish_time_ns: u64) -> ImageEmbedding {
    ImageEmbedding {
        seq,
        frame_seq: seq,
        frame_sim_time_ns: 0,
        frame_publish_time_ns,
        publish_time_ns: monotonic_ns(),
        encode_ns: 1,
        encoder_hash: ENCODER_HASH,
        flags: embedding_flags::VALID,
        len: WIDTH as u32,
        cube_position: [0.5, -0.2, 0.4],
        values: [0.1; EMBEDDING_MAX],
    }
}

#[test]
fn embeddings_are_planned_from_or_refused_by_reason() {
    let dir = std::env::temp_dir().join(format!("vocam-planner-vision-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let model = dir.join("qpnet-vision.safetensors");
    holding_vision_model(&model);

    // The wrong network for the goal source is refused at load, the model named.
    let err = load_step(&config(GoalSource::MotionCapture, model.clone()))
        .err()
        .expect("a vision network in motion-capture mode");
    assert!(
        matches!(err, PlannerProcessError::WrongGoalSource { .. })
            && err.to_string().contains("qpnet-vision"),
        "{err}"
    );
    let mc_model = repo().join("models/qpnet-reach.safetensors");
    let err = load_step(&config(GoalSource::Vision, mc_model))
        .err()
        .expect("a motion-capture network in vision mode");
    assert!(
        matches!(err, PlannerProcessError::WrongGoalSource { .. }),
        "{err}"
    );

    let config = config(GoalSource::Vision, model);
    let step = load_step(&config).unwrap();
    let names = StackNames::new(format!("vt{}_plan_vision_", std::process::id()), "vocam");
    let node = names.node().unwrap();
    let state_pub = publisher::<RobotState>(&node, &names, Channel::RobotState).unwrap();
    let embedding_pub =
        publisher::<ImageEmbedding>(&node, &names, Channel::ImageEmbedding).unwrap();
    let plan_sub = subscriber::<Plan>(&node, &names, Channel::Plan).unwrap();
    let refusal_sub = subscriber::<PlanRefusal>(&node, &names, Channel::PlanRefusal).unwrap();
    let (link, PlannerReceivers { samples, .. }) = PlannerLink::new();
    let ports = PlannerPorts::open_for(&node, &names, GoalSource::Vision).unwrap();
    let mut planning = PlanningLoop::new(step, ports, &config, false);
    let state = RobotState {
        seq: 1,
        q: Q,
        publish_time_ns: monotonic_ns(),
        ..RobotState::default()
    };
    state_pub.send_copy(state).unwrap();

    let spoiled: [(&str, &Spoil); 6] = [
        ("embedding not valid (target not visible)", &|e| {
            e.flags = embedding_flags::TARGET_NOT_VISIBLE
        }),
        ("embedding from another encoder than the network's", &|e| {
            e.encoder_hash ^= 1
        }),
        ("embedding of the wrong size", &|e| e.len = 255),
        ("embedding of the wrong size", &|e| e.len = u32::MAX),
        ("goal not finite", &|e| e.values[17] = f32::NAN),
        ("goal measurement too old", &|e| {
            e.frame_publish_time_ns = monotonic_ns().saturating_sub(2_000_000_000)
        }),
    ];
    let mut seq = 0;
    // One good embedding, then each spoiled one, then a good one again.
    let mut send_and_step = |spoil: &Spoil| -> (Option<Plan>, Option<PlanRefusal>) {
        seq += 1;
        let mut e = embedding(seq, monotonic_ns());
        spoil(&mut e);
        embedding_pub.send_copy(e).unwrap();
        planning.step(&link).unwrap();
        while samples.try_recv().is_ok() {}
        (
            plan_sub.receive().unwrap().map(|p| *p),
            refusal_sub.receive().unwrap().map(|r| *r),
        )
    };
    let good = |plan: Option<Plan>, what: &str| {
        let plan = plan.unwrap_or_else(|| panic!("{what}: no plan from a valid embedding"));
        assert_eq!(plan.source, source::VISION, "{what}");
        assert!(plan.measurement_time_ns > 0 && plan.measurement_time_ns <= plan.publish_time_ns);
    };
    let (plan, refusal) = send_and_step(&|_| {});
    good(plan, "first");
    assert!(refusal.is_none());
    for (reason, spoil) in spoiled {
        let (plan, refusal) = send_and_step(spoil);
        assert!(plan.is_none(), "{reason}: planned from a bad embedding");
        let refusal = refusal.unwrap_or_else(|| panic!("{reason}: no refusal"));
        assert_eq!(SKIP_REASONS[refusal.reason as usize], reason);
        assert_eq!(refusal.state_seq, state.seq);
    }
    let (plan, _) = send_and_step(&|_| {});
    good(plan, "after the bad ones");
    let spoiled_position = |e: &mut ImageEmbedding| e.cube_position[1] = f64::NAN;
    let (plan, refusal) = send_and_step(&spoiled_position);
    assert!(plan.is_none(), "planned from a non-finite estimate");
    assert_eq!(
        SKIP_REASONS[refusal.expect("a refusal").reason as usize],
        "goal not finite"
    );

    // The plausibility check: an estimate 50 cm from the last accepted one is refused and
    // counted, and the plans go on to the last accepted goal, until the same new estimate
    // has persisted for `persist_frames` frames (the cube moved): then it is the goal.
    let implausible = |reason: usize| link.implausible[reason].load(Ordering::Relaxed);
    let persist = config.vision.persist_frames as u64;
    assert!(
        persist >= 2,
        "the test needs a refusal before the acceptance"
    );
    let moved = |e: &mut ImageEmbedding| e.cube_position = [0.5, 0.3, 0.4];
    for k in 1..persist {
        let (plan, refusal) = send_and_step(&moved);
        good(plan, "a jumped estimate: the last accepted goal held");
        assert!(refusal.is_none());
        assert_eq!(implausible(plausibility::JUMPED), k);
    }
    let (plan, _) = send_and_step(&moved);
    good(plan, "the jump persisted");
    assert_eq!(implausible(plausibility::JUMPED), persist - 1);
    let (plan, _) = send_and_step(&moved);
    good(plan, "at the new goal");
    assert_eq!(
        implausible(plausibility::JUMPED),
        persist - 1,
        "the new goal was accepted"
    );
    // Under the table's margin: held too (without the check: "goal too low", no plan).
    let (plan, refusal) = send_and_step(&|e| e.cube_position = [0.5, 0.3, 0.0]);
    good(
        plan,
        "an estimate under the table: the last accepted goal held",
    );
    assert!(refusal.is_none());
    assert_eq!(implausible(plausibility::BELOW_SURFACE), 1);
    let count = |reason: &str| {
        let k = SKIP_REASONS.iter().position(|r| *r == reason).unwrap();
        link.skipped[k].load(Ordering::Relaxed)
    };
    assert_eq!(count("embedding not valid (target not visible)"), 1);
    assert_eq!(
        count("embedding from another encoder than the network's"),
        1
    );
    assert_eq!(count("embedding of the wrong size"), 2);
    assert_eq!(count("goal not finite"), 2);
    assert_eq!(count("goal measurement too old"), 1);
    assert_eq!(count("goal too low"), 0);
    assert_eq!(planning.published(), 2 + persist + 2);
    drop((
        planning,
        state_pub,
        embedding_pub,
        plan_sub,
        refusal_sub,
        node,
    ));
    names.remove_shared_memory_files();
    let _ = std::fs::remove_dir_all(&dir);
}
