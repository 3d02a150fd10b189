//! The results file of `vocam eval --all` (RESULTS.md): the paper's table (task x figure)
//! for the network and the baselines, the targets marked reached or not from the
//! measured figures, and every evaluation's full tables with its plots.

use std::path::Path;

use planner::safety::solve_count;
use shm_schema::messages::contact;

use crate::closed_loop::ViolationSteps;
use crate::eval::EvalReport;
use crate::figures::{PAPER_REACH_MEAN_M, PAPER_REACH_STD_M, PlannerFigures};
use crate::planners::PlannerKind;

fn cm(m: f64) -> String {
    format!("{:.2}", 100.0 * m)
}

fn pct(share: f64) -> String {
    format!("{:.1}%", 100.0 * share)
}

fn mark(reached: bool) -> &'static str {
    if reached {
        "reached"
    } else {
        "**not reached**"
    }
}

fn summary_row(name: &str, r: &PlannerFigures) -> String {
    let task_figure = match (r.final_rotation, r.min_clearance) {
        (Some(rot), _) => format!(
            "rotation {:.3} rad mean, {} within 2 cm and 0.05 rad",
            rot.mean,
            pct(r.pose_within.unwrap_or(0.0))
        ),
        (_, Some(c)) => format!(
            "{} entered the sphere, {} obstacle contact steps, worst clearance {} cm",
            r.entered_obstacle,
            r.safety.contact_steps[contact::OBSTACLE],
            cm(c.min)
        ),
        _ => String::from("-"),
    };
    let push = r.push.as_ref().map_or_else(
        || String::from("-"),
        |p| {
            format!(
                "{} of {} recovered, peak {} cm",
                pct(p.recovered),
                p.reached_before,
                cm(p.peak_deviation.max)
            )
        },
    );
    format!(
        "| {name} | {} | {} | {} ({} of {}) | {} | {} ± {} | {} | {} | {} | {} / {} | {} / {} |\n",
        r.label,
        pct(r.within_reached),
        pct(r.within_reached_of_reachable),
        r.reachable_episodes,
        r.episodes,
        pct(r.within_precise),
        cm(r.final_error.mean),
        cm(r.final_error.std),
        cm(r.hold_error.p95),
        task_figure,
        push,
        r.safety.joint_limit_steps,
        r.safety.contact_steps.iter().sum::<u64>(),
        r.compute_ns.p50 / 1000,
        r.compute_ns.p99 / 1000,
    )
}

fn planner(report: &EvalReport, kind: PlannerKind) -> Option<(usize, &PlannerFigures)> {
    report
        .planners
        .iter()
        .enumerate()
        .find(|(_, p)| p.planner == kind)
}

/// A figure of the targets table: how it reads from a planner's figures, and whether
/// larger is better.
struct Figure {
    name: &'static str,
    read: fn(&PlannerFigures) -> Option<f64>,
    unit: Unit,
    network_target: f64,
    expert_target: Option<f64>,
    /// The task's main figure: the network must also be ahead of the fixed cost on it.
    main: bool,
}

/// What a figure counts.
#[derive(Clone, Copy, PartialEq)]
enum Unit {
    /// A share of episodes (0..1): shown in per cent, compared with the expert in points,
    /// judged at least its target.
    Share,
    /// A distance (m): shown in cm, judged at most its target.
    Distance,
    /// A count of steps, judged at most its target.
    Count,
}

impl Unit {
    fn show(self, v: f64) -> String {
        match self {
            Unit::Share => pct(v),
            Unit::Distance => format!("{} cm", cm(v)),
            Unit::Count => format!("{v:.0}"),
        }
    }

    fn meets(self, v: f64, target: f64) -> bool {
        match self {
            Unit::Share => v >= target - 1e-12,
            Unit::Distance | Unit::Count => v <= target + 1e-12,
        }
    }

    fn bound(self) -> &'static str {
        match self {
            Unit::Share => "at least",
            Unit::Distance | Unit::Count => "at most",
        }
    }
}

/// How far the network may be behind the expert on a share, on the same episodes.
pub const EXPERT_GAP_POINTS: f64 = 2.0;

/// Within 5 cm, over the episodes whose goal some posture holds with every margin kept
/// (`reachable`): a goal no posture can hold measures the goal sampler, not a planner.
fn within(r: &PlannerFigures) -> Option<f64> {
    Some(r.within_reached_of_reachable)
}
fn recovered(r: &PlannerFigures) -> Option<f64> {
    r.push.as_ref().map(|p| p.recovered)
}
fn pose_within(r: &PlannerFigures) -> Option<f64> {
    r.pose_within
}

