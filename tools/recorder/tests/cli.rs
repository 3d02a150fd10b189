//! The recorder and `vocam replay` refuse bad input with a clear error and no panic: bad
//! numbers, a missing robot description, a file that is not a recording. (Also what makes
//! cargo build the `recorder` binary for the stack tests.)

use std::process::Command;

fn recorder(args: &[&str]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_recorder"))
        .current_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/../.."))
        .args(args)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stderr).to_string();
    (out.status.success(), text)
}

#[test]
fn bad_arguments_are_refused_by_name() {
    let (ok, err) = recorder(&["--flush-ms", "0", "--max-seconds", "0"]);
    assert!(!ok && err.contains("--flush-ms (0)"), "{err}");
    let (ok, err) = recorder(&["--view-rate-hz", "NaN", "--max-seconds", "0"]);
    assert!(!ok && err.contains("--view-rate-hz (NaN)"), "{err}");
    let dir = std::env::temp_dir().join(format!("vocam-recorder-cli-{}", std::process::id()));
    let out = dir.join("run.mcap");
    let (ok, err) = recorder(&[
        "--urdf",
        "no/such.urdf",
        "--prefix",
        &format!("vt{}_reccli_", std::process::id()),
        "--out",
        out.to_str().unwrap(),
        "--max-seconds",
        "0",
    ]);
    assert!(
        !ok && err.contains("no/such.urdf") && !err.contains("panicked"),
        "{err}"
    );
    assert!(!out.exists(), "no recording was started");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_file_that_is_not_a_recording_is_named() {
    let path = std::env::temp_dir().join(format!("vocam-not-mcap-{}.mcap", std::process::id()));
    std::fs::write(&path, b"this is not MCAP").unwrap();
    let err = recorder::read::for_each_message(&path, |_| std::ops::ControlFlow::Continue(()))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains(path.to_str().unwrap()) && err.contains("not an MCAP"),
        "{err}"
    );
    std::fs::remove_file(&path).unwrap();
}
