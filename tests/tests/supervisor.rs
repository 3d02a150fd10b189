//! The supervised stack in real time (`vocam supervise`): killing the planner and then the
//! controller with SIGKILL, the stack recovers (told by the supervisor's events, the
//! controller's mode changes and the plant's brakes, not by waiting a guessed time), no
//! command beyond the limits reaches the plant, and an orderly stop leaves no process and
//! no shared-memory file behind. Bad stack descriptions fail at once, named.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use shm_schema::messages::RobotState;
use shm_schema::{Channel, StackNames, publisher, subscriber};
use supervisor::supervise::{StackSpec, SuperviseOptions};
use vocam_tests::{
    StackProcess, TempDir, alive, binary, last_pid, repo, stack_names, start_supervisor,
    supervise_args, wait_for, wait_for_sequence,
};

fn stack_config(prefix: &str, scenario: &Path, planner_args: &str) -> String {
    let text = std::fs::read_to_string(repo().join("assets/stack.toml")).unwrap();
    text.replace("prefix = \"vocam_\"", &format!("prefix = \"{prefix}\""))
        .replace(
            "args = [\"--scenario\", \"scenarios/reach.toml\"]",
            &format!("args = [\"--scenario\", \"{}\"]", scenario.display()),
        )
        .replace("args = [\"--task\", \"reach\"]", planner_args)
}

/// The default stack on this test's prefix with the reaching planner, running scenario
/// `text` (written to `file` in `dir`); returns the stack description's path.
fn reaching_stack(dir: &TempDir, prefix: &str, file: &str, text: &str) -> PathBuf {
    let scenario = dir.path(file);
    std::fs::write(&scenario, text).unwrap();
    write_stack(dir, prefix, &scenario, "args = [\"--task\", \"reach\"]")
}

/// [`stack_config`] written to `stack.toml` in `dir`; returns its path.
fn write_stack(dir: &TempDir, prefix: &str, scenario: &Path, planner_args: &str) -> PathBuf {
    let config = dir.path("stack.toml");
    std::fs::write(&config, stack_config(prefix, scenario, planner_args)).unwrap();
    config
}

/// `vocam supervise` on the reaching stack holding one target for 600 s, in `dir`, with
/// `env` set for it and its children: (stack description, run folder, the supervisor).
fn supervise_reaching(
    dir: &TempDir,
    names: &StackNames,
    env: &[(&str, &str)],
) -> (PathBuf, PathBuf, StackProcess) {
    let config = reaching_stack(
        dir,
        &names.prefix,
        "scenario.toml",
        "duration_s = 600.0\nseed = 1\ninterpolation = \"step\"\n[[target]]\nt = 0.0\nposition = [0.55, 0.2, 0.45]\n",
    );
    // A killed planner comes back after 400 ms, longer than a plan's 0.25 s horizon, so its
    // last plan always runs out first and the controller must hold: with the default
    // 100 ms a fast restart could beat the horizon, and whether the hold happens would
    // depend on the machine's load.
    let text = std::fs::read_to_string(&config).unwrap();
    let at = text
        .find("name = \"planner\"")
        .expect("a planner in the stack");
    let (head, planner) = text.split_at(at);
    assert!(planner.contains("backoff_ms = 100"), "{planner}");
    std::fs::write(
        &config,
        format!(
            "{head}{}",
            planner.replacen("backoff_ms = 100", "backoff_ms = 400", 1)
        ),
    )
    .unwrap();
    let run = dir.path("run");
    let supervisor = start_supervisor(names, &config, &run, &[], env);
    (config, run, supervisor)
}

/// The arm did not jump when the brakes let go: its acceleration over one plant step, at
/// every step of the 0.2 s after each release (the plant's own count, not the observer's
/// samples), stayed within the plans' largest bound. The plans may command that bound from
/// their first knot, and an arm on such a plan follows it to within 0.2% (MuJoCo's
/// integration; `rt-controller/tests/controller.rs` holds tracking at the bound to 1%):
/// hence 1% over it. The defects this guards against made 4.1 and 4.26 rad/s^2 (a blend
/// into tracking, a blend from the old arm's holding torque), 1.6x the bound.
/// On a failure it prints the run's timeline (`run`'s `timeline.log`, every process's
/// events merged): which release it was, and what the controller did around it.
fn assert_no_jump_at_a_release(o: &report::outcome::Observation, run: &Path) {
    let a_max = trajectory_qp::qp::REFERENCE_A_MAX
        .iter()
        .fold(0.0f64, |m, a| m.max(*a));
    let (joint, a) = realtime::largest(&o.release_max_acceleration);
    assert!(
        a < 1.01 * a_max,
        "jump at a release: {a} rad/s² at joint {} (plans allow {a_max}): {:?}; {} steps in the release windows without a fresh command\ntimeline:\n{}",
        joint + 1,
        o.release_max_acceleration,
        o.release_steps_without_command,
        std::fs::read_to_string(run.join("timeline.log")).unwrap_or_default()
    );
}

