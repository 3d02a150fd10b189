//! This project's own messages as bytes outside shared memory: in a recording (the
//! recorder and replay) and through the Zenoh link. Each message is the bytes it has in
//! shared memory (the `repr(C)` struct, little-endian), under its iceoryx2 type name as the
//! schema name and the schema version in the channel's metadata, so that replay puts back
//! exactly what was published and refuses a recording of another layout by name.
//!
//! A camera frame is stored compactly: its fields up to the pixels, then only the
//! `width * height` valid pixels of each image (the message has room for 128x128; the
//! stack's camera fills 64x64, and the rest is never read).

use std::mem::{offset_of, size_of};

use crate::messages::{
    CameraFrame, Heartbeat, IMAGE_MAX_PIXELS, ImageEmbedding, ObstacleDescription, Plan,
    PlanRefusal, RobotState, TargetMeasurement, TorqueCommand,
};
use crate::{Channel, SCHEMA_VERSION, SCHEMA_VERSION_KEY};
use iceoryx2::prelude::ZeroCopySend;

/// The message encoding of this project's channels in a recording.
pub const MESSAGE_ENCODING: &str = "vocam-repr-c";
/// Channel metadata: the message's size in bytes as stored (a camera frame's: its header).
pub const SIZE_KEY: &str = "vocam.size";
/// Channel metadata: the stack channel (`robot_state`, ...) the messages came from.
pub const CHANNEL_KEY: &str = "vocam.channel";

/// Why recorded bytes do not make a message of this build.
#[derive(Debug, thiserror::Error)]
pub enum RawError {
    #[error(
        "{topic}: recorded with schema version {found}, this build reads version {SCHEMA_VERSION}"
    )]
    Version { topic: String, found: String },
    #[error("{topic}: recorded as {found}, expected {expected}")]
    Type {
        topic: String,
        found: String,
        expected: &'static str,
    },
    #[error("{topic}: a message of {found} bytes, expected {expected}")]
    Size {
        topic: String,
        found: usize,
        expected: usize,
    },
    #[error("{topic}: a camera frame of {width}x{height} pixels (at most {IMAGE_MAX_PIXELS})")]
    FrameSize {
        topic: String,
        width: u32,
        height: u32,
    },
}

/// A stack message as a recording holds it.
pub trait RawMessage: ZeroCopySend + std::fmt::Debug + Sized + 'static {
    const CHANNEL: Channel;
    fn seq(&self) -> u64;
    fn publish_time_ns(&self) -> u64;
    /// Appends the message's recorded bytes to `out`.
    fn encode(&self, out: &mut Vec<u8>);
    /// Rebuilds the message from recorded bytes into `out` (`topic` names it in errors).
    fn decode_into(bytes: &[u8], out: &mut Self, topic: &str) -> Result<(), RawError>;
    /// The size its channel's metadata records.
    fn recorded_size() -> usize {
        size_of::<Self>()
    }
}

/// An all-zero message to decode into.
pub fn zeroed<T: RawMessage + Copy>() -> T {
    // SAFETY: the stack's messages are plain data (integers, floats, arrays of them): all
    // zero bits is a valid value of each.
    unsafe { std::mem::zeroed() }
}

/// The schema name of `T`: its iceoryx2 type name (e.g. `vocam.RobotState/v2`).
pub fn schema_name<T: RawMessage>() -> &'static str {
    // SAFETY: `type_name` is unsafe only to implement; calling it reads a constant.
    unsafe { <T as ZeroCopySend>::type_name() }
}

/// The schema's text: what the bytes are, for a person opening the file.
pub fn schema_text<T: RawMessage>() -> String {
    format!(
        "{}: the repr(C) struct of vocam's shm-schema crate (schema version {SCHEMA_VERSION}) \
         as little-endian bytes, {} bytes{}",
        schema_name::<T>(),
        T::recorded_size(),
        if T::CHANNEL == Channel::CameraFrame {
            " up to `rgb`, then width*height RGB8 triples, then width*height f32 depths (m)"
        } else {
            ""
        }
    )
}

