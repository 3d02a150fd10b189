//! `vocam bench model`: speed of robot-model's FK, Jacobian, RNEA and CRBA against MuJoCo's
//! own routines on the same URDF and the same random states, measured in one run.
//!
//! Method: for each of `states` random states, every routine runs a batch of `batch` calls
//! on that state and the batch's mean time per call is one sample; routines take turns on
//! each state, so machine noise hits them alike. Reported: median and percentiles of the
//! samples. MuJoCo routines read their inputs from `mjData`, so each is timed twice where
//! it matters: alone, with the kinematics it needs already cached by `mj_forward`, and as
//! the pipeline that computes the same thing from q (which is what robot-model's functions do).

use std::hint::black_box;
use std::time::Instant;

use indicatif::{ProgressBar, ProgressStyle};
use mujoco_rs::mujoco_c;
use mujoco_rs::prelude::*;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use robot_model::{
    Data, Jacobian, Model, crba, forward_kinematics, frame_jacobian, gravity_torques, rnea,
};
use serde::Serialize;

#[derive(Debug, Clone, Copy)]
pub struct BenchConfig {
    pub states: usize,
    pub batch: usize,
    pub seed: u64,
}

#[derive(Debug, Serialize)]
pub struct BenchRow {
    pub routine: &'static str,
    pub median_ns: f64,
    pub p10_ns: f64,
    pub p90_ns: f64,
    pub p99_ns: f64,
}

#[derive(Debug, Serialize)]
pub struct BenchReport {
    pub states: usize,
    pub batch: usize,
    pub seed: u64,
    pub mujoco_version: String,
    pub rows: Vec<BenchRow>,
}

type Routine<'a> = (&'static str, Box<dyn FnMut(&State) + 'a>);

struct State {
    q: Vec<f64>,
    v: Vec<f64>,
    a: Vec<f64>,
}