#[test]
fn killed_processes_are_restarted_and_the_stack_recovers() {
    let names = stack_names("sup");
    let dir = TempDir::new("supervisor");
    let (config, run, mut supervisor) = supervise_reaching(&dir, &names, &[]);
    let events_path = run.join("events.log");
    let events = wait_for(&events_path, "all processes up", 1, "start");
    let node = names.node().unwrap();
    let states = subscriber::<RobotState>(&node, &names, Channel::RobotState).unwrap();
    let controller_events = run.join("rt-controller/rt-controller-events.log");
    wait_for_sequence(&controller_events, 0, &["-> track"], "first plan tracked");

    // The planner dies: the controller holds when the plan runs out, the planner comes
    // back, tracking resumes.
    let planner = last_pid(&events, "planner");
    let before_kill = std::fs::read_to_string(&controller_events).unwrap().len();
    // SAFETY: kill(2) on a process of this test's stack.
    unsafe { libc::kill(planner, libc::SIGKILL) };
    let events = wait_for(&events_path, "planner: recovered", 1, "planner restart");
    assert!(
        events.contains("planner: died (signal 9 (KILL))"),
        "{events}"
    );
    assert!(!alive(planner));
    wait_for_sequence(
        &controller_events,
        before_kill,
        &["track -> hold (the plan ran past its horizon)", "-> track"],
        "tracking after the restart",
    );
    // `vocam status` shows the restart and each process's last saved latency.
    let spec = StackSpec::from_file(&config).unwrap();
    let table = supervisor::supervise::status(&spec, Some(&run)).unwrap();
    let row = |process: &str| {
        table
            .lines()
            .find(|l| l.starts_with(&format!("| {process} |")))
            .unwrap_or_else(|| panic!("no {process} in:\n{table}"))
            .to_string()
    };
    assert!(row("planner").contains("| running | 1 |"), "{table}");
    assert!(row("planner").contains("compute p99"), "{table}");
    // The mode column says what the watchdog does (tracking, normally; a stale state can
    // show for a cycle or two).
    assert!(row("rt-controller").contains("| running | 0 | "), "{table}");
    assert!(
        ["| track |", "| hold", "| stale-state hold"]
            .iter()
            .any(|m| row("rt-controller").contains(m)),
        "{table}"
    );
    assert!(
        row("rt-controller").contains("wake-up lateness p99"),
        "{table}"
    );

    // The controller dies: the plant brakes, the controller comes back and releases them.
    let controller = last_pid(&events, "rt-controller");
    // SAFETY: as above.
    unsafe { libc::kill(controller, libc::SIGKILL) };
    let events = wait_for(
        &events_path,
        "rt-controller: recovered",
        1,
        "controller restart",
    );
    assert!(
        events.contains("rt-controller: died (signal 9 (KILL))"),
        "{events}"
    );
    assert!(!alive(controller));
    let plant_log = wait_for(
        &run.join("plant-sim.log"),
        "brakes released",
        2,
        "brakes released",
    );
    assert!(plant_log.contains("brakes engaged"), "{plant_log}");
    // The new controller tracks the planner's plans again.
    // Each instance has its own folder: the restarted controller writes to `.restart1`.
    let new_events = run.join("rt-controller.restart1/rt-controller-events.log");
    wait_for_sequence(
        &new_events,
        0,
        &["-> track"],
        "tracking with the new controller",
    );

    // No command beyond the limits reached the plant in all this.
    let mut last = None;
    let give_up = Instant::now() + Duration::from_secs(10);
    while last.is_none() && Instant::now() < give_up {
        while let Some(s) = states.receive().unwrap() {
            last = Some(*s.payload());
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let last = last.expect("robot states");
    assert_eq!(last.rejected_commands, 0, "commands the plant refused");

    // The plant dies: the controller sees no new state and holds where it was; the plant
    // is restarted from its defined safe start (the start posture, on its brakes).
    let plant = last_pid(&events, "plant-sim");
    // SAFETY: as above.
    unsafe { libc::kill(plant, libc::SIGKILL) };
    let events = wait_for(&events_path, "plant-sim: recovered", 1, "plant restart");
    assert!(
        events.contains("plant-sim: died (signal 9 (KILL))"),
        "{events}"
    );
    wait_for(&new_events, "-> stale-state hold", 1, "stale-state hold");
    let plant_log = wait_for(
        &run.join("plant-sim.log"),
        "brakes released",
        3,
        "new plant released",
    );
    assert!(plant_log.matches("brakes released").count() >= 3);
    // The controller sees the state count start again: it starts afresh in the hold, as a
    // new controller would (the old plan and the old arm's holding torque would pull the
    // new arm to the old arm's place), until the planner plans from the new states.
    wait_for_sequence(
        &new_events,
        0,
        &["the plant restarted (robot state 0 after", "-> track"],
        "tracking after the plant restart",
    );

    // A stopped (hung) planner sends no heartbeat: it is killed and restarted.
    let before_stop = std::fs::read_to_string(&new_events).unwrap().len();
    let planner = last_pid(&events, "planner");
    // SAFETY: as above.
    unsafe { libc::kill(planner, libc::SIGSTOP) };
    let events = wait_for(
        &events_path,
        "planner: recovered",
        2,
        "hung planner restarted",
    );
    assert!(events.contains("planner: no heartbeat for"), "{events}");
    assert!(!alive(planner));
    // The controller tracks the new planner's plans (so it has planned before the stop,
    // and its metrics reach the report: a process killed within its first second has
    // written no interval yet).
    wait_for_sequence(
        &new_events,
        before_stop,
        &["track -> hold (the plan ran past its horizon)", "-> track"],
        "tracking the restarted planner",
    );

    // An orderly stop: every process ends, nothing is left in /dev/shm.
    drop(states);
    drop(node);
    supervisor.terminate();
    let out = supervisor.finish();
    let events = std::fs::read_to_string(&events_path).unwrap();
    assert!(
        events.contains("stopping: SIGINT/SIGTERM"),
        "{events}\n{out}"
    );
    for process in ["plant-sim", "rt-controller", "planner"] {
        assert!(!alive(last_pid(&events, process)), "{process} still runs");
        assert!(events.contains(&format!("{process}: stopped")), "{events}");
    }
    let left: Vec<String> = std::fs::read_dir("/dev/shm")
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with(&names.prefix))
        .collect();
    assert!(left.is_empty(), "left in /dev/shm: {left:?}");
    // The report merges every instance's logs and counts the faults.
    let report = report::run::run_report(&run).unwrap();
    let row = |process: &str, metric: &str| {
        report
            .rows
            .iter()
            .find(|r| r.process == process && r.metric == metric)
            .unwrap_or_else(|| panic!("no {process} {metric} in the report"))
            .clone()
    };
    assert!(row("rt-controller", "wake_latency").ns.count > 1000);
    assert!(row("planner", "compute").ns.count > 0);
    assert_eq!(row("planner", "compute").budget_ns, Some(2_000_000));
    // The plant's exit summary (the restarted instance's; the killed one wrote none) and
    // the budgets judged at the top, the command lag's among them.
    assert!(
        report
            .plant
            .iter()
            .any(|p| p.steps > 0 && p.wall_time_s > 0.0),
        "{:?}",
        report.plant
    );
    assert!(row("plant-sim", "command_lag").ns.count > 1000);
    // Plans followed have their sensor-to-torque samples (one at each plan's first command;
    // a killed planner's last plans are in no planner.hlog, so the counts are not compared).
    assert!(row("rt-controller", "sensor_to_torque").ns.count > 0);
    for budget in [
        "controller wake-up",
        "plant steps",
        "commands answered",
        "planner compute",
        "motion-capture measurement to torque",
    ] {
        assert!(
            report
                .budgets
                .iter()
                .any(|b| b.name.starts_with(budget) && b.met.is_some()),
            "no verdict on '{budget}': {:?}",
            report.budgets
        );
    }
    let markdown = std::fs::read_to_string(run.join("report.md")).unwrap();
    assert!(markdown.contains("## Budgets"), "{markdown}");
    assert!(
        report.deaths.contains(&("planner".to_string(), 2)),
        "{:?}",
        report.deaths
    );
    assert!(
        report.restarts.contains(&("plant-sim".to_string(), 1)),
        "{:?}",
        report.restarts
    );
    for file in ["report.md", "report.json", "latency.svg", "report.html"] {
        assert!(run.join(file).is_file(), "{file}");
    }
    // Neither the controller's restart nor the plant's made the arm jump when the brakes
    // let go (a blend from the old arm's holding torque did, before the controller started
    // afresh on a restarted plant), and no limit was broken.
    let o = report.observation.as_ref().expect("outcome.json");
    eprintln!(
        "{} brake releases, largest acceleration after one {:?} rad/s², {} steps there without a fresh command",
        o.brake_releases, o.release_max_acceleration, o.release_steps_without_command
    );
    assert!(o.brake_releases >= 2, "{o:?}");
    assert_no_jump_at_a_release(o, &run);
    assert_eq!(o.rejected_commands, 0);
    assert_eq!(o.commands_beyond_effort, 0);
    assert_eq!(o.plans_beyond_bounds, 0);
}

#[test]
fn a_loop_that_stalls_while_its_process_beats_on_is_killed_and_restarted() {
    // The test hook stalls the controller's loop 2 s after it starts; its main thread
    // keeps sending heartbeats, so only the loop's pass count shows the hang.
    let names = stack_names("stall");
    let dir = TempDir::new("stall");
    let (_, run, mut supervisor) = supervise_reaching(
        &dir,
        &names,
        &[(realtime::setup::STALL_LOOP_VAR, "rt-controller:2.0")],
    );
    let events_path = run.join("events.log");
    let events = wait_for(&events_path, "all processes up", 1, "start");
    let stalled = last_pid(&events, "rt-controller");
    let events = wait_for_sequence(
        &events_path,
        0,
        &[
            "rt-controller: loop stalled: its heartbeats go on but its loop has not advanced",
            "rt-controller: died (signal 9 (KILL))",
            "rt-controller: restarted, pid",
            "rt-controller: recovered",
        ],
        "the stalled loop found, killed and restarted",
    );
    assert!(!alive(stalled));
    // Nobody else was taken for hung: their loops advance.
    for other in ["plant-sim", "planner"] {
        assert!(
            !events.contains(&format!("{other}: loop stalled")),
            "{events}"
        );
    }
    supervisor.terminate();
    supervisor.finish();
}

#[test]
fn peers_killed_in_the_middle_of_a_transfer_take_none_of_their_neighbours_with_them() {
    // The test hook kills the controller holding a robot state it received (2 s after each
    // start) and the plant holding a robot state it loaned (5 s after its start). Both are
    // restarted; nobody else dies, of a failed transfer or anything else.
    let names = stack_names("midxfer");
    let dir = TempDir::new("midxfer");
    let (_, run, mut supervisor) = supervise_reaching(
        &dir,
        &names,
        &[(
            realtime::setup::DIE_IN_TRANSFER_VAR,
            "rt-controller:2.0,plant-sim:5.0",
        )],
    );
    let events_path = run.join("events.log");
    let events = wait_for(&events_path, "all processes up", 1, "start");
    let planner = last_pid(&events, "planner");
    let first_plant = last_pid(&events, "plant-sim");
    wait_for_sequence(
        &events_path,
        0,
        &[
            "rt-controller: died (signal 9 (KILL))",
            "rt-controller: recovered",
        ],
        "the controller killed mid-transfer and restarted",
    );
    let events = wait_for_sequence(
        &events_path,
        0,
        &["plant-sim: died (signal 9 (KILL))", "plant-sim: recovered"],
        "the plant killed mid-transfer and restarted",
    );
    assert!(!alive(first_plant));
    assert!(alive(planner), "the planner lives on:\n{events}");
    let deaths: Vec<&str> = events.lines().filter(|l| l.contains(": died")).collect();
    assert!(
        deaths
            .iter()
            .all(|l| l.contains("died (signal 9 (KILL))") && !l.contains("planner")),
        "only the hook's kills: {deaths:?}"
    );
    supervisor.terminate();
    supervisor.finish();
    // The planner, the only process never killed, ran on the same instance throughout and
    // says how many transfers it survived.
    let summary = std::fs::read_to_string(run.join("planner/planner-summary.json")).unwrap();
    let summary: serde_json::Value = serde_json::from_str(&summary).unwrap();
    eprintln!(
        "planner survived {} failed transfer(s); deaths: {deaths:?}",
        summary["transfer_errors"]
    );
    assert!(summary["transfer_errors"].is_u64(), "{summary}");
}

#[test]
fn a_process_that_fails_at_start_fails_the_start_with_its_error() {
    let names = stack_names("supbad");
    let dir = TempDir::new("supervisor-bad");
    let config = write_stack(
        &dir,
        &names.prefix,
        &repo().join("scenarios/reach.toml"),
        "args = [\"--model\", \"models/missing.safetensors\"]",
    );
    let run = dir.path("run");
    let out = std::process::Command::new(binary("vocam"))
        .current_dir(repo())
        .args(supervise_args(&config, &run))
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        text.contains("planner ended (exit status 1) before its first heartbeat"),
        "{text}"
    );
    assert!(text.contains("missing.safetensors"), "{text}");
    // The processes started before it were stopped again.
    let events = std::fs::read_to_string(run.join("events.log")).unwrap();
    assert!(events.contains("rt-controller: stopped"), "{events}");
    assert!(events.contains("plant-sim: stopped"), "{events}");
    names.remove_shared_memory_files();
}

