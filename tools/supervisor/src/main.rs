//! `vocam-stack`: the supervisor's commands alone ([`supervisor::cli::StackCommand`]), so
//! a stack starts without building the training and evaluation tools (`tools/stack up`
//! runs this). The `vocam` command has the same commands beside its tools.

use std::process::ExitCode;

use clap::Parser;

#[derive(Parser)]
#[command(
    name = "vocam-stack",
    about = "vocam: run a stack of processes and look at it (the supervisor)",
    version
)]
struct Cli {
    #[command(subcommand)]
    command: supervisor::cli::StackCommand,
}

fn main() -> ExitCode {
    match Cli::parse().command.run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("vocam-stack: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
