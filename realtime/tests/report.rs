//! Report files are written whole or not at all: a temporary name, then a rename; a
//! missing folder is made.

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
    // A missing folder is made; one that cannot be (under a file) is an error.
    let nested = dir.join("new/folder/out.json");
    write_atomically(&nested, b"x").unwrap();
    assert_eq!(std::fs::read(&nested).unwrap(), b"x");
    let under_a_file = dir.join("out.json/below/out.json");
    assert!(write_atomically(&under_a_file, b"x").is_err());
    assert_eq!(
        std::fs::read(&path).unwrap(),
        b"second",
        "the file stays as it was"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}