/// The figures issue 29 sets targets for, per evaluation.
fn figures_of(name: &str) -> Vec<Figure> {
    let share = |name, read, network_target, expert_target, main| Figure {
        name,
        read,
        unit: Unit::Share,
        network_target,
        expert_target,
        main,
    };
    match name {
        "reach" => vec![
            share(
                "within 5 cm (reachable goals)",
                within,
                0.995,
                Some(0.99),
                true,
            ),
            Figure {
                name: "final error mean",
                read: |r| Some(r.final_error.mean),
                unit: Unit::Distance,
                network_target: 0.005,
                expert_target: None,
                main: false,
            },
            Figure {
                name: "hold error p95 (last 2 s of every episode, reachable goals)",
                read: |r| Some(r.hold_error_reachable.p95),
                unit: Unit::Distance,
                network_target: 0.01,
                expert_target: Some(0.01),
                main: false,
            },
        ],
        "reach-wide" => vec![share(
            "within 5 cm (reachable goals)",
            within,
            0.97,
            Some(0.99),
            true,
        )],
        "reach-pushes" => vec![share(
            "recovered (of the episodes at the goal when pushed)",
            recovered,
            0.90,
            Some(0.95),
            true,
        )],
        "reach-moving" => vec![share(
            "within 5 cm of the moved goal (reachable goals)",
            within,
            0.95,
            None,
            true,
        )],
        "pose" => vec![share(
            "within 2 cm and 0.05 rad",
            pose_within,
            0.95,
            None,
            true,
        )],
        "pose-pushes" => vec![share(
            "within 2 cm and 0.05 rad",
            pose_within,
            0.85,
            None,
            true,
        )],
        "obstacle" => vec![
            share(
                "within 5 cm (reachable goals)",
                within,
                0.95,
                Some(0.99),
                true,
            ),
            Figure {
                name: "obstacle contact steps",
                read: |r| Some(r.safety.contact_steps[contact::OBSTACLE] as f64),
                unit: Unit::Count,
                network_target: 0.0,
                expert_target: Some(0.0),
                main: false,
            },
        ],
        _ => Vec::new(),
    }
}

/// The targets: per evaluation and figure, the network (on all the episodes and
/// on the expert's), the expert and the fixed cost, each judged.
fn targets(reports: &[(&str, EvalReport)]) -> String {
    let mut out = format!(
        "Judged per episode over every episode of the report seed. The network's figure \
         must meet its target; on shares it must also be at most {EXPERT_GAP_POINTS} points \
         behind the expert on the same episodes (the expert runs the first episodes only: \
         the network's figure on those is beside it), and on each task's main figure \
         ahead of the fixed cost. The expert's own targets are judged on its episodes. \
         \"Reachable goals\": the episodes whose goal some posture inside the knot limits \
         holds (flange within 1 cm) with every link keeping the planner's margins from the \
         table, the floor, the base and the obstacle (`evaluation::reachable`); the main \
         tables give every figure over all episodes as well.\n\n\
         | evaluation | figure | network target | QPNet + QP | QPNet + QP on the expert's episodes | bi-level expert (target) | fixed QP cost | network: target / vs expert / vs fixed |\n\
         |---|---|---:|---:|---:|---:|---:|---|\n"
    );
    for (name, report) in reports {
        let Some((net_index, net)) = planner(report, PlannerKind::Network) else {
            continue;
        };
        let task = planner::goal::TaskKind::parse(report.task).expect("a task's own name");
        let expert = planner(report, PlannerKind::Expert).map(|(_, e)| e);
        let fixed = planner(report, PlannerKind::Fixed).map(|(_, f)| f);
        // The network on the expert's episodes (the first ones).
        let net_on_expert = expert.map(|e| {
            let outcomes = &report.outcomes[net_index];
            PlannerFigures::of(
                PlannerKind::Network,
                task,
                &outcomes[..e.episodes.min(outcomes.len())],
                &report.settings,
            )
        });
        for f in figures_of(name) {
            let Some(value) = (f.read)(net) else { continue };
            let u = f.unit;
            let on_expert = net_on_expert.as_ref().and_then(|n| (f.read)(n));
            let expert_value = expert.and_then(|e| (f.read)(e));
            let vs_expert = match (on_expert, expert_value) {
                (Some(n), Some(e)) if u == Unit::Share => {
                    mark(100.0 * (e - n) <= EXPERT_GAP_POINTS + 1e-9).to_string()
                }
                _ => String::from("-"),
            };
            let fixed_value = fixed.and_then(|x| (f.read)(x));
            let vs_fixed = match fixed_value {
                Some(x) if f.main => mark(match u {
                    Unit::Share => value > x,
                    Unit::Distance | Unit::Count => value < x,
                })
                .to_string(),
                _ => String::from("-"),
            };
            out.push_str(&format!(
                "| {name} | {} | {} {} | {} | {} | {} | {} | {} / {vs_expert} / {vs_fixed} |\n",
                f.name,
                u.bound(),
                u.show(f.network_target),
                u.show(value),
                on_expert.map_or_else(|| String::from("-"), |v| u.show(v)),
                match (expert_value, f.expert_target) {
                    (Some(v), Some(t)) => format!(
                        "{} ({} {}: {})",
                        u.show(v),
                        u.bound(),
                        u.show(t),
                        mark(u.meets(v, t))
                    ),
                    (Some(v), None) => u.show(v),
                    _ => String::from("-"),
                },
                fixed_value.map_or_else(|| String::from("-"), |v| u.show(v)),
                mark(u.meets(value, f.network_target)),
            ));
        }
        out.push_str(&format!(
            "| {name} | planner compute p99 | at most 1000 us | {} us | - | - | - | {} / - / - |\n",
            net.compute_ns.p99 / 1000,
            mark(net.compute_ns.p99 < 1_000_000)
        ));
    }
    out
}

