//! `vocam report`, and what the command-line crates share: the run report printed with its
//! files written, JSON figures written whole, the warning that a debug build measures
//! nothing worth quoting.

use std::path::{Path, PathBuf};

use anyhow::Context;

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

/// Writes `value` as JSON to `path`, if one is given (atomically: whole or not at all).
pub fn write_json_to(path: Option<&Path>, value: &impl serde::Serialize) -> anyhow::Result<()> {
    if let Some(path) = path {
        realtime::report::write_json(path, value)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

/// Says so when this is a debug build (whose timings are no benchmark figures).
pub fn warn_if_debug_build() {
    if cfg!(debug_assertions) {
        eprintln!("vocam: warning: this is a debug build; benchmark figures need --release");
    }
}

/// The folder of the running binary, where its sibling binaries are.
pub fn bin_dir() -> anyhow::Result<PathBuf> {
    let exe = std::env::current_exe().context("locating the vocam binary")?;
    Ok(exe.parent().map(PathBuf::from).unwrap_or_default())
}