#[test]
fn bad_stack_descriptions_are_refused_with_file_line_and_field() {
    let text = std::fs::read_to_string(repo().join("assets/stack.toml")).unwrap();
    let bin_dir: PathBuf = binary("vocam").parent().unwrap().to_path_buf();
    let path = Path::new("stack.toml");
    StackSpec::from_toml(&text, path)
        .unwrap()
        .check_binaries(&bin_dir)
        .unwrap();
    // A binary is checked once the processes to start are chosen (the view's only with
    // --view): the description itself reads.
    let misnamed = StackSpec::from_toml(
        &text.replacen("name = \"planner\"", "name = \"plannr\"", 1),
        path,
    )
    .unwrap();
    let err = misnamed.check_binaries(&bin_dir).unwrap_err().to_string();
    assert!(
        err.contains("stack.toml") && err.contains("'plannr'") && err.contains("no such program"),
        "{err}"
    );
    for (from, to, expect) in [
        ("cpu = 1", "cpu = 64", "process[1] ('plant-sim').cpu: 64"),
        ("priority = 60", "priority = 150", "priority: 150"),
        (
            "restart = \"always\"",
            "restart = \"sometimes\"",
            "sometimes",
        ),
        ("backoff_ms = 100", "backoff_ms = 100\nbackof = 1", "backof"),
        (
            "stop_timeout_ms = 3000",
            "stop_timeout_ms = = 3000",
            "line 10",
        ),
    ] {
        assert!(text.contains(from), "{from}");
        let err = StackSpec::from_toml(&text.replacen(from, to, 1), path)
            .err()
            .unwrap_or_else(|| panic!("{to} accepted"))
            .to_string();
        assert!(err.contains("stack.toml"), "{err}");
        assert!(err.contains(expect), "{expect}: {err}");
    }
}