/// Runs the benchmark; `mj` must be MuJoCo's compilation of the same URDF as `model`, and
/// `flange` names the frame (and MuJoCo body) whose Jacobian is timed.
pub fn bench_model(
    model: &Model,
    mj: &MjModel,
    flange: &str,
    cfg: BenchConfig,
    progress: bool,
) -> anyhow::Result<BenchReport> {
    let nv = model.nv();
    let frame = model
        .frame_id(flange)
        .ok_or_else(|| anyhow::anyhow!("robot has no frame '{flange}'"))?;
    let body = mj
        .name_to_id(MjtObjBase::mjOBJ_BODY, flange)
        .ok_or_else(|| anyhow::anyhow!("MuJoCo model has no body '{flange}'"))?;
    let mut rng = StdRng::seed_from_u64(cfg.seed);
    let states: Vec<State> = (0..cfg.states)
        .map(|_| State {
            q: model.random_configuration(&mut rng),
            v: (0..nv).map(|_| rng.random_range(-2.0..=2.0)).collect(),
            a: (0..nv).map(|_| rng.random_range(-5.0..=5.0)).collect(),
        })
        .collect();

    // Each closure owns its own workspace; the MuJoCo ones share one mjData.
    let mut d_fk = Data::new(model);
    let mut d_jac = Data::new(model);
    let mut jac = Jacobian::zeros(nv);
    let mut d_rnea = Data::new(model);
    let mut d_grav = Data::new(model);
    let mut d_crba = Data::new(model);
    let data = std::cell::RefCell::new(mj.make_data());
    let mut tau = vec![0.0; nv];
    let mut tau_pipeline = vec![0.0; nv];
    let mut jacp = vec![0.0; 3 * nv];
    let mut jacr = vec![0.0; 3 * nv];
    let mut dense = vec![0.0; nv * nv];
    let mut dense_pipeline = vec![0.0; nv * nv];
    let point_of = |d: &MjData<&MjModel>| d.xpos()[body];

    let mut routines: Vec<Routine> = vec![
        (
            "robot-model forward_kinematics (9 frames)",
            Box::new(|s: &State| {
                forward_kinematics(model, &mut d_fk, black_box(&s.q));
                black_box(&d_fk.frame_in_world);
            }),
        ),
        (
            "robot-model FK + frame_jacobian (flange)",
            Box::new(|s: &State| {
                forward_kinematics(model, &mut d_jac, black_box(&s.q));
                frame_jacobian(model, &d_jac, frame, &mut jac);
                black_box(&jac);
            }),
        ),
        (
            "robot-model rnea(q, v, a)",
            Box::new(|s: &State| {
                black_box(rnea(model, &mut d_rnea, black_box(&s.q), &s.v, &s.a));
            }),
        ),
        (
            "robot-model gravity_torques(q)",
            Box::new(|s: &State| {
                black_box(gravity_torques(model, &mut d_grav, black_box(&s.q)));
            }),
        ),
        (
            "robot-model crba(q)",
            Box::new(|s: &State| {
                black_box(crba(model, &mut d_crba, black_box(&s.q)));
            }),
        ),
        (
            "MuJoCo mj_kinematics",
            Box::new(|_s: &State| {
                data.borrow_mut().kinematics();
            }),
        ),
        (
            "MuJoCo mj_kinematics + mj_comPos + mj_jac (flange)",
            Box::new(|_s: &State| {
                let mut d = data.borrow_mut();
                d.kinematics();
                d.com_pos();
                let point = point_of(&d);
                // Raw call: the wrapper's jac() returns fresh Vecs, which would time the allocator.
                unsafe {
                    mujoco_c::mj_jac(
                        mj.ffi(),
                        d.ffi(),
                        jacp.as_mut_ptr(),
                        jacr.as_mut_ptr(),
                        &point,
                        body as i32,
                    );
                }
                black_box(&jacp);
            }),
        ),
        (
            "MuJoCo mj_rne (kinematics cached)",
            Box::new(|_s: &State| {
                data.borrow_mut().rne_into(true, &mut tau);
                black_box(&tau);
            }),
        ),
        (
            "MuJoCo mj_kinematics + mj_comPos + mj_comVel + mj_rne",
            Box::new(|_s: &State| {
                let mut d = data.borrow_mut();
                d.kinematics();
                d.com_pos();
                d.com_vel();
                d.rne_into(true, &mut tau_pipeline);
                black_box(&tau_pipeline);
            }),
        ),
        (
            "MuJoCo mj_crb + mj_fullM (kinematics cached)",
            Box::new(|_s: &State| {
                let mut d = data.borrow_mut();
                d.crb_comp();
                d.full_m(&mut dense).expect("buffer is nv x nv");
                black_box(&dense);
            }),
        ),
        (
            "MuJoCo mj_kinematics + mj_comPos + mj_crb + mj_fullM",
            Box::new(|_s: &State| {
                let mut d = data.borrow_mut();
                d.kinematics();
                d.com_pos();
                d.crb_comp();
                d.full_m(&mut dense_pipeline).expect("buffer is nv x nv");
                black_box(&dense_pipeline);
            }),
        ),
    ];

    let bar = if progress {
        ProgressBar::new(cfg.states as u64)
    } else {
        ProgressBar::hidden()
    };
    bar.set_style(
        ProgressStyle::with_template("{msg} {bar:40} {pos}/{len} states, {per_sec}, ETA {eta}")
            .expect("static template"),
    );
    bar.set_message("bench model");
    let mut samples = vec![Vec::with_capacity(cfg.states); routines.len()];
    for s in &states {
        {
            let mut d = data.borrow_mut();
            d.qpos_mut().copy_from_slice(&s.q);
            d.qvel_mut().copy_from_slice(&s.v);
            d.forward();
            d.qacc_mut().copy_from_slice(&s.a);
        }
        for (k, (_, f)) in routines.iter_mut().enumerate() {
            f(s); // warm the caches for this state
            let start = Instant::now();
            for _ in 0..cfg.batch {
                f(s);
            }
            samples[k].push(start.elapsed().as_nanos() as f64 / cfg.batch as f64);
        }
        bar.inc(1);
    }
    bar.finish_and_clear();

    let rows = routines
        .iter()
        .zip(samples.iter_mut())
        .map(|((name, _), s)| {
            s.sort_by(f64::total_cmp);
            let pct = |p: f64| s[((s.len() - 1) as f64 * p).round() as usize];
            BenchRow {
                routine: name,
                median_ns: pct(0.5),
                p10_ns: pct(0.1),
                p90_ns: pct(0.9),
                p99_ns: pct(0.99),
            }
        })
        .collect();
    Ok(BenchReport {
        states: cfg.states,
        batch: cfg.batch,
        seed: cfg.seed,
        mujoco_version: mujoco_rs::mujoco_version().to_string(),
        rows,
    })
}

