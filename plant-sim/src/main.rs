//! plant-sim binary: runs the simulated arm and its sensors on the stack's channels until
//! stopped (SIGINT/SIGTERM), a step count, or the scenario's end; then prints its timing
//! report, and writes it as JSON: `plant-sim-summary.json` in its run folder
//! (`--run-dir`) and the file `--stats-out` names.

use std::path::PathBuf;
use std::sync::atomic::AtomicBool;

use anyhow::Context;
use clap::Parser;
use mujoco_rs::prelude::*;
use plant_sim::process::{PlantOptions, RunReport, run};
use plant_sim::scenario::Scenario;
use plant_sim::scene::{SceneConfig, scene_model};
use realtime::cli::{LoopArgs, StackArgs};
use shm_schema::messages::{RELEASE_WATCH_NS, SafetyCounters, contact};

#[derive(Parser)]
#[command(
    about = "The simulated KUKA LBR iiwa 14 (MuJoCo) with motion capture and an RGB-D camera"
)]
struct Args {
    /// Robot description (URDF).
    #[arg(long, default_value = "assets/iiwa14.urdf")]
    urdf: PathBuf,
    /// Scene description (TOML).
    #[arg(long, default_value = "assets/scene.toml")]
    scene: PathBuf,
    /// Scenario script (TOML); without one the cube holds still where the scene puts it.
    #[arg(long)]
    scenario: Option<PathBuf>,
    #[command(flatten)]
    stack: StackArgs,
    /// The physics thread's core and SCHED_FIFO priority (real-time mode: memory locked
    /// too; without them the plant runs at normal priority, wherever the kernel puts it).
    #[command(flatten)]
    placement: LoopArgs,
    /// Step only when the command answering the latest state arrived (or after the
    /// scene's lockstep timeout): deterministic and as fast as the stack can go.
    #[arg(long)]
    lockstep: bool,
    /// Stop after this many physics steps.
    #[arg(long)]
    max_steps: Option<u64>,
    /// Seed of the sensor noise and of the scenario's random mode (default: the scenario's).
    #[arg(long)]
    seed: Option<u64>,
    /// Do not render camera frames.
    #[arg(long)]
    no_camera: bool,
    /// Write the run report (timing percentiles, counts) as JSON to this file.
    #[arg(long)]
    stats_out: Option<PathBuf>,
    /// Describe the MuJoCo scene and exit.
    #[arg(long)]
    describe: bool,
}

fn main() -> std::process::ExitCode {
    realtime::cli::main_of("plant-sim", run_main)
}

