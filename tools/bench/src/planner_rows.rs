//! `vocam bench planner --offline`: the planner's step (`MpcStep::plan`: QPNet, the QP,
//! the plan and its checks) with the hard Cartesian rows against the same step without
//! them, on the same states, in one thread, alternating state by state so that both see
//! the same machine. The states are those a closed-loop evaluation visited at every
//! planner step (the committed network, with the rows, on MuJoCo: `vocam eval`'s
//! `run_planner`), so they include the arm near the table, the floor, the obstacle and the
//! base, where the rows bind. Reported: compute time over every plan, and over the plans
//! whose coupled QP was solved (the costly case), for both steps on those same states.

use std::path::Path;

use evaluation::closed_loop::EpisodeSettings;
use evaluation::episodes::draw_episodes;
use evaluation::eval::{EvalSetup, run_planner};
use evaluation::planners::{PlannerKind, PlannerTuning};
use indicatif::ProgressBar;
use learning::datagen::GoalRegion;
use planner::goal::{Goal, TaskKind};
use realtime::{Percentiles, histogram, percentiles};
use serde::Serialize;
use shm_schema::messages::{Plan, RobotState};

/// One task's comparison.
#[derive(Debug, Clone, Serialize)]
pub struct RowsBenchRow {
    pub task: &'static str,
    pub region: &'static str,
    pub states: usize,
    /// States whose plan (with the rows) solved the coupled QP.
    pub coupled_states: usize,
    pub with_rows: Percentiles,
    pub without_rows: Percentiles,
    pub with_rows_coupled: Percentiles,
    pub without_rows_on_coupled: Percentiles,
    /// Plans refused (by either step) on these states, with and without the rows.
    pub refused_with: usize,
    pub refused_without: usize,
}

/// Runs `episodes` closed-loop episodes per task (seed `seed`), then times both steps on
/// every state they visited.
pub fn bench_rows(repo: &Path, episodes: usize, seed: u64) -> anyhow::Result<Vec<RowsBenchRow>> {
    let load = || {
        EvalSetup::load(
            &repo.join("assets/iiwa14.urdf"),
            &repo.join("assets/planner.toml"),
            &repo.join("assets/controller.toml"),
            &repo.join("assets/scene.toml"),
        )
    };
    let (setup, mut without) = (load()?, load()?);
    without.planner.safety.enabled = false;
    let settings = EpisodeSettings {
        record_states: true,
        plan_period_steps: 20,
        ..EpisodeSettings::default()
    };
    let mut rows = Vec::new();
    for (task, region) in [
        (TaskKind::Reach, GoalRegion::Wide),
        (TaskKind::Obstacle, GoalRegion::Training),
    ] {
        let model = repo.join(task.default_model());
        let drawn = draw_episodes(
            task,
            region,
            episodes,
            seed,
            evaluation::episodes::EpisodeExtras::default(),
            &setup.robot,
            &setup.surfaces,
        );
        let bar = ProgressBar::hidden();
        let outcomes = run_planner(
            &setup,
            PlannerKind::Network,
            &model,
            task,
            PlannerTuning::default(),
            &drawn,
            &settings,
            None,
            &bar,
        )?;
        let mut a = setup.mpc_step(&model, task)?;
        let mut b = without.mpc_step(&model, task)?;
        let (mut all_a, mut all_b, mut coupled_a, mut coupled_b) =
            (histogram(), histogram(), histogram(), histogram());
        let (mut states, mut coupled, mut refused_a, mut refused_b) = (0, 0, 0, 0);
        let mut plan = Plan::from_accelerations(0, &RobotState::default(), 0.05, &[], 0);
        for (episode, outcome) in drawn.iter().zip(&outcomes) {
            let goal: Goal = episode.goal;
            for (q, v) in &outcome.visited {
                let state = RobotState {
                    q: *q,
                    v: *v,
                    ..RobotState::default()
                };
                let time = |step: &mut planner::mpc::MpcStep, plan: &mut Plan| {
                    let started = realtime::clock::monotonic_ns();
                    let ok = step
                        .plan(&state, &goal, plan, &mut realtime::clock::monotonic_ns)
                        .is_ok();
                    (realtime::clock::monotonic_ns() - started, ok)
                };
                let (ns_a, ok_a) = time(&mut a, &mut plan);
                let bound = a.last_solve().coupled;
                let (ns_b, ok_b) = time(&mut b, &mut plan);
                states += 1;
                refused_a += usize::from(!ok_a);
                refused_b += usize::from(!ok_b);
                all_a.record(ns_a.max(1)).ok();
                all_b.record(ns_b.max(1)).ok();
                if bound {
                    coupled += 1;
                    coupled_a.record(ns_a.max(1)).ok();
                    coupled_b.record(ns_b.max(1)).ok();
                }
            }
        }
        rows.push(RowsBenchRow {
            task: task.name(),
            region: match region {
                GoalRegion::Wide => "beyond the training region",
                _ => "training region",
            },
            states,
            coupled_states: coupled,
            with_rows: percentiles(&all_a),
            without_rows: percentiles(&all_b),
            with_rows_coupled: percentiles(&coupled_a),
            without_rows_on_coupled: percentiles(&coupled_b),
            refused_with: refused_a,
            refused_without: refused_b,
        });
    }
    Ok(rows)
}

fn us(p: &Percentiles) -> String {
    format!(
        "{:.0} / {:.0} / {:.0} / {:.0}",
        p.p50 as f64 / 1e3,
        p.p99 as f64 / 1e3,
        p.p99_9 as f64 / 1e3,
        p.max as f64 / 1e3
    )
}

pub fn to_markdown(rows: &[RowsBenchRow]) -> String {
    let mut out = String::from(
        "| task | states | with the rows: every plan p50 / p99 / p99.9 / max (us) | without | states whose coupled QP was solved | with the rows there | without, on the same states | refused with / without |\n|---|---:|---:|---:|---:|---:|---:|---:|\n",
    );
    for r in rows {
        out.push_str(&format!(
            "| {} ({}) | {} | {} | {} | {} | {} | {} | {} / {} |\n",
            r.task,
            r.region,
            r.states,
            us(&r.with_rows),
            us(&r.without_rows),
            r.coupled_states,
            us(&r.with_rows_coupled),
            us(&r.without_rows_on_coupled),
            r.refused_with,
            r.refused_without
        ));
    }
    out
}
