//! `vocam eval-offline`: how well a trained QPNet plans, with no processes. For N random
//! goals of the model's task (drawn as in data generation, from random start states), the
//! QPNet + QP is rolled out in MPC fashion on the QP's own double-integrator dynamics (each
//! plan's last knot is the next state, 20 plans), and the bi-level optimiser solves the
//! same tasks from the same states (with the via point for obstacles, as in data
//! generation). Reported for both: the final flange error (mean, std, max), the share
//! within 5 cm, the rotation error (pose), the obstacle clearance (obstacle), the goals
//! with a plan the planner would refuse for going below the table's or floor's margin, and
//! the time per MPC step (one thread). The QP is the planner's (its joint limits) and the
//! goals lie above the surfaces, as in data generation.

use std::path::Path;

use crate::bilevel::{BilevelConfig, BilevelSolver, TaskLoss};
use anyhow::Context;
use hdrhistogram::Histogram;
use indicatif::{ProgressBar, ProgressStyle};
use planner::goal::TaskKind;
use planner::qpnet::QpNet;
use planner::safety::{SafeQp, SafetySettings};
use planner::surfaces::SupportSurfaces;
use rand::SeedableRng;
use rand::rngs::StdRng;
use realtime::{Percentiles, percentiles};
use robot_model::Model;
use serde::Serialize;
use trajectory_qp::qp::QpSpec;

use crate::datagen::{random_start, sample_goal};

/// Mean, standard deviation and maximum of a sample.
#[derive(Debug, Clone, Copy, Serialize, PartialEq)]
pub struct Spread {
    pub mean: f64,
    pub std: f64,
    pub max: f64,
}

impl Spread {
    pub fn of(values: &[f64]) -> Self {
        let n = values.len().max(1) as f64;
        let mean = values.iter().sum::<f64>() / n;
        let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
        Self {
            mean,
            std: var.sqrt(),
            max: values.iter().copied().fold(0.0, f64::max),
        }
    }
}

/// One planner's results over all goals.
#[derive(Debug, Clone, Serialize)]
pub struct PlannerResult {
    pub name: &'static str,
    /// Final flange position error per goal (m).
    pub final_errors: Vec<f64>,
    pub final_error: Spread,
    /// Share of goals ended within 5 cm (and 0.2 rad for a pose).
    pub success_rate: f64,
    /// Final rotation error (rad; pose task only).
    pub final_rotation: Option<Spread>,
    /// Smallest obstacle clearance per goal over every knot (m; obstacle task only).
    pub min_clearance: Option<Spread>,
    /// Goals whose plans put a watched frame inside the obstacle.
    pub collisions: usize,
    /// Goals with a plan that took a watched frame below the surfaces' margin.
    pub below_surface: usize,
    /// Time per MPC step (ns).
    pub step_time_ns: Percentiles,
}

#[derive(Debug, Clone, Serialize)]
pub struct EvalReport {
    pub task: &'static str,
    pub goals: usize,
    pub seed: u64,
    pub mpc_steps: usize,
    pub qpnet: PlannerResult,
    pub bilevel: PlannerResult,
}

/// Timings of offline rollouts, up to 100 s.
fn histogram() -> Histogram<u64> {
    realtime::histogram_up_to(100_000_000_000)
}

/// What one rollout records.
struct Outcome {
    error: f64,
    rotation: f64,
    clearance: f64,
    below_surface: bool,
}

/// Collects outcomes and step times into a [`PlannerResult`].
struct Tally {
    name: &'static str,
    outcomes: Vec<Outcome>,
    times: Histogram<u64>,
}

impl Tally {
    fn new(name: &'static str) -> Self {
        Self {
            name,
            outcomes: Vec::new(),
            times: histogram(),
        }
    }

    fn finish(self, kind: TaskKind, bilevel: &BilevelConfig) -> PlannerResult {
        let errors: Vec<f64> = self.outcomes.iter().map(|o| o.error).collect();
        let rotations: Vec<f64> = self.outcomes.iter().map(|o| o.rotation).collect();
        let clearances: Vec<f64> = self.outcomes.iter().map(|o| o.clearance).collect();
        let successes = self
            .outcomes
            .iter()
            .filter(|o| o.error <= bilevel.accept_distance && o.rotation <= bilevel.accept_rotation)
            .count();
        PlannerResult {
            name: self.name,
            final_error: Spread::of(&errors),
            final_errors: errors,
            success_rate: successes as f64 / self.outcomes.len().max(1) as f64,
            final_rotation: (kind == TaskKind::Pose).then(|| Spread::of(&rotations)),
            min_clearance: (kind == TaskKind::Obstacle).then(|| {
                let mut s = Spread::of(&clearances);
                // For clearance the worst case is the smallest.
                s.max = clearances.iter().copied().fold(f64::INFINITY, f64::min);
                s
            }),
            collisions: clearances.iter().filter(|c| **c <= 0.0).count(),
            below_surface: self.outcomes.iter().filter(|o| o.below_surface).count(),
            step_time_ns: percentiles(&self.times),
        }
    }
}

