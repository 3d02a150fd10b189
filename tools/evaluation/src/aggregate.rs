//! `vocam dagger`: closed-loop data aggregation (DAgger, Ross et al. 2011). The network
//! drives the arm in the MuJoCo closed loop (the episodes of `vocam eval`); every state it
//! planned from (on the way, near the goal, at rest where it stopped) is labelled by the
//! bi-level expert for the same goal from that state, and the labelled states are added
//! to a data set. Training on it teaches the network what to do in the states it drives
//! itself into, which the expert's own rollouts never visit.
//!
//! A label is kept only if the expert's plan from the state would pass the planner's
//! checks: no knot below the surfaces' margin and, with an obstacle, none inside it. The
//! obstacle task's labels aim at the via point until the flange has passed it, as in data
//! generation. `--label-from network` starts each expert solve from the network's own
//! prediction rather than from random weights, so labels of neighbouring states agree.

use std::path::PathBuf;

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use learning::bilevel::{BilevelConfig, BilevelSolver, TaskLoss};
use learning::datagen::GoalRegion;
use learning::dataset::{Dataset, DatasetMeta};
use planner::goal::TaskKind;
use planner::obstacle::knot_enters;
use planner::qpnet::QpNet;
use rand::SeedableRng;
use rand::rngs::StdRng;
use rayon::prelude::*;
use shm_schema::messages::RobotState;
use trajectory_qp::qp::knot_limits_within;

use crate::closed_loop::{Episode, EpisodeOutcome, EpisodeSettings};
use crate::episodes::draw_episodes;
use crate::eval::{EvalSetup, SetupArgs, TaskArg, VisionFiles, plan_period_steps, run_planner};
use crate::figures::Stats;
use crate::planners::{PlannerKind, PlannerTuning, ViaRule, detour_via};

/// Where each expert solve starts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum LabelStart {
    /// Random weights, as in data generation (the reference).
    Random,
    /// The network's prediction for the state.
    Network,
}

/// One episode's labelled samples.
struct Labelled {
    inputs: Vec<f64>,
    targets: Vec<f64>,
    skipped: usize,
}

#[allow(clippy::too_many_arguments)]
fn label_episode(
    setup: &EvalSetup,
    spec: &trajectory_qp::qp::QpSpec,
    net: &mut QpNet,
    solver: &mut BilevelSolver,
    episode: &Episode,
    outcome: &EpisodeOutcome,
    start: LabelStart,
    label_every: usize,
    via_rule: ViaRule,
) -> anyhow::Result<Labelled> {
    let robot = &setup.robot;
    let nq = spec.joints;
    let goal = episode.goal;
    let mut task = TaskLoss::for_goal(&goal, robot, setup.surfaces)?;
    let mut rng = StdRng::seed_from_u64(episode.seed ^ 0x5bd1_e995);
    // With the roll-outs rule, the via point the online expert would choose from the
    // episode's start; with the detour rule, chosen again at every labelled state below.
    let start_state = RobotState {
        q: episode.start_q,
        ..Default::default()
    };
    let mut via = match episode.via {
        Some(_) if via_rule == ViaRule::Rollouts => crate::planners::expert_via(
            solver,
            robot,
            &mut task,
            &goal,
            &setup.surfaces,
            &start_state,
            episode.seed,
        )
        .context("the expert's choice of via point")?,
        _ => None,
    };
    let iw = net.meta.input_width;
    let mut input = vec![0.0; iw];
    let mut prediction = vec![0.0; net.meta.output_width];
    let mut out = Labelled {
        inputs: Vec::new(),
        targets: Vec::new(),
        skipped: 0,
    };
    let goal_position = goal.position;
    for (q, v) in outcome.visited.iter().step_by(label_every) {
        if via_rule == ViaRule::Detour {
            via = detour_via(robot, &goal, &setup.surfaces, q);
        }
        task.aim(robot, &mut via, goal_position, q, solver.config.via_reached);
        goal.write_input(q, v, &mut input);
        let result = match start {
            LabelStart::Random => solver.solve_step(robot, &mut task, q, v, &mut rng),
            LabelStart::Network => {
                net.predict(&input, &mut prediction);
                solver.solve_step_from(robot, &mut task, q, v, prediction.clone())
            }
        };
        task.reach.goal = goal_position;
        let result = result.context("the expert's solve")?;
        // As the planner checks plans (`planner::obstacle::knot_enters`): a label from
        // inside the sphere that leads out of it is kept.
        let enters = task.barrier.as_mut().is_some_and(|b| {
            let start = b.clearance(robot, q);
            (1..=spec.steps).any(|t| {
                let k = spec.q(t, 0);
                knot_enters(start, b.clearance(robot, &result.x[k..k + nq]))
            })
        });
        if enters || task.surfaces.plan_goes_below(robot, spec, &result.x) {
            out.skipped += 1;
            continue;
        }
        out.inputs.extend_from_slice(&input);
        out.targets.extend_from_slice(&result.w);
        out.targets.extend_from_slice(&result.x_nom);
    }
    Ok(out)
}

