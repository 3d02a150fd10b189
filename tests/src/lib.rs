//! Integration tests of vocam that run several crates and processes together; this library
//! holds what those tests share: paths, the stack's binaries, a guard for a running
//! process that cleans up after it, the wait for processes' heartbeats, the lockstep
//! planner and controller, the flange's distance from a point, the waits on a
//! supervised run's event logs, and the committed encoder's measured accuracy.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use shm_schema::{StackNames, subscriber};

/// The committed encoder's p95 cube-position error on held-out unoccluded images (m):
/// 7.39 cm (MODELS.md, "Issue 30, fourth part"). The bound of every unoccluded frame's
/// estimate in the process tests, of the vision-set test's mean estimate, and of the
/// evaluation's reach to the encoder's estimate beyond the network's own.
pub const ENCODER_P95_M: f64 = 0.075;

/// The repository's root.
pub fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// Width and height (pixels) of the frames the default scene's camera renders.
pub fn camera_size() -> (u32, u32) {
    let scene = plant_sim::scene::SceneConfig::from_file(asset("scene.toml")).unwrap();
    (scene.camera.width, scene.camera.height)
}

/// Absolute path of a file under the repository's `assets/` folder.
pub fn asset(name: &str) -> PathBuf {
    repo().join("assets").join(name)
}

/// A binary of the workspace, built next to this test (`cargo test --workspace` builds
/// every process; a lone `cargo test -p vocam-tests` needs `cargo build` first).
pub fn binary(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("the test knows its own path");
    // target/<profile>/deps/<test> -> target/<profile>/<name>
    let path = exe
        .parent()
        .and_then(Path::parent)
        .expect("test binaries live in target/<profile>/deps")
        .join(name);
    assert!(
        path.exists(),
        "{} is not built; run `cargo build --bins` (or the whole `cargo test --workspace`)",
        path.display()
    );
    path
}

/// Held by the test whose stack runs: one stack at a time in a test binary. The machine is
/// the stack's, as on a real-time bench: two stacks on two cores starve each other's loops
/// (their controllers share a core and a priority, a lockstep stack runs flat out), and
/// the plant's brakes engage mid-motion, which is not what a test of one stack checks.
static MACHINE: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Stack names private to this test process and tag, and the machine to this test's stack
/// alone until the test ends (the test that holds the machine waits for the test before
/// it). The stack's shared-memory files are removed when the test drops them (at its end:
/// declared first, dropped last).
pub fn stack_names(tag: &str) -> TestStack {
    // A test that failed holding the machine still ended: its stack is gone.
    let machine = MACHINE.lock().unwrap_or_else(|e| e.into_inner());
    TestStack {
        names: StackNames::new(format!("vt{}_{tag}_", std::process::id()), "vocam"),
        _machine: Some(machine),
    }
}

/// A test's stack names (dereferences to [`StackNames`]); not `Clone`, so only the end of
/// the test removes the files and lets the next test's stack run.
pub struct TestStack {
    names: StackNames,
    /// None for a stack beside another of the same test ([`TestStack::beside`]).
    _machine: Option<std::sync::MutexGuard<'static, ()>>,
}

impl TestStack {
    /// Names for a second stack of this test, running beside this one on the machine this
    /// one holds.
    pub fn beside(&self, tag: &str) -> TestStack {
        TestStack {
            names: StackNames::new(format!("vt{}_{tag}_", std::process::id()), "vocam"),
            _machine: None,
        }
    }
}

impl std::ops::Deref for TestStack {
    type Target = StackNames;
    fn deref(&self) -> &StackNames {
        &self.names
    }
}

impl Drop for TestStack {
    fn drop(&mut self) {
        self.names.remove_shared_memory_files();
    }
}

/// A running process of a stack; killed when dropped (e.g. when the test fails), and its
/// stack's shared-memory files removed then if the test failed.
pub struct StackProcess {
    pub child: Child,
    names: StackNames,
    /// The binary's name, for the post-mortem of a failed test.
    name: String,
}