#[test]
fn stacks_on_two_domains_are_checked_and_split_by_domain() {
    let text = std::fs::read_to_string(repo().join("assets/stack-link.toml")).unwrap();
    let path = Path::new("stack-link.toml");
    let spec = StackSpec::from_toml(&text, path).unwrap();
    let planner = spec.processes.iter().find(|p| p.name == "planner").unwrap();
    assert_eq!(spec.names_of(planner).prefix, "vocamremote_");
    let domains: Vec<String> = spec.domain_names().into_iter().map(|n| n.prefix).collect();
    assert_eq!(domains, ["vocam_", "vocamremote_"]);
    // One host's share: only the remote domain's processes, and only its files cleaned.
    let mut remote = spec.clone();
    remote.select_domain("remote").unwrap();
    let names: Vec<&str> = remote.processes.iter().map(|p| p.name.as_str()).collect();
    assert_eq!(names, ["planner", "link-remote"]);
    let domains: Vec<String> = remote
        .domain_names()
        .into_iter()
        .map(|n| n.prefix)
        .collect();
    assert_eq!(domains, ["vocamremote_"]);
    let err = spec
        .clone()
        .select_domain("elsewhere")
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("--domain elsewhere: no such domain") && err.contains("main, remote"),
        "{err}"
    );
    for (from, to, expect) in [
        (
            "domain = \"remote\"\nargs = [\"--task\"",
            "domain = \"remot\"\nargs = [\"--task\"",
            "process[3] ('planner').domain: 'remot': no such domain (the stack has main, remote)",
        ),
        (
            "prefix = \"vocamremote_\"",
            "prefix = \"vocam_remote_\"",
            "domain[0] ('remote').prefix: 'vocam_remote_' and domain 'main''s 'vocam_': one begins the other",
        ),
        (
            "name = \"remote\"",
            "name = \"main\"",
            "domain[0] ('main').name: named twice",
        ),
    ] {
        assert!(text.contains(from), "{from}");
        let err = StackSpec::from_toml(&text.replacen(from, to, 1), path)
            .err()
            .unwrap_or_else(|| panic!("{to} accepted"))
            .to_string();
        assert!(
            err.contains("stack-link.toml") && err.contains(expect),
            "{expect}: {err}"
        );
    }
}

