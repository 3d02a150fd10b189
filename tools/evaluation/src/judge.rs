//! How an episode is judged from the flange's distance to its goal at every plant step:
//! when it first came within the reach and precision thresholds of the goal it has now,
//! how far it strayed over the episode's last `hold_window_s` (every episode has one, so a
//! planner that arrives late or never cannot leave its worst episodes out), and how it
//! recovered from a push it was holding at the goal for.
//!
//! A pure function of the distances (no plant, no planner), so that the figures are tested
//! on hand-made traces; `closed_loop::run_episode` feeds it.

use serde::Serialize;

use crate::closed_loop::EpisodeSettings;

/// What happened to a push.
#[derive(Debug, Clone, Copy, Serialize, PartialEq)]
pub struct PushOutcome {
    /// Within `reached_m` of the goal when the push began: only such a push tests recovery.
    pub reached_before: bool,
    /// Largest distance from the goal from the push's start to the episode's end (m).
    pub peak_deviation: f64,
    /// Time from the push's end until the flange was back within `reached_m` for good
    /// (s; None: not within `recover_s`, or not back by the episode's end).
    pub recovered_after_s: Option<f64>,
}

/// What the judge concluded about one episode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Judgement {
    /// Distance at the last step (m).
    pub final_distance: f64,
    /// First time within `reached_m` / `precise_m` of the last goal, from when that goal
    /// was set (s).
    pub reached_at_s: Option<f64>,
    pub precise_at_s: Option<f64>,
    /// Largest distance over the last `hold_window_s` of the episode (m).
    pub hold_error: f64,
    pub push: Option<PushOutcome>,
}

/// Judges an episode step by step ([`EpisodeJudge::observe`] at steps 0, 1, ..., `steps`).
#[derive(Debug, Clone)]
pub struct EpisodeJudge {
    reached_m: f64,
    precise_m: f64,
    dt: f64,
    steps: u64,
    hold_from: u64,
    recover_steps: u64,
    /// The push's first and last-plus-one steps.
    push_window: Option<(u64, u64)>,
    goal_set_at: u64,
    reached_at: Option<u64>,
    precise_at: Option<u64>,
    hold_error: f64,
    final_distance: f64,
    push: Option<PushOutcome>,
    /// The last step the flange was outside `reached_m` after the push began.
    last_outside_after_push: Option<u64>,
}

impl EpisodeJudge {
    /// An episode of `settings.seconds` at 1 kHz; `push_window`: the steps a push starts
    /// and ends at.
    pub fn new(settings: &EpisodeSettings, push_window: Option<(u64, u64)>) -> Self {
        let dt = 1e-3;
        let steps = (settings.seconds / dt).round() as u64;
        Self {
            reached_m: settings.reached_m,
            precise_m: settings.precise_m,
            dt,
            steps,
            hold_from: steps.saturating_sub((settings.hold_window_s / dt).round() as u64),
            recover_steps: (settings.recover_s / dt).round() as u64,
            push_window,
            goal_set_at: 0,
            reached_at: None,
            precise_at: None,
            hold_error: 0.0,
            final_distance: f64::NAN,
            push: push_window.map(|_| PushOutcome {
                reached_before: false,
                peak_deviation: 0.0,
                recovered_after_s: None,
            }),
            last_outside_after_push: None,
        }
    }

    /// The goal changed at step `k` (a moving goal): arrival is timed from here.
    pub fn goal_changed(&mut self, k: u64) {
        self.goal_set_at = k;
        self.reached_at = None;
        self.precise_at = None;
    }

    /// The flange's distance to the goal at step `k`.
    pub fn observe(&mut self, k: u64, distance: f64) {
        if distance <= self.reached_m && self.reached_at.is_none() {
            self.reached_at = Some(k);
        }
        if distance <= self.precise_m && self.precise_at.is_none() {
            self.precise_at = Some(k);
        }
        if k >= self.hold_from {
            self.hold_error = self.hold_error.max(distance);
        }
        if let (Some(p), Some((start, _))) = (&mut self.push, self.push_window) {
            if k == start {
                p.reached_before = distance <= self.reached_m;
            }
            if k >= start {
                p.peak_deviation = p.peak_deviation.max(distance);
                if distance > self.reached_m {
                    self.last_outside_after_push = Some(k);
                }
            }
        }
        if k == self.steps {
            self.final_distance = distance;
        }
    }

