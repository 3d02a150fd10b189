//! `vocam bench qp`: time per solve of the trajectory QP (the planner's 119-variable
//! problem, with the robot's joint limits at the knots) by clarabel in the full space and by the condensed active-set solver, and of
//! the implicit-differentiation backward pass, on the same random instances in one run.
//! Instances: random measured states (half of them with some joints near or beyond a
//! limit and moving towards it), weights in [0.05, 3] (a fifth negative, i.e. at the
//! regularisation only) and nominal trajectories in +-`reach`, so that a share of the
//! acceleration bounds and of the knot limits is active. With `--model`, also the QPNet's
//! inference and a whole planner step (network, then the QP on its cost).

use std::hint::black_box;

use indicatif::{ProgressBar, ProgressStyle};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use realtime::clock::monotonic_ns;
use realtime::{Percentiles, histogram, percentiles};
use serde::Serialize;
use trajectory_qp::condensed::{CondensedQp, Constraint};
use trajectory_qp::qp::{ClarabelQp, QpSpec};

#[derive(Debug, Clone, Serialize)]
pub struct QpBenchRow {
    pub what: &'static str,
    pub calls: usize,
    pub time_ns: Percentiles,
}

#[derive(Debug, Clone, Serialize)]
pub struct QpBenchReport {
    pub rows: Vec<QpBenchRow>,
    /// Share of acceleration bounds active at the solutions.
    pub active_bound_share: f64,
    /// Share of knot limits (a joint's position or velocity at a knot) active.
    pub active_limit_share: f64,
    /// Largest difference between the two solvers' solutions (where clarabel converged).
    pub max_solver_difference: f64,
    /// Instances clarabel did not solve to its tolerances.
    pub clarabel_unsolved: usize,
}

