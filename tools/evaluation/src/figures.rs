//! The figures of one planner over an evaluation's episodes, and the tables they make.

use planner::goal::TaskKind;
use planner::plausibility::IMPLAUSIBLE_REASONS;
use planner::safety::{SOLVE_COUNTS, solve_count};
use realtime::{Percentiles, percentiles};
use serde::Serialize;
use shm_schema::messages::contact;

use crate::closed_loop::{EpisodeOutcome, EpisodeSettings, ViolationSteps};
use crate::planners::PlannerKind;

/// Distribution of a sample.
#[derive(Debug, Clone, Copy, Serialize, PartialEq, Default)]
pub struct Stats {
    pub count: usize,
    pub mean: f64,
    pub std: f64,
    pub p50: f64,
    pub p95: f64,
    pub min: f64,
    pub max: f64,
}

impl Stats {
    pub fn of(values: &[f64]) -> Self {
        if values.is_empty() {
            return Self::default();
        }
        let mut sorted = values.to_vec();
        sorted.sort_by(f64::total_cmp);
        let n = sorted.len() as f64;
        let mean = sorted.iter().sum::<f64>() / n;
        let var = sorted.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
        Self {
            count: sorted.len(),
            mean,
            std: var.sqrt(),
            p50: nearest_rank(&sorted, 0.5),
            p95: nearest_rank(&sorted, 0.95),
            min: sorted[0],
            max: sorted[sorted.len() - 1],
        }
    }
}

/// The `p` quantile (0..=1) by nearest rank of times some of which never came (None:
/// later than any time); None when the rank falls on a never, or `times` is empty.
pub fn rank_with_never(times: &[Option<f64>], p: f64) -> Option<f64> {
    let mut sorted: Vec<f64> = times.iter().map(|t| t.unwrap_or(f64::INFINITY)).collect();
    if sorted.is_empty() {
        return None;
    }
    sorted.sort_by(f64::total_cmp);
    Some(nearest_rank(&sorted, p)).filter(|t| t.is_finite())
}