    /// The judgement, after the last step.
    pub fn finish(mut self) -> Judgement {
        let since_goal = |k: u64| (k - self.goal_set_at) as f64 * self.dt;
        if let (Some(p), Some((_, end))) = (&mut self.push, self.push_window) {
            let back_at = self
                .last_outside_after_push
                .map_or(end, |k| (k + 1).max(end));
            // Back for good before the episode's end, and soon enough.
            let for_good = self.last_outside_after_push.is_none_or(|k| k < self.steps);
            p.recovered_after_s = (for_good && back_at - end <= self.recover_steps)
                .then_some((back_at - end) as f64 * self.dt);
        }
        Judgement {
            final_distance: self.final_distance,
            reached_at_s: self.reached_at.map(since_goal),
            precise_at_s: self.precise_at.map(since_goal),
            hold_error: self.hold_error,
            push: self.push,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn settings() -> EpisodeSettings {
        EpisodeSettings {
            seconds: 1.0,
            hold_window_s: 0.2,
            recover_s: 0.1,
            ..EpisodeSettings::default()
        }
    }

    /// Judges a trace of distances, one per step (the episode's `steps + 1` of them).
    fn judge(trace: &[f64], push: Option<(u64, u64)>, goal_change: Option<u64>) -> Judgement {
        let mut judge = EpisodeJudge::new(&settings(), push);
        assert_eq!(trace.len() as u64, judge.steps + 1);
        for (k, d) in trace.iter().enumerate() {
            if goal_change == Some(k as u64) {
                judge.goal_changed(k as u64);
            }
            judge.observe(k as u64, *d);
        }
        judge.finish()
    }

    /// Within a step of `expected` (s): a threshold crossed exactly may round either way.
    fn assert_near(time: Option<f64>, expected: f64) {
        let t = time.expect("an arrival");
        assert!(
            (t - expected).abs() <= 1.5e-3,
            "{t} s, expected {expected} s"
        );
    }

    /// Distance falling linearly from `from` to `to` over steps 0..`over`, then `to`.
    fn approach(from: f64, to: f64, over: usize) -> Vec<f64> {
        (0..=1000)
            .map(|k| {
                let s = (k as f64 / over as f64).min(1.0);
                from + (to - from) * s
            })
            .collect()
    }

    #[test]
    fn arrival_times_and_the_final_distance_come_from_the_thresholds() {
        // 0.30 m to 0.0 over 600 steps: 5 cm at step 500, 2 cm at step 560.
        let j = judge(&approach(0.30, 0.0, 600), None, None);
        assert_near(j.reached_at_s, 0.5);
        assert_near(j.precise_at_s, 0.56);
        assert_eq!(j.final_distance, 0.0);
        assert_eq!(j.hold_error, 0.0);
        // Never within 5 cm: no arrival, and the hold error is the distance it stayed at.
        let j = judge(&approach(0.30, 0.08, 600), None, None);
        assert_eq!((j.reached_at_s, j.precise_at_s), (None, None));
        assert!((j.hold_error - 0.08).abs() < 1e-12);
    }

    #[test]
    fn the_hold_error_is_the_worst_distance_of_the_last_window_of_every_episode() {
        let mut trace = approach(0.30, 0.001, 300);
        // An overshoot before the window does not count, one inside it does.
        trace[700] = 0.04;
        assert!((judge(&trace, None, None).hold_error - 0.001).abs() < 1e-12);
        trace[850] = 0.03;
        assert!((judge(&trace, None, None).hold_error - 0.03).abs() < 1e-12);
        // A late arrival (inside the window) shows as a large hold error, not as none.
        let late = approach(0.5, 0.0, 900);
        let j = judge(&late, None, None);
        assert!(j.hold_error > 0.05, "{}", j.hold_error);
    }

    #[test]
    fn a_push_is_recovered_when_the_flange_is_back_for_good_soon_enough() {
        // At the goal, pushed over steps 400..450, out to 10 cm, back within 5 cm at 500.
        let mut trace = vec![0.0; 1001];
        for (k, d) in trace.iter_mut().enumerate().take(500).skip(400) {
            *d = if k < 450 {
                0.002 * (k - 400) as f64
            } else {
                0.1
            };
        }
        let p = judge(&trace, Some((400, 450)), None).push.unwrap();
        assert!(p.reached_before);
        assert!((p.peak_deviation - 0.1).abs() < 1e-12);
        assert_eq!(p.recovered_after_s, Some(0.05));
        // Back at 500, out again at 700: not for good until then, 0.25 s after the end.
        trace[700] = 0.06;
        let p = judge(&trace, Some((400, 450)), None).push.unwrap();
        assert_eq!(
            p.recovered_after_s, None,
            "0.25 s is beyond recover_s (0.1 s)"
        );
        // Still out at the last step: never recovered.
        let mut out = vec![0.0; 1001];
        out[400..].fill(0.2);
        let p = judge(&out, Some((400, 450)), None).push.unwrap();
        assert_eq!(p.recovered_after_s, None);
        // Not at the goal when pushed: recorded, so the figures can leave it out.
        let far = approach(0.3, 0.0, 800);
        let p = judge(&far, Some((400, 450)), None).push.unwrap();
        assert!(!p.reached_before);
    }

    #[test]
    fn arrival_at_a_moved_goal_is_timed_from_the_move() {
        // At the first goal by 200, the goal jumps at 300 (20 cm away), reached again at 500.
        let mut trace = approach(0.1, 0.0, 200);
        for (k, d) in trace.iter_mut().enumerate().skip(300) {
            *d = (0.2 * (1.0 - (k - 300) as f64 / 250.0)).max(0.0);
        }
        let j = judge(&trace, None, Some(300));
        // 5 cm at step 300 + 187.5, 2 cm at 300 + 225.
        assert_near(j.reached_at_s, 0.188);
        assert_near(j.precise_at_s, 0.225);
        assert_eq!(j.final_distance, 0.0);
    }
}
