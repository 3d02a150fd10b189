//! recorder: a run of the stack into an MCAP file, and reading it back.
//!
//! - `shm_schema::raw` (not here: the link carries the same bytes): the stack's own
//!   messages as a recording holds them (bytes + schema version);
//! - [`views`]: the same messages as Foxglove's well-known types (link frames, joint
//!   states, target, obstacles, plan path, images);
//! - [`recording`]: the MCAP file being written (chunked, flushed, renamed when done);
//! - [`taps`]: a recording subscriber on every channel of a stack, drained into messages
//!   with what was missed counted;
//! - [`queue`]: the byte-bounded hand-over from the taps' thread to the writer;
//! - [`recorder`]: the received messages into a recording, with their views;
//! - [`process`]: the `recorder` process of the supervised stack;
//! - [`read`]: a recording read front to back, whole or cut off;
//! - [`replay`]: `vocam replay`, a recording published again into a stack.

pub mod process;
pub mod queue;
pub mod read;
pub mod recorder;
pub mod recording;
pub mod replay;
pub mod taps;
pub mod views;
