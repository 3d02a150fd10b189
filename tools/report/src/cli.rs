//! `vocam report`: the run report printed with its files written.

use std::path::{Path, PathBuf};

use crate::run::{latest_run, run_report};

/// The latency and event report of a supervised run (default: the newest in runs/).
#[derive(Debug, clap::Args)]
pub struct ReportArgs {
    pub run_dir: Option<PathBuf>,
}

impl ReportArgs {
    pub fn run(self) -> anyhow::Result<()> {
        let run_dir = match self.run_dir {
            Some(d) => d,
            None => latest_run(Path::new("runs"))?,
        };
        print_run_report(&run_dir)
    }
}

/// Writes a run's report files and prints its table.
pub fn print_run_report(run_dir: &Path) -> anyhow::Result<()> {
    let report = run_report(run_dir)?;
    print!("{}", report.to_markdown());
    println!("report: {}", run_dir.join("report.html").display());
    Ok(())
}
