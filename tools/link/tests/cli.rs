//! The link refuses what it must not or cannot do with a clear error and no panic: the
//! torque loop or heartbeats across, an unknown channel, a malformed endpoint, no tunnel
//! installed, a second tunnel in one domain. (Also what makes cargo build the `link`
//! binary for the link-stack tests.)

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn prefix(tag: &str) -> String {
    format!("vt{}_{tag}_", std::process::id())
}

fn link(args: &[&str]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_link"))
        .current_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/../.."))
        .args(args)
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stderr).to_string(),
    )
}

#[test]
fn what_must_not_cross_or_cannot_start_is_named() {
    let p = prefix("linkcli");
    let base = ["--prefix", p.as_str(), "--listen", "tcp/127.0.0.1:1"];
    let with = |extra: &[&str]| link(&[&base[..], extra].concat());
    let (ok, err) = with(&["--out", "robot_state,torque_command"]);
    assert!(
        !ok && err.contains("torque_command: the torque loop stays"),
        "{err}"
    );
    let (ok, err) = with(&["--in", "heartbeat"]);
    assert!(
        !ok && err.contains("heartbeats stay in their domain"),
        "{err}"
    );
    let (ok, err) = with(&["--in", "plans"]);
    assert!(!ok && err.contains("'plans': no such channel"), "{err}");
    let (ok, err) = with(&[]);
    assert!(!ok && err.contains("nothing to forward"), "{err}");
    let (ok, err) = link(&[
        "--prefix",
        &p,
        "--connect",
        "127.0.0.1:7447",
        "--in",
        "plan",
    ]);
    assert!(
        !ok && err.contains("'127.0.0.1:7447'") && err.contains("<protocol>/"),
        "{err}"
    );
    let (ok, err) = with(&["--in", "plan", "--tunnel", "no/such/tunnel"]);
    assert!(
        !ok && err.contains("no/such/tunnel is not installed") && err.contains("tools/setup"),
        "{err}"
    );
    assert!(!err.contains("panicked"), "{err}");
    // The refused starts leave the domain's management file behind: this test's own.
    for entry in std::fs::read_dir("/dev/shm").unwrap().flatten() {
        if entry.file_name().to_string_lossy().starts_with(&p) {
            let _ = std::fs::remove_file(entry.path());
        }
    }
}

#[test]
fn a_second_tunnel_in_one_domain_is_refused() {
    let p = prefix("linktwo");
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let dir = std::env::temp_dir().join(format!("vocam-linktwo-{}", std::process::id()));
    let mut first = Command::new(env!("CARGO_BIN_EXE_link"))
        .current_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/../.."))
        .args(["--prefix", &p, "--listen", &endpoint, "--in", "plan"])
        .arg("--run-dir")
        .arg(&dir)
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // Up once its event log says the tunnel's node is in the domain.
    let events = dir.join("link-events.log");
    let give_up = Instant::now() + Duration::from_secs(60);
    while !std::fs::read_to_string(&events)
        .unwrap_or_default()
        .contains("tunnel up")
    {
        assert!(Instant::now() < give_up, "the first link never came up");
        assert!(first.try_wait().unwrap().is_none(), "the first link ended");
        std::thread::sleep(Duration::from_millis(20));
    }
    let (ok, err) = link(&["--prefix", &p, "--connect", &endpoint, "--out", "plan"]);
    assert!(
        !ok && err.contains("a Zenoh tunnel already runs in domain"),
        "{err}"
    );
    // An orderly stop ends its tunnel too and writes the summary.
    // SAFETY: kill(2) on our own child.
    unsafe { libc::kill(first.id() as libc::pid_t, libc::SIGTERM) };
    assert!(first.wait().unwrap().success());
    let summary = std::fs::read_to_string(dir.join("link-summary.json")).unwrap();
    assert!(summary.contains("\"end\": \"stopped"), "{summary}");
    let _ = std::fs::remove_dir_all(&dir);
    shm_schema::StackNames::new(p, "vocam").remove_shared_memory_files();
}
