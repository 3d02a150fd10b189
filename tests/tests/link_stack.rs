//! The stack on two iceoryx2 domains joined by the Zenoh link (`assets/stack-link.toml`):
//! the planner in the second domain drives the arm to its targets in real time; killing
//! either end of the link makes the controller hold when the last plan runs out, and the
//! link's restart resumes tracking; a link that turns slow (a delaying relay between the
//! two tunnels) makes the plans arrive late, and the controller refuses and counts them
//! and holds until the link is fast again; with perception in the second domain instead
//! (`assets/stack-link-vision.toml`), the camera frames go out and the embeddings come
//! back, and the local planner's vision plans are tracked. No limit is broken throughout
//! (the plant's own counters). Told by the processes' events, counters and the plant's states, not by
//! waiting a guessed time.

use std::net::{SocketAddr, TcpListener};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use link::delay::DelayProxy;
use shm_schema::messages::{Plan, RobotState, source};
use shm_schema::{Channel, StackNames, subscriber};
use vocam_tests::{
    StackProcess, TempDir, alive, distance, flange, last_pid, repo, stack_names, start_supervisor,
    wait_for, wait_for_sequence,
};

/// A port no one listens on now.
fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free port")
}

/// `assets/<file>` (a stack on two domains) on the test's two prefixes, running `scenario`, the real-time
/// side listening on `listen`, the remote side connecting to `connect`; the recorder left
/// out. The links come back 400 ms after a death, longer than a plan's 0.25 s horizon, so
/// a killed link always makes the controller hold (a faster restart could beat the
/// horizon, and whether the hold happens would depend on the machine's load).
fn link_stack(
    file: &str,
    dir: &TempDir,
    main: &StackNames,
    remote: &StackNames,
    scenario: &str,
    listen: u16,
    connect: u16,
) -> PathBuf {
    let scenario_path = dir.path("scenario.toml");
    std::fs::write(&scenario_path, scenario).unwrap();
    let text = std::fs::read_to_string(repo().join("assets").join(file)).unwrap();
    let replace = |text: String, from: &str, to: &str| {
        assert!(text.contains(from), "{file} has no '{from}'");
        text.replace(from, to)
    };
    let mut text = replace(
        text,
        "prefix = \"vocam_\"",
        &format!("prefix = \"{}\"", main.prefix),
    );
    text = replace(
        text,
        "prefix = \"vocamremote_\"",
        &format!("prefix = \"{}\"", remote.prefix),
    );
    text = replace(
        text,
        "args = [\"--scenario\", \"scenarios/reach.toml\"]",
        &format!("args = [\"--scenario\", \"{}\"]", scenario_path.display()),
    );
    text = replace(
        text,
        "\"--listen\", \"tcp/127.0.0.1:7447\"",
        &format!("\"--listen\", \"tcp/127.0.0.1:{listen}\""),
    );
    text = replace(
        text,
        "\"--connect\", \"tcp/127.0.0.1:7447\"",
        &format!("\"--connect\", \"tcp/127.0.0.1:{connect}\""),
    );
    assert_eq!(text.matches("backoff_ms = 200").count(), 4, "{text}");
    // The recorder and plant keep theirs; the two links (the last two) get 400 ms.
    let at = text.find("name = \"link-rt\"").unwrap();
    let (head, links) = text.split_at(at);
    let text = format!(
        "{head}{}",
        links.replace("backoff_ms = 200", "backoff_ms = 400")
    );
    let config = dir.path("stack.toml");
    std::fs::write(&config, text).unwrap();
    config
}

fn supervise(dir: &TempDir, main: &StackNames, config: &Path) -> (PathBuf, StackProcess) {
    let run = dir.path("run");
    let supervisor = start_supervisor(main, config, &run, &["--no-record"], &[]);
    (run, supervisor)
}

