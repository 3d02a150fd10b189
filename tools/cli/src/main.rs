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
    Datagen(learning::datagen::DatagenArgs),
    EvalOffline(learning::eval_offline::EvalOfflineArgs),
    Eval(evaluation::eval::EvalArgs),
    Dagger(evaluation::aggregate::DaggerArgs),
    Supervise(supervisor::cli::SuperviseArgs),
    Soak(supervisor::cli::SoakArgs),
    Report(report::cli::ReportArgs),
    Status(supervisor::cli::StatusArgs),
    Kill(supervisor::cli::KillArgs),
    /// Train a network.
    #[command(subcommand)]
    Train(learning::train::TrainCommand),
    /// Benchmarks (figures for BENCHMARKS.md).
    #[command(subcommand)]
    Bench(bench::BenchCommand),
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Model(a) => a.run(),
        Command::Snapshot(a) => a.run(),
        Command::HandPlan(a) => a.run(),
        Command::Datagen(a) => a.run(),
        Command::EvalOffline(a) => a.run(),
        Command::Eval(a) => a.run(),
        Command::Dagger(a) => a.run(),
        Command::Supervise(a) => a.run(),
        Command::Soak(a) => a.run(),
        Command::Report(a) => a.run(),
        Command::Status(a) => a.run(),
        Command::Kill(a) => a.run(),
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
