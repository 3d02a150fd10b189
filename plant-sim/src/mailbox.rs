//! A single-slot, lock-free mailbox handing the latest [`SceneSnapshot`] from the physics
//! thread to the render thread (a sequence lock over atomic words): the writer never
//! waits, allocates or locks, and the reader retries if a write overlapped its read.

use std::sync::atomic::{AtomicU64, Ordering, fence};

use crate::camera::{SNAPSHOT_MOCAP_MAX, SceneSnapshot};
use shm_schema::messages::JOINTS;

const WORDS: usize = 1 + JOINTS + 3 * SNAPSHOT_MOCAP_MAX + 4 * SNAPSHOT_MOCAP_MAX;

pub struct SnapshotMailbox {
    /// Even: stable, odd: a write is in progress. Version `2k` holds the k-th snapshot.
    version: AtomicU64,
    words: [AtomicU64; WORDS],
}

impl Default for SnapshotMailbox {
    fn default() -> Self {
        Self {
            version: AtomicU64::new(0),
            words: std::array::from_fn(|_| AtomicU64::new(0)),
        }
    }
}

impl SnapshotMailbox {
    /// Publishes `snapshot` (one writer only).
    pub fn post(&self, snapshot: &SceneSnapshot) {
        let v = self.version.load(Ordering::Relaxed);
        self.version.store(v + 1, Ordering::Relaxed);
        fence(Ordering::Release);
        let mut i = 0;
        let mut put = |x: u64| {
            self.words[i].store(x, Ordering::Relaxed);
            i += 1;
        };
        put(snapshot.sim_time_ns);
        snapshot.qpos.iter().for_each(|x| put(x.to_bits()));
        snapshot
            .mocap_pos
            .iter()
            .flatten()
            .for_each(|x| put(x.to_bits()));
        snapshot
            .mocap_quat
            .iter()
            .flatten()
            .for_each(|x| put(x.to_bits()));
        self.version.store(v + 2, Ordering::Release);
    }

    /// The latest snapshot if it is newer than version `seen`, with its version.
    pub fn take_newer(&self, seen: u64) -> Option<(u64, SceneSnapshot)> {
        loop {
            let before = self.version.load(Ordering::Acquire);
            if before == seen || before == 0 {
                return None;
            }
            if before % 2 == 1 {
                std::hint::spin_loop();
                continue;
            }
            let mut w = [0u64; WORDS];
            for (slot, word) in w.iter_mut().zip(&self.words) {
                *slot = word.load(Ordering::Relaxed);
            }
            fence(Ordering::Acquire);
            if self.version.load(Ordering::Relaxed) != before {
                continue;
            }
            let f = |i: usize| f64::from_bits(w[i]);
            let mut snapshot = SceneSnapshot {
                sim_time_ns: w[0],
                qpos: std::array::from_fn(|j| f(1 + j)),
                mocap_pos: [[0.0; 3]; SNAPSHOT_MOCAP_MAX],
                mocap_quat: [[0.0; 4]; SNAPSHOT_MOCAP_MAX],
            };
            let base = 1 + JOINTS;
            for b in 0..SNAPSHOT_MOCAP_MAX {
                snapshot.mocap_pos[b] = std::array::from_fn(|k| f(base + 3 * b + k));
                snapshot.mocap_quat[b] =
                    std::array::from_fn(|k| f(base + 3 * SNAPSHOT_MOCAP_MAX + 4 * b + k));
            }
            return Some((before, snapshot));
        }
    }
}