/// Roll a network out in the MuJoCo closed loop, label the states it visits with the
/// bi-level expert, and write them (added to `--merge`'s samples) as a data set.
#[derive(Debug, clap::Args)]
pub struct DaggerArgs {
    #[arg(long, value_enum, default_value = "reach")]
    task: TaskArg,
    /// The network to roll out (default: models/qpnet-<task>.safetensors).
    #[arg(long)]
    model: Option<PathBuf>,
    #[arg(long, default_value_t = 500)]
    episodes: usize,
    #[arg(long, default_value_t = 101)]
    seed: u64,
    #[arg(long, value_enum, default_value = "training")]
    region: GoalRegion,
    /// Plans per second in the rollouts (must divide 1000): the planner's rate, so that
    /// the network visits the states it meets in `vocam eval` and the stack.
    #[arg(long, default_value_t = 50.0)]
    rate_hz: f64,
    /// Label every n-th planner step of a rollout (1: every one). At 50 Hz, 10 labels as
    /// many states as rollouts at 5 Hz did, spread over the states the planner meets.
    #[arg(long, default_value_t = 10)]
    label_every: usize,
    /// One push per episode while the arm holds at the goal (as `vocam eval --pushes`), so
    /// that the set has the states a pushed arm recovers from.
    #[arg(long)]
    pushes: bool,
    #[arg(long, default_value_t = 6.0)]
    seconds: f64,
    #[arg(long, value_enum, default_value = "random")]
    label_from: LabelStart,
    /// How the obstacle labels choose their via point (as `vocam eval --via-rule`).
    #[arg(long, value_enum, default_value = "rollouts")]
    via_rule: ViaRule,
    /// A data set to add the new samples to (same task and QP).
    #[arg(long)]
    merge: Option<PathBuf>,
    /// Roll out this vision network instead (reaching, on the plant's camera through
    /// `--encoder`): the visited states are labelled for the true goal into a
    /// motion-capture set, whose vision set `vocam datagen vision` then makes.
    #[arg(long)]
    vision_model: Option<PathBuf>,
    /// The vision rollouts' encoder.
    #[arg(long, default_value = perception::config::DEFAULT_ENCODER)]
    encoder: PathBuf,
    /// The vision rollouts' perception settings (visibility threshold, memory).
    #[arg(long, default_value = "assets/perception.toml")]
    perception_config: PathBuf,
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    files: SetupArgs,
}