impl BenchReport {
    fn median(&self, routine: &str) -> f64 {
        self.rows
            .iter()
            .find(|r| r.routine == routine)
            .map_or(f64::NAN, |r| r.median_ns)
    }

    /// Markdown table plus the ratios and targets of the issue, for BENCHMARKS.md.
    pub fn to_markdown(&self) -> String {
        let mut out =
            "| routine | median ns | p10 | p90 | p99 |\n|---|---:|---:|---:|---:|\n".to_string();
        for r in &self.rows {
            out += &format!(
                "| {} | {:.0} | {:.0} | {:.0} | {:.0} |\n",
                r.routine, r.median_ns, r.p10_ns, r.p90_ns, r.p99_ns
            );
        }
        let pairs = [
            (
                "FK + Jacobian",
                "robot-model FK + frame_jacobian (flange)",
                "MuJoCo mj_kinematics + mj_comPos + mj_jac (flange)",
            ),
            (
                "RNEA from q",
                "robot-model rnea(q, v, a)",
                "MuJoCo mj_kinematics + mj_comPos + mj_comVel + mj_rne",
            ),
            (
                "RNEA vs mj_rne alone",
                "robot-model rnea(q, v, a)",
                "MuJoCo mj_rne (kinematics cached)",
            ),
            (
                "mass matrix from q",
                "robot-model crba(q)",
                "MuJoCo mj_kinematics + mj_comPos + mj_crb + mj_fullM",
            ),
        ];
        out += "\n| comparison (medians) | robot-model / MuJoCo |\n|---|---:|\n";
        for (label, ours, theirs) in pairs {
            out += &format!(
                "| {label} | {:.2} |\n",
                self.median(ours) / self.median(theirs)
            );
        }
        out += "\nTargets (median under 1 us):\n";
        for (label, routine) in [
            ("RNEA", "robot-model rnea(q, v, a)"),
            ("FK + Jacobian", "robot-model FK + frame_jacobian (flange)"),
        ] {
            let m = self.median(routine);
            let verdict = if m < 1000.0 { "reached" } else { "NOT reached" };
            out += &format!("- {label}: {m:.0} ns, target {verdict}\n");
        }
        out
    }
}

/// robot-model FK, Jacobian, RNEA, CRBA against MuJoCo's routines on the same states.
#[derive(Debug, clap::Args)]
pub struct ModelBenchArgs {
    #[arg(long, default_value = "assets/iiwa14.urdf")]
    urdf: std::path::PathBuf,
    /// Frame (and MuJoCo body) whose Jacobian is timed.
    #[arg(long, default_value = "iiwa_link_ee")]
    frame: String,
    /// Number of random states.
    #[arg(long, default_value_t = 2000)]
    states: usize,
    /// Calls per timed batch.
    #[arg(long, default_value_t = 200)]
    batch: usize,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Also write the figures as JSON here.
    #[arg(long)]
    json: Option<std::path::PathBuf>,
}

impl ModelBenchArgs {
    pub fn run(self) -> anyhow::Result<()> {
        let (states, batch, seed) = (self.states, self.batch, self.seed);
        anyhow::ensure!(states > 0 && batch > 0, "--states and --batch must be > 0");
        realtime::cli::warn_if_debug_build();
        let model = Model::from_urdf_file(&self.urdf)?;
        let physics = plant_sim::scene::Physics {
            timestep: 0.001,
            integrator: plant_sim::scene::Integrator::Implicitfast,
        };
        let mj = plant_sim::scene::robot_model(&self.urdf, &physics)?;
        let cfg = BenchConfig {
            states,
            batch,
            seed,
        };
        let report = bench_model(&model, &mj, &self.frame, cfg, true)?;
        println!(
            "bench model: {states} states x {batch} calls per batch, seed {seed}, MuJoCo {}\n",
            report.mujoco_version
        );
        print!("{}", report.to_markdown());
        Ok(realtime::cli::write_json_to(self.json.as_deref(), &report)?)
    }
}
