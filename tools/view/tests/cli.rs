//! The view refuses what it cannot serve with a clear error and no panic: missing npm
//! packages (tools/setup not run), a bad rate, a port already taken. (Also what makes cargo
//! build the `view` binary for the browser test.)

use std::process::Command;

fn view(args: &[&str]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_view"))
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
fn what_it_cannot_serve_is_named() {
    let (ok, err) = view(&["--node-modules", "no/such/node_modules"]);
    assert!(
        !ok && err.contains("no/such/node_modules/three") && err.contains("tools/setup"),
        "{err}"
    );
    let (ok, err) = view(&["--rate-hz", "0"]);
    assert!(!ok && err.contains("--rate-hz 0"), "{err}");
    // With the packages tools/setup installs, a port already taken is named.
    let packages = concat!(env!("CARGO_MANIFEST_DIR"), "/../../.deps/npm/node_modules");
    assert!(
        std::path::Path::new(packages).join("three").is_dir(),
        "{packages}: run tools/setup view"
    );
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let port = taken.local_addr().unwrap().port().to_string();
    let (ok, err) = view(&[
        "--port",
        &port,
        "--prefix",
        &format!("vt{}_viewcli_", std::process::id()),
    ]);
    assert!(
        !ok && err.contains(&format!("listening on 127.0.0.1:{port}")) && !err.contains("panicked"),
        "{err}"
    );
}
