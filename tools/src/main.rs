//! The `vocam` command: thin argument parsing over the `tools` library.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use clap::{Parser, Subcommand};
use robot_model::Model;
use tools::bench_ipc::{IpcBenchConfig, Kind, bench_ipc, ipc_peer};
use tools::bench_model::{BenchConfig, bench_model};
use tools::model_report::model_report;

#[derive(Parser)]
#[command(
    name = "vocam",
    about = "vocam: sensor-driven MPC for robot arms; tools",
    version
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Print FK, Jacobian, gravity, RNEA and mass matrix of the robot at one state.
    Model {
        /// Robot description.
        #[arg(long, default_value = "assets/iiwa14.urdf")]
        urdf: PathBuf,
        /// Joint positions (rad), comma separated, e.g. --q=0,0.5,0,-1.2,0,0.8,0 (default zeros).
        #[arg(long, value_delimiter = ',', allow_negative_numbers = true)]
        q: Option<Vec<f64>>,
        /// Joint velocities (rad/s), comma separated (default zeros).
        #[arg(long, value_delimiter = ',', allow_negative_numbers = true)]
        v: Option<Vec<f64>>,
        /// Joint accelerations (rad/s^2), comma separated (default zeros).
        #[arg(long, value_delimiter = ',', allow_negative_numbers = true)]
        a: Option<Vec<f64>>,
        /// Frame to report (a URDF link name); default: the last link (the flange).
        #[arg(long)]
        frame: Option<String>,
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Render what the plant's RGB-D camera sees at one moment of a scenario, as a PNG
    /// (colour left, depth right).
    Snapshot {
        #[arg(long, default_value = "assets/iiwa14.urdf")]
        urdf: PathBuf,
        #[arg(long, default_value = "assets/scene.toml")]
        scene: PathBuf,
        /// Scenario (default: the scene's cube, holding still).
        #[arg(long)]
        scenario: Option<PathBuf>,
        /// Simulated time in the scenario (s).
        #[arg(long, default_value_t = 0.0)]
        t: f64,
        /// Seed of the depth noise.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Screen pixels per camera pixel.
        #[arg(long, default_value_t = 6)]
        scale: u32,
        #[arg(long, default_value = "runs/snapshot.png")]
        out: PathBuf,
    },
    /// Publish hand-given plans (a smooth joint swing from the current posture) in place
    /// of the planner, for running the plant and controller on their own.
    HandPlan {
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
    },
    /// Generate the QPNet data set by solving the bi-level problem (tasks in MPC fashion).
    Datagen {
        /// reach, obstacle or pose.
        #[arg(long, default_value = "reach", value_parser = parse_task)]
        task: planner::goal::TaskKind,
        #[arg(long, default_value_t = 10_000)]
        samples: usize,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Independent chains of tasks (the result depends on it, not on the threads).
        #[arg(long, default_value_t = 32)]
        chains: usize,
        #[arg(long, default_value = "assets/iiwa14.urdf")]
        urdf: PathBuf,
        /// Default: runs/dataset-<task>.safetensors.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Start every bi-level solve from w = this value instead of the reference's
        /// uniform random w, so that each sample's target is a function of its input.
        #[arg(long)]
        w_init: Option<f64>,
    },
    /// Roll a trained QPNet + QP out in MPC fashion on the QP's dynamics for random goals,
    /// beside the bi-level optimiser on the same goals (no processes).
    EvalOffline {
        #[arg(long, default_value = "models/qpnet-reach.safetensors")]
        model: PathBuf,
        #[arg(long, default_value_t = 200)]
        goals: usize,
        #[arg(long, default_value_t = 7)]
        seed: u64,
        #[arg(long, default_value = "assets/iiwa14.urdf")]
        urdf: PathBuf,
        /// Also write the figures as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
        /// Also plot the final errors' distributions (SVG) here.
        #[arg(long)]
        plot: Option<PathBuf>,
    },
    /// Start the stack of a stack description and keep it running (restarts by policy,
    /// event log, orderly stop); `tools/stack up` runs this.
    Supervise {
        #[arg(long, default_value = "assets/stack.toml")]
        config: PathBuf,
        /// Replaces plant-sim's scenario.
        #[arg(long)]
        scenario: Option<PathBuf>,
        /// Stop after this many seconds.
        #[arg(long)]
        duration: Option<f64>,
        /// Run directory (default: runs/<UTC date and time>).
        #[arg(long)]
        run_dir: Option<PathBuf>,
        /// The robot description for the run observer (flange position).
        #[arg(long, default_value = "assets/iiwa14.urdf")]
        urdf: PathBuf,
    },
    /// Kill random processes of the supervised stack at random times and report the
    /// recoveries, limit violations and targets reached.
    Soak {
        #[arg(long, default_value_t = 10)]
        kills: usize,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Mean time between kills (s).
        #[arg(long, default_value_t = 10.0)]
        mean_interval_s: f64,
        #[arg(long, default_value = "assets/stack.toml")]
        config: PathBuf,
        #[arg(long, default_value = "assets/iiwa14.urdf")]
        urdf: PathBuf,
        #[arg(long)]
        run_dir: Option<PathBuf>,
    },
    /// The latency and event report of a supervised run (default: the newest in runs/).
    Report { run_dir: Option<PathBuf> },
    /// The stack's processes as their heartbeats tell (pid, mode, cycles, overruns,
    /// real-time refusals), from two seconds of listening.
    Status {
        #[arg(long, default_value = "assets/stack.toml")]
        config: PathBuf,
        /// The run folder for restarts and latencies (default: the newest in runs/).
        #[arg(long)]
        run_dir: Option<PathBuf>,
    },
    /// Send a signal to a process of the newest (or the given) supervised run, for fault
    /// injection by hand.
    Kill {
        /// plant-sim, rt-controller or planner.
        process: String,
        /// KILL, TERM, INT or STOP.
        #[arg(long, default_value = "KILL")]
        signal: String,
        /// Wait this many seconds first.
        #[arg(long, default_value_t = 0.0)]
        after: f64,
        #[arg(long)]
        run_dir: Option<PathBuf>,
    },
    /// Train a network.
    Train {
        #[command(subcommand)]
        what: Train,
    },
    /// Benchmarks (figures for BENCHMARKS.md).
    Bench {
        #[command(subcommand)]
        what: Bench,
    },
}

