//! The `vocam` command: argument parsing and dispatch only. Each subcommand's arguments and
//! code live in the crate of its job (inspect, bench, learning, supervisor, report).

use std::process::ExitCode;

use clap::{Parser, Subcommand};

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
    Model(inspect::model_report::ModelArgs),
    Snapshot(inspect::snapshot::SnapshotArgs),
    HandPlan(bench::hand_plan::HandPlanArgs),
    Datagen(Datagen),
    EvalOffline(learning::eval_offline::EvalOfflineArgs),
    Eval(evaluation::eval::EvalArgs),
    Dagger(evaluation::aggregate::DaggerArgs),
    #[command(flatten)]
    Stack(supervisor::cli::StackCommand),
    Replay(recorder::replay::ReplayArgs),
    /// Train a network.
    #[command(subcommand)]
    Train(learning::train::TrainCommand),
    /// Benchmarks (figures for BENCHMARKS.md).
    #[command(subcommand)]
    Bench(bench::BenchCommand),
}

/// Generate training data: the QPNet data set (bi-level solutions; the default), with
/// `images` the encoder's labelled RGB-D images, with `vision` the vision QPNet's set.
#[derive(clap::Args)]
#[command(args_conflicts_with_subcommands = true)]
struct Datagen {
    #[command(subcommand)]
    images: Option<DatagenKind>,
    #[command(flatten)]
    qp: learning::datagen::DatagenArgs,
}

#[derive(Subcommand)]
enum DatagenKind {
    /// Labelled RGB-D images for the perception encoder, rendered by the plant's camera.
    Images(imaging::ImageDatagenArgs),
    /// The vision QPNet's data set: a reaching set's goals replaced by the image embedding
    /// of each sample's scene (rendered by the live camera, encoded by the encoder).
    Vision(imaging::vision_set::VisionDatagenArgs),
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Model(a) => a.run(),
        Command::Snapshot(a) => a.run(),
        Command::HandPlan(a) => a.run(),
        Command::Datagen(Datagen {
            images: Some(DatagenKind::Images(a)),
            ..
        }) => a.run(),
        Command::Datagen(Datagen {
            images: Some(DatagenKind::Vision(a)),
            ..
        }) => a.run(),
        Command::Datagen(Datagen { qp, .. }) => qp.run(),
        Command::EvalOffline(a) => a.run(),
        Command::Eval(a) => a.run(),
        Command::Dagger(a) => a.run(),
        Command::Stack(c) => c.run(),
        Command::Replay(a) => a.run(),
        Command::Train(c) => c.run(),
        Command::Bench(c) => c.run(),
    }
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
