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
                "{} recovered, peak {} cm",
                pct(p.recovered),
                cm(p.peak_deviation.max)
            )
        },
    );
    format!(
        "| {name} | {} | {} | {} | {} ± {} | {} | {} | {} | {} / {} | {} / {} |\n",
        r.label,
        pct(r.within_reached),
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

fn network<'a>(reports: &'a [(&str, EvalReport)], name: &str) -> Option<&'a PlannerFigures> {
    reports
        .iter()
        .find(|(n, _)| *n == name)?
        .1
        .planners
        .iter()
        .find(|p| p.planner == PlannerKind::Network)
}

/// The targets for the network, each with the measured figure.
fn targets(reports: &[(&str, EvalReport)]) -> String {
    let mut out = String::from("| target | measured (QPNet + QP) | |\n|---|---|---|\n");
    let mut row = |target: &str, measured: String, reached: bool| {
        out.push_str(&format!("| {target} | {measured} | {} |\n", mark(reached)));
    };
    if let Some(r) = network(reports, "reach") {
        row(
            "reaching: mean final error under 2 cm (paper: 8 cm)",
            format!("{} cm", cm(r.final_error.mean)),
            r.final_error.mean < 0.02,
        );
        row(
            "reaching: 100% within 5 cm",
            pct(r.within_reached),
            r.within_reached >= 1.0,
        );
        row(
            "reaching: hold error under 1 cm (p95 over the episodes that came within 2 cm)",
            format!(
                "{} cm ({} episodes)",
                cm(r.hold_error.p95),
                r.hold_error.count
            ),
            r.hold_error.count > 0 && r.hold_error.p95 < 0.01,
        );
    }
    if let Some(r) = network(reports, "reach-wide") {
        row(
            "reaching beyond the training region: 100% within 5 cm",
            format!(
                "{}, mean {} cm",
                pct(r.within_reached),
                cm(r.final_error.mean)
            ),
            r.within_reached >= 1.0,
        );
    }
    if let Some(r) = network(reports, "pose") {
        let rot = r.final_rotation.unwrap_or_default();
        row(
            "6D pose: under 2 cm and 0.05 rad (means)",
            format!("{} cm, {:.3} rad", cm(r.final_error.mean), rot.mean),
            r.final_error.mean < 0.02 && rot.mean < 0.05,
        );
    }
    if let Some(r) = network(reports, "obstacle") {
        let contacts = r.safety.contact_steps[contact::OBSTACLE];
        row(
            "obstacle: 0 contacts with the obstacle",
            format!(
                "{contacts} contact steps, {} episodes entered the sphere",
                r.entered_obstacle
            ),
            contacts == 0,
        );
        row(
            "obstacle: at least 95% within 5 cm",
            pct(r.within_reached),
            r.within_reached >= 0.95,
        );
    }
    for name in ["reach-pushes", "pose-pushes"] {
        if let Some(r) = network(reports, name)
            && let Some(p) = &r.push
        {
            row(
                &format!("{name}: 100% recovered with 0 limit violations"),
                format!(
                    "{} recovered, {} joint-limit steps, {} velocity-limit steps",
                    pct(p.recovered),
                    r.safety.joint_limit_steps,
                    r.safety.velocity_limit_steps
                ),
                p.recovered >= 1.0
                    && r.safety.joint_limit_steps == 0
                    && r.safety.velocity_limit_steps == 0,
            );
        }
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
         | evaluation | planner | within 5 cm | within 2 cm | final error mean ± std (cm) | hold error p95 (cm) | task figure | push recovery | joint-limit / contact steps | compute p50 / p99 (us) |\n\
         |---|---|---:|---:|---:|---:|---|---|---:|---:|\n"
    );
    for (name, report) in reports {
        for r in &report.planners {
            text.push_str(&summary_row(name, r));
        }
    }
    text.push_str(&format!(
        "| reach | paper (published; simulation, 1000 targets incl. outside the training region) | 100% | - | {} ± {} | - | - | every push recovered | - | under 2 ms |\n\n",
        cm(PAPER_REACH_MEAN_M),
        cm(PAPER_REACH_STD_M)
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