fn parse_task(name: &str) -> Result<planner::goal::TaskKind, String> {
    planner::goal::TaskKind::parse(name)
        .ok_or_else(|| format!("'{name}' is none of reach, obstacle, pose"))
}

#[derive(Subcommand)]
enum Train {
    /// QPNet on a data set from `vocam datagen` (L1 loss, Adam, validation split).
    Qpnet {
        #[arg(long, default_value = "runs/dataset-reach.safetensors")]
        data: PathBuf,
        #[arg(long, default_value = "runs/qpnet-reach.safetensors")]
        out: PathBuf,
        #[arg(long, default_value_t = 40)]
        epochs: usize,
        #[arg(long, default_value_t = 256)]
        batch_size: usize,
        #[arg(long, default_value_t = 1e-3)]
        learning_rate: f64,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Dropout after the second hidden layer.
        #[arg(long, default_value_t = 0.5)]
        dropout: f32,
        /// Cosine learning-rate decay to this fraction of the start (1: constant).
        #[arg(long, default_value_t = 1.0)]
        final_lr_fraction: f64,
    },
}

#[derive(Subcommand)]
enum Bench {
    /// robot-model FK, Jacobian, RNEA, CRBA against MuJoCo's routines on the same states.
    Model {
        #[arg(long, default_value = "assets/iiwa14.urdf")]
        urdf: PathBuf,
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
        json: Option<PathBuf>,
    },
    /// Latency of state and image messages between two processes, with a raw iceoryx2
    /// reference in the same run.
    Ipc {
        /// Messages per kind (after the warm-up).
        #[arg(long, default_value_t = 100_000)]
        messages: u64,
        #[arg(long, default_value_t = 2_000)]
        warmup: u64,
        /// Kinds to measure, comma separated.
        #[arg(
            long,
            value_delimiter = ',',
            default_value = "raw-state,schema-state,raw-image,schema-image-16,schema-image-64,schema-image-128"
        )]
        kinds: Vec<String>,
        /// Also write the figures as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// The planner at --rate-hz in the live stack, one run per task model, beside a
    /// hand-plan reference run.
    Planner {
        /// Seconds per run.
        #[arg(long, default_value_t = 60.0)]
        seconds: f64,
        #[arg(long, default_value_t = 500.0)]
        rate_hz: f64,
        /// Task models to run, comma separated.
        #[arg(long, value_delimiter = ',', default_value = "reach,obstacle,pose", value_parser = parse_task)]
        tasks: Vec<planner::goal::TaskKind>,
        #[arg(long, default_value = "runs/bench-planner")]
        out: PathBuf,
    },
    /// The peer process of `vocam bench ipc` (started by it).
    #[command(hide = true)]
    IpcPeer {
        #[arg(long)]
        kind: String,
        #[arg(long)]
        prefix: String,
    },
    /// Wake-up lateness of rt-controller running with the plant, beside a sleep-only
    /// SCHED_FIFO 1 kHz loop (the machine's floor), idle and with the other cores busy.
    Jitter {
        /// Seconds per loop and load condition (four in all).
        #[arg(long, default_value_t = 60.0)]
        seconds: f64,
        /// Rounds the loops take turns in (noise bursts then hit both alike).
        #[arg(long, default_value_t = 6)]
        rounds: u32,
        /// Core of the loops (the load goes to every other core).
        #[arg(long, default_value_t = 1)]
        cpu: usize,
        #[arg(long, default_value_t = 80)]
        priority: i32,
        /// Folder for the run logs, jitter.json and jitter.svg.
        #[arg(long, default_value = "runs/bench-jitter")]
        out: PathBuf,
    },
    /// Busy loop pinned to a core (the load of `bench jitter`).
    #[command(hide = true)]
    Burn {
        #[arg(long)]
        cpu: usize,
        #[arg(long)]
        seconds: f64,
    },
    /// Trajectory-QP solve time (clarabel and the condensed solver) and backward pass.
    Qp {
        #[arg(long, default_value_t = 10_000)]
        calls: usize,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Range of the random nominal trajectories (larger: more active bounds).
        #[arg(long, default_value_t = 2.0)]
        reach: f64,
        /// Also time this QPNet model's inference.
        #[arg(long)]
        model: Option<PathBuf>,
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Ray-cast RGB-D render time per frame, with a physics step as the reference.
    Render {
        #[arg(long, default_value = "assets/iiwa14.urdf")]
        urdf: PathBuf,
        #[arg(long, default_value = "assets/scene.toml")]
        scene: PathBuf,
        /// Square image sizes, comma separated.
        #[arg(long, value_delimiter = ',', default_value = "32,64,128")]
        sizes: Vec<u32>,
        #[arg(long, default_value_t = 500)]
        frames: usize,
        #[arg(long, default_value_t = 5000)]
        steps: usize,
        /// Also write the figures as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
    },
}

