//! `vocam kill` signals only the run's own process: the pid the events log names must be
//! a child of the run's supervisor (from `run.json`) at the moment of the signal, so a pid
//! recycled by another process after the run's one exited is refused, never signalled.

use std::path::{Path, PathBuf};
use std::process::{Child, Command};

use report::timeline::RunInfo;
use supervisor::supervise::{PidCheckError, verified_pid};

struct RunDir(PathBuf);

impl RunDir {
    /// A run folder whose events log says `planner` started as `pid`, and whose run.json
    /// names `supervisor` (None: a run of an older supervisor).
    fn new(tag: &str, pid: u32, supervisor: Option<u32>) -> Self {
        let dir = std::env::temp_dir().join(format!("vocam-kill-{tag}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(
            dir.join("events.log"),
            format!("     0.010 supervisor: starting\n     0.100 planner: started, pid {pid}\n"),
        )
        .unwrap();
        let info = RunInfo {
            unix_start_s: 0.0,
            monotonic_start_s: 0.0,
            prefix: "vocam_".into(),
            root: "vocam".into(),
            scenario: None,
            processes: vec!["planner".into()],
            supervisor_pid: supervisor,
        };
        std::fs::write(dir.join("run.json"), serde_json::to_string(&info).unwrap()).unwrap();
        Self(dir)
    }

    fn path(&self) -> &Path {
        &self.0
    }
}

impl Drop for RunDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn sleeper() -> Child {
    Command::new("sleep").arg("30").spawn().unwrap()
}

fn refusal(dir: &RunDir) -> PidCheckError {
    verified_pid(dir.path(), "planner")
        .unwrap_err()
        .downcast::<PidCheckError>()
        .unwrap()
}

#[test]
fn the_supervisors_own_child_is_accepted() {
    // This test plays the supervisor: the sleeper is its child.
    let mut child = sleeper();
    let dir = RunDir::new("ours", child.id(), Some(std::process::id()));
    assert_eq!(
        verified_pid(dir.path(), "planner").unwrap(),
        child.id() as i32
    );
    child.kill().unwrap();
    child.wait().unwrap();
}

#[test]
fn a_pid_that_is_not_the_supervisors_child_is_refused() {
    // The log's pid belongs to a live process whose parent is not the run's supervisor
    // (pid 1 here): what a recycled pid looks like.
    let mut child = sleeper();
    let dir = RunDir::new("recycled", child.id(), Some(1));
    let err = refusal(&dir);
    assert!(
        matches!(err, PidCheckError::NotOurs { supervisor: 1, .. }),
        "{err}"
    );
    assert!(
        err.to_string().contains("not the run's supervisor"),
        "{err}"
    );
    // Still alive: nothing was sent.
    assert!(child.try_wait().unwrap().is_none());
    child.kill().unwrap();
    child.wait().unwrap();
}

#[test]
fn an_exited_process_and_an_old_run_without_a_supervisor_pid_are_refused() {
    let mut child = sleeper();
    let pid = child.id();
    child.kill().unwrap();
    child.wait().unwrap();
    let gone = RunDir::new("gone", pid, Some(std::process::id()));
    assert!(
        matches!(refusal(&gone), PidCheckError::NotRunning { .. }),
        "{}",
        refusal(&gone)
    );
    let old = RunDir::new("old", std::process::id(), None);
    assert!(matches!(refusal(&old), PidCheckError::NoSupervisor { .. }));
}