/// The bound on the joint accelerations the plant may see apart from pushes (rad/s^2):
/// the plans' largest bound or the hold's hardest stop, whichever is larger; and where the
/// controller made overspeed stops (a joint too fast after a push), their deceleration.
#[derive(Debug, Clone, Copy)]
pub struct AccelerationBound {
    pub plans: f64,
    pub hold: f64,
    /// `hold.overspeed_deceleration`'s largest.
    pub overspeed: f64,
}

impl AccelerationBound {
    /// Without overspeed stops.
    pub fn value(&self) -> f64 {
        self.plans.max(self.hold)
    }

    /// For an evaluation whose controller made `overspeed_stops`.
    pub fn with_stops(&self, overspeed_stops: u64) -> f64 {
        if overspeed_stops > 0 {
            self.value().max(self.overspeed)
        } else {
            self.value()
        }
    }
}

/// The hard-safety targets (issue 28), every planner on every evaluation: what the plant
/// counted at 1 kHz apart from the push windows must be nothing, and what the table check
/// after the fact refused is shown.
fn safety_targets(reports: &[(&str, EvalReport)], bound: AccelerationBound) -> String {
    let mut out = format!(
        "Counted by the plant at every 1 kHz step. \"Apart from pushes\": while no push force \
         acts (with the rows relaxed or not, and while the plant applied a push as it \
         reports it). The acceleration bound is {:.1} rad/s^2, the largest of the plans' \
         bounds ({:.1}) and the hold's hardest stop (`hold.max_deceleration`, {:.1}); on \
         rows where the controller made overspeed stops (a joint faster than \
         `hold.overspeed_fraction` of its limit, or too fast for the room to its position \
         limit: after a push) it is their deceleration, {:.1} \
         (`hold.overspeed_deceleration`). Reached: 0 contact, 0 joint-limit and 0 \
         velocity-limit steps apart from pushes, and the largest acceleration there within \
         the row's bound.\n\n\
         | evaluation | planner | episodes | contact steps table / floor / obstacle / self | joint-limit steps | velocity-limit steps | largest acceleration (rad/s^2) / bound | of these while rows were relaxed: contact / limit steps | during pushes: contact / limit steps | overspeed stops | plans | refused by the table check | plans with relaxed rows | braking fallbacks | |\n\
         |---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|\n",
        bound.value(),
        bound.plans,
        bound.hold,
        bound.overspeed
    );
    let limit_steps = |v: &ViolationSteps| v.joint_limit_steps + v.velocity_limit_steps;
    for (name, report) in reports {
        for r in &report.planners {
            let mut apart = r.otherwise;
            apart.merge(&r.while_relaxed);
            let table_refusals: u64 = r
                .refusals
                .iter()
                .filter(|(why, _)| *why == planner::mpc::Refusal::PlanBelowSurface.describe())
                .map(|(_, n)| n)
                .sum();
            let row_bound = bound.with_stops(r.overspeed_stops);
            let reached = apart.contacts() == 0
                && apart.joint_limit_steps == 0
                && apart.velocity_limit_steps == 0
                && apart.max_acceleration <= row_bound;
            out.push_str(&format!(
                "| {name} | {} | {} | {} | {} | {} | {:.1} / {row_bound:.1} | {} / {} | {} / {} | {} | {} | {} | {} | {} | {} |\n",
                r.label,
                r.episodes,
                apart
                    .contact_steps
                    .iter()
                    .map(u64::to_string)
                    .collect::<Vec<_>>()
                    .join(" / "),
                apart.joint_limit_steps,
                apart.velocity_limit_steps,
                apart.max_acceleration,
                r.while_relaxed.contacts(),
                limit_steps(&r.while_relaxed),
                r.during_push.contacts(),
                limit_steps(&r.during_push),
                r.overspeed_stops,
                r.plans,
                table_refusals,
                r.solves[solve_count::RELAXED],
                r.solves[solve_count::QP_FALLBACK] + r.solves[solve_count::CLEARANCE_FALLBACK],
                mark(reached),
            ));
        }
    }
    out
}