impl DaggerArgs {
    pub fn run(self) -> anyhow::Result<()> {
        anyhow::ensure!(self.episodes > 0, "--episodes must be > 0");
        anyhow::ensure!(self.label_every > 0, "--label-every must be > 0");
        realtime::cli::warn_if_debug_build();
        let task = self.task.kind();
        let setup = self.files.load()?;
        let model = self.model.clone().unwrap_or_else(|| task.default_model());
        let base = match &self.merge {
            Some(path) => {
                let set = Dataset::load(path)?;
                let base = set.meta.spec();
                let same_qp = base.joints == setup.spec.joints
                    && base.steps == setup.spec.steps
                    && base.dt == setup.spec.dt
                    && base.a_max == setup.spec.a_max
                    && knot_limits_within(
                        setup.spec.knot_limits.as_ref(),
                        base.knot_limits.as_ref(),
                    );
                anyhow::ensure!(
                    set.meta.embedding.is_none(),
                    "--merge {}: a vision data set (embeddings for goals); aggregate into the motion-capture set, then make its vision set (`vocam datagen vision`)",
                    path.display()
                );
                anyhow::ensure!(
                    set.meta.task == task.name() && same_qp,
                    "--merge {}: a {} data set on another QP (dimensions, acceleration bounds, or knot limits not containing the planner's); the rollouts are {} on the planner's QP",
                    path.display(),
                    set.meta.task,
                    task.name()
                );
                Some(set)
            }
            None => None,
        };
        let settings = EpisodeSettings {
            seconds: self.seconds,
            plan_period_steps: plan_period_steps(self.rate_hz)?,
            record_states: true,
            ..EpisodeSettings::default()
        };
        let episodes = draw_episodes(
            task,
            self.region,
            self.episodes,
            self.seed,
            crate::episodes::EpisodeExtras {
                pushes: self.pushes,
                moving: false,
                moving_cube: false,
            },
            &setup.robot,
            &setup.surfaces,
        );
        // Labels are made on the QP of the set they join (the planner's may be narrower: a
        // model trained on the wider one plans inside the planner's), so a set has one QP.
        let label_spec = base
            .as_ref()
            .map_or_else(|| setup.spec.clone(), |b| b.meta.spec());
        let bar = ProgressBar::new(2 * episodes.len() as u64);
        bar.set_style(
            ProgressStyle::with_template(
                "dagger {msg} [{bar:30}] {human_pos}/{human_len} {per_sec} ETA {eta}",
            )
            .expect("constant template")
            .progress_chars("=> "),
        );
        bar.set_message("rollouts");
        let vision = match &self.vision_model {
            Some(vision_model) => {
                anyhow::ensure!(
                    task == TaskKind::Reach,
                    "--vision-model: the vision planner is a reaching network: --task reach"
                );
                let files = VisionFiles {
                    model: vision_model.clone(),
                    encoder: self.encoder.clone(),
                    perception_config: self.perception_config.clone(),
                };
                Some((vision_model, files.load_sensor()?))
            }
            None => None,
        };
        let (kind, rolled_out) = match &vision {
            Some((vision_model, _)) => (PlannerKind::Vision, *vision_model),
            None => (PlannerKind::Network, &model),
        };
        let outcomes = run_planner(
            &setup,
            kind,
            rolled_out,
            task,
            PlannerTuning::default(),
            &episodes,
            &settings,
            vision
                .as_ref()
                .map(|(_, sensor)| sensor.input(setup.planner.vision)),
            &bar,
        )?;
        let finals: Vec<f64> = outcomes.iter().map(|o| o.final_distance).collect();
        let rollout = Stats::of(&finals);
        bar.set_message("labels");
        let start = self.label_from;
        let labelled: anyhow::Result<Vec<Labelled>> = episodes
            .par_iter()
            .zip(&outcomes)
            .map_init(
                || -> anyhow::Result<(QpNet, BilevelSolver)> {
                    Ok((
                        QpNet::load(&model, &setup.spec, task.name())?,
                        BilevelSolver::new(
                            &setup.robot,
                            label_spec.clone(),
                            setup.surfaces,
                            BilevelConfig {
                                safety: setup.planner.safety,
                                ..Default::default()
                            },
                        )?,
                    ))
                },
                |state, (episode, outcome)| {
                    let (net, solver) = state.as_mut().map_err(|e| anyhow::anyhow!("{e:#}"))?;
                    let l = label_episode(
                        &setup,
                        &label_spec,
                        net,
                        solver,
                        episode,
                        outcome,
                        start,
                        self.label_every,
                        self.via_rule,
                    )
                    .with_context(|| format!("labelling episode {}", episode.index))?;
                    bar.inc(1);
                    Ok(l)
                },
            )
            .collect();
        bar.finish_and_clear();
        let labelled = labelled?;
        let skipped: usize = labelled.iter().map(|l| l.skipped).sum();
        let (mut inputs, mut targets) = (Vec::new(), Vec::new());
        for l in labelled {
            inputs.extend(l.inputs);
            targets.extend(l.targets);
        }
        let iw = task.input_width(setup.spec.joints);
        let added = inputs.len() / iw;
        let generation = serde_json::json!({
            "dagger": {
                "model": rolled_out,
                "vision_encoder": vision.as_ref().map(|_| &self.encoder),
                "episodes": self.episodes,
                "seed": self.seed,
                "region": self.region,
                "rate_hz": self.rate_hz,
                "label_every": self.label_every,
                "pushes": self.pushes,
                "seconds": self.seconds,
                "label_from": self.label_from,
                "via_rule": self.via_rule,
                "states_visited": added + skipped,
                "labels_added": added,
                "labels_skipped": skipped,
                "rollout_final_error_mean_m": rollout.mean,
            },
            "merged_into": base.as_ref().map(|b| serde_json::json!({
                "file": self.merge,
                "samples": b.meta.samples,
                "generation": b.meta.generation,
            })),
        });
        let spec = &label_spec;
        let mut set = base.unwrap_or_else(|| Dataset {
            meta: DatasetMeta::new(task.name(), spec, self.seed),
            inputs: Vec::new(),
            targets: Vec::new(),
        });
        set.inputs.extend(inputs);
        set.targets.extend(targets);
        set.meta.samples += added;
        set.meta.generation = generation;
        set.save(&self.out)
            .with_context(|| format!("writing {}", self.out.display()))?;
        println!(
            "dagger: {} rollouts of {} ({} task, {} region, {} Hz): final error mean {:.2} cm, p50 {:.2}, p95 {:.2}, {:.1}% within 5 cm",
            outcomes.len(),
            rolled_out.display(),
            task.name(),
            self.region.name(),
            self.rate_hz,
            100.0 * rollout.mean,
            100.0 * rollout.p50,
            100.0 * rollout.p95,
            100.0 * finals.iter().filter(|d| **d <= 0.05).count() as f64
                / finals.len().max(1) as f64
        );
        println!(
            "dagger: {added} states labelled by the expert ({skipped} skipped: the expert's plan failed the planner's checks); {} has {} samples",
            self.out.display(),
            set.meta.samples
        );
        Ok(())
    }
}