fn run_main() -> anyhow::Result<()> {
    let args = Args::parse();
    let scene = SceneConfig::from_file(&args.scene)?;
    let mut scenario = match &args.scenario {
        Some(path) => Scenario::from_file(path, &scene)?,
        None => Scenario::hold(&scene),
    };
    if args.describe {
        return describe(&args, &scenario.apply_to_scene(&scene));
    }
    if let Some(seed) = args.seed {
        scenario.seed = seed;
    }
    let options = PlantOptions {
        urdf: args.urdf.clone(),
        seed: scenario.seed,
        scene,
        scenario,
        names: args.stack.names(),
        lockstep: args.lockstep,
        max_steps: args.max_steps,
        camera: !args.no_camera,
        run_dir: args.stack.run_dir.clone(),
        cpu: args.placement.cpu,
        priority: args.placement.priority.unwrap_or(0),
    };
    args.stack.create_run_dir()?;
    eprintln!(
        "plant-sim: {} mode, prefix '{}', root '{}'{}",
        if args.lockstep {
            "lockstep"
        } else {
            "real-time 1 kHz"
        },
        args.stack.prefix,
        args.stack.root,
        args.scenario
            .as_ref()
            .map(|p| format!(", scenario {}", p.display()))
            .unwrap_or_default()
    );
    let stop = AtomicBool::new(false);
    let report = run(&options, &stop, &mut |line| eprintln!("plant-sim: {line}"))?;
    print_report(&report);
    // The exit summary: `--stats-out` where asked, and `plant-sim-summary.json` in the run
    // folder (`vocam report` reads the simulated-to-wall-time ratio and the missed
    // deadlines from it).
    let summary = args
        .stack
        .run_dir
        .as_ref()
        .map(|dir| dir.join("plant-sim-summary.json"));
    for path in args.stats_out.iter().chain(&summary) {
        realtime::report::write_json(path, &report_json(&report))
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

fn print_report(r: &RunReport) {
    println!(
        "plant-sim: stopped ({:?}) after {} steps ({:.3} s simulated in {:.3} s of wall time, {:.3}x real time): {} frames, {} motion-capture measurements, {} rejected commands, brakes engaged {} times",
        r.stop,
        r.physics.steps,
        r.physics.sim_time_s,
        r.physics.wall_time_s,
        sim_to_wall(r),
        r.physics.frames,
        r.physics.mocap_measurements,
        r.physics.rejected_commands,
        r.physics.brake_engagements
    );
    println!("  {}", safety_line(&r.physics.safety));
    if r.physics.foreign_commands > 0 {
        println!(
            "  {} commands ignored as meant for another run",
            r.physics.foreign_commands
        );
    }
    if r.physics.lockstep_steps_unanswered > 0 {
        println!(
            "  {} lockstep steps taken without the answering command (not deterministic)",
            r.physics.lockstep_steps_unanswered
        );
    }
    if r.dropped_events > 0 {
        println!(
            "  {} log events dropped (event queue full)",
            r.dropped_events
        );
    }
    for line in r.totals.lines(Some(&r.physics.missed_deadlines)) {
        println!("{line}");
    }
}

/// The safety counters in a line: contacts by kind, limit steps, largest acceleration.
fn safety_line(s: &SafetyCounters) -> String {
    let contacts: Vec<String> = contact::NAMES
        .iter()
        .zip(&s.contact_steps)
        .map(|(name, n)| format!("{name} {n}"))
        .collect();
    let (joint, a) = realtime::largest(&s.max_acceleration);
    let (release_joint, release_a) = realtime::largest(&s.release_max_acceleration);
    format!(
        "safety: contact steps {}; {} steps at a joint limit, {} above a velocity limit; largest joint acceleration {a:.1} rad/s^2 (joint {}); {} brake releases, largest acceleration in the {} s after one {release_a:.2} rad/s^2 (joint {}), {} steps there without a fresh command",
        contacts.join(", "),
        s.joint_limit_steps,
        s.velocity_limit_steps,
        joint + 1,
        s.brake_releases,
        RELEASE_WATCH_NS as f64 * 1e-9,
        release_joint + 1,
        s.release_steps_without_command
    )
}

/// Simulated over wall time (1: real time; 0 without wall time).
fn sim_to_wall(r: &RunReport) -> f64 {
    if r.physics.wall_time_s > 0.0 {
        r.physics.sim_time_s / r.physics.wall_time_s
    } else {
        0.0
    }
}

fn report_json(r: &RunReport) -> serde_json::Value {
    serde_json::json!({
        "stop": format!("{:?}", r.stop),
        "steps": r.physics.steps,
        "sim_time_s": r.physics.sim_time_s,
        "wall_time_s": r.physics.wall_time_s,
        "sim_to_wall": sim_to_wall(r),
        "frames": r.physics.frames,
        "mocap_measurements": r.physics.mocap_measurements,
        "rejected_commands": r.physics.rejected_commands,
        "foreign_commands": r.physics.foreign_commands,
        "brake_engagements": r.physics.brake_engagements,
        "lockstep_steps_unanswered": r.physics.lockstep_steps_unanswered,
        "safety": {
            "contact_steps": contact::NAMES.iter().zip(&r.physics.safety.contact_steps).map(|(k, n)| (k.to_string(), serde_json::json!(n))).collect::<serde_json::Map<_, _>>(),
            "joint_limit_steps": r.physics.safety.joint_limit_steps,
            "velocity_limit_steps": r.physics.safety.velocity_limit_steps,
            "max_acceleration": r.physics.safety.max_acceleration,
            "brake_releases": r.physics.safety.brake_releases,
            "release_max_acceleration": r.physics.safety.release_max_acceleration,
            "release_steps_without_command": r.physics.safety.release_steps_without_command,
        },
        "dropped_events": r.dropped_events,
        "dropped_samples": r.totals.dropped_samples,
        "transfer_errors": r.totals.transfer_errors,
        "realtime_refusals": r.totals.realtime_refusals,
        "missed_deadlines": r.physics.missed_deadlines,
        "metrics_ns": r.totals.metrics_ns.iter().map(|(name, p)| (name.to_string(), serde_json::to_value(p).unwrap_or_default())).collect::<serde_json::Map<_, _>>(),
    })
}

fn describe(args: &Args, scene: &SceneConfig) -> anyhow::Result<()> {
    let model = scene_model(&args.urdf, scene).context("building the scene")?;
    println!(
        "MuJoCo {}: {} bodies, {} geoms, {} joints (nq {}), {} cameras, {} mocap bodies, timestep {} s",
        mujoco_rs::mujoco_version(),
        model.nbody(),
        model.ngeom(),
        model.njnt(),
        model.nq(),
        model.ncam(),
        model.nmocap(),
        model.opt().timestep
    );
    for body in 0..model.nbody() as usize {
        let name = model
            .id_to_name(MjtObjBase::mjOBJ_BODY, body)
            .unwrap_or("?");
        println!(
            "  body {body:2} {name:16} mass {:.3} kg",
            model.body_mass()[body]
        );
    }
    Ok(())
}