/// The channel metadata of `T`'s recorded channel.
pub fn channel_metadata<T: RawMessage>() -> std::collections::BTreeMap<String, String> {
    [
        (SCHEMA_VERSION_KEY.to_string(), SCHEMA_VERSION.to_string()),
        (SIZE_KEY.to_string(), T::recorded_size().to_string()),
        (CHANNEL_KEY.to_string(), T::CHANNEL.leaf().to_string()),
    ]
    .into()
}

/// Checks that a recorded channel holds `T` as this build lays it out.
pub fn check_channel<T: RawMessage>(
    topic: &str,
    schema: &str,
    metadata: &std::collections::BTreeMap<String, String>,
) -> Result<(), RawError> {
    let found = metadata
        .get(SCHEMA_VERSION_KEY)
        .map_or("none", String::as_str);
    if found != SCHEMA_VERSION {
        return Err(RawError::Version {
            topic: topic.into(),
            found: found.into(),
        });
    }
    if schema != schema_name::<T>() {
        return Err(RawError::Type {
            topic: topic.into(),
            found: schema.into(),
            expected: schema_name::<T>(),
        });
    }
    let size = metadata.get(SIZE_KEY).and_then(|s| s.parse().ok());
    if size != Some(T::recorded_size()) {
        return Err(RawError::Size {
            topic: topic.into(),
            found: size.unwrap_or(0),
            expected: T::recorded_size(),
        });
    }
    Ok(())
}

/// The bytes of a plain message struct.
fn struct_bytes<T: Copy>(value: &T) -> &[u8] {
    // SAFETY: the stack's messages are repr(C) structs of integers, floats and arrays of
    // them with explicit reserved fields and no pointers; every byte is initialised (they
    // are built whole, in shared memory the OS zeroed).
    unsafe { std::slice::from_raw_parts((value as *const T).cast::<u8>(), size_of::<T>()) }
}

/// A plain message struct from its bytes.
fn struct_from_bytes<T: Copy>(bytes: &[u8], out: &mut T, topic: &str) -> Result<(), RawError> {
    if bytes.len() != size_of::<T>() {
        return Err(RawError::Size {
            topic: topic.into(),
            found: bytes.len(),
            expected: size_of::<T>(),
        });
    }
    // SAFETY: the length matches and every bit pattern is a valid value of these structs
    // (integers and floats only); read_unaligned copes with the buffer's alignment.
    *out = unsafe { std::ptr::read_unaligned(bytes.as_ptr().cast::<T>()) };
    Ok(())
}

macro_rules! plain_message {
    ($($t:ty => $channel:expr, $time:ident;)*) => {$(
        impl RawMessage for $t {
            const CHANNEL: Channel = $channel;
            fn seq(&self) -> u64 {
                self.seq
            }
            fn publish_time_ns(&self) -> u64 {
                self.$time
            }
            fn encode(&self, out: &mut Vec<u8>) {
                out.extend_from_slice(struct_bytes(self));
            }
            fn decode_into(bytes: &[u8], out: &mut Self, topic: &str) -> Result<(), RawError> {
                struct_from_bytes(bytes, out, topic)
            }
        }
    )*};
}

plain_message! {
    RobotState => Channel::RobotState, publish_time_ns;
    TorqueCommand => Channel::TorqueCommand, publish_time_ns;
    Plan => Channel::Plan, publish_time_ns;
    PlanRefusal => Channel::PlanRefusal, publish_time_ns;
    TargetMeasurement => Channel::Target, publish_time_ns;
    ObstacleDescription => Channel::Obstacles, publish_time_ns;
    ImageEmbedding => Channel::ImageEmbedding, publish_time_ns;
    Heartbeat => Channel::Heartbeat, publish_time_ns;
}

/// Bytes of a camera frame before its pixels.
const FRAME_HEADER: usize = offset_of!(CameraFrame, rgb);

