//! Whether an encoded frame may be planned from, and the target remembered while it is
//! hidden. Reaching the cube puts the arm's hand over it, so the camera loses the cube in
//! the last centimetres of every reach; the cube does not move because it is hidden. So
//! for a while after the encoder last saw it (`frames.remember_hidden_ms`, on the camera's
//! simulated clock, so lockstep runs repeat), a frame in which the encoder does not see
//! the target gives the embedding and the cube estimate of the last frame that did, marked
//! remembered; after that, "target not visible" as before.
//!
//! The perception process and the closed-loop evaluation both judge frames here. Nothing
//! allocates.

use shm_schema::messages::EMBEDDING_MAX;

use crate::encoder::Decoded;

/// What [`TargetMemory::judge`] made of a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sighting {
    /// The encoder saw the target in this frame.
    Seen,
    /// It did not; the embedding and estimate are those of the last frame it did.
    Remembered,
    /// It did not, and has not within the memory's time (or never): not to be planned from.
    NotVisible,
}

impl Sighting {
    /// Whether a planner may plan from the embedding.
    pub fn valid(self) -> bool {
        self != Sighting::NotVisible
    }
}

/// The visibility threshold and the last sighting.
#[derive(Debug, Clone)]
pub struct TargetMemory {
    min_visibility: f32,
    remember_ns: u64,
    /// Simulated capture time of the last frame the target was seen in.
    seen_at_ns: Option<u64>,
    values: [f32; EMBEDDING_MAX],
    len: usize,
    position: [f64; 3],
}

impl TargetMemory {
    /// Frames below `min_visibility` do not see the target; the last sighting stands in
    /// for them for `remember_ns` (0: never).
    pub fn new(min_visibility: f32, remember_ns: u64) -> Self {
        Self {
            min_visibility,
            remember_ns,
            seen_at_ns: None,
            values: [0.0; EMBEDDING_MAX],
            len: 0,
            position: [0.0; 3],
        }
    }

    /// Judges the frame captured at `sim_time_ns` (simulated) whose encoding is
    /// `decoded` and `embedding`: a sighting is kept; without one, the last sighting
    /// within the memory's time replaces both. A frame whose estimate or embedding is not
    /// finite sees nothing.
    pub fn judge(
        &mut self,
        sim_time_ns: u64,
        decoded: &mut Decoded,
        embedding: &mut [f32],
    ) -> Sighting {
        let seen = decoded.visible >= self.min_visibility
            && decoded.position.iter().all(|p| p.is_finite())
            && embedding.iter().all(|v| v.is_finite());
        let len = embedding.len().min(EMBEDDING_MAX);
        if seen {
            self.seen_at_ns = Some(sim_time_ns);
            self.values[..len].copy_from_slice(&embedding[..len]);
            self.len = len;
            self.position = decoded.position;
            return Sighting::Seen;
        }
        // A camera whose clock went back (a restarted plant) starts a new memory.
        match self.seen_at_ns {
            Some(at)
                if sim_time_ns >= at
                    && sim_time_ns - at <= self.remember_ns
                    && self.len == embedding.len() =>
            {
                embedding.copy_from_slice(&self.values[..self.len]);
                decoded.position = self.position;
                Sighting::Remembered
            }
            _ => Sighting::NotVisible,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    fn frame(visible: f32, x: f64, value: f32) -> (Decoded, [f32; 3]) {
        (
            Decoded {
                position: [x, 0.0, 0.5],
                visible,
            },
            [value; 3],
        )
    }

    #[test]
    fn a_hidden_target_is_remembered_for_the_memory_time_then_not_visible() {
        let mut memory = TargetMemory::new(0.5, 100 * MS);
        // Hidden before any sighting: nothing to remember.
        let (mut d, mut e) = frame(0.1, 9.0, 9.0);
        assert_eq!(memory.judge(0, &mut d, &mut e), Sighting::NotVisible);
        let (mut d, mut e) = frame(0.9, 0.6, 1.0);
        assert_eq!(memory.judge(10 * MS, &mut d, &mut e), Sighting::Seen);
        assert_eq!(
            (d.position[0], e),
            (0.6, [1.0; 3]),
            "a sighting is kept as is"
        );
        // Hidden 50 and 100 ms later: the sighting stands in, estimate and embedding.
        for at in [60 * MS, 110 * MS] {
            let (mut d, mut e) = frame(0.2, 9.0, 9.0);
            assert_eq!(memory.judge(at, &mut d, &mut e), Sighting::Remembered);
            assert_eq!((d.position[0], e), (0.6, [1.0; 3]));
        }
        // Past the memory time.
        let (mut d, mut e) = frame(0.2, 9.0, 9.0);
        assert_eq!(memory.judge(111 * MS, &mut d, &mut e), Sighting::NotVisible);
        assert_eq!(e, [9.0; 3], "left as encoded");
        // A new sighting renews the memory; a non-finite estimate sees nothing.
        let (mut d, mut e) = frame(0.9, 0.7, 2.0);
        assert_eq!(memory.judge(200 * MS, &mut d, &mut e), Sighting::Seen);
        let (mut d, mut e) = frame(0.9, f64::NAN, 3.0);
        assert_eq!(memory.judge(210 * MS, &mut d, &mut e), Sighting::Remembered);
        assert_eq!((d.position[0], e), (0.7, [2.0; 3]));
        // A camera clock that went back (a restarted plant) starts again.
        let (mut d, mut e) = frame(0.2, 9.0, 9.0);
        assert_eq!(memory.judge(5 * MS, &mut d, &mut e), Sighting::NotVisible);
    }

    #[test]
    fn with_no_memory_time_only_sightings_are_valid() {
        let mut memory = TargetMemory::new(0.5, 0);
        let (mut d, mut e) = frame(0.9, 0.6, 1.0);
        assert!(memory.judge(0, &mut d, &mut e).valid());
        let (mut d, mut e) = frame(0.4, 0.6, 1.0);
        assert!(!memory.judge(33 * MS, &mut d, &mut e).valid());
    }
}
