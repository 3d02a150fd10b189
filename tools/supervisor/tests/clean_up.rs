//! A start's clean-up of earlier runs (`clean_dead_nodes`) removes an empty shared-memory
//! object that a kill left half-created moments ago even while a node of the stack is
//! alive: it waits until the object has been unchanged for `HALF_CREATED_AFTER`, so a start
//! soon after a crash does not depend on iceoryx2 listing every node of the stack dead.

use std::os::unix::fs::PermissionsExt as _;
use std::time::{Duration, SystemTime};

use shm_schema::StackNames;
use supervisor::supervise::clean_dead_nodes;

#[test]
fn a_fresh_half_created_object_goes_while_a_node_is_alive() {
    let names = StackNames::new(format!("vsc{}_", std::process::id()), "vocam");
    let node = names.node().unwrap();
    // As a kill between `shm_open` and `ftruncate` leaves it, 2 s before this start (younger
    // than `HALF_CREATED_AFTER`, 10 s).
    let half = std::path::Path::new("/dev/shm").join(format!("{}x.connection", names.prefix));
    std::fs::write(&half, b"").unwrap();
    std::fs::File::options()
        .write(true)
        .open(&half)
        .unwrap()
        .set_modified(SystemTime::now() - Duration::from_secs(2))
        .unwrap();
    std::fs::set_permissions(&half, std::fs::Permissions::from_mode(0o200)).unwrap();
    let cleaned = clean_dead_nodes(&names).unwrap();
    let gone = !half.exists();
    // The live node's own objects are whole: none of them went.
    let node_objects_left = names.describe_shared_memory().lines().count();
    drop(node);
    names.remove_shared_memory_files();
    assert!(gone, "the half-created object is still there");
    assert_eq!(cleaned.half_created, 1, "{cleaned:?}");
    assert_eq!(cleaned.dead_nodes, 0, "{cleaned:?}");
    assert!(
        node_objects_left > 0,
        "the live node's objects were removed"
    );
}
