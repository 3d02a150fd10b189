//! `vocam bench qp`: time per solve of the trajectory QP (the reference 119-variable
//! problem) by clarabel in the full space and by the condensed active-set solver, and of
//! the implicit-differentiation backward pass, on the same random instances in one run.
//! Instances: random measured states, weights in [0.05, 3] (a fifth negative, i.e. at the
//! regularisation only) and nominal trajectories in +-`reach`, so that a share of the
//! acceleration bounds is active, as in data generation. With `--model`, also the QPNet's
//! inference and a whole planner step (network, then the QP on its cost).

use std::hint::black_box;

use indicatif::{ProgressBar, ProgressStyle};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use realtime::clock::monotonic_ns;
use realtime::{Percentiles, percentiles};
use serde::Serialize;
use trajectory_qp::condensed::{Bound, CondensedQp};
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
    /// Largest difference between the two solvers' solutions.
    pub max_solver_difference: f64,
}

fn histogram() -> hdrhistogram::Histogram<u64> {
    hdrhistogram::Histogram::new_with_bounds(1, 10_000_000_000, 3).expect("constant bounds")
}

pub fn bench_qp(
    calls: usize,
    seed: u64,
    reach: f64,
    mut qpnet: Option<planner::qpnet::QpNet>,
) -> anyhow::Result<QpBenchReport> {
    let spec = QpSpec::default();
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
    let (mut active, mut bounds, mut worst) = (0usize, 0usize, 0.0f64);
    for _ in 0..calls {
        let q0: Vec<f64> = (0..7).map(|_| rng.random_range(-1.0..1.0)).collect();
        let v0: Vec<f64> = (0..7).map(|_| rng.random_range(-0.5..0.5)).collect();
        let w: Vec<f64> = (0..n)
            .map(|_| {
                let w: f64 = rng.random_range(0.05..3.0);
                if rng.random_bool(0.2) { -w } else { w }
            })
            .collect();
        let x_nom: Vec<f64> = (0..n).map(|_| rng.random_range(-reach..reach)).collect();
        let t0 = monotonic_ns();
        let a = clarabel.solve(&q0, &v0, &w, &x_nom)?;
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
        black_box((&a, &grad));
        hc.saturating_record((t1 - t0).max(1));
        hd.saturating_record((t2 - t1).max(1));
        hb.saturating_record((t3 - t2).max(1));
        active += b.bounds.iter().filter(|k| **k != Bound::Free).count();
        bounds += b.bounds.len();
        worst = worst.max(
            a.x.iter()
                .zip(&b.x)
                .map(|(p, q)| (p - q).abs())
                .fold(0.0, f64::max),
        );
        bar.inc(1);
    }
    bar.finish_and_clear();
    Ok(QpBenchReport {
        rows: [
            QpBenchRow {
                what: "clarabel, full space (119 variables, setup reused)",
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
        active_bound_share: active as f64 / bounds.max(1) as f64,
        max_solver_difference: worst,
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
        "\nactive acceleration bounds: {:.1}% of all; largest difference between the solvers: {:.2e}\n",
        100.0 * report.active_bound_share,
        report.max_solver_difference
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
    #[arg(long)]
    json: Option<std::path::PathBuf>,
}

impl QpBenchArgs {
    pub fn run(self) -> anyhow::Result<()> {
        let (calls, seed, reach) = (self.calls, self.seed, self.reach);
        anyhow::ensure!(calls > 0, "--calls must be > 0");
        anyhow::ensure!(reach.is_finite() && reach > 0.0, "--reach must be > 0");
        report::cli::warn_if_debug_build();
        let qpnet = self
            .model
            .map(|path| planner::qpnet::QpNet::load(&path, &QpSpec::default(), "reach"))
            .transpose()?;
        let report = bench_qp(calls, seed, reach, qpnet)?;
        println!("bench qp: {calls} random instances, seed {seed}, reach {reach}\n");
        print!("{}", to_markdown(&report));
        report::cli::write_json_to(self.json.as_deref(), &report)
    }
}
