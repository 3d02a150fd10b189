//! `vocam snapshot` and `vocam bench ipc` as a user runs them: files written whole, counts
//! as asked, bad flags refused by name.

use std::path::{Path, PathBuf};
use std::process::Command;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn vocam(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_vocam"))
        .current_dir(repo())
        .args(args)
        .output()
        .unwrap()
}

fn temp_dir(tag: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("vocam-{tag}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

#[test]
fn snapshot_writes_a_whole_png_and_refuses_bad_flags() {
    let dir = temp_dir("snapshot");
    let out = dir.join("frame.png");
    let run = vocam(&[
        "snapshot",
        "--scenario",
        "scenarios/obstacle.toml",
        "--t",
        "9",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(stdout.contains("64x64 frame"), "{stdout}");
    let bytes = std::fs::read(&out).unwrap();
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
    // Nothing half-written is left next to it.
    let names: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names, vec!["frame.png".to_string()]);

    let run = vocam(&["snapshot", "--t=-1", "--out", out.to_str().unwrap()]);
    assert!(!run.status.success());
    assert!(String::from_utf8_lossy(&run.stderr).contains("--t"));
    let run = vocam(&["snapshot", "--scenario", "/no/such.toml"]);
    assert!(!run.status.success());
    assert!(String::from_utf8_lossy(&run.stderr).contains("/no/such.toml"));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bench_ipc_runs_every_kind_between_two_processes() {
    let dir = temp_dir("bench-ipc");
    let json = dir.join("ipc.json");
    let run = vocam(&[
        "bench",
        "ipc",
        "--messages",
        "300",
        "--warmup",
        "20",
        "--json",
        json.to_str().unwrap(),
    ]);
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let rows: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    let rows = rows.as_array().unwrap();
    let kinds: Vec<&str> = rows.iter().map(|r| r["kind"].as_str().unwrap()).collect();
    assert_eq!(
        kinds,
        [
            "raw-state",
            "schema-state",
            "raw-image",
            "schema-image-16",
            "schema-image-64",
            "schema-image-128"
        ]
    );
    for r in rows {
        assert_eq!(r["one_way_ns"]["count"], 300);
        assert_eq!(r["round_trip_ns"]["count"], 300);
        assert!(
            r["one_way_ns"]["p50"].as_u64().unwrap() <= r["round_trip_ns"]["p50"].as_u64().unwrap()
        );
    }
    let run = vocam(&["bench", "ipc", "--kinds", "schema-image-500"]);
    assert!(!run.status.success());
    assert!(String::from_utf8_lossy(&run.stderr).contains("schema-image-500"));
    std::fs::remove_dir_all(&dir).unwrap();
    // The benchmark removes its own shared-memory files.
    let leftovers = std::fs::read_dir("/dev/shm")
        .unwrap()
        .filter(|e| {
            let name = e
                .as_ref()
                .unwrap()
                .file_name()
                .to_string_lossy()
                .into_owned();
            name.starts_with("vbench")
        })
        .count();
    assert_eq!(leftovers, 0);
}