impl StackProcess {
    /// Starts binary `name` with `--prefix`/`--root` of `names` and `args`, from the
    /// repository's root (so default asset paths resolve).
    pub fn start(name: &str, names: &StackNames, args: &[&str]) -> Self {
        let mut all = vec![
            "--prefix",
            names.prefix.as_str(),
            "--root",
            names.root.as_str(),
        ];
        all.extend_from_slice(args);
        Self::start_raw(name, names, &all)
    }

    /// Starts binary `name` with exactly `args` (for commands whose stack flags come after
    /// a subcommand); `names` is the stack it works on, cleaned up at the end.
    pub fn start_raw(name: &str, names: &StackNames, args: &[&str]) -> Self {
        Self::start_raw_with_env(name, names, args, &[])
    }

    /// [`Self::start_raw`] with extra environment variables (inherited by its children).
    pub fn start_raw_with_env(
        name: &str,
        names: &StackNames,
        args: &[&str],
        env: &[(&str, &str)],
    ) -> Self {
        let child = Command::new(binary(name))
            .current_dir(repo())
            .args(args)
            .envs(env.iter().copied())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap_or_else(|e| panic!("starting {name}: {e}"));
        Self {
            child,
            names: names.clone(),
            name: name.to_string(),
        }
    }

    pub fn exited(&mut self) -> bool {
        self.child.try_wait().expect("waiting on a child").is_some()
    }

    /// Sends SIGTERM (an orderly stop).
    pub fn terminate(&self) {
        // SAFETY: kill(2) with a pid we own and a valid signal.
        unsafe { libc::kill(self.child.id() as libc::pid_t, libc::SIGTERM) };
    }

    /// What the process's stdout and stderr hold now, without waiting: a child it started
    /// may still hold the pipes open after it ended.
    fn available_output(&mut self) -> String {
        fn drain(pipe: &mut (impl std::io::Read + std::os::fd::AsRawFd), out: &mut Vec<u8>) {
            // SAFETY: fcntl(2) on a pipe the caller owns.
            unsafe { libc::fcntl(pipe.as_raw_fd(), libc::F_SETFL, libc::O_NONBLOCK) };
            let mut buf = [0u8; 4096];
            while let Ok(n @ 1..) = pipe.read(&mut buf) {
                out.extend_from_slice(&buf[..n]);
            }
        }
        let mut out = Vec::new();
        if let Some(stdout) = self.child.stdout.as_mut() {
            drain(stdout, &mut out);
        }
        if let Some(stderr) = self.child.stderr.as_mut() {
            drain(stderr, &mut out);
        }
        String::from_utf8_lossy(&out).into_owned()
    }

    /// Waits for a clean exit; returns stdout followed by stderr.
    pub fn finish(&mut self) -> String {
        use std::io::Read as _;
        let mut out = String::new();
        if let Some(mut stdout) = self.child.stdout.take() {
            stdout.read_to_string(&mut out).expect("reading stdout");
        }
        if let Some(mut stderr) = self.child.stderr.take() {
            stderr.read_to_string(&mut out).expect("reading stderr");
        }
        let status = self.child.wait().expect("waiting on a child");
        assert!(status.success(), "process failed ({status}): {out}");
        out
    }
}

impl Drop for StackProcess {
    fn drop(&mut self) {
        // A failed test says how each of its processes had ended, or that it still ran,
        // and what it wrote (it may have said why it stopped, or where it hung).
        let ended = std::thread::panicking().then(|| self.child.try_wait());
        let _ = self.child.kill();
        let _ = self.child.wait();
        if let Some(ended) = ended {
            let ended = match ended {
                Ok(Some(status)) => format!("had ended ({status})"),
                Ok(None) => "still ran: killed".to_string(),
                Err(e) => format!("unknown ({e})"),
            };
            let output = self.available_output();
            eprintln!(
                "{} (pid {}) {ended}; its output:\n{output}",
                self.name,
                self.child.id()
            );
        }
        // A failing test leaves no shared memory behind. A passing one may go on using
        // the stack (its own ports, a restarted process): removing the files now would
        // break the services under it.
        if std::thread::panicking() {
            self.names.remove_shared_memory_files();
        }
    }
}