pub fn eval_offline(
    model: &Model,
    spec: &QpSpec,
    surfaces: SupportSurfaces,
    safety: SafetySettings,
    net: &mut QpNet,
    goals: usize,
    seed: u64,
) -> anyhow::Result<EvalReport> {
    let kind = net.task();
    let config = BilevelConfig {
        safety,
        ..Default::default()
    };
    let mut qp = SafeQp::new(model, spec.clone(), surfaces, safety)?;
    let mut solver = BilevelSolver::new(model, spec.clone(), surfaces, config.clone())?;
    let nq = spec.joints;
    let (qi, vi) = (spec.q(spec.steps, 0), spec.v(spec.steps, 0));
    let mut input = vec![0.0; net.meta.input_width];
    let mut output = vec![0.0; net.meta.output_width];
    let (mut qpnet, mut bilevel) = (Tally::new("QPNet + QP"), Tally::new("bi-level (online)"));
    let bar = ProgressBar::new(goals as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "eval [{bar:30}] {human_pos}/{human_len} goals {per_sec} ETA {eta}",
        )
        .expect("constant template")
        .progress_chars("=> "),
    );
    let mut rng = StdRng::seed_from_u64(seed);
    for _ in 0..goals {
        let (q0, v0) = random_start(model, &mut rng);
        let (goal, via) = sample_goal(kind, model, &surfaces, &q0, &mut rng);
        let mut task = TaskLoss::for_goal(&goal, model, surfaces)?;

        // QPNet + QP in MPC fashion.
        let (mut q, mut v) = (q0.clone(), v0.clone());
        let mut clearance = f64::INFINITY;
        let mut below_surface = false;
        for _ in 0..config.mpc_steps {
            let started = std::time::Instant::now();
            goal.write_input(&q, &v, &mut input);
            net.predict(&input, &mut output);
            let (w, x_nom) = output.split_at(spec.vars());
            let solution = qp
                .solve(model, &q, &v, w, x_nom, task.obstacles())
                .context("the QP on the network's cost")?;
            qpnet.times.record(started.elapsed().as_nanos() as u64).ok();
            if let Some(barrier) = &mut task.barrier {
                for t in 0..=spec.steps {
                    let k = spec.q(t, 0);
                    clearance = clearance.min(barrier.clearance(model, &solution.x[k..k + nq]));
                }
            }
            below_surface |= task.surfaces.plan_goes_below(model, spec, &solution.x);
            q.copy_from_slice(&solution.x[qi..qi + nq]);
            v.copy_from_slice(&solution.x[vi..vi + nq]);
        }
        let (error, rotation) = task.reach.errors(model, &q);
        qpnet.outcomes.push(Outcome {
            error,
            rotation,
            clearance,
            below_surface,
        });

        // The bi-level optimiser on the same task.
        task.via_point = via;
        let result = solver.run_task(model, &mut task, &q0, &v0, &mut rng)?;
        for (_, _, step) in &result.steps {
            bilevel.times.record(step.solve_ns.max(1)).ok();
        }
        bilevel.outcomes.push(Outcome {
            error: result.final_distance,
            rotation: result.final_rotation,
            clearance: result.min_clearance,
            below_surface: result.below_surface,
        });
        bar.inc(1);
    }
    bar.finish_and_clear();
    Ok(EvalReport {
        task: kind.name(),
        goals,
        seed,
        mpc_steps: config.mpc_steps,
        qpnet: qpnet.finish(kind, &config),
        bilevel: bilevel.finish(kind, &config),
    })
}

