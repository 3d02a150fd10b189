//! The live view in a real browser: a lockstep run of plant, controller and planner, the
//! `view` bridge on it, and headless Chromium (Debian's, driven by puppeteer-core from the
//! npm packages `tools/setup` installs) opening the page: it connects, loads the robot from
//! the URDF, draws, and the joint angles it shows (in its table and on the 3D model) are a
//! robot state of the run, bit for bit; a screenshot is kept in the test's output folder.
//! Killing the view then leaves the run going.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use shm_schema::messages::RobotState;
use shm_schema::{Channel, recording_subscriber};
use vocam_tests::{StackProcess, TempDir, repo, stack_names, wait_for_heartbeats};

const CHROMIUM: &str = "/usr/bin/chromium";

#[test]
fn the_live_view_shows_the_arm_of_a_lockstep_run_in_a_headless_browser() {
    let node_modules = repo().join(".deps/npm/node_modules");
    assert!(
        node_modules.join("puppeteer-core").is_dir() && node_modules.join("three").is_dir(),
        "the view's npm packages are not installed in {}: run tools/setup view",
        node_modules.display()
    );
    assert!(
        std::path::Path::new(CHROMIUM).is_file(),
        "{CHROMIUM} is missing: run tools/setup view (as root it installs Debian's chromium)"
    );
    let names = stack_names("view");
    let dir = TempDir::new("view");
    let scenario = dir.path("scenario.toml");
    std::fs::write(&scenario, vocam_tests::two_targets(600.0, 20.0)).unwrap();
    let node = names.node().unwrap();
    let states = recording_subscriber::<RobotState>(&node, &names, Channel::RobotState).unwrap();
    let mut planner = vocam_tests::start_lockstep_planner(&names, None);
    let mut controller = vocam_tests::start_lockstep_controller(&names, "0.25", None);
    let view_dir = dir.path("view");
    let mut view = StackProcess::start(
        "view",
        &names,
        &["--port", "0", "--run-dir", view_dir.to_str().unwrap()],
    );
    wait_for_heartbeats(&names, &["planner", "rt-controller", "view"]);
    let address: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(view_dir.join("view.json")).unwrap())
            .unwrap();
    let url = address["url"].as_str().unwrap().to_string();
    let mut plant =
        vocam_tests::start_lockstep_plant(&names, &["--scenario", scenario.to_str().unwrap()]);

    // The browser, while the run goes on; every state of the run recorded meanwhile.
    let out_dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("view");
    std::fs::create_dir_all(&out_dir).unwrap();
    let screenshot = out_dir.join("screenshot.png");
    let _ = std::fs::remove_file(&screenshot);
    // An ES module finds its packages beside it: the script beside a link to them.
    let script = dir.path("check-page.mjs");
    std::fs::copy(repo().join("tools/view/web/check-page.mjs"), &script).unwrap();
    std::os::unix::fs::symlink(&node_modules, dir.path("node_modules")).unwrap();
    let mut browser = std::process::Command::new("node")
        .arg(&script)
        .arg(&url)
        .arg(&screenshot)
        .arg(CHROMIUM)
        .current_dir(&dir.0)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("starting node");
    let mut seen: BTreeMap<u64, RobotState> = BTreeMap::new();
    let give_up = Instant::now() + Duration::from_secs(180);
    while browser.try_wait().unwrap().is_none() {
        assert!(Instant::now() < give_up, "the browser did not finish");
        assert!(
            !plant.exited(),
            "the lockstep run ended before the browser was done"
        );
        while let Some(s) = states.receive().unwrap() {
            seen.insert(s.payload().seq, *s.payload());
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    let output = browser.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&output.stdout);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        output.status.success(),
        "the page check failed:\n{stdout}\n{stderr}"
    );
    // Killing the view never reaches the stack: the lockstep run goes on.
    view.child.kill().unwrap();
    view.child.wait().unwrap();
    let killed_at = seen.keys().next_back().copied().unwrap_or(0);
    while seen
        .keys()
        .next_back()
        .is_none_or(|&last| last < killed_at + 2000)
    {
        assert!(
            Instant::now() < give_up,
            "the run stopped after the view was killed"
        );
        assert!(!plant.exited(), "the plant ended after the view was killed");
        while let Some(s) = states.receive().unwrap() {
            seen.insert(s.payload().seq, *s.payload());
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    plant.terminate();
    plant.finish();
    let shown: serde_json::Value =
        serde_json::from_str(stdout.trim()).unwrap_or_else(|e| panic!("{e}: {stdout}\n{stderr}"));
    assert_eq!(
        shown["errors"],
        serde_json::json!([]),
        "errors in the page: {shown}"
    );
    assert_eq!(shown["connected"], true);
    let seq = shown["seq"].as_u64().unwrap();
    assert!(seq > 0, "the page shows no state: {shown}");
    let state = seen.get(&seq).unwrap_or_else(|| {
        panic!(
            "state {seq} shown was not published (saw {} states)",
            seen.len()
        )
    });
    let numbers = |key: &str| -> Vec<f64> {
        shown[key]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect()
    };
    // The table and the sample carry the state's joint positions exactly (JSON keeps a
    // double's shortest round-trip form); the 3D model's joint angles are what it draws.
    assert_eq!(numbers("table"), state.q.to_vec(), "the page's joint table");
    assert_eq!(numbers("sampleQ"), state.q.to_vec());
    assert_eq!(shown["sampleSeq"].as_u64(), Some(seq));
    let model = numbers("model");
    assert_eq!(model.len(), state.q.len());
    for (j, (m, q)) in model.iter().zip(&state.q).enumerate() {
        assert!((m - q).abs() < 1e-12, "joint {j} drawn at {m}, state {q}");
    }
    let processes: Vec<&str> = shown["processes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p.as_str().unwrap())
        .collect();
    for p in ["planner", "rt-controller", "view"] {
        assert!(
            processes.contains(&p),
            "{p} not in the page's table: {processes:?}"
        );
    }
    let png = std::fs::read(&screenshot).expect("the screenshot");
    assert!(
        png.starts_with(b"\x89PNG") && png.len() > 10_000,
        "a real screenshot"
    );
    eprintln!("screenshot: {}", screenshot.display());
    planner.terminate();
    planner.finish();
    controller.terminate();
    controller.finish();
}
