//! `vocam hand-plan`: a stand-in for the planner that publishes hand-given joint-space
//! plans, so the plant and the controller can be run and judged before the QPNet planner
//! exists. At `rate_hz` it takes the newest robot state and publishes a plan from it that
//! follows a smooth swing about the posture it started from (accelerations
//! `A w^2 cos(w t)` per joint, weighted), integrated with the QP's discretisation.

use std::time::Duration;

use anyhow::Context;
use realtime::clock::{monotonic_ns, sleep_until_ns};
use shm_schema::messages::{JOINTS, PLAN_MAX_KNOTS, Plan, RobotState, source};
use shm_schema::{Channel, StackNames, open_channel};

#[derive(Debug, Clone)]
pub struct HandPlanConfig {
    pub names: StackNames,
    pub rate_hz: f64,
    pub dt: f64,
    pub knots: usize,
    /// Swing amplitude (rad) of each joint.
    pub amplitude: [f64; JOINTS],
    pub period_s: f64,
    /// Stop after this long (wall time); None: until SIGINT/SIGTERM.
    pub duration_s: Option<f64>,
}

/// Accelerations of the swing at `t` seconds after it began.
pub fn swing_acceleration(amplitude: &[f64; JOINTS], period_s: f64, t: f64) -> [f64; JOINTS] {
    let w = std::f64::consts::TAU / period_s;
    std::array::from_fn(|j| amplitude[j] * w * w * (w * t).cos())
}

/// The plan from `state`, `t` seconds into the swing.
pub fn swing_plan(cfg: &HandPlanConfig, seq: u64, state: &RobotState, t: f64) -> Plan {
    let accelerations: [[f64; JOINTS]; PLAN_MAX_KNOTS - 1] = std::array::from_fn(|k| {
        swing_acceleration(&cfg.amplitude, cfg.period_s, t + k as f64 * cfg.dt)
    });
    Plan::from_accelerations(
        seq,
        state,
        cfg.dt,
        &accelerations[..cfg.knots - 1],
        source::MOTION_CAPTURE,
    )
}

/// Publishes plans until the duration ends or a termination signal; returns how many.
pub fn run_hand_plan(cfg: &HandPlanConfig) -> anyhow::Result<u64> {
    anyhow::ensure!(
        cfg.rate_hz.is_finite() && cfg.rate_hz > 0.0 && cfg.rate_hz <= 1000.0,
        "--rate-hz must be in (0, 1000]"
    );
    anyhow::ensure!(
        cfg.dt.is_finite() && cfg.dt > 0.0 && cfg.dt <= 1.0,
        "--dt must be in (0, 1] s"
    );
    anyhow::ensure!(
        (2..=PLAN_MAX_KNOTS).contains(&cfg.knots),
        "--knots must be 2..={PLAN_MAX_KNOTS}"
    );
    anyhow::ensure!(
        cfg.period_s.is_finite() && cfg.period_s > 0.0,
        "--period-s must be > 0"
    );
    anyhow::ensure!(
        cfg.amplitude.iter().all(|a| a.is_finite()),
        "--amplitude must be finite"
    );
    let node = cfg.names.node()?;
    let states = open_channel::<RobotState>(&node, &cfg.names, Channel::RobotState)?
        .subscriber()
        .context("subscribing to robot states")?;
    let plans = open_channel::<Plan>(&node, &cfg.names, Channel::Plan)?
        .publisher()
        .context("publishing plans")?;
    let period_ns = (1e9 / cfg.rate_hz).round() as u64;
    let end = cfg
        .duration_s
        .map(|d| monotonic_ns() + (d * 1e9).round() as u64);
    let mut start_sim_ns = None;
    let mut latest = None;
    let mut seq = 0;
    let mut next = monotonic_ns();
    loop {
        if end.is_some_and(|e| monotonic_ns() >= e) || node.wait(Duration::ZERO).is_err() {
            break;
        }
        while let Some(s) = states.receive().map_err(|e| anyhow::anyhow!("{e:?}"))? {
            latest = Some(*s.payload());
        }
        if let Some(state) = &latest {
            let start = *start_sim_ns.get_or_insert(state.sim_time_ns);
            let t = (state.sim_time_ns - start) as f64 * 1e-9;
            seq += 1;
            let mut plan = swing_plan(cfg, seq, state, t);
            plan.measurement_time_ns = state.publish_time_ns;
            plan.publish_time_ns = monotonic_ns();
            plans
                .send_copy(plan)
                .map_err(|e| anyhow::anyhow!("sending a plan: {e:?}"))?;
        }
        next += period_ns;
        sleep_until_ns(next);
    }
    Ok(seq)
}

/// Publish hand-given plans (a smooth joint swing from the current posture) in place
/// of the planner, for running the plant and controller on their own.
#[derive(Debug, clap::Args)]
pub struct HandPlanArgs {
    #[arg(long, default_value = "vocam_")]
    prefix: String,
    #[arg(long, default_value = "vocam")]
    root: String,
    /// Plans per second.
    #[arg(long, default_value_t = 20.0)]
    rate_hz: f64,
    /// Knot spacing (s) and knot count of each plan.
    #[arg(long, default_value_t = 0.05)]
    dt: f64,
    #[arg(long, default_value_t = 16)]
    knots: usize,
    /// Swing amplitude per joint (rad), comma separated.
    #[arg(
        long,
        value_delimiter = ',',
        allow_negative_numbers = true,
        default_value = "0.25,0,0,-0.1,0,0.2,0"
    )]
    amplitude: Vec<f64>,
    /// Swing period (s).
    #[arg(long, default_value_t = 2.0)]
    period_s: f64,
    /// Stop after this many seconds (default: until Ctrl-C).
    #[arg(long)]
    duration_s: Option<f64>,
}

impl HandPlanArgs {
    pub fn run(self) -> anyhow::Result<()> {
        let amplitude: [f64; JOINTS] = self.amplitude.as_slice().try_into().map_err(|_| {
            anyhow::anyhow!("--amplitude needs 7 values, got {}", self.amplitude.len())
        })?;
        let cfg = HandPlanConfig {
            names: shm_schema::StackNames::new(self.prefix, self.root),
            rate_hz: self.rate_hz,
            dt: self.dt,
            knots: self.knots,
            amplitude,
            period_s: self.period_s,
            duration_s: self.duration_s,
        };
        let sent = run_hand_plan(&cfg)?;
        eprintln!("vocam hand-plan: {sent} plans published");
        Ok(())
    }
}