#[test]
fn a_scenario_given_is_the_plants_even_when_the_stack_names_none() {
    let text = std::fs::read_to_string(repo().join("assets/stack.toml")).unwrap();
    let bin_dir: PathBuf = binary("vocam").parent().unwrap().to_path_buf();
    let path = Path::new("stack.toml");
    let options = |text: &str, scenario: Option<&str>| SuperviseOptions {
        spec: StackSpec::from_toml(text, path).unwrap(),
        bin_dir: bin_dir.clone(),
        run_dir: PathBuf::from("runs/unused"),
        scenario: scenario.map(PathBuf::from),
        duration: None,
        urdf: repo().join("assets/iiwa14.urdf"),
    };
    let plant = |o: &SuperviseOptions| {
        let p = o
            .spec
            .processes
            .iter()
            .find(|p| p.name == "plant-sim")
            .unwrap();
        o.process_args(p, None)
    };
    // The stack's own scenario, replaced by the one given.
    let o = options(&text, Some("scenarios/push.toml"));
    assert_eq!(plant(&o), ["--scenario", "scenarios/push.toml"]);
    assert_eq!(
        o.scenario_path(),
        Some(PathBuf::from("scenarios/push.toml"))
    );
    // A plant without a scenario in the stack: the one given is added, not ignored, and
    // it is also where the scheduled faults come from.
    let bare = text.replace(
        "args = [\"--scenario\", \"scenarios/reach.toml\"]",
        "args = []",
    );
    assert_ne!(bare, text);
    let o = options(&bare, Some("scenarios/faults.toml"));
    assert_eq!(plant(&o), ["--scenario", "scenarios/faults.toml"]);
    assert_eq!(
        o.scenario_path(),
        Some(PathBuf::from("scenarios/faults.toml"))
    );
    o.check_scenario().unwrap();
    let controller = o
        .spec
        .processes
        .iter()
        .find(|p| p.name == "rt-controller")
        .unwrap();
    assert!(
        o.process_args(controller, None).is_empty(),
        "only the plant runs the scenario"
    );
    assert!(plant(&options(&bare, None)).is_empty());
    // A stack without a plant cannot run a scenario: refused, naming it.
    let start = bare.find("[[process]]\nname = \"plant-sim\"").unwrap();
    let end = bare[start + 1..].find("[[process]]").unwrap() + start + 1;
    let no_plant = format!("{}{}", &bare[..start], &bare[end..]);
    let err = options(&no_plant, Some("scenarios/faults.toml"))
        .check_scenario()
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("scenarios/faults.toml") && err.contains("no plant-sim"),
        "{err}"
    );
}