impl RawMessage for CameraFrame {
    const CHANNEL: Channel = Channel::CameraFrame;
    fn seq(&self) -> u64 {
        self.seq
    }
    fn publish_time_ns(&self) -> u64 {
        self.publish_time_ns
    }
    fn recorded_size() -> usize {
        FRAME_HEADER
    }
    fn encode(&self, out: &mut Vec<u8>) {
        // SAFETY: as in `struct_bytes`; the header is the struct's leading fields.
        let header =
            unsafe { std::slice::from_raw_parts((self as *const Self).cast::<u8>(), FRAME_HEADER) };
        out.extend_from_slice(header);
        let n = self.pixels();
        out.extend_from_slice(&self.rgb[..3 * n]);
        for d in &self.depth_m[..n] {
            out.extend_from_slice(&d.to_le_bytes());
        }
    }
    fn decode_into(bytes: &[u8], out: &mut Self, topic: &str) -> Result<(), RawError> {
        let short = |expected| RawError::Size {
            topic: topic.into(),
            found: bytes.len(),
            expected,
        };
        if bytes.len() < FRAME_HEADER {
            return Err(short(FRAME_HEADER));
        }
        let field = |offset: usize| {
            u32::from_le_bytes(bytes[offset..offset + 4].try_into().expect("4 bytes"))
        };
        let (width, height) = (
            field(offset_of!(CameraFrame, width)),
            field(offset_of!(CameraFrame, height)),
        );
        let n = width as usize * height as usize;
        if n > IMAGE_MAX_PIXELS {
            return Err(RawError::FrameSize {
                topic: topic.into(),
                width,
                height,
            });
        }
        let expected = FRAME_HEADER + 3 * n + 4 * n;
        if bytes.len() != expected {
            return Err(short(expected));
        }
        // SAFETY: the header's fields are integers, floats and bytes (any bit pattern is
        // valid); the destination is a whole frame, at least FRAME_HEADER bytes long.
        unsafe {
            std::ptr::copy_nonoverlapping(
                bytes.as_ptr(),
                (out as *mut Self).cast::<u8>(),
                FRAME_HEADER,
            );
        }
        let (rgb, depth) = bytes[FRAME_HEADER..].split_at(3 * n);
        out.rgb[..3 * n].copy_from_slice(rgb);
        out.rgb[3 * n..].fill(0);
        for (d, b) in out.depth_m[..n].iter_mut().zip(depth.chunks_exact(4)) {
            *d = f32::from_le_bytes(b.try_into().expect("4 bytes"));
        }
        out.depth_m[n..].fill(0.0);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::messages::JOINTS;

    #[test]
    fn messages_come_back_bit_for_bit() {
        let state = RobotState {
            seq: 7,
            q: [0.1, -0.2, f64::NAN, 1e-300, -0.0, 3.0, 2.5],
            v: [0.5; JOINTS],
            ..RobotState::default()
        };
        let mut bytes = Vec::new();
        state.encode(&mut bytes);
        assert_eq!(bytes.len(), RobotState::recorded_size());
        let mut back = RobotState::default();
        RobotState::decode_into(&bytes, &mut back, "t").unwrap();
        assert_eq!(struct_bytes(&back), struct_bytes(&state));
        let err = RobotState::decode_into(&bytes[1..], &mut back, "/vocam/robot_state");
        assert!(
            err.unwrap_err().to_string().contains("/vocam/robot_state"),
            "the error names the topic"
        );
    }

    #[test]
    fn a_camera_frame_keeps_its_valid_pixels_only() {
        let mut frame = CameraFrame::boxed();
        frame.seq = 3;
        frame.width = 4;
        frame.height = 2;
        frame.fx = 50.0;
        for i in 0..8 {
            frame.rgb[3 * i] = i as u8;
            frame.depth_m[i] = i as f32 * 0.5;
        }
        let mut bytes = Vec::new();
        frame.encode(&mut bytes);
        assert_eq!(bytes.len(), FRAME_HEADER + 8 * 7);
        let mut back = CameraFrame::boxed();
        back.rgb.fill(9);
        CameraFrame::decode_into(&bytes, &mut back, "t").unwrap();
        assert_eq!(
            (back.seq, back.width, back.height, back.fx),
            (3, 4, 2, 50.0)
        );
        assert_eq!(&back.rgb[..24], &frame.rgb[..24]);
        assert_eq!(&back.depth_m[..8], &frame.depth_m[..8]);
        assert!(back.rgb[24..].iter().all(|&b| b == 0));
        // A header claiming more pixels than the bytes hold is refused, not read past.
        bytes.truncate(bytes.len() - 1);
        assert!(CameraFrame::decode_into(&bytes, &mut back, "t").is_err());
    }
}
