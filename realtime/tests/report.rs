//! Report files are written whole or not at all: a temporary name, then a rename.

use realtime::report::write_atomically;

#[test]
fn atomic_write_replaces_whole_files_and_leaves_no_temporaries() {
    let dir = std::env::temp_dir().join(format!("vocam-atomic-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("out.json");
    write_atomically(&path, b"first").unwrap();
    write_atomically(&path, b"second").unwrap();
    assert_eq!(std::fs::read(&path).unwrap(), b"second");
    let names: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names.len(), 1, "{names:?}");
    let missing = dir.join("no/such/dir/out.json");
    assert!(write_atomically(&missing, b"x").is_err());
    std::fs::remove_dir_all(&dir).unwrap();
}
