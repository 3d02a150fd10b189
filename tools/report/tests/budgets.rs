//! The report's verdicts say what matters: the plant's command lag counts the steps whose
//! command came late (not the round trip, which includes the next step's wake-up), and
//! the summary at the top marks each budget met or not, by its stated rule, from the rows
//! and the plants' exit summaries.

use hdrhistogram::Histogram;
use realtime::{MissedDeadlines, percentiles};
use report::run::{MetricRow, budget_lines, command_lag_verdict};
use report::summaries::PlantSummary;

fn lag_histogram(on_time: u64, late_steps: &[(u64, u64)]) -> Histogram<u64> {
    let mut h = report::intervals::histogram();
    h.record_n(1, on_time).unwrap();
    for &(steps, n) in late_steps {
        h.record_n(steps * 1_000_000, n).unwrap();
    }
    h
}

fn row(process: &str, metric: &'static str, h: &Histogram<u64>, budget: u64) -> MetricRow {
    let (over_budget, verdict) = if metric == "command_lag" {
        command_lag_verdict(h, 1_000_000)
    } else {
        let over = h.count_between(budget + 1, h.max().max(budget + 1));
        (over, format!("{over} over"))
    };
    MetricRow {
        process: process.into(),
        metric,
        what: "",
        ns: percentiles(h),
        p90_ns: h.value_at_quantile(0.9),
        budget_ns: Some(budget),
        over_budget,
        verdict,
    }
}

fn plant(steps: u64, missed: u64) -> PlantSummary {
    PlantSummary {
        steps,
        sim_time_s: steps as f64 * 1e-3,
        wall_time_s: (steps + missed) as f64 * 1e-3,
        missed_deadlines: MissedDeadlines::from_counts(missed, missed.min(3)),
    }
}

#[test]
fn the_command_lag_counts_late_commands_by_how_many_steps() {
    let (late, text) = command_lag_verdict(&lag_histogram(9_990, &[(1, 7), (21, 3)]), 1_000_000);
    assert_eq!(late, 10);
    assert!(text.contains("99.900% of steps (9990 of 10000)"), "{text}");
    assert!(
        text.contains("by 1 step 7, by more 3 (at most 21 steps)"),
        "{text}"
    );
    // A long stall: the largest lag is read from its bucket's middle, not its upper edge.
    let (_, text) = command_lag_verdict(&lag_histogram(10, &[(600, 1)]), 1_000_000);
    assert!(text.contains("at most 600 steps"), "{text}");
    // A plant stepping every 2 ms: a 2 ms lag is one step.
    let (late, text) = command_lag_verdict(&lag_histogram(10, &[(2, 4)]), 2_000_000);
    assert_eq!(late, 4);
    assert!(
        text.contains("by 1 step 4, by more 0 (at most 1 steps)"),
        "{text}"
    );
    let (late, text) = command_lag_verdict(&lag_histogram(500, &[]), 1_000_000);
    assert_eq!(late, 0);
    assert_eq!(
        text,
        "answered within one step in 100.000% of steps (500 of 500)"
    );
}

#[test]
fn each_budget_is_met_or_not_by_its_rule() {
    let fast = lag_histogram(100_000, &[]);
    let mut slow = report::intervals::histogram();
    slow.record_n(500_000, 99_000).unwrap();
    slow.record_n(2_500_000, 1_000).unwrap(); // 1% over 2 ms
    let rows = vec![
        row("rt-controller", "wake_latency", &fast, 1_000_000),
        row("rt-controller", "cycle_compute", &fast, 1_000_000),
        // 0.1% late: exactly the target.
        row(
            "plant-sim",
            "command_lag",
            &lag_histogram(99_900, &[(2, 100)]),
            1,
        ),
        row("planner", "compute", &fast, 2_000_000),
        row("planner", "measurement_to_plan", &slow, 2_000_000),
    ];
    let lines = budget_lines(&rows, &[plant(59_000, 1_000)]);
    let met = |prefix: &str| {
        lines
            .iter()
            .find(|l| l.name.starts_with(prefix))
            .unwrap_or_else(|| panic!("no '{prefix}' in {lines:?}"))
            .met
    };
    assert_eq!(met("controller wake-up"), Some(true));
    assert_eq!(met("controller compute"), Some(true));
    assert_eq!(met("commands answered"), Some(true), "{lines:?}");
    assert_eq!(met("planner compute"), Some(true));
    assert_eq!(met("motion-capture measurement"), Some(false));
    // 1,000 of 60,000 deadlines missed: 1.7%, over the 0.1% rule.
    assert_eq!(met("plant steps"), Some(false));
    let plant_line = lines.iter().find(|l| l.name.starts_with("plant")).unwrap();
    assert!(
        plant_line.detail.contains("1000 of 60000 deadlines missed")
            && plant_line.detail.contains("59.000 s simulated in 60.000 s")
            && plant_line.detail.contains("0.983x real time"),
        "{}",
        plant_line.detail
    );
    // A motion-capture run says nothing of the camera path.
    assert!(!lines.iter().any(|l| l.name.starts_with("camera frame")));

    // One late step more than the target allows, and a run without the plant's summary.
    let mut rows = rows;
    rows[2] = row(
        "plant-sim",
        "command_lag",
        &lag_histogram(99_899, &[(2, 101)]),
        1,
    );
    let lines = budget_lines(&rows, &[]);
    let line = |prefix: &str| lines.iter().find(|l| l.name.starts_with(prefix)).unwrap();
    assert_eq!(line("commands answered").met, Some(false));
    assert_eq!(line("plant steps").met, None);
}

#[test]
fn sensor_to_torque_is_judged_on_its_median_and_p99() {
    // 98.5% at 1.2 ms, 1.5% at 2.9 ms: p50 and p99 within 1.5 / 3 ms.
    let mut h = report::intervals::histogram();
    h.record_n(1_200_000, 985).unwrap();
    h.record_n(2_900_000, 15).unwrap();
    let mut late = report::intervals::histogram();
    late.record_n(1_200_000, 980).unwrap();
    late.record_n(3_500_000, 20).unwrap(); // 2% over 3 ms: the p99 over
    let line = |rows: &[MetricRow]| {
        budget_lines(rows, &[])
            .into_iter()
            .find(|l| l.name.starts_with("motion-capture measurement to torque"))
            .unwrap()
    };
    let ok = line(&[row("rt-controller", "sensor_to_torque", &h, 3_000_000)]);
    assert_eq!(ok.met, Some(true), "{ok:?}");
    assert!(ok.detail.contains("1000 plans"), "{}", ok.detail);
    let over = line(&[row("rt-controller", "sensor_to_torque", &late, 3_000_000)]);
    assert_eq!(over.met, Some(false), "{over:?}");
    // A median over 1.5 ms is not met either, whatever the tail.
    let mut slow = report::intervals::histogram();
    slow.record_n(1_700_000, 1000).unwrap();
    let slow = line(&[row("rt-controller", "sensor_to_torque", &slow, 3_000_000)]);
    assert_eq!(slow.met, Some(false), "{slow:?}");
    // The camera path's line is judged against its own 6 ms, and only in a vision run.
    let camera = budget_lines(
        &[row("rt-controller", "camera_to_torque", &late, 6_000_000)],
        &[],
    );
    let camera_line = camera
        .iter()
        .find(|l| l.name.starts_with("camera frame to torque"))
        .unwrap();
    assert_eq!(camera_line.met, Some(true), "{camera_line:?}");
    assert!(
        !camera
            .iter()
            .any(|l| l.name.starts_with("motion-capture measurement to torque"))
    );
}
