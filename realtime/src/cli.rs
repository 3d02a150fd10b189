//! What vocam's commands share, whichever crate holds them: JSON figures written whole to
//! a file given on the command line, the warning that a debug build measures nothing worth
//! quoting, the folder of the running binary (where its sibling process binaries are); and
//! what every process's command line has: the stack it joins ([`StackArgs`]), where its
//! loop runs ([`LoopArgs`]) and its `main` ([`main_of`]).

use std::path::{Path, PathBuf};

/// A file a command could not write, named.
#[derive(Debug, thiserror::Error)]
#[error("cannot write {path}: {source}")]
pub struct WriteError {
    pub path: PathBuf,
    #[source]
    pub source: std::io::Error,
}

/// Writes `value` as JSON to `path`, if one is given (atomically: whole or not at all).
pub fn write_json_to(path: Option<&Path>, value: &impl serde::Serialize) -> Result<(), WriteError> {
    match path {
        Some(path) => crate::report::write_json(path, value).map_err(|source| WriteError {
            path: path.to_path_buf(),
            source,
        }),
        None => Ok(()),
    }
}

/// Says so when this is a debug build (whose timings are no benchmark figures).
pub fn warn_if_debug_build() {
    if cfg!(debug_assertions) {
        eprintln!("vocam: warning: this is a debug build; benchmark figures need --release");
    }
}

/// The folder of the running binary, where its sibling binaries are.
pub fn bin_dir() -> std::io::Result<PathBuf> {
    let exe = std::env::current_exe()?;
    Ok(exe.parent().map(PathBuf::from).unwrap_or_default())
}

/// The arguments every process of a stack takes (clap `flatten`): which stack it joins and
/// where its files go. The supervisor passes them to each process it starts.
#[derive(Debug, Clone, clap::Args)]
pub struct StackArgs {
    /// iceoryx2 prefix of the stack's shared-memory files.
    #[arg(long, default_value = "vocam_")]
    pub prefix: String,
    /// Root of the stack's service names.
    #[arg(long, default_value = "vocam")]
    pub root: String,
    /// Folder for the process's files: its timing log (`<process>.hlog`, one interval a
    /// second), its event log and its summary.
    #[arg(long)]
    pub run_dir: Option<PathBuf>,
}

impl StackArgs {
    /// The stack's names (prefix and service root).
    pub fn names(&self) -> shm_schema::StackNames {
        shm_schema::StackNames::new(self.prefix.clone(), self.root.clone())
    }

    /// Creates the run folder, if one is given.
    pub fn create_run_dir(&self) -> Result<(), WriteError> {
        match &self.run_dir {
            Some(dir) => std::fs::create_dir_all(dir).map_err(|source| WriteError {
                path: dir.clone(),
                source,
            }),
            None => Ok(()),
        }
    }
}

/// Where a process's loop thread runs (clap `flatten`): its core and SCHED_FIFO priority,
/// each overriding the process's settings when given.
#[derive(Debug, Clone, Copy, clap::Args)]
pub struct LoopArgs {
    /// Pin the loop thread to this CPU.
    #[arg(long)]
    pub cpu: Option<usize>,
    /// SCHED_FIFO priority of the loop thread, 1..=99 (0: none).
    #[arg(long, value_parser = clap::value_parser!(i32).range(0..=99))]
    pub priority: Option<i32>,
}

impl LoopArgs {
    /// Puts the arguments given over the settings' core and priority.
    pub fn override_settings(&self, cpu: &mut Option<usize>, priority: &mut i32) {
        if self.cpu.is_some() {
            *cpu = self.cpu;
        }
        if let Some(p) = self.priority {
            *priority = p;
        }
    }
}

/// [`LoopArgs`] accepted and ignored (hidden from the help): for the processes that run at
/// normal priority wherever the kernel puts them (the recorder, the view, the link), which
/// the supervisor may still start with a core and a priority.
#[derive(Debug, Clone, Copy, clap::Args)]
pub struct IgnoredLoopArgs {
    #[arg(long = "cpu", hide = true)]
    pub cpu: Option<usize>,
    #[arg(long = "priority", hide = true)]
    pub priority: Option<i32>,
}

/// A process's `main`: runs `run`, and on an error prints it (with its causes) as
/// `<process>: error: ...` and exits with failure.
pub fn main_of(process: &str, run: impl FnOnce() -> anyhow::Result<()>) -> std::process::ExitCode {
    match run() {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("{process}: error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