/// The `p` quantile (0..=1) of `sorted` (ascending, not empty) by nearest rank.
pub fn nearest_rank(sorted: &[f64], p: f64) -> f64 {
    sorted[((p * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len()) - 1]
}

/// Push recovery over the pushed episodes.
#[derive(Debug, Clone, Serialize)]
pub struct PushFigures {
    pub episodes: usize,
    /// Episodes within the reach threshold when the push began: only these test recovery
    /// (an arm not yet at its goal has nothing to recover).
    pub reached_before: usize,
    /// Share of `reached_before` episodes back within the reach threshold within the
    /// recovery time, for good (0 when none was at the goal).
    pub recovered: f64,
    pub peak_deviation: Stats,
    pub time_to_recover_s: Stats,
}

/// What the plant counted over all episodes.
#[derive(Debug, Clone, Serialize)]
pub struct SafetyFigures {
    /// Steps with a contact, by kind ([`contact::NAMES`]).
    pub contact_steps: [u64; contact::KINDS],
    /// Episodes with any contact.
    pub episodes_with_contact: usize,
    pub joint_limit_steps: u64,
    pub velocity_limit_steps: u64,
    /// Largest joint acceleration over one step in any episode (rad/s^2).
    pub max_acceleration: f64,
}

/// One planner's figures.
#[derive(Debug, Clone, Serialize)]
pub struct PlannerFigures {
    pub planner: PlannerKind,
    pub label: &'static str,
    pub episodes: usize,
    /// Share of episodes ending within 5 cm / 2 cm (and for a pose, the share ending within
    /// 2 cm and 0.05 rad).
    pub within_reached: f64,
    pub within_precise: f64,
    /// Episodes whose goal some posture holds with every margin kept (`reachable`), and
    /// the share of those ending within 5 cm.
    pub reachable_episodes: usize,
    pub within_reached_of_reachable: f64,
    pub pose_within: Option<f64>,
    pub final_error: Stats,
    pub final_rotation: Option<Stats>,
    /// Over the episodes that came within 5 cm / 2 cm (s).
    pub time_to_reach_s: Stats,
    pub time_to_precise_s: Stats,
    /// Time to 5 cm at the median and the 95th percentile over every episode, those that
    /// never came within 5 cm counted as never (None) (s).
    pub time_to_reach_all_s: (Option<f64>, Option<f64>),
    /// Largest distance over the episode's last `hold_window_s`, over every episode (m),
    /// and over the episodes whose goal some posture holds (`reachable`).
    pub hold_error: Stats,
    pub hold_error_reachable: Stats,
    /// Obstacle task: the smallest clearance per episode (m), the episodes in which a
    /// watched frame entered the sphere, and MuJoCo's contact steps with it.
    pub min_clearance: Option<Stats>,
    pub entered_obstacle: usize,
    pub safety: SafetyFigures,
    /// The same steps split by when they happened: while a push acted, while the tracked
    /// plan had relaxed Cartesian rows, and otherwise (`closed_loop::ViolationSteps`).
    pub during_push: ViolationSteps,
    pub while_relaxed: ViolationSteps,
    pub otherwise: ViolationSteps,
    /// The plans' QPs by what their Cartesian rows did (`planner::safety::SOLVE_COUNTS`).
    pub solves: [u64; SOLVE_COUNTS.len()],
    pub plans: u64,
    pub refusals: Vec<(&'static str, u64)>,
    /// Camera planners: frames judged by the plausibility check, and those it refused by
    /// reason (`planner::plausibility::IMPLAUSIBLE_REASONS`).
    pub judged_frames: u64,
    pub implausible_frames: [u64; IMPLAUSIBLE_REASONS.len()],
    /// Share of controller steps in a hold (no plan to track).
    pub hold_share: f64,
    /// The controller's overspeed stops over all episodes.
    pub overspeed_stops: u64,
    /// Planner compute per step (ns; episodes ran two at a time on two cores).
    pub compute_ns: Percentiles,
    pub push: Option<PushFigures>,
    /// Final error per episode (m), for the plots.
    pub final_errors: Vec<f64>,
}

impl PlannerFigures {
    pub fn of(
        planner: PlannerKind,
        task: TaskKind,
        outcomes: &[EpisodeOutcome],
        settings: &EpisodeSettings,
    ) -> Self {
        let n = outcomes.len().max(1) as f64;
        let share = |f: &dyn Fn(&EpisodeOutcome) -> bool| {
            outcomes.iter().filter(|o| f(o)).count() as f64 / n
        };
        let collect = |f: &dyn Fn(&EpisodeOutcome) -> Option<f64>| -> Vec<f64> {
            outcomes.iter().filter_map(f).collect()
        };
        let final_errors = collect(&|o| Some(o.final_distance));
        let mut times = realtime::histogram_up_to(100_000_000_000);
        let mut refusals: Vec<(&'static str, u64)> = Vec::new();
        let mut judged_frames = 0;
        let mut implausible_frames = [0; IMPLAUSIBLE_REASONS.len()];
        let mut contact_steps = [0; contact::KINDS];
        let mut safety = SafetyFigures {
            contact_steps,
            episodes_with_contact: 0,
            joint_limit_steps: 0,
            velocity_limit_steps: 0,
            max_acceleration: 0.0,
        };
        let mut hold_steps = 0;
        let mut overspeed_stops = 0;
        let mut plans = 0;
        let mut parts = [ViolationSteps::default(); 3];
        let mut solves = [0; SOLVE_COUNTS.len()];
        for o in outcomes {
            for (part, own) in
                parts
                    .iter_mut()
                    .zip([&o.during_push, &o.while_relaxed, &o.otherwise])
            {
                part.merge(own);
            }
            for (total, n) in solves.iter_mut().zip(o.solves) {
                *total += n;
            }
            for ns in &o.compute_ns {
                times.record((*ns).max(1)).ok();
            }
            judged_frames += o.judged_frames;
            for (total, n) in implausible_frames.iter_mut().zip(o.implausible_frames) {
                *total += n;
            }
            for (why, count) in &o.refusals {
                match refusals.iter_mut().find(|(r, _)| r == why) {
                    Some((_, c)) => *c += count,
                    None => refusals.push((why, *count)),
                }
            }
            for (k, c) in o.safety.contact_steps.iter().enumerate() {
                contact_steps[k] += c;
            }
            safety.episodes_with_contact += usize::from(o.safety.contact_steps_total() > 0);
            safety.joint_limit_steps += o.safety.joint_limit_steps;
            safety.velocity_limit_steps += o.safety.velocity_limit_steps;
            safety.max_acceleration = o
                .safety
                .max_acceleration
                .iter()
                .copied()
                .fold(safety.max_acceleration, f64::max);
            hold_steps += o.hold_steps;
            overspeed_stops += o.overspeed_stops;
            plans += o.plans;
        }
        safety.contact_steps = contact_steps;
        let steps = (settings.seconds * 1000.0).round() * n;
        let pushed: Vec<_> = outcomes.iter().filter_map(|o| o.push).collect();
        let at_goal: Vec<_> = pushed.iter().filter(|p| p.reached_before).collect();
        let push = (!pushed.is_empty()).then(|| PushFigures {
            episodes: pushed.len(),
            reached_before: at_goal.len(),
            recovered: at_goal
                .iter()
                .filter(|p| p.recovered_after_s.is_some())
                .count() as f64
                / at_goal.len().max(1) as f64,
            peak_deviation: Stats::of(
                &at_goal.iter().map(|p| p.peak_deviation).collect::<Vec<_>>(),
            ),
            time_to_recover_s: Stats::of(
                &at_goal
                    .iter()
                    .filter_map(|p| p.recovered_after_s)
                    .collect::<Vec<_>>(),
            ),
        });
        let arrivals: Vec<Option<f64>> = outcomes.iter().map(|o| o.reached_at_s).collect();
        let clearances = collect(&|o| Some(o.min_clearance));
        Self {
            planner,
            label: planner.label(),
            episodes: outcomes.len(),
            within_reached: share(&|o| o.final_distance <= settings.reached_m),
            reachable_episodes: outcomes.iter().filter(|o| o.reachable).count(),
            within_reached_of_reachable: outcomes
                .iter()
                .filter(|o| o.reachable && o.final_distance <= settings.reached_m)
                .count() as f64
                / outcomes.iter().filter(|o| o.reachable).count().max(1) as f64,
            within_precise: share(&|o| o.final_distance <= settings.precise_m),
            pose_within: (task == TaskKind::Pose).then(|| {
                share(&|o| o.final_distance <= POSE_TARGET_M && o.final_rotation <= POSE_TARGET_RAD)
            }),
            final_error: Stats::of(&final_errors),
            final_rotation: (task == TaskKind::Pose)
                .then(|| Stats::of(&collect(&|o| Some(o.final_rotation)))),
            time_to_reach_s: Stats::of(&collect(&|o| o.reached_at_s)),
            time_to_precise_s: Stats::of(&collect(&|o| o.precise_at_s)),
            time_to_reach_all_s: (
                rank_with_never(&arrivals, 0.5),
                rank_with_never(&arrivals, 0.95),
            ),
            hold_error: Stats::of(&collect(&|o| Some(o.hold_error))),
            hold_error_reachable: Stats::of(&collect(&|o| o.reachable.then_some(o.hold_error))),
            min_clearance: (task == TaskKind::Obstacle).then(|| Stats::of(&clearances)),
            entered_obstacle: clearances.iter().filter(|c| **c <= 0.0).count(),
            safety,
            during_push: parts[0],
            while_relaxed: parts[1],
            otherwise: parts[2],
            solves,
            plans,
            refusals,
            hold_share: hold_steps as f64 / steps.max(1.0),
            judged_frames,
            implausible_frames,
            overspeed_stops,
            compute_ns: percentiles(&times),
            push,
            final_errors,
        }
    }
}

/// The pose target: within 2 cm and 0.05 rad.
pub const POSE_TARGET_M: f64 = 0.02;
pub const POSE_TARGET_RAD: f64 = 0.05;

/// The paper's published figures (reaching in simulation, 1000 targets over the whole
/// workspace including outside the training region): all reached, 8 cm mean, 3 cm std.
pub const PAPER_REACH_MEAN_M: f64 = 0.08;
pub const PAPER_REACH_STD_M: f64 = 0.03;

fn cm(m: f64) -> String {
    format!("{:.2}", 100.0 * m)
}

fn pct(share: f64) -> String {
    format!("{:.1}%", 100.0 * share)
}

/// A time (s), or "never" for a percentile that fell on episodes that never arrived.
pub fn seconds_or_never(t: Option<f64>) -> String {
    t.map_or_else(|| String::from("never"), |t| format!("{t:.2}"))
}

fn us(ns: u64) -> String {
    format!("{:.0}", ns as f64 / 1000.0)
}

/// The main table: one row per planner (and the paper's row for reaching).
pub fn main_table(task: TaskKind, rows: &[PlannerFigures]) -> String {
    let mut out = String::from(
        "| planner | episodes | within 5 cm | within 2 cm | reachable goals: within 5 cm (of) | final error mean (cm) | std | p50 | p95 | max | time to 5 cm p50 / p95 (s) | hold error p50 / p95 / max (cm) | compute p50 / p99 (us) |\n\
         |---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n",
    );
    for r in rows {
        let e = &r.final_error;
        out.push_str(&format!(
            "| {} | {} | {} | {} | {} ({}) | {} | {} | {} | {} | {} | {} / {} | {} / {} / {} | {} / {} |\n",
            r.label,
            r.episodes,
            pct(r.within_reached),
            pct(r.within_precise),
            pct(r.within_reached_of_reachable),
            r.reachable_episodes,
            cm(e.mean),
            cm(e.std),
            cm(e.p50),
            cm(e.p95),
            cm(e.max),
            seconds_or_never(r.time_to_reach_all_s.0),
            seconds_or_never(r.time_to_reach_all_s.1),
            cm(r.hold_error.p50),
            cm(r.hold_error.p95),
            cm(r.hold_error.max),
            us(r.compute_ns.p50),
            us(r.compute_ns.p99),
        ));
    }
    if task == TaskKind::Reach {
        out.push_str(&format!(
            "| paper (published; simulation, 1000 targets) | 1000 | 100% | - | - | {} | {} | - | - | - | - | - | under 2 ms |\n",
            cm(PAPER_REACH_MEAN_M),
            cm(PAPER_REACH_STD_M)
        ));
    }
    out
}

/// The task's own figures, the safety counters and the pushes.
pub fn detail_table(task: TaskKind, rows: &[PlannerFigures]) -> String {
    let mut out = String::new();
    if task == TaskKind::Pose {
        out.push_str(
            "| planner | within 2 cm and 0.05 rad | final rotation mean (rad) | p50 | p95 | max |\n|---|---:|---:|---:|---:|---:|\n",
        );
        for r in rows {
            let s = r.final_rotation.unwrap_or_default();
            out.push_str(&format!(
                "| {} | {} | {:.3} | {:.3} | {:.3} | {:.3} |\n",
                r.label,
                pct(r.pose_within.unwrap_or(0.0)),
                s.mean,
                s.p50,
                s.p95,
                s.max
            ));
        }
        out.push('\n');
    }
    if task == TaskKind::Obstacle {
        out.push_str(
            "| planner | smallest clearance: worst (cm) | p50 (cm) | episodes entering the sphere | obstacle contact steps (MuJoCo) |\n|---|---:|---:|---:|---:|\n",
        );
        for r in rows {
            let s = r.min_clearance.unwrap_or_default();
            out.push_str(&format!(
                "| {} | {} | {} | {} | {} |\n",
                r.label,
                cm(s.min),
                cm(s.p50),
                r.entered_obstacle,
                r.safety.contact_steps[contact::OBSTACLE]
            ));
        }
        out.push('\n');
    }
    out.push_str(
        "| planner | contact steps table / floor / obstacle / self | episodes with contact | joint-limit steps | velocity-limit steps | largest acceleration (rad/s^2) | plans | refused | steps in hold | overspeed stops |\n|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n",
    );
    for r in rows {
        let c = r.safety.contact_steps;
        let refused: u64 = r.refusals.iter().map(|(_, n)| n).sum();
        out.push_str(&format!(
            "| {} | {} / {} / {} / {} | {} | {} | {} | {:.1} | {} | {} | {} | {} |\n",
            r.label,
            c[0],
            c[1],
            c[2],
            c[3],
            r.safety.episodes_with_contact,
            r.safety.joint_limit_steps,
            r.safety.velocity_limit_steps,
            r.safety.max_acceleration,
            r.plans,
            refused,
            pct(r.hold_share),
            r.overspeed_stops,
        ));
    }
    out.push_str(
        "\n| planner | apart from pushes and relaxed rows: contact steps table / floor / obstacle / self | joint-limit steps | velocity-limit steps | largest acceleration (rad/s^2) | while rows were relaxed: contact / joint-limit / velocity-limit steps | while pushed: contact / joint-limit / velocity-limit steps | plans with Cartesian rows | with relaxed rows | coupled solves | braking fallbacks (QP / clearance) |\n|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n",
    );
    for r in rows {
        let (o, x, p) = (&r.otherwise, &r.while_relaxed, &r.during_push);
        let c = o.contact_steps;
        out.push_str(&format!(
            "| {} | {} / {} / {} / {} | {} | {} | {:.1} | {} / {} / {} | {} / {} / {} | {} | {} | {} | {} / {} |\n",
            r.label,
            c[0],
            c[1],
            c[2],
            c[3],
            o.joint_limit_steps,
            o.velocity_limit_steps,
            o.max_acceleration,
            x.contacts(),
            x.joint_limit_steps,
            x.velocity_limit_steps,
            p.contacts(),
            p.joint_limit_steps,
            p.velocity_limit_steps,
            r.solves[solve_count::WITH_ROWS],
            r.solves[solve_count::RELAXED],
            r.solves[solve_count::COUPLED],
            r.solves[solve_count::QP_FALLBACK],
            r.solves[solve_count::CLEARANCE_FALLBACK],
        ));
    }
    for r in rows {
        if !r.refusals.is_empty() {
            let reasons: Vec<String> = r
                .refusals
                .iter()
                .map(|(why, n)| format!("{why}: {n}"))
                .collect();
            out.push_str(&format!("\n{} refused: {}", r.label, reasons.join(", ")));
        }
    }
    for r in rows.iter().filter(|r| r.judged_frames > 0) {
        let refused: Vec<String> = IMPLAUSIBLE_REASONS
            .iter()
            .zip(r.implausible_frames)
            .map(|(why, n)| format!("{why}: {n}"))
            .collect();
        out.push_str(&format!(
            "\n{} goal plausibility: {} of {} judged frames refused, the last accepted goal held ({})",
            r.label,
            r.implausible_frames.iter().sum::<u64>(),
            r.judged_frames,
            refused.join(", ")
        ));
    }
    if rows.iter().any(|r| r.push.is_some()) {
        out.push_str(
            "\n\n| planner | pushed episodes | at the goal when pushed | of these recovered (within 5 cm within 2 s of the push's end, for good) | their peak deviation p50 / max (cm) | time to recover p50 / max (s) |\n|---|---:|---:|---:|---:|---:|\n",
        );
        for r in rows {
            if let Some(p) = &r.push {
                out.push_str(&format!(
                    "| {} | {} | {} | {} | {} / {} | {:.2} / {:.2} |\n",
                    r.label,
                    p.episodes,
                    p.reached_before,
                    pct(p.recovered),
                    cm(p.peak_deviation.p50),
                    cm(p.peak_deviation.max),
                    p.time_to_recover_s.p50,
                    p.time_to_recover_s.max,
                ));
            }
        }
    }
    out.push('\n');
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::judge::PushOutcome;

    /// An outcome ending `final_cm` away, first within 5 cm at `reached_s`, with a hold
    /// error of `hold_cm` and a push, if any.
    fn outcome(
        final_cm: f64,
        reached_s: Option<f64>,
        hold_cm: f64,
        push: Option<PushOutcome>,
    ) -> EpisodeOutcome {
        let mut o = EpisodeOutcome::new(0, [0.5, 0.0, 0.4]);
        o.final_distance = final_cm / 100.0;
        o.reached_at_s = reached_s;
        o.hold_error = hold_cm / 100.0;
        o.push = push;
        o
    }

    #[test]
    fn shares_hold_errors_and_arrival_times_count_every_episode() {
        let mut outcomes = [
            outcome(0.5, Some(1.0), 0.6, None),
            outcome(4.9, Some(1.5), 5.0, None),
            outcome(5.1, Some(2.0), 9.0, None),
            outcome(30.0, None, 31.0, None),
        ];
        // No posture holds the last goal.
        outcomes[3].reachable = false;
        let f = PlannerFigures::of(
            PlannerKind::Network,
            TaskKind::Reach,
            &outcomes,
            &EpisodeSettings::default(),
        );
        assert_eq!(f.within_reached, 0.5, "5.1 cm is not within 5 cm");
        assert_eq!(f.within_precise, 0.25);
        // The hold error of every episode, the one that never arrived included.
        assert_eq!(f.hold_error.count, 4);
        assert!((f.hold_error.max - 0.31).abs() < 1e-12);
        assert!((f.hold_error.p50 - 0.05).abs() < 1e-12);
        // Time to 5 cm: the median is an arrival, the 95th percentile falls on "never".
        assert_eq!(f.time_to_reach_all_s, (Some(1.5), None));
        assert_eq!(seconds_or_never(f.time_to_reach_all_s.1), "never");
        assert_eq!(f.time_to_reach_s.count, 3);
        // Over the goals some posture holds: 2 of 3 within 5 cm, the worst hold 9 cm.
        assert_eq!(f.reachable_episodes, 3);
        assert!((f.within_reached_of_reachable - 2.0 / 3.0).abs() < 1e-12);
        assert_eq!(f.hold_error_reachable.count, 3);
        assert!((f.hold_error_reachable.max - 0.09).abs() < 1e-12);
    }

    #[test]
    fn push_recovery_counts_the_episodes_at_the_goal_when_pushed() {
        let push = |reached_before, recovered_after_s| {
            Some(PushOutcome {
                reached_before,
                peak_deviation: 0.1,
                recovered_after_s,
            })
        };
        let outcomes = [
            outcome(1.0, Some(1.0), 1.0, push(true, Some(0.4))),
            outcome(1.0, Some(1.0), 1.0, push(true, None)),
            // Not at the goal when pushed: not a recovery test, whatever happened after.
            outcome(20.0, None, 20.0, push(false, None)),
            outcome(1.0, Some(3.8), 1.0, push(false, Some(0.1))),
        ];
        let f = PlannerFigures::of(
            PlannerKind::Network,
            TaskKind::Reach,
            &outcomes,
            &EpisodeSettings::default(),
        );
        let p = f.push.expect("pushed episodes");
        assert_eq!((p.episodes, p.reached_before), (4, 2));
        assert_eq!(p.recovered, 0.5);
        assert_eq!(p.time_to_recover_s.count, 1);
        assert_eq!(p.time_to_recover_s.max, 0.4);
        // None at the goal: nothing recovered, not a division by zero.
        let f = PlannerFigures::of(
            PlannerKind::Network,
            TaskKind::Reach,
            &outcomes[2..3],
            &EpisodeSettings::default(),
        );
        assert_eq!(f.push.unwrap().recovered, 0.0);
    }

    #[test]
    fn stats_take_nearest_rank_percentiles() {
        let values: Vec<f64> = (1..=100).map(f64::from).collect();
        let s = Stats::of(&values);
        assert_eq!(
            (s.p50, s.p95, s.min, s.max, s.count),
            (50.0, 95.0, 1.0, 100.0, 100)
        );
        assert!((s.mean - 50.5).abs() < 1e-12);
        assert_eq!(Stats::of(&[]), Stats::default());
    }
}
