//! The goal plausibility check on sequences of estimates: what it refuses and why, what it
//! holds, when a persisting estimate is accepted, and its settings' validation.

use std::path::Path;

use planner::config::{ConfigError, PlannerConfig};
use planner::plausibility::{
    BEHIND_ARM, BELOW_SURFACE, GoalPlausibility, JUMPED, PlausibilitySettings, Verdict,
};
use realtime::settings::SettingsError;

const GOAL: [f64; 3] = [0.5, -0.2, 0.4];

fn settings(persist_frames: u32) -> PlausibilitySettings {
    PlausibilitySettings {
        enabled: true,
        min_forward_m: -0.05,
        max_jump_m: 0.15,
        persist_frames,
    }
}

#[test]
fn implausible_estimates_are_refused_by_reason_and_the_goal_held() {
    let mut check = GoalPlausibility::new(settings(4));
    assert_eq!(check.accepted(), None);
    // The first estimate has nothing to jump from.
    assert_eq!(check.judge(GOAL, false), Verdict::Accepted);
    // Small moves (the cube moving, the encoder's noise) are followed.
    let near = [0.55, -0.15, 0.42];
    assert_eq!(check.judge(near, false), Verdict::Accepted);
    assert_eq!(check.accepted(), Some(near));
    // A jump, an estimate behind the arm, one under the table: refused, the goal held.
    assert_eq!(
        check.judge([0.5, 0.4, 0.4], false),
        Verdict::Refused(JUMPED)
    );
    assert_eq!(
        check.judge([-0.3, -0.2, 0.4], false),
        Verdict::Refused(BEHIND_ARM)
    );
    assert_eq!(check.judge(near, true), Verdict::Refused(BELOW_SURFACE));
    assert_eq!(check.accepted(), Some(near));
    // A plausible estimate again is accepted at once.
    assert_eq!(check.judge(GOAL, false), Verdict::Accepted);
}

#[test]
fn a_jump_that_persists_is_accepted_and_one_that_wanders_is_not() {
    let persist = 4;
    let mut check = GoalPlausibility::new(settings(persist));
    assert_eq!(check.judge(GOAL, false), Verdict::Accepted);
    // The cube put down elsewhere: the same new estimate, frame after frame.
    let moved = [0.5, 0.4, 0.3];
    for _ in 1..persist {
        assert_eq!(check.judge(moved, false), Verdict::Refused(JUMPED));
        assert_eq!(check.accepted(), Some(GOAL));
    }
    assert_eq!(check.judge(moved, false), Verdict::Accepted);
    assert_eq!(check.accepted(), Some(moved));
    // Estimates that jump about without agreeing never persist.
    let wander = [[0.5, -0.6, 0.3], [0.2, 0.7, 0.3], [0.8, 0.0, 0.6]];
    for k in 0..(3 * persist as usize) {
        assert_eq!(
            check.judge(wander[k % 3], false),
            Verdict::Refused(JUMPED),
            "frame {k}"
        );
    }
    assert_eq!(check.accepted(), Some(moved));
    // An interrupted run starts over: persist - 1 agreeing, a plausible one, persist - 1.
    for _ in 1..persist {
        assert_eq!(check.judge(GOAL, false), Verdict::Refused(JUMPED));
    }
    assert_eq!(check.judge(moved, false), Verdict::Accepted);
    for _ in 1..persist {
        assert_eq!(check.judge(GOAL, false), Verdict::Refused(JUMPED));
    }
    assert_eq!(check.accepted(), Some(moved));
}

#[test]
fn a_persisting_estimate_under_the_table_is_accepted_for_the_planner_to_refuse() {
    // The check defers to the planner's own goal checks once an estimate persists: a cube
    // really lying low is then refused there as too low, not held off forever here.
    let mut check = GoalPlausibility::new(settings(2));
    let low = [0.5, -0.2, 0.02];
    assert_eq!(check.judge(low, true), Verdict::Refused(BELOW_SURFACE));
    assert_eq!(check.accepted(), None);
    assert_eq!(check.judge(low, true), Verdict::Accepted);
    assert_eq!(check.accepted(), Some(low));
}

#[test]
fn disabled_it_accepts_every_estimate() {
    let mut check = GoalPlausibility::new(PlausibilitySettings {
        enabled: false,
        ..settings(3)
    });
    for (p, below) in [(GOAL, false), ([-0.5, 0.0, 0.4], false), (GOAL, true)] {
        assert_eq!(check.judge(p, below), Verdict::Accepted);
    }
}

#[test]
fn its_settings_are_checked_with_the_field_named() {
    let text = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../assets/planner.toml"),
    )
    .unwrap();
    let path = Path::new("planner.toml");
    let defaults = PlannerConfig::from_toml(&text, path).unwrap();
    assert_eq!(defaults.vision, PlausibilitySettings::default());
    // The section as the file has it, one value spoiled at a time.
    let with = |line: &str| {
        let start = text.find("\n[vision]").expect("planner.toml has [vision]");
        let key = line.split(" =").next().unwrap();
        let mut lines: Vec<String> = text[start..].lines().map(str::to_string).collect();
        let at = lines
            .iter()
            .position(|l| l.starts_with(key))
            .unwrap_or_else(|| panic!("[vision] has no {key}"));
        lines[at] = line.to_string();
        format!("{}{}", &text[..start], lines.join("\n"))
    };
    for (line, field) in [
        ("max_jump_m = 0.0", "vision.max_jump_m"),
        ("max_jump_m = nan", "vision.max_jump_m"),
        ("persist_frames = 0", "vision.persist_frames"),
        ("min_forward_m = inf", "vision.min_forward_m"),
    ] {
        let err = PlannerConfig::from_toml(&with(line), path).expect_err(line);
        assert!(
            matches!(&err, ConfigError::Settings(SettingsError::Invalid { field: f, .. }) if f == field),
            "{line}: {err}"
        );
    }
    let misspelt = with("max_jump_m = 0.15").replace("max_jump_m", "max_jmp_m");
    let err = PlannerConfig::from_toml(&misspelt, path).expect_err("a misspelt field");
    assert!(err.to_string().contains("max_jmp_m"), "{err}");
}