#[test]
fn after_a_crashed_run_the_next_starts_cleanly() {
    let names = stack_names("supcrash");
    let dir = TempDir::new("supervisor-crash");
    let config = write_stack(
        &dir,
        &names.prefix,
        &repo().join("scenarios/reach.toml"),
        "args = [\"--task\", \"reach\"]",
    );
    let start =
        |run: &Path| StackProcess::start_raw("vocam", &names, &supervise_args(&config, run));
    let pids_of = |events: &str| -> Vec<i32> {
        ["recorder", "plant-sim", "rt-controller", "planner"]
            .iter()
            .map(|p| last_pid(events, p))
            .collect()
    };
    let all_gone = |pids: &[i32], what: &str| {
        let give_up = Instant::now() + Duration::from_secs(30);
        while pids.iter().any(|p| alive(*p)) {
            assert!(Instant::now() < give_up, "{what}: processes still run");
            std::thread::sleep(Duration::from_millis(10));
        }
    };
    let shm_files = || {
        std::fs::read_dir("/dev/shm")
            .unwrap()
            .flatten()
            .filter(|e| e.file_name().to_string_lossy().starts_with(&names.prefix))
            .count()
    };
    // The supervisor alone is killed: its children get SIGTERM from the kernel and stop.
    let first = dir.path("run1");
    let mut lone = start(&first);
    let events = wait_for(
        &first.join("events.log"),
        "all processes up",
        1,
        "first start",
    );
    let pids = pids_of(&events);
    lone.child.kill().unwrap();
    lone.child.wait().unwrap();
    all_gone(&pids, "after the supervisor's death");
    // Everything is killed at once: nobody cleans up, the iceoryx2 nodes are left dead.
    let second = dir.path("run2");
    let mut crashed = start(&second);
    let events = wait_for(
        &second.join("events.log"),
        "all processes up",
        1,
        "second start",
    );
    let pids = pids_of(&events);
    for pid in &pids {
        // SAFETY: kill(2) on processes of this test's stack.
        unsafe { libc::kill(*pid, libc::SIGKILL) };
    }
    crashed.child.kill().unwrap();
    crashed.child.wait().unwrap();
    all_gone(&pids, "after SIGKILL");
    assert!(shm_files() > 1, "the crash left nothing to clean");
    // And one shared-memory object as a kill between its creation's `shm_open` and its
    // `ftruncate` leaves it: empty, owner-write only, last changed when the run crashed
    // (here: set to just over `HALF_CREATED_AFTER` before, as for a start that follows a
    // crash by that long; a start sooner removes it at once if iceoryx2 lists no node of
    // the stack alive, and otherwise waits until it is that old:
    // tools/supervisor/tests/clean_up.rs). Opened by root, iceoryx2 0.10 waits on it for
    // its size without end, and so would the dead node's clean-up.
    let connection = std::fs::read_dir("/dev/shm")
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .find(|p| {
            let name = p.file_name().unwrap().to_string_lossy();
            name.starts_with(&names.prefix) && name.ends_with(".connection")
        })
        .expect("a connection of the crashed run");
    let emptied = std::fs::File::options()
        .write(true)
        .open(&connection)
        .unwrap();
    emptied.set_len(0).unwrap();
    emptied
        .set_modified(
            std::time::SystemTime::now()
                - supervisor::supervise::HALF_CREATED_AFTER
                - Duration::from_secs(1),
        )
        .unwrap();
    drop(emptied);
    std::fs::set_permissions(
        &connection,
        std::os::unix::fs::PermissionsExt::from_mode(0o200),
    )
    .unwrap();
    // The next run on the same stack removes the dead nodes and starts cleanly.
    let third = dir.path("run3");
    let mut next = start(&third);
    let events = wait_for(
        &third.join("events.log"),
        "all processes up",
        1,
        "third start",
    );
    let cleaned: u64 = events
        .lines()
        .find(|l| l.contains("dead node(s)"))
        .and_then(|l| l.split("resources of ").nth(1))
        .and_then(|r| r.split(' ').next())
        .and_then(|n| n.parse().ok())
        .unwrap();
    assert!(cleaned >= 3, "{events}");
    assert!(
        events.contains("removed 1 shared-memory object(s) a kill left half-created"),
        "{events}"
    );
    assert!(!connection.exists());
    next.terminate();
    next.finish();
    assert_eq!(shm_files(), 0, "files left after the orderly stop");
}

/// The scheduled-fault scenario of `scheduled_faults_...`: two targets, a push, the
/// planner killed and later stopped for half a second, the controller killed.
const FAULT_SCENARIO: &str = r#"
duration_s = 14.0
seed = 1
interpolation = "step"

[[target]]
t = 0.0
position = [0.55, 0.0, 0.55]

[[target]]
t = 7.0
position = [0.6, 0.2, 0.5]

[[push]]
start_s = 5.0
duration_s = 0.2
body = "iiwa_link_4"
force = [0.0, 30.0, 0.0]

[[fault]]
at_s = 2.0
process = "planner"
signal = "KILL"

[[fault]]
at_s = 8.0
process = "planner"
signal = "STOP"
for_s = 0.5

[[fault]]
at_s = 10.0
process = "rt-controller"
signal = "KILL"
"#;

