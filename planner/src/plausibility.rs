//! The camera planners' goal plausibility check. A cube estimate from an image can be
//! wrong in ways the workspace checks let through or catch too late: placed below the
//! table's margin where the arm partly hides the cube, behind the arm, or a sudden jump
//! away from where the cube has been. Such an estimate is refused (counted by reason) and
//! the last accepted goal is held, so the arm goes on to where the cube was seen well
//! instead of stopping or lunging. A cube that really moved keeps giving the same new
//! estimate: implausible estimates that agree with each other for
//! [`PlausibilitySettings::persist_frames`] frames are accepted. The check judges each
//! frame once (not each plan), allocates nothing, and is the one both the planner process
//! and `vocam eval` run.

use serde::Deserialize;

realtime::name_table! {
    /// Why an estimate was refused, one counter each (indices of
    /// [`GoalPlausibility::judge`]'s refusals).
    pub const IMPLAUSIBLE_REASONS = [
        pub BELOW_SURFACE => "estimate below the table or floor margin",
        pub BEHIND_ARM => "estimate behind the arm",
        pub JUMPED => "estimate jumped from the last accepted goal",
    ];
}
/// Why there is no goal while every estimate so far was refused.
pub const NO_PLAUSIBLE_GOAL: &str = "no plausible goal yet (every estimate so far refused)";

/// `[vision]` in the planner's settings.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct PlausibilitySettings {
    /// Judge the estimates at all (off: every estimate the workspace checks pass is planned
    /// to, as before).
    pub enabled: bool,
    /// An estimate whose x (the base's forward axis, towards the workspace) is below this
    /// (m) is behind the arm.
    pub min_forward_m: f64,
    /// An estimate farther than this (m) from the last accepted goal has jumped; also how
    /// closely a run of implausible estimates must agree to persist.
    pub max_jump_m: f64,
    /// Implausible estimates that agree for this many frames in a row are accepted.
    pub persist_frames: u32,
}

impl Default for PlausibilitySettings {
    fn default() -> Self {
        Self {
            enabled: true,
            min_forward_m: -0.05,
            // The cube moves at most ~0.3 m/s in the moving-target scenarios: 1 cm per
            // frame at 30 Hz. 15 cm is several times an encoder's error on a hidden cube.
            max_jump_m: 0.15,
            // 0.2 s at the camera's 30 Hz.
            persist_frames: 6,
        }
    }
}

impl PlausibilitySettings {
    /// The field that is out of range (as the planner's settings name it), its value and
    /// why.
    pub fn check(&self) -> Result<(), (&'static str, f64, &'static str)> {
        if !self.min_forward_m.is_finite() {
            return Err(("vision.min_forward_m", self.min_forward_m, "must be finite"));
        }
        if !(self.max_jump_m.is_finite() && self.max_jump_m > 0.0) {
            return Err((
                "vision.max_jump_m",
                self.max_jump_m,
                "must be finite and > 0",
            ));
        }
        if self.persist_frames == 0 {
            return Err((
                "vision.persist_frames",
                0.0,
                "must be >= 1 (1: a refused estimate is accepted on the next frame that agrees)",
            ));
        }
        Ok(())
    }
}

/// What [`GoalPlausibility::judge`] made of one frame's estimate.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// The estimate is the goal now.
    Accepted,
    /// Refused for [`IMPLAUSIBLE_REASONS`]`[reason]`: the last accepted goal (if any) holds.
    Refused(usize),
}

/// The check's state over one run (an episode, a planner process).
#[derive(Debug, Clone)]
pub struct GoalPlausibility {
    settings: PlausibilitySettings,
    accepted: Option<[f64; 3]>,
    /// The first estimate of the current run of implausible ones, and the run's length.
    run_start: Option<[f64; 3]>,
    run_frames: u32,
}

fn distance(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).powi(2))
        .sum::<f64>()
        .sqrt()
}

impl GoalPlausibility {
    pub fn new(settings: PlausibilitySettings) -> Self {
        Self {
            settings,
            accepted: None,
            run_start: None,
            run_frames: 0,
        }
    }

    /// The last accepted goal.
    pub fn accepted(&self) -> Option<[f64; 3]> {
        self.accepted
    }

    /// Judges a frame's estimate; `below_surface` is whether it lies below the margin over
    /// the table or floor (the planner's support surfaces say). An implausible estimate
    /// that agrees (within `max_jump_m`) with the first of the implausible run before it,
    /// for `persist_frames` frames in a row, is accepted.
    pub fn judge(&mut self, estimate: [f64; 3], below_surface: bool) -> Verdict {
        let s = &self.settings;
        let reason = if !s.enabled {
            None
        } else if below_surface {
            Some(BELOW_SURFACE)
        } else if estimate[0] < s.min_forward_m {
            Some(BEHIND_ARM)
        } else if self
            .accepted
            .is_some_and(|a| distance(&a, &estimate) > s.max_jump_m)
        {
            Some(JUMPED)
        } else {
            None
        };
        let Some(reason) = reason else {
            return self.accept(estimate);
        };
        match self.run_start {
            Some(start) if distance(&start, &estimate) <= s.max_jump_m => self.run_frames += 1,
            _ => {
                self.run_start = Some(estimate);
                self.run_frames = 1;
            }
        }
        if self.run_frames >= s.persist_frames {
            return self.accept(estimate);
        }
        Verdict::Refused(reason)
    }

    fn accept(&mut self, estimate: [f64; 3]) -> Verdict {
        self.accepted = Some(estimate);
        self.run_start = None;
        self.run_frames = 0;
        Verdict::Accepted
    }
}