fn warn_if_debug() {
    if cfg!(debug_assertions) {
        eprintln!("vocam: warning: this is a debug build; benchmark figures need --release");
    }
}

/// Writes a run's report files and prints its table.
fn print_run_report(run_dir: &Path) -> anyhow::Result<()> {
    let report = tools::run_report::run_report(run_dir)?;
    print!("{}", report.to_markdown());
    println!("report: {}", run_dir.join("report.html").display());
    Ok(())
}

fn unix_now() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs())
}

/// `YYYYmmdd-HHMMSS` in UTC for a Unix time (civil-from-days, so no date crate is needed).
fn utc_stamp(secs: u64) -> String {
    let days = (secs / 86_400) as i64;
    let rem = secs % 86_400;
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!(
        "{year:04}{month:02}{day:02}-{:02}{:02}{:02}",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60
    )
}

fn write_json(path: Option<PathBuf>, value: &impl serde::Serialize) -> anyhow::Result<()> {
    if let Some(path) = path {
        realtime::report::write_json(&path, value)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Model {
            urdf,
            q,
            v,
            a,
            frame,
            json,
        } => {
            let model = Model::from_urdf_file(&urdf)?;
            let report = model_report(&model, frame.as_deref(), q, v, a)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&report)?);
            } else {
                print!("{}", report.to_text());
            }
        }
        Command::HandPlan {
            prefix,
            root,
            rate_hz,
            dt,
            knots,
            amplitude,
            period_s,
            duration_s,
        } => {
            let amplitude: [f64; 7] = amplitude.as_slice().try_into().map_err(|_| {
                anyhow::anyhow!("--amplitude needs 7 values, got {}", amplitude.len())
            })?;
            let cfg = tools::hand_plan::HandPlanConfig {
                names: shm_schema::StackNames::new(prefix, root),
                rate_hz,
                dt,
                knots,
                amplitude,
                period_s,
                duration_s,
            };
            let sent = tools::hand_plan::run_hand_plan(&cfg)?;
            eprintln!("vocam hand-plan: {sent} plans published");
        }
        Command::Datagen {
            task,
            samples,
            seed,
            chains,
            urdf,
            out,
            w_init,
        } => {
            warn_if_debug();
            let model = Model::from_urdf_file(&urdf)?;
            let out = out.unwrap_or_else(|| {
                PathBuf::from(format!("runs/dataset-{}.safetensors", task.name()))
            });
            if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
                std::fs::create_dir_all(dir)
                    .with_context(|| format!("creating {}", dir.display()))?;
            }
            let cfg = tools::datagen::DatagenConfig {
                task,
                samples,
                seed,
                chains,
                spec: planner::qp::QpSpec::default(),
                bilevel: planner::bilevel::BilevelConfig {
                    w_init,
                    ..Default::default()
                },
            };
            let s = tools::datagen::datagen(&model, &cfg, &out)?;
            println!(
                "{}: {} tasks accepted, {} rejected, mean final distance {:.4} m, {:.1} s ({:.1} samples/s){}",
                out.display(),
                s.accepted_tasks,
                s.rejected_tasks,
                s.mean_final_distance,
                s.seconds,
                (s.accepted_tasks * cfg.bilevel.mpc_steps).min(samples) as f64
                    / s.seconds.max(1e-9),
                if s.interrupted {
                    "; INTERRUPTED, the samples finished are written"
                } else {
                    ""
                }
            );
        }
        Command::Supervise {
            config,
            scenario,
            duration,
            run_dir,
            urdf,
        } => {
            let exe = std::env::current_exe().context("locating the vocam binary")?;
            let bin_dir = exe.parent().map(PathBuf::from).unwrap_or_default();
            let spec = tools::supervisor::StackSpec::from_file(&config, &bin_dir)?;
            if let Some(d) = duration {
                anyhow::ensure!(d.is_finite() && d > 0.0, "--duration must be > 0 s");
            }
            let run_dir =
                run_dir.unwrap_or_else(|| PathBuf::from(format!("runs/{}", utc_stamp(unix_now()))));
            let options = tools::supervisor::SuperviseOptions {
                spec,
                bin_dir,
                run_dir: run_dir.clone(),
                scenario,
                duration: duration.map(std::time::Duration::from_secs_f64),
                urdf,
            };
            eprintln!("supervisor: run directory {}", run_dir.display());
            let summary = tools::supervisor::supervise(&options, true)?;
            println!(
                "supervisor: run ended ({}); restarts {:?}, deaths {:?}; events in {}\n",
                summary.ended_by,
                summary.restarts,
                summary.deaths,
                run_dir.join("events.log").display()
            );
            print_run_report(&run_dir)?;
        }
        Command::Soak {
            kills,
            seed,
            mean_interval_s,
            config,
            urdf,
            run_dir,
        } => {
            anyhow::ensure!(
                mean_interval_s.is_finite() && mean_interval_s >= 1.0,
                "--mean-interval-s must be >= 1"
            );
            let exe = std::env::current_exe().context("locating the vocam binary")?;
            let bin_dir = exe.parent().map(PathBuf::from).unwrap_or_default();
            let spec = tools::supervisor::StackSpec::from_file(&config, &bin_dir)?;
            let run_dir = run_dir
                .unwrap_or_else(|| PathBuf::from(format!("runs/soak-{}", utc_stamp(unix_now()))));
            let options = tools::supervisor::SuperviseOptions {
                spec,
                bin_dir,
                run_dir: run_dir.clone(),
                scenario: None,
                duration: None,
                urdf,
            };
            let report = tools::soak::soak(options, kills, mean_interval_s, seed)?;
            println!("soak: {}\n", run_dir.display());
            print!("{}", report.to_markdown());
            println!();
            print_run_report(&run_dir)?;
        }
        Command::Status { config, run_dir } => {
            let exe = std::env::current_exe().context("locating the vocam binary")?;
            let bin_dir = exe.parent().map(PathBuf::from).unwrap_or_default();
            let spec = tools::supervisor::StackSpec::from_file(&config, &bin_dir)?;
            let run_dir = run_dir.or_else(|| tools::run_report::latest_run(Path::new("runs")).ok());
            print!("{}", tools::supervisor::status(&spec, run_dir.as_deref())?);
        }
        Command::Report { run_dir } => {
            let run_dir = match run_dir {
                Some(d) => d,
                None => tools::run_report::latest_run(Path::new("runs"))?,
            };
            print_run_report(&run_dir)?;
        }
        Command::Kill {
            process,
            signal,
            after,
            run_dir,
        } => {
            let sig = plant_sim::scenario::FaultSignal::from_name(&signal)
                .with_context(|| format!("--signal {signal}: must be KILL, TERM, INT or STOP"))?
                .number();
            anyhow::ensure!(after.is_finite() && after >= 0.0, "--after must be >= 0 s");
            let run_dir = match run_dir {
                Some(d) => d,
                None => tools::run_report::latest_run(Path::new("runs"))?,
            };
            std::thread::sleep(std::time::Duration::from_secs_f64(after));
            let pid = tools::supervisor::current_pid(&run_dir, &process)?;
            // SAFETY: kill(2) with a pid the supervisor's log names and a valid signal.
            if unsafe { libc::kill(pid, sig) } != 0 {
                anyhow::bail!("{process} (pid {pid}): {}", std::io::Error::last_os_error());
            }
            println!(
                "sent SIG{signal} to {process} (pid {pid}) of {}",
                run_dir.display()
            );
        }
        Command::EvalOffline {
            model: model_path,
            goals,
            seed,
            urdf,
            json,
            plot,
        } => {
            anyhow::ensure!(goals > 0, "--goals must be > 0");
            warn_if_debug();
            let model = Model::from_urdf_file(&urdf)?;
            let mut net =
                planner::qpnet::QpNet::load_any_task(&model_path, &planner::qp::QpSpec::default())?;
            let report = tools::eval_offline::eval_offline(&model, &mut net, goals, seed)?;
            println!(
                "eval-offline: {} ({} task), {goals} goals, seed {seed}, {} MPC steps each, one thread\n",
                model_path.display(),
                report.task,
                report.mpc_steps
            );
            println!("{}", report.to_markdown());
            write_json(json, &report)?;
            if let Some(path) = plot {
                report.plot(&path)?;
            }
        }
        Command::Train {
            what:
                Train::Qpnet {
                    data,
                    out,
                    epochs,
                    batch_size,
                    learning_rate,
                    seed,
                    dropout,
                    final_lr_fraction,
                },
        } => {
            anyhow::ensure!(
                epochs > 0 && batch_size >= 2,
                "--epochs > 0 and --batch-size >= 2"
            );
            anyhow::ensure!(
                learning_rate.is_finite() && learning_rate > 0.0,
                "--learning-rate must be > 0"
            );
            anyhow::ensure!((0.0..1.0).contains(&dropout), "--dropout must be in [0, 1)");
            anyhow::ensure!(
                final_lr_fraction > 0.0 && final_lr_fraction <= 1.0,
                "--final-lr-fraction must be in (0, 1]"
            );
            warn_if_debug();
            let set = planner::dataset::Dataset::load(&data)?;
            let cfg = planner::qpnet::TrainConfig {
                epochs,
                batch_size,
                learning_rate,
                validation_fraction: 0.1,
                seed,
                dropout,
                final_lr_fraction,
            };
            let bar = indicatif::ProgressBar::new(epochs as u64);
            bar.set_style(
                indicatif::ProgressStyle::with_template(
                    "epoch {pos}/{len} [{bar:30}] {msg} ETA {eta}",
                )
                .expect("constant template")
                .progress_chars("=> "),
            );
            let model = planner::qpnet::train(&set, &cfg, |e| {
                bar.set_message(format!(
                    "train L1 {:.4}, validation L1 {:.4}",
                    e.train_l1, e.validation_l1
                ));
                // Printed also when the bar is hidden (output not a terminal).
                bar.suspend(|| {
                    println!(
                        "epoch {:3}: train L1 {:.4}, validation L1 {:.4}",
                        e.epoch, e.train_l1, e.validation_l1
                    )
                });
                bar.inc(1);
            })?;
            bar.finish_and_clear();
            if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
                std::fs::create_dir_all(dir)
                    .with_context(|| format!("creating {}", dir.display()))?;
            }
            model.save(&out)?;
            println!(
                "{}: {} samples ({} validation), validation L1 {:.4} (normalised), batch-norm folding error {:.1e}",
                out.display(),
                set.meta.samples,
                model.meta.validation_samples,
                model.meta.validation_l1,
                model.meta.fold_error
            );
        }
        Command::Snapshot {
            urdf,
            scene,
            scenario,
            t,
            seed,
            scale,
            out,
        } => {
            anyhow::ensure!(t.is_finite() && t >= 0.0, "--t must be finite and >= 0");
            anyhow::ensure!((1..=32).contains(&scale), "--scale must be 1..=32");
            let scene = plant_sim::scene::SceneConfig::from_file(&scene)?;
            let scenario = match scenario {
                Some(path) => plant_sim::scenario::Scenario::from_file(path, &scene)?,
                None => plant_sim::scenario::Scenario::hold(&scene),
            };
            if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
                std::fs::create_dir_all(dir)
                    .with_context(|| format!("creating {}", dir.display()))?;
            }
            let s = tools::snapshot::snapshot(&urdf, &scene, &scenario, t, seed, scale, &out)?;
            println!(
                "{}: {}x{} frame, {} valid depth pixels, depth {:.3}..{:.3} m",
                out.display(),
                s.width,
                s.height,
                s.valid_depth_pixels,
                s.min_depth_m,
                s.max_depth_m
            );
        }
        Command::Bench {
            what:
                Bench::Model {
                    urdf,
                    frame,
                    states,
                    batch,
                    seed,
                    json,
                },
        } => {
            anyhow::ensure!(states > 0 && batch > 0, "--states and --batch must be > 0");
            warn_if_debug();
            let model = Model::from_urdf_file(&urdf)?;
            let physics = plant_sim::scene::Physics {
                timestep: 0.001,
                integrator: plant_sim::scene::Integrator::Implicitfast,
            };
            let mj = plant_sim::scene::robot_model(&urdf, &physics)?;
            let cfg = BenchConfig {
                states,
                batch,
                seed,
            };
            let report = bench_model(&model, &mj, &frame, cfg, true)?;
            println!(
                "bench model: {states} states x {batch} calls per batch, seed {seed}, MuJoCo {}\n",
                report.mujoco_version
            );
            print!("{}", report.to_markdown());
            write_json(json, &report)?;
        }
        Command::Bench {
            what:
                Bench::Ipc {
                    messages,
                    warmup,
                    kinds,
                    json,
                },
        } => {
            anyhow::ensure!(messages > 0, "--messages must be > 0");
            warn_if_debug();
            let kinds = kinds
                .iter()
                .map(|k| Kind::parse(k))
                .collect::<anyhow::Result<Vec<_>>>()?;
            let cfg = IpcBenchConfig {
                messages,
                warmup,
                kinds,
                peer_exe: std::env::current_exe().context("locating the vocam binary")?,
            };
            let rows = bench_ipc(&cfg)?;
            println!(
                "bench ipc: {messages} messages per kind after {warmup} warm-up, ping-pong between two processes, busy-polling; microseconds\n"
            );
            print!("{}", tools::bench_ipc::to_markdown(&rows));
            write_json(json, &rows)?;
        }
        Command::Bench {
            what: Bench::IpcPeer { kind, prefix },
        } => ipc_peer(Kind::parse(&kind)?, &prefix)?,
        Command::Bench {
            what: Bench::Burn { cpu, seconds },
        } => tools::bench_jitter::burn(cpu, seconds)?,
        Command::Bench {
            what:
                Bench::Qp {
                    calls,
                    seed,
                    reach,
                    model,
                    json,
                },
        } => {
            anyhow::ensure!(calls > 0, "--calls must be > 0");
            anyhow::ensure!(reach.is_finite() && reach > 0.0, "--reach must be > 0");
            warn_if_debug();
            let qpnet = model
                .map(|path| {
                    planner::qpnet::QpNet::load(&path, &planner::qp::QpSpec::default(), "reach")
                })
                .transpose()?;
            let report = tools::bench_qp::bench_qp(calls, seed, reach, qpnet)?;
            println!("bench qp: {calls} random instances, seed {seed}, reach {reach}\n");
            print!("{}", tools::bench_qp::to_markdown(&report));
            write_json(json, &report)?;
        }
        Command::Bench {
            what:
                Bench::Jitter {
                    seconds,
                    rounds,
                    cpu,
                    priority,
                    out,
                },
        } => {
            anyhow::ensure!(
                seconds.is_finite() && seconds >= 1.0,
                "--seconds must be >= 1"
            );
            anyhow::ensure!((1..=99).contains(&priority), "--priority must be 1..=99");
            warn_if_debug();
            let exe = std::env::current_exe().context("locating the vocam binary")?;
            anyhow::ensure!(rounds >= 1, "--rounds must be >= 1");
            let cfg = tools::bench_jitter::JitterConfig {
                seconds,
                rounds,
                cpu,
                priority,
                bin_dir: exe.parent().map(PathBuf::from).unwrap_or_default(),
                out_dir: out.clone(),
            };
            let result = tools::bench_jitter::bench_jitter(&cfg)?;
            println!(
                "bench jitter: {seconds} s per loop and load condition in {rounds} alternating rounds, loops on CPU {cpu} at SCHED_FIFO {priority}\n"
            );
            print!("{}", tools::bench_jitter::to_markdown(&result.rows));
            for row in &result.rows {
                for line in &row.realtime_refusals {
                    println!("WARNING ({}): {line}", row.what);
                }
            }
            write_json(Some(out.join("jitter.json")), &result.rows)?;
            tools::bench_jitter::plot(
                "1 kHz loop wake-up latency after the deadline",
                &result.histograms,
                &out.join("jitter.svg"),
            )?;
            println!("plot: {}", out.join("jitter.svg").display());
        }
        Command::Bench {
            what:
                Bench::Planner {
                    seconds,
                    rate_hz,
                    tasks,
                    out,
                },
        } => {
            anyhow::ensure!(
                seconds.is_finite() && seconds >= 1.0,
                "--seconds must be >= 1"
            );
            warn_if_debug();
            let exe = std::env::current_exe().context("locating the vocam binary")?;
            let cfg = tools::bench_planner::PlannerBenchConfig {
                seconds,
                rate_hz,
                tasks,
                bin_dir: exe.parent().map(PathBuf::from).unwrap_or_default(),
                out_dir: out.clone(),
            };
            let rows = tools::bench_planner::bench_planner(&cfg)?;
            println!(
                "bench planner: {seconds} s per run, planner at {rate_hz} Hz, live stack in real time\n"
            );
            print!("{}", tools::bench_planner::to_markdown(&rows));
            for row in &rows {
                for line in &row.realtime_refusals {
                    println!("WARNING ({}): {line}", row.what);
                }
            }
            write_json(Some(out.join("planner.json")), &rows)?;
        }
        Command::Bench {
            what:
                Bench::Render {
                    urdf,
                    scene,
                    sizes,
                    frames,
                    steps,
                    json,
                },
        } => {
            anyhow::ensure!(frames > 0 && steps > 0, "--frames and --steps must be > 0");
            warn_if_debug();
            let scene = plant_sim::scene::SceneConfig::from_file(&scene)?;
            let rows = tools::bench_render::bench_render(&urdf, &scene, &sizes, frames, steps)?;
            println!("bench render: {frames} frames per size, {steps} physics steps\n");
            print!("{}", tools::bench_render::to_markdown(&rows));
            write_json(json, &rows)?;
        }
    }
    Ok(())
}

fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("vocam: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