#[test]
fn scheduled_faults_are_injected_and_the_run_records_timeline_outcome_and_plots() {
    let names = stack_names("supfault");
    let dir = TempDir::new("supervisor-faults");
    let config = reaching_stack(&dir, &names.prefix, "faults.toml", FAULT_SCENARIO);
    let run = dir.path("run");
    // The plant ends the run at the scenario's end (ends_run): the supervisor exits.
    let mut supervisor = start_supervisor(&names, &config, &run, &[], &[]);
    let out = supervisor.finish();
    let events = std::fs::read_to_string(run.join("events.log")).unwrap();
    assert!(
        events.contains("stopping: plant-sim ended cleanly"),
        "{events}\n{out}"
    );
    // The plant's end of its scenario is no death (the run report counts the deaths).
    assert!(
        events.contains("plant-sim: ended (exit status 0)"),
        "{events}"
    );
    assert!(!events.contains("plant-sim: died"), "{events}");
    // Each fault was sent as scheduled and the stack recovered from it.
    let position = |text: &str, needle: &str| {
        text.find(needle)
            .unwrap_or_else(|| panic!("'{needle}' not in:\n{text}"))
    };
    let kill_planner = position(&events, "fault: SIGKILL to planner");
    assert!(kill_planner < position(&events, "planner: recovered"));
    let stop_planner = position(&events, "fault: SIGSTOP to planner");
    assert!(stop_planner < position(&events, "fault: SIGCONT to planner"));
    assert!(
        !events.contains("planner: no heartbeat for"),
        "a 0.5 s stop is within the heartbeat timeout:\n{events}"
    );
    let kill_controller = position(&events, "fault: SIGKILL to rt-controller");
    assert!(kill_controller < position(&events, "rt-controller: recovered"));

    // The timeline merges the processes' own events with the supervisor's, in order.
    let report = report::run::run_report(&run).unwrap();
    assert!(
        !report.deaths.iter().any(|(p, _)| p == "plant-sim"),
        "{:?}",
        report.deaths
    );
    let timeline: String = report.timeline.iter().map(|e| e.line() + "\n").collect();
    assert!(report.timeline.windows(2).all(|w| w[0].t_s <= w[1].t_s));
    let in_order = |needles: &[&str]| {
        let mut from = 0;
        for needle in needles {
            let at = timeline[from..]
                .find(needle)
                .unwrap_or_else(|| panic!("'{needle}' not after offset {from} in:\n{timeline}"));
            from += at + needle.len();
        }
    };
    in_order(&[
        // A killed planner's restart can be quicker than its last plan's horizon (the new
        // planner's plans continue it, without a hold); a 0.5 s stop is not.
        "supervisor: fault: SIGKILL to planner",
        "supervisor: planner: recovered",
        "plant-sim: push[0] starts",
        "plant-sim: push[0] ends",
        "supervisor: fault: SIGSTOP to planner",
        "rt-controller: cycle",
        "track -> hold (the plan ran past its horizon)",
        "rt-controller: cycle",
        "hold -> track",
        "supervisor: fault: SIGKILL to rt-controller",
        "plant-sim: brakes engaged",
        "plant-sim: brakes released",
    ]);
    // Events are stamped when they happen: the new controller's first command releases
    // the brakes, and its first plan may come just before or after that command.
    in_order(&[
        "supervisor: fault: SIGKILL to rt-controller",
        "rt-controller.restart1: cycle",
        "hold -> track",
    ]);
    assert!(
        timeline.contains("planner.restart1: task reach"),
        "{timeline}"
    );

    // The scenario outcome: both targets, with errors; no limit was broken; the arm was
    // released without a jump (no acceleration beyond the plans' largest bound).
    let o = report.observation.as_ref().expect("outcome.json");
    assert_eq!(o.targets.len(), 2, "{:?}", o.targets);
    assert!((o.targets[1].position[1] - 0.2).abs() < 0.01);
    assert!(o.targets.iter().all(|t| t.final_error_m.is_some()));
    for t in o.targets.iter().filter(|t| t.reached) {
        let reach = t.time_to_reach_s.unwrap();
        assert!(reach >= 0.0 && reach <= t.shown_s, "{t:?}");
        assert!(t.min_error_m.unwrap() < o.reach_tolerance_m);
    }
    assert_eq!(o.rejected_commands, 0);
    assert_eq!(o.commands_beyond_effort, 0);
    assert!(o.commands_seen > 1000, "{o:?}");
    assert_eq!(o.plans_beyond_bounds, 0);
    assert!(o.plans_seen > 20, "{o:?}");
    assert!(o.brake_releases >= 1, "{o:?}");
    assert_no_jump_at_a_release(o, &run);
    let md = std::fs::read_to_string(run.join("report.md")).unwrap();
    assert!(md.contains("## Scenario outcome"), "{md}");
    for file in [
        "timeline.log",
        "outcome.json",
        "tracking.csv",
        "lateness.svg",
        "distance.svg",
        "report.html",
    ] {
        assert!(run.join(file).is_file(), "{file}");
    }
    let html = std::fs::read_to_string(run.join("report.html")).unwrap();
    assert!(
        html.contains("SIGKILL planner"),
        "the plots mark the faults"
    );
    assert!(html.contains("plant-sim: push[0] starts"));
}

#[test]
fn a_scheduled_fault_for_an_unknown_process_fails_the_start_naming_it() {
    let names = stack_names("supfaultbad");
    let dir = TempDir::new("supervisor-fault-bad");
    let config = reaching_stack(
        &dir,
        &names.prefix,
        "faults.toml",
        "[[fault]]\nat_s = 1.0\nprocess = \"perception\"\nsignal = \"KILL\"\n",
    );
    let out = std::process::Command::new(binary("vocam"))
        .current_dir(repo())
        .args(supervise_args(&config, &dir.path("run")))
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(text.contains("faults.toml"), "{text}");
    assert!(text.contains("fault[0].process = 'perception'"), "{text}");
    // Nothing was started.
    assert!(!dir.path("run").join("events.log").exists(), "{text}");
}