/// Waits until the plant's states put the flange within `tolerance` of `goal`.
fn wait_until_near(main: &StackNames, goal: [f64; 3], tolerance: f64, what: &str) {
    let model = robot_model::Model::from_urdf_file(repo().join("assets/iiwa14.urdf")).unwrap();
    let node = main.node().unwrap();
    let states = subscriber::<RobotState>(&node, main, Channel::RobotState).unwrap();
    let give_up = Instant::now() + Duration::from_secs(90);
    let mut closest = f64::INFINITY;
    loop {
        while let Ok(Some(s)) = states.receive() {
            let d = distance(flange(&model, &s.q), goal);
            closest = closest.min(d);
            if d < tolerance {
                return;
            }
        }
        assert!(
            Instant::now() < give_up,
            "{what}: the flange never came within {tolerance} m of {goal:?} (closest {closest:.3} m)"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Stops the supervised run and returns its report, checking that nothing was broken.
fn stop_and_check_limits(run: &Path, mut supervisor: StackProcess) -> report::run::RunReport {
    supervisor.terminate();
    let out = supervisor.finish();
    let events = std::fs::read_to_string(run.join("events.log")).unwrap();
    assert!(
        events.contains("stopping: SIGINT/SIGTERM"),
        "{events}\n{out}"
    );
    let report = report::run::run_report(run).unwrap();
    let o = report.observation.as_ref().expect("outcome.json");
    assert_eq!(o.joint_limit_steps, 0, "{o:?}");
    assert_eq!(o.velocity_limit_steps, 0, "{o:?}");
    assert_eq!(o.contact_steps_total(), 0, "{o:?}");
    assert_eq!(o.rejected_commands, 0, "{o:?}");
    assert_eq!(o.commands_beyond_effort, 0, "{o:?}");
    assert_eq!(o.plans_beyond_bounds, 0, "{o:?}");
    report
}

/// A running stack on two domains; dropped in field order (the test's stack names last).
struct LinkRun {
    supervisor: StackProcess,
    run: PathBuf,
    _dir: TempDir,
    remote: vocam_tests::TestStack,
    main: vocam_tests::TestStack,
}

/// Starts `assets/<file>` on prefixes of `tag` with `targets` (simulated time, position),
/// the real-time end listening on `listen`, the remote one connecting to `connect`; returns
/// once every process is up.
fn start_link_stack(
    file: &str,
    tag: &str,
    targets: &[(f64, [f64; 3])],
    listen: u16,
    connect: u16,
) -> LinkRun {
    let main = stack_names(tag);
    let remote = main.beside(&format!("{tag}r"));
    let dir = TempDir::new(&format!("{tag}-stack"));
    let mut scenario = String::from("duration_s = 600.0\nseed = 1\ninterpolation = \"step\"\n");
    for (t, position) in targets {
        scenario.push_str(&format!("[[target]]\nt = {t:?}\nposition = {position:?}\n"));
    }
    let config = link_stack(file, &dir, &main, &remote, &scenario, listen, connect);
    let (run, supervisor) = supervise(&dir, &main, &config);
    wait_for(&run.join("events.log"), "all processes up", 1, "start");
    LinkRun {
        supervisor,
        run,
        _dir: dir,
        remote,
        main,
    }
}

const FIRST: [f64; 3] = [0.55, 0.2, 0.45];
const SECOND: [f64; 3] = [0.6, -0.15, 0.5];

#[test]
fn a_planner_in_another_domain_drives_the_arm_and_a_killed_link_ends_in_the_hold() {
    let port = free_port();
    // The second target appears at 30 s of simulated time: after the kills below.
    let stack = start_link_stack(
        "stack-link.toml",
        "link",
        &[(0.0, FIRST), (30.0, SECOND)],
        port,
        port,
    );
    let (run, main, remote) = (&stack.run, &stack.main, &stack.remote);
    let events_path = run.join("events.log");
    let controller_events = run.join("rt-controller/rt-controller-events.log");
    wait_for_sequence(
        &controller_events,
        0,
        &["-> track"],
        "first plan over the link",
    );
    // The planner runs in the second domain only: the plans come through the link.
    let events = std::fs::read_to_string(&events_path).unwrap();
    assert!(
        events.contains(&format!("stack '{}vocam'", remote.prefix)),
        "{events}"
    );
    wait_until_near(
        main,
        FIRST,
        0.05,
        "the first target, planned in the other domain",
    );

    // Either end of the link dies: the last plan runs out, the controller holds; the link
    // comes back and the arm tracks again.
    for (k, end) in ["link-rt", "link-remote"].into_iter().enumerate() {
        let events = std::fs::read_to_string(&events_path).unwrap();
        let pid = last_pid(&events, end);
        let before = std::fs::read_to_string(&controller_events).unwrap().len();
        // SAFETY: kill(2) on a process of this test's stack.
        unsafe { libc::kill(pid, libc::SIGKILL) };
        wait_for_sequence(
            &controller_events,
            before,
            &["track -> hold (the plan ran past its horizon)", "-> track"],
            &format!("hold and tracking again after {end} was killed"),
        );
        let events = wait_for(&events_path, &format!("{end}: recovered"), 1, end);
        assert!(
            events.contains(&format!("{end}: died (signal 9 (KILL))")),
            "{events}"
        );
        assert!(!alive(pid), "{end} (pid {pid}) still runs");
        // The killed link's tunnel died with it: never two tunnels in one domain.
        let first =
            std::fs::read_to_string(run.join(end).join(format!("{end}-events.log"))).unwrap();
        let tunnel: i32 = first
            .split("tunnel started, pid ")
            .nth(1)
            .and_then(|rest| rest.split(' ').next())
            .and_then(|pid| pid.parse().ok())
            .unwrap_or_else(|| panic!("no tunnel start in:\n{first}"));
        assert!(!alive(tunnel), "{end}'s tunnel (pid {tunnel}) outlived it");
        eprintln!("{end} killed and back ({k})");
    }
    wait_until_near(
        main,
        SECOND,
        0.05,
        "the second target, after both links' restarts",
    );
    let report = stop_and_check_limits(run, stack.supervisor);
    let o = report.observation.unwrap();
    assert_eq!(o.targets_reached(), 2, "{}", o.outcome_markdown());
    // Each link counted what crossed: plans came in on the real-time side.
    let summary: serde_json::Value = serde_json::from_slice(
        &std::fs::read(run.join("link-rt.restart1/link-summary.json")).unwrap(),
    )
    .unwrap();
    let plans = summary["channels"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["channel"] == "plan")
        .unwrap();
    assert_eq!(plans["direction"], "in");
    assert!(plans["received"].as_u64().unwrap() > 0, "{summary}");
}

#[test]
fn a_slow_link_makes_plans_late_and_the_controller_refuses_them_until_it_is_fast_again() {
    let listen = free_port();
    let upstream: SocketAddr = format!("127.0.0.1:{listen}").parse().unwrap();
    let proxy =
        DelayProxy::start("127.0.0.1:0".parse().unwrap(), upstream, Duration::ZERO).unwrap();
    let stack = start_link_stack(
        "stack-link.toml",
        "slow",
        &[(0.0, FIRST)],
        listen,
        proxy.address().port(),
    );
    let (run, main) = (&stack.run, &stack.main);
    let controller_events = run.join("rt-controller/rt-controller-events.log");
    wait_for_sequence(
        &controller_events,
        0,
        &["-> track"],
        "first plan over the link",
    );

    // 30 ms each way: a plan reaches the controller at least 60 ms after its state, three
    // times the controller's 20 ms limit, whatever the machine's speed.
    let delay = Duration::from_millis(30);
    let before = std::fs::read_to_string(&controller_events).unwrap().len();
    proxy.set_delay(delay);
    wait_for_sequence(
        &controller_events,
        before,
        &[
            "planned from a state older than the plan age limit",
            "track -> hold (the plan ran past its horizon)",
        ],
        "late plans refused, then the hold",
    );
    let before = std::fs::read_to_string(&controller_events).unwrap().len();
    proxy.set_delay(Duration::ZERO);
    wait_for_sequence(
        &controller_events,
        before,
        &["hold -> track"],
        "tracking once the link is fast",
    );
    wait_until_near(main, FIRST, 0.05, "the target, after the slow spell");

    let report = stop_and_check_limits(run, stack.supervisor);
    let controller: report::summaries::ControllerSummary =
        report::summaries::read_summary(&run.join("rt-controller"), "rt-controller-summary.json")
            .unwrap();
    assert!(controller.old_plans > 0, "{controller:?}");
    // The measurement-to-plan latency the controller saw grew by the two delays.
    let latency = report::intervals::read_total(
        &run.join("rt-controller/rt-controller.hlog"),
        "measurement_to_controller",
    )
    .unwrap();
    assert!(
        latency.max() >= 2 * delay.as_nanos() as u64,
        "largest measurement-to-controller {} ns",
        latency.max()
    );
    let row = report
        .rows
        .iter()
        .find(|r| r.process == "rt-controller" && r.metric == "measurement_to_controller")
        .expect("the report's row of the link's latency");
    assert!(row.ns.count > 0);
}

#[test]
fn perception_in_another_domain_gets_the_frames_and_its_embeddings_drive_the_planner() {
    let port = free_port();
    let stack = start_link_stack(
        "stack-link-vision.toml",
        "linkv",
        &[(0.0, SECOND)],
        port,
        port,
    );
    let (run, main) = (&stack.run, &stack.main);
    let node = main.node().unwrap();
    let plans = subscriber::<Plan>(&node, main, Channel::Plan).unwrap();
    let controller_events = run.join("rt-controller/rt-controller-events.log");
    wait_for_sequence(
        &controller_events,
        0,
        &["-> track"],
        "a plan from the remote embeddings",
    );
    // The plans the controller tracks are the vision planner's, here on the main domain.
    let give_up = Instant::now() + Duration::from_secs(60);
    let vision_plans = loop {
        let mut seen = 0;
        while let Ok(Some(p)) = plans.receive() {
            assert_eq!(p.source, source::VISION, "a plan not from the embeddings");
            seen += 1;
        }
        if seen > 0 {
            break seen;
        }
        assert!(Instant::now() < give_up, "no plan on the main domain");
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(vision_plans > 0);
    drop((plans, node));
    stop_and_check_limits(run, stack.supervisor);
    // What crossed, counted at the real-time end: frames out, embeddings in.
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("link-rt/link-summary.json")).unwrap())
            .unwrap();
    let channel = |name: &str| {
        summary["channels"]
            .as_array()
            .unwrap()
            .iter()
            .find(|c| c["channel"] == name)
            .unwrap_or_else(|| panic!("no {name} in {summary}"))
            .clone()
    };
    assert_eq!(channel("camera_frame")["direction"], "out");
    assert_eq!(channel("image_embedding")["direction"], "in");
    assert!(
        channel("camera_frame")["received"].as_u64().unwrap() > 0,
        "{summary}"
    );
    assert!(
        channel("image_embedding")["received"].as_u64().unwrap() > 0,
        "{summary}"
    );
    // The planner reads no motion capture (its goal source is vision): it planned from
    // what came back.
    let planner: report::summaries::PlannerSummary =
        report::summaries::read_summary(&run.join("planner"), "planner-summary.json").unwrap();
    assert!(planner.plans > 0, "{planner:?}");
}