impl EvalReport {
    pub fn to_markdown(&self) -> String {
        let us = |ns: u64| ns as f64 / 1000.0;
        let mut out = String::from(
            "| planner | final error mean (m) | std | max | within 5 cm | step p50 (us) | step p99 (us) | step max (us) |\n|---|---:|---:|---:|---:|---:|---:|---:|\n",
        );
        for r in [&self.qpnet, &self.bilevel] {
            out.push_str(&format!(
                "| {} | {:.4} | {:.4} | {:.4} | {:.1}% | {:.1} | {:.1} | {:.1} |\n",
                r.name,
                r.final_error.mean,
                r.final_error.std,
                r.final_error.max,
                100.0 * r.success_rate,
                us(r.step_time_ns.p50),
                us(r.step_time_ns.p99),
                us(r.step_time_ns.max),
            ));
        }
        for r in [&self.qpnet, &self.bilevel] {
            if let Some(s) = r.final_rotation {
                out.push_str(&format!(
                    "\n{}: final rotation error {:.3} rad mean, {:.3} std, {:.3} max",
                    r.name, s.mean, s.std, s.max
                ));
            }
            out.push_str(&format!(
                "\n{}: {} of {} goals had a plan below the table's or floor's margin (the planner refuses those)",
                r.name, r.below_surface, self.goals
            ));
            if let Some(s) = r.min_clearance {
                out.push_str(&format!(
                    "\n{}: smallest obstacle clearance {:.3} m mean, {:.3} worst; {} of {} goals entered the obstacle",
                    r.name, s.mean, s.max, r.collisions, self.goals
                ));
            }
        }
        let ratio =
            self.bilevel.step_time_ns.p50 as f64 / self.qpnet.step_time_ns.p50.max(1) as f64;
        out.push_str(&format!(
            "\n\nPer MPC step the bi-level solve takes {ratio:.0}x the QPNet + QP time (p50).\n"
        ));
        out
    }

    /// The final errors of both planners as cumulative distributions (SVG).
    pub fn plot(&self, path: &Path) -> anyhow::Result<()> {
        use plotters::style::{BLUE, RED};
        let worst = self
            .qpnet
            .final_error
            .max
            .max(self.bilevel.final_error.max)
            .max(0.05);
        report::svg::plot_error_distributions(
            path,
            &format!(
                "Final flange error, {} task, {} goals",
                self.task, self.goals
            ),
            "goals",
            &[
                (self.qpnet.name, self.qpnet.final_errors.as_slice(), BLUE),
                (self.bilevel.name, self.bilevel.final_errors.as_slice(), RED),
            ],
            100.0 * worst,
        )
    }
}

/// Roll a trained QPNet + QP out in MPC fashion on the QP's dynamics for random goals,
/// beside the bi-level optimiser on the same goals (no processes).
#[derive(Debug, clap::Args)]
pub struct EvalOfflineArgs {
    #[arg(long, default_value = "models/qpnet-reach.safetensors")]
    model: std::path::PathBuf,
    #[arg(long, default_value_t = 200)]
    goals: usize,
    #[arg(long, default_value_t = 7)]
    seed: u64,
    #[arg(long, default_value = "assets/iiwa14.urdf")]
    urdf: std::path::PathBuf,
    /// The planner's settings (the QP's joint limits, the scene and its surface margin).
    #[arg(long, default_value = "assets/planner.toml")]
    planner_config: std::path::PathBuf,
    /// Also write the figures as JSON here.
    #[arg(long)]
    json: Option<std::path::PathBuf>,
    /// Also plot the final errors' distributions (SVG) here.
    #[arg(long)]
    plot: Option<std::path::PathBuf>,
}

impl EvalOfflineArgs {
    pub fn run(self) -> anyhow::Result<()> {
        let (goals, seed) = (self.goals, self.seed);
        anyhow::ensure!(goals > 0, "--goals must be > 0");
        realtime::cli::warn_if_debug_build();
        let model = Model::from_urdf_file(&self.urdf)?;
        let planner = planner::config::PlannerConfig::from_file(&self.planner_config)?;
        let spec = planner.qp_spec(&model)?;
        let surfaces = planner.support_surfaces()?;
        let mut net = QpNet::load_any_task(&self.model, &spec)?;
        let report = eval_offline(
            &model,
            &spec,
            surfaces,
            planner.safety,
            &mut net,
            goals,
            seed,
        )?;
        println!(
            "eval-offline: {} ({} task), {goals} goals, seed {seed}, {} MPC steps each, one thread\n",
            self.model.display(),
            report.task,
            report.mpc_steps
        );
        println!("{}", report.to_markdown());
        realtime::cli::write_json_to(self.json.as_deref(), &report)?;
        if let Some(path) = self.plot {
            report.plot(&path)?;
        }
        Ok(())
    }
}