#[test]
fn a_scenarios_task_is_the_planners_and_a_bad_one_is_refused_naming_the_file() {
    let bin_dir: PathBuf = binary("vocam").parent().unwrap().to_path_buf();
    // The planner's settings by absolute path: the test's working directory is not the
    // repository's.
    let planner_config = repo().join("assets/planner.toml");
    let text = std::fs::read_to_string(repo().join("assets/stack.toml"))
        .unwrap()
        .replace(
            "args = [\"--task\", \"reach\"]",
            &format!(
                "args = [\"--task\", \"reach\", \"--config\", \"{}\"]",
                planner_config.display()
            ),
        );
    let options = |scenario: &Path| SuperviseOptions {
        spec: StackSpec::from_toml(&text, Path::new("stack.toml")).unwrap(),
        bin_dir: bin_dir.clone(),
        run_dir: PathBuf::from("runs/unused"),
        scenario: Some(scenario.to_path_buf()),
        duration: None,
        urdf: repo().join("assets/iiwa14.urdf"),
    };
    let args_of = |o: &SuperviseOptions, name: &str, task| {
        let p = o.spec.processes.iter().find(|p| p.name == name).unwrap();
        o.process_args(p, task)
    };
    let task_flags = |args: &[String]| {
        args.windows(2)
            .filter(|w| w[0] == "--task")
            .map(|w| w[1].clone())
            .collect::<Vec<_>>()
    };
    // The pose scenario: the planner runs the pose task in place of the description's
    // reach, and its settings (read as the planner reads them) say so.
    let pose = options(&repo().join("scenarios/pose.toml"));
    let directions = pose.scenario_directions().unwrap();
    assert_eq!(directions.task, Some(planner::goal::TaskKind::Pose));
    assert_eq!(
        task_flags(&args_of(&pose, "planner", directions.task)),
        ["pose"]
    );
    assert!(task_flags(&args_of(&pose, "plant-sim", directions.task)).is_empty());
    let settings = pose.planner_settings(directions.task).unwrap().unwrap();
    assert_eq!(settings.task, planner::goal::TaskKind::Pose);
    // A scenario that names no task leaves the description's.
    let reach = options(&repo().join("scenarios/reach.toml"));
    let directions = reach.scenario_directions().unwrap();
    assert_eq!(directions.task, None);
    assert_eq!(task_flags(&args_of(&reach, "planner", None)), ["reach"]);
    // A task no planner has: refused with the file and the field.
    let dir = TempDir::new("supervisor-bad-task");
    let bad = dir.path("bad-task.toml");
    std::fs::write(
        &bad,
        "task = \"grasp\"\n[[target]]\nt = 0.0\nposition = [0.6, 0.0, 0.5]\n",
    )
    .unwrap();
    let err = options(&bad).scenario_directions().unwrap_err().to_string();
    assert!(
        err.contains("bad-task.toml") && err.contains("task = 'grasp'"),
        "{err}"
    );
}

/// What the run observer, judging orientations as the pose task does (the cube turned by
/// the planner's offset, 0.05 rad), makes of a cube placed where the flange is at `goal_q`
/// and of the robot states at `states`, each published and polled in turn.
fn observe_pose_target(
    tag: &str,
    goal_q: [f64; 7],
    states: &[[f64; 7]],
) -> report::outcome::Observation {
    use nalgebra::UnitQuaternion;
    use shm_schema::messages::TargetMeasurement;
    use supervisor::observer::{Observer, OrientationJudgement};
    let names = stack_names(tag);
    let dir = TempDir::new(tag);
    let node = names.node().unwrap();
    let targets = publisher::<TargetMeasurement>(&node, &names, Channel::Target).unwrap();
    let state_publisher = publisher::<RobotState>(&node, &names, Channel::RobotState).unwrap();
    let urdf = repo().join("assets/iiwa14.urdf");
    let model = robot_model::Model::from_urdf_file(&urdf).unwrap();
    let offset =
        robot_model::Pose::from_xyz_rpy([0.0; 3], [std::f64::consts::PI, 0.0, 0.0]).rotation;
    let mut observer = Observer::new(
        &node,
        &names,
        &urdf,
        &dir.path(""),
        realtime::clock::monotonic_ns(),
        0.05,
        Some(OrientationJudgement {
            pose_offset: offset,
            tolerance_rad: 0.05,
        }),
    )
    .unwrap();
    let mut data = robot_model::Data::new(&model);
    robot_model::forward_kinematics(&model, &mut data, &goal_q);
    let flange = data.frame_in_world[model.tip_frame().0];
    // The goal orientation is the cube's turned by the offset: the flange's at goal_q.
    let cube = UnitQuaternion::from_matrix(&(flange.rotation * offset.transpose()));
    targets
        .send_copy(TargetMeasurement::motion_capture(
            1,
            0,
            realtime::clock::monotonic_ns(),
            flange.translation.into(),
            [cube.w, cube.i, cube.j, cube.k],
        ))
        .unwrap();
    for (k, q) in states.iter().enumerate() {
        let seq = k as u64 + 1;
        state_publisher
            .send_copy(RobotState {
                seq,
                sim_time_ns: seq * 1_000_000,
                publish_time_ns: realtime::clock::monotonic_ns(),
                q: *q,
                ..Default::default()
            })
            .unwrap();
        observer.poll().unwrap();
    }
    observer.finish(realtime::clock::monotonic_ns()).unwrap().0
}

#[test]
fn the_observer_counts_a_pose_target_reached_only_with_the_flange_turned_to_it() {
    let q = [0.3, 0.5, -0.2, -1.1, 0.4, 0.7, 0.1];
    // The last joint turned 0.3 rad: it turns the flange about its own axis, so the flange
    // is at the goal's position but not in its orientation.
    let mut turned = q;
    turned[6] += 0.3;
    let o = observe_pose_target("observer-pose-turned", q, &[turned]);
    assert_eq!(o.targets.len(), 1, "{:?}", o.targets);
    let t = &o.targets[0];
    assert!(!t.reached, "{t:?}");
    assert!(t.final_error_m.unwrap() < 1e-9, "{t:?}");
    assert!((t.final_rotation_rad.unwrap() - 0.3).abs() < 1e-6, "{t:?}");
    // Turned to it afterwards: reached, at the second state.
    let o = observe_pose_target("observer-pose", q, &[turned, q]);
    assert_eq!((o.targets.len(), o.states_seen), (1, 2), "{:?}", o.targets);
    let t = &o.targets[0];
    assert!(t.reached, "{t:?}");
    assert!(t.final_rotation_rad.unwrap() < 1e-6, "{t:?}");
    assert!(t.min_rotation_rad.unwrap() < 1e-6, "{t:?}");
    assert!(
        o.reached_line().contains("0.05 rad"),
        "{}",
        o.reached_line()
    );
}