pub fn bench_qp(
    spec: &QpSpec,
    calls: usize,
    seed: u64,
    reach: f64,
    mut qpnet: Option<planner::qpnet::QpNet>,
) -> anyhow::Result<QpBenchReport> {
    let n = spec.vars();
    let mut clarabel = ClarabelQp::new(spec.clone())?;
    let condensed = CondensedQp::new(spec.clone())?;
    let mut rng = StdRng::seed_from_u64(seed);
    let bar = ProgressBar::new(calls as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{msg:10} [{bar:30}] {human_pos}/{human_len} {per_sec} ETA {eta}",
        )
        .expect("constant template")
        .progress_chars("=> "),
    );
    bar.set_message("qp");
    let (mut hc, mut hd, mut hb, mut hn) = (histogram(), histogram(), histogram(), histogram());
    let mut hp = histogram();
    let mut prediction = vec![0.0; 2 * n];
    let (mut active, mut limits, mut worst) = (0usize, 0usize, 0.0f64);
    let mut clarabel_unsolved = 0;
    for _ in 0..calls {
        let (mut q0, mut v0): (Vec<f64>, Vec<f64>) = (0..7)
            .map(|_| (rng.random_range(-1.0..1.0), rng.random_range(-0.5..0.5)))
            .unzip();
        // Half the instances put some joints near a limit (up to 0.05 rad beyond, up to
        // 0.15 inside) and moving towards it, so that the knot limits bind.
        if let (Some(limits), true) = (&spec.knot_limits, rng.random_bool(0.5)) {
            for j in 0..7 {
                if rng.random_bool(0.5) {
                    let inside = rng.random_range(-0.05..0.15);
                    let speed = rng.random_range(0.0..1.5);
                    (q0[j], v0[j]) = if rng.random_bool(0.5) {
                        (limits.q_max[j] - inside, speed)
                    } else {
                        (limits.q_min[j] + inside, -speed)
                    };
                }
            }
        }
        let w: Vec<f64> = (0..n)
            .map(|_| {
                let w: f64 = rng.random_range(0.05..3.0);
                if rng.random_bool(0.2) { -w } else { w }
            })
            .collect();
        let x_nom: Vec<f64> = (0..n).map(|_| rng.random_range(-reach..reach)).collect();
        let t0 = monotonic_ns();
        // Clarabel stops short of its tight tolerances on a few degenerate instances near
        // the limits ("AlmostSolved"): counted, and left out of the solvers' comparison.
        let a = clarabel.solve(&q0, &v0, &w, &x_nom);
        let t1 = monotonic_ns();
        let b = condensed.solve(&q0, &v0, &w, &x_nom)?;
        let t2 = monotonic_ns();
        let g: Vec<f64> = b.x.iter().map(|x| x - 0.1).collect();
        let grad = condensed.backward(&w, &x_nom, &b, &g);
        let t3 = monotonic_ns();
        if let Some(net) = &mut qpnet {
            let input: Vec<f64> = q0
                .iter()
                .chain(&v0)
                .copied()
                .chain([0.6, 0.1, 0.4])
                .collect();
            let t4 = monotonic_ns();
            net.predict(&input, &mut prediction);
            hn.saturating_record((monotonic_ns() - t4).max(1));
            // The planner's step: the network, then the QP on its cost.
            let (w_pred, x_pred) = prediction.split_at(n);
            let planned = condensed.solve(&q0, &v0, w_pred, x_pred)?;
            hp.saturating_record((monotonic_ns() - t4).max(1));
            black_box(&planned);
        }
        black_box((a.is_ok(), &grad));
        hc.saturating_record((t1 - t0).max(1));
        hd.saturating_record((t2 - t1).max(1));
        hb.saturating_record((t3 - t2).max(1));
        let accelerations = b
            .active
            .iter()
            .filter(|a| matches!(a.constraint, Constraint::Acceleration { .. }))
            .count();
        active += accelerations;
        limits += b.active.len() - accelerations;
        match &a {
            Ok(a) => {
                worst = worst.max(
                    a.x.iter()
                        .zip(&b.x)
                        .map(|(p, q)| (p - q).abs())
                        .fold(0.0, f64::max),
                )
            }
            Err(_) => clarabel_unsolved += 1,
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    Ok(QpBenchReport {
        rows: [
            QpBenchRow {
                what: "clarabel, full space (119 variables, set up per solve: its rows depend on the state)",
                calls,
                time_ns: percentiles(&hc),
            },
            QpBenchRow {
                what: "condensed active-set (35 accelerations)",
                calls,
                time_ns: percentiles(&hd),
            },
            QpBenchRow {
                what: "backward pass (implicit differentiation)",
                calls,
                time_ns: percentiles(&hb),
            },
        ]
        .into_iter()
        .chain((!hn.is_empty()).then(|| QpBenchRow {
            what: "QPNet inference (folded, f32, one sample)",
            calls,
            time_ns: percentiles(&hn),
        }))
        .chain((!hp.is_empty()).then(|| QpBenchRow {
            what: "QPNet + condensed QP on its cost (one planner step)",
            calls,
            time_ns: percentiles(&hp),
        }))
        .collect(),
        active_bound_share: active as f64 / (calls * spec.joints * spec.steps).max(1) as f64,
        // Each joint has one position and one velocity limit per knot (each two-sided,
        // at most one side active).
        active_limit_share: limits as f64 / (calls * spec.joints * spec.steps * 2).max(1) as f64,
        max_solver_difference: worst,
        clarabel_unsolved,
    })
}

pub fn to_markdown(report: &QpBenchReport) -> String {
    let us = |ns: u64| format!("{:.1}", ns as f64 / 1000.0);
    let mut out =
        String::from("| what | calls | p50 us | p99 us | max us |\n|---|---:|---:|---:|---:|\n");
    for r in &report.rows {
        out += &format!(
            "| {} | {} | {} | {} | {} |\n",
            r.what,
            r.calls,
            us(r.time_ns.p50),
            us(r.time_ns.p99),
            us(r.time_ns.max)
        );
    }
    out += &format!(
        "\nactive acceleration bounds: {:.1}% of all; active knot limits: {:.1}%; largest difference between the solvers: {:.2e}; clarabel short of its tolerances: {} instances\n",
        100.0 * report.active_bound_share,
        100.0 * report.active_limit_share,
        report.max_solver_difference,
        report.clarabel_unsolved
    );
    out
}

/// Trajectory-QP solve time (clarabel and the condensed solver) and backward pass.
#[derive(Debug, clap::Args)]
pub struct QpBenchArgs {
    #[arg(long, default_value_t = 10_000)]
    calls: usize,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Range of the random nominal trajectories (larger: more active bounds).
    #[arg(long, default_value_t = 2.0)]
    reach: f64,
    /// Also time this QPNet model's inference.
    #[arg(long)]
    model: Option<std::path::PathBuf>,
    #[arg(long, default_value = "assets/iiwa14.urdf")]
    urdf: std::path::PathBuf,
    /// The planner's settings, for the QP's joint limits.
    #[arg(long, default_value = "assets/planner.toml")]
    planner_config: std::path::PathBuf,
    #[arg(long)]
    json: Option<std::path::PathBuf>,
}

impl QpBenchArgs {
    pub fn run(self) -> anyhow::Result<()> {
        let (calls, seed, reach) = (self.calls, self.seed, self.reach);
        anyhow::ensure!(calls > 0, "--calls must be > 0");
        anyhow::ensure!(reach.is_finite() && reach > 0.0, "--reach must be > 0");
        realtime::cli::warn_if_debug_build();
        let robot = robot_model::Model::from_urdf_file(&self.urdf)?;
        let spec =
            planner::config::PlannerConfig::from_file(&self.planner_config)?.qp_spec(&robot)?;
        let qpnet = self
            .model
            .map(|path| planner::qpnet::QpNet::load(&path, &spec, "reach"))
            .transpose()?;
        let report = bench_qp(&spec, calls, seed, reach, qpnet)?;
        println!("bench qp: {calls} random instances, seed {seed}, reach {reach}\n");
        print!("{}", to_markdown(&report));
        Ok(realtime::cli::write_json_to(self.json.as_deref(), &report)?)
    }
}