/// Each planner's figures over the reach and reach-wide episodes together (the paper's
/// 1000 targets mix both regions).
fn pooled_reach(reports: &[(&str, EvalReport)]) -> Vec<PlannerFigures> {
    let find = |name: &str| reports.iter().find(|(n, _)| *n == name).map(|(_, r)| r);
    let (Some(training), Some(wide)) = (find("reach"), find("reach-wide")) else {
        return Vec::new();
    };
    training
        .planners
        .iter()
        .zip(&training.outcomes)
        .filter_map(|(p, outcomes)| {
            let (i, _) = planner(wide, p.planner)?;
            let both: Vec<_> = outcomes.iter().chain(&wide.outcomes[i]).cloned().collect();
            Some(PlannerFigures::of(
                p.planner,
                planner::goal::TaskKind::Reach,
                &both,
                &training.settings,
            ))
        })
        .collect()
}

/// RESULTS.md for `reports` (name, report), whose figures are in `figures_dir`.
pub fn results_markdown(
    command: &str,
    figures_dir: &Path,
    out: &Path,
    reports: &[(&str, EvalReport)],
    bound: AccelerationBound,
) -> String {
    let base = out.parent().unwrap_or(Path::new(""));
    let rel = figures_dir.strip_prefix(base).unwrap_or(figures_dir);
    let mut text = format!(
        "# Results: the MuJoCo closed loop\n\n\
         Generated by `{command}` (release build; the machine of BENCHMARKS.md). Every \
         episode runs the plant (MuJoCo, 1 kHz), the controller's control law at every step \
         and the planner at its rate, in lockstep in one thread, through the library code \
         the three processes run; the planners get the same episodes (start posture at \
         rest, goal, push). Compute times are per planner step with two episodes running \
         at once on the two cores.\n\n\
         ## The paper's table\n\n\
         | evaluation | planner | within 5 cm | reachable goals: within 5 cm | within 2 cm | final error mean ± std (cm) | hold error p95 (cm) | task figure | push recovery (at the goal when pushed) | joint-limit / contact steps | compute p50 / p99 (us) |\n\
         |---|---|---:|---:|---:|---:|---:|---|---|---:|---:|\n"
    );
    for (name, report) in reports {
        for r in &report.planners {
            text.push_str(&summary_row(name, r));
        }
    }
    for r in pooled_reach(reports) {
        text.push_str(&summary_row("reach + reach-wide, pooled", &r));
    }
    text.push_str(&format!(
        "| reach | paper (published; simulation, 1000 targets incl. outside the training region) | 100% | - | - | {} ± {} | - | - | every push recovered | - | under 2 ms |\n\n\
         The paper's 1000 reaching targets include goals outside its training region and it \
         does not say how many: the pooled rows put the training-region and the wide \
         episodes together in equal numbers, as one reading of its row. What each planner \
         is given: the network the measured state and the goal (with the sphere, on the \
         obstacle task); the expert the same and a bi-level optimisation of several ms per \
         plan, and on the obstacle task a via point {} cm outside the sphere that it aims at \
         until the flange passes it (data generation's help, which the network is not \
         given): data generation's over the sphere or one of eight square to the way, the \
         one whose roll-out on the QP's dynamics from the episode's start ends best (about \
         a second of compute at its first plan, counted in its compute figures); the \
         fixed cost a posture from inverse kinematics for the goal (it does not \
         know the sphere). All plan through the same QP, rows and checks.\n\n",
        cm(PAPER_REACH_MEAN_M),
        cm(PAPER_REACH_STD_M),
        cm(learning::datagen::FLANGE_CLEARANCE_M),
    ));
    text.push_str("## The targets\n\n");
    text.push_str(&targets(reports));
    text.push_str("\n## Hard safety: what the arm must never do\n\n");
    text.push_str(&safety_targets(reports, bound));
    for (name, report) in reports {
        let dir = rel.join(name);
        text.push_str(&format!(
            "\n## {name}\n\n{}\n![final errors]({}/errors.svg)\n![error against time]({}/error-time.svg)\n",
            report.to_markdown(),
            dir.display(),
            dir.display()
        ));
    }
    text
}