/// The arguments of `vocam supervise` on stack description `config`, run folder `run`.
pub fn supervise_args<'a>(config: &'a Path, run: &'a Path) -> [&'a str; 5] {
    [
        "supervise",
        "--config",
        config.to_str().expect("a UTF-8 path"),
        "--run-dir",
        run.to_str().expect("a UTF-8 path"),
    ]
}

/// `vocam supervise --config CONFIG --run-dir RUN` and `extra`, from the repository's root,
/// with `env` set for it and its children (`names`: the stack it runs, cleaned up at the end).
pub fn start_supervisor(
    names: &StackNames,
    config: &Path,
    run: &Path,
    extra: &[&str],
    env: &[(&str, &str)],
) -> StackProcess {
    let mut args = supervise_args(config, run).to_vec();
    args.extend_from_slice(extra);
    StackProcess::start_raw_with_env("vocam", names, &args, env)
}

/// A temporary folder removed when dropped, unless the test failed or
/// `VOCAM_KEEP_TEST_DIRS` is set (to read a passing run's logs beside a failing one's).
pub struct TempDir(pub PathBuf);

impl TempDir {
    pub fn new(tag: &str) -> Self {
        let dir = std::env::temp_dir().join(format!("vocam-{tag}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("creating a temporary folder");
        Self(dir)
    }

    pub fn path(&self, name: &str) -> PathBuf {
        self.0.join(name)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        // A failed test keeps its files (run folders, logs) for the post-mortem.
        if std::thread::panicking() || std::env::var_os("VOCAM_KEEP_TEST_DIRS").is_some() {
            eprintln!("kept for inspection: {}", self.0.display());
        } else {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
}

/// Waits (at most 60 s) until each of `processes` has sent a heartbeat on `names`' stack.
pub fn wait_for_heartbeats(names: &StackNames, processes: &[&str]) {
    use shm_schema::Channel;
    use shm_schema::messages::Heartbeat;
    let node = names.node().unwrap();
    let beats = subscriber::<Heartbeat>(&node, names, Channel::Heartbeat).unwrap();
    let mut seen = vec![false; processes.len()];
    let give_up = std::time::Instant::now() + std::time::Duration::from_secs(60);
    while seen.iter().any(|s| !s) {
        assert!(
            std::time::Instant::now() < give_up,
            "no heartbeat from {processes:?}: {seen:?}"
        );
        while let Some(b) = beats.receive().unwrap() {
            let name = String::from_utf8_lossy(&b.payload().process);
            for (k, p) in processes.iter().enumerate() {
                seen[k] |= name.trim_end_matches('\0') == *p;
            }
        }
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
}

/// The flange's position at joint positions `q`.
pub fn flange(model: &robot_model::Model, q: &[f64]) -> [f64; 3] {
    let mut data = robot_model::Data::new(model);
    robot_model::forward_kinematics(model, &mut data, q);
    data.frame_in_world[model.tip_frame().0].translation.into()
}

pub fn distance(a: [f64; 3], b: [f64; 3]) -> f64 {
    (0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f64>().sqrt()
}

/// The lockstep planner: the committed reaching network, 4 plans per simulated second (one
/// per plan horizon), its files in `run_dir` if given.
pub fn start_lockstep_planner(names: &StackNames, run_dir: Option<&Path>) -> StackProcess {
    let mut args = vec![
        "--lockstep".to_string(),
        "--rate-hz".into(),
        "4".into(),
        "--model".into(),
        "models/qpnet-reach.safetensors".into(),
    ];
    if let Some(dir) = run_dir {
        args.extend(["--run-dir".into(), dir.display().to_string()]);
    }
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    StackProcess::start("planner", names, &args)
}

/// The controller in lockstep with the plant: at each state on the planner's
/// `plan_period_s` grid (0.25 s: [`start_lockstep_planner`]'s) it waits for the plan made
/// from that state, so a run is the same whatever the machine's speed; its files in
/// `run_dir` if given.
pub fn start_lockstep_controller(
    names: &StackNames,
    plan_period_s: &str,
    run_dir: Option<&Path>,
) -> StackProcess {
    let mut args = vec!["--lockstep", "--lockstep-plan-period-s", plan_period_s];
    if let Some(dir) = run_dir {
        args.extend(["--run-dir", dir.to_str().expect("a UTF-8 path")]);
    }
    StackProcess::start("rt-controller", names, &args)
}

/// The plant in lockstep without its camera (no rendering thread), then `args`.
pub fn start_lockstep_plant(names: &StackNames, args: &[&str]) -> StackProcess {
    let mut all = vec!["--lockstep", "--no-camera"];
    all.extend_from_slice(args);
    StackProcess::start("plant-sim", names, &all)
}

/// The stack tests' scenario of two targets, the second reached for at `second_at_s`
/// (linear interpolation between them), `duration_s` long.
pub fn two_targets(duration_s: f64, second_at_s: f64) -> String {
    format!(
        "duration_s = {duration_s:?}\nseed = 4\ninterpolation = \"linear\"\n\
         [[target]]\nt = 0.0\nposition = [0.55, -0.25, 0.45]\n\
         [[target]]\nt = {second_at_s:?}\nposition = [0.6, 0.15, 0.5]\n"
    )
}

/// Polls `path` (every 20 ms, for up to 90 s) until `found` accepts its text; returns the
/// text. Fails with `what` and `missing` (what never appeared) once the time is up.
fn poll_file(
    path: &Path,
    what: &str,
    missing: &dyn Fn() -> String,
    found: &dyn Fn(&str) -> bool,
) -> String {
    let give_up = Instant::now() + Duration::from_secs(90);
    loop {
        let text = std::fs::read_to_string(path).unwrap_or_default();
        if found(&text) {
            return text;
        }
        assert!(
            Instant::now() < give_up,
            "{what}: {} never appeared in {}:\n{text}",
            missing(),
            path.display()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Polls `path` until it contains `needle` `count` times; returns the text.
pub fn wait_for(path: &Path, needle: &str, count: usize, what: &str) -> String {
    poll_file(path, what, &|| format!("'{needle}' x{count}"), &|text| {
        text.matches(needle).count() >= count
    })
}

/// Polls `path` until `needles` appear in that order after byte `from` of it; returns the
/// text. Mode changes may pass through other modes (a stale state for a cycle or two), so
/// the tests look for the transitions that matter in order, not for exact neighbours.
pub fn wait_for_sequence(path: &Path, from: usize, needles: &[&str], what: &str) -> String {
    let missing = || format!("{needles:?} in order after byte {from}");
    poll_file(path, what, &missing, &|text| {
        let mut at = from.min(text.len());
        needles.iter().all(|needle| match text[at..].find(needle) {
            Some(k) => {
                at += k + needle.len();
                true
            }
            None => false,
        })
    })
}

/// The pid of the last start of `process` in the events log.
pub fn last_pid(events: &str, process: &str) -> i32 {
    events
        .lines()
        .rev()
        .find(|l| {
            l.contains(&format!("{process}: started, pid"))
                || l.contains(&format!("{process}: restarted, pid"))
        })
        .and_then(|l| l.rsplit(' ').next())
        .and_then(|p| p.parse().ok())
        .unwrap_or_else(|| panic!("no start of {process} in:\n{events}"))
}

/// Whether process `pid` runs: it exists and is not a zombie (a killed process whose
/// parent died is reaped by the container's init whenever that gets to it).
pub fn alive(pid: i32) -> bool {
    // SAFETY: signal 0 only checks that the process exists.
    let exists = unsafe { libc::kill(pid, 0) == 0 };
    let zombie = std::fs::read_to_string(format!("/proc/{pid}/stat")).is_ok_and(|stat| {
        // The state follows the parenthesised name, which may hold spaces.
        stat.rfind(')')
            .and_then(|k| stat[k + 1..].split_whitespace().next())
            .is_some_and(|state| state == "Z" || state == "X")
    });
    exists && !zombie
}
