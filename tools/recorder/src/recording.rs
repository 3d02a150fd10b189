//! The MCAP file of a recording, written with the `mcap` crate (uncompressed: its
//! compressors are C libraries, and a run's messages are small), chunk by chunk.
//!
//! The file is written as `<name>.mcap.partial` and renamed to `<name>.mcap` when the
//! recording ends cleanly (the summary and index written). A recorder killed before leaves
//! the `.partial` file, readable up to its last flushed chunk ([`Recording::flush`] ends
//! the chunk in progress; the recorder flushes every second): [`crate::read`] reads such a
//! file to its last complete message.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use mcap::records::MessageHeader;

use shm_schema::raw::{MESSAGE_ENCODING, RawMessage, channel_metadata, schema_name, schema_text};

/// The MCAP profile of vocam's recordings.
pub const PROFILE: &str = "vocam";

#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    #[error("cannot create the recording {path}: {source}")]
    Create {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot write the recording {path}: {source}")]
    Write {
        path: PathBuf,
        #[source]
        source: mcap::McapError,
    },
    #[error("cannot encode a {schema} message for {path}: {message}")]
    Encode {
        path: PathBuf,
        schema: String,
        message: String,
    },
    #[error("cannot rename {from} to {to}: {source}")]
    Rename {
        from: PathBuf,
        to: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

/// A channel of the file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChannelId {
    id: u16,
    index: usize,
}

/// What was written to one channel.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct ChannelCount {
    pub topic: String,
    pub schema: String,
    pub messages: u64,
    pub bytes: u64,
}

pub struct Recording {
    writer: mcap::Writer<BufWriter<File>>,
    partial: PathBuf,
    path: PathBuf,
    channels: Vec<ChannelCount>,
    buffer: Vec<u8>,
}

/// The error of a failed write to the file at `path`.
fn write_error(path: &Path) -> impl FnOnce(mcap::McapError) -> RecordingError + '_ {
    move |source| RecordingError::Write {
        path: path.to_path_buf(),
        source,
    }
}

/// The path a recording in progress is written to.
pub fn partial_path(path: &Path) -> PathBuf {
    let mut name = path.as_os_str().to_owned();
    name.push(".partial");
    PathBuf::from(name)
}

impl Recording {
    /// Starts a recording that ends as `path` (written as `path` + `.partial` until then).
    pub fn create(path: &Path) -> Result<Self, RecordingError> {
        let partial = partial_path(path);
        let file = File::create(&partial).map_err(|source| RecordingError::Create {
            path: partial.clone(),
            source,
        })?;
        let writer = mcap::WriteOptions::new()
            .compression(None)
            .profile(PROFILE)
            .library(concat!("vocam recorder ", env!("CARGO_PKG_VERSION")))
            .chunk_size(Some(1 << 20))
            .create(BufWriter::with_capacity(1 << 20, file))
            .map_err(write_error(&partial))?;
        Ok(Self {
            writer,
            partial,
            path: path.to_path_buf(),
            channels: Vec::new(),
            buffer: Vec::with_capacity(1 << 17),
        })
    }

    /// The file being written (`.partial` until [`Self::finish`]).
    pub fn partial(&self) -> &Path {
        &self.partial
    }

    fn add_channel(
        &mut self,
        topic: &str,
        schema: (&str, &str, &[u8]),
        message_encoding: &str,
        metadata: &BTreeMap<String, String>,
    ) -> Result<ChannelId, RecordingError> {
        let schema_id = self
            .writer
            .add_schema(schema.0, schema.1, schema.2)
            .map_err(write_error(&self.partial))?;
        let id = self
            .writer
            .add_channel(schema_id, topic, message_encoding, metadata)
            .map_err(write_error(&self.partial))?;
        self.channels.push(ChannelCount {
            topic: topic.into(),
            schema: schema.0.into(),
            ..ChannelCount::default()
        });
        Ok(ChannelId {
            id,
            index: self.channels.len() - 1,
        })
    }

    /// A channel of the stack's own messages `T` (their bytes, [`crate::raw`]).
    pub fn raw_channel<T: RawMessage>(&mut self, topic: &str) -> Result<ChannelId, RecordingError> {
        let text = schema_text::<T>();
        self.add_channel(
            topic,
            (schema_name::<T>(), MESSAGE_ENCODING, text.as_bytes()),
            MESSAGE_ENCODING,
            &channel_metadata::<T>(),
        )
    }

    /// A channel of Foxglove's well-known type `M` (protobuf).
    pub fn foxglove_channel<M: foxglove::Encode>(
        &mut self,
        topic: &str,
    ) -> Result<ChannelId, RecordingError> {
        let schema = M::get_schema().expect("Foxglove's message types carry their schema");
        self.add_channel(
            topic,
            (&schema.name, &schema.encoding, &schema.data),
            &M::get_message_encoding(),
            &BTreeMap::new(),
        )
    }

    /// Writes one message's bytes.
    pub fn write_bytes(
        &mut self,
        channel: ChannelId,
        log_time_ns: u64,
        publish_time_ns: u64,
        bytes: &[u8],
    ) -> Result<(), RecordingError> {
        let count = &mut self.channels[channel.index];
        count.messages += 1;
        count.bytes += bytes.len() as u64;
        let header = MessageHeader {
            channel_id: channel.id,
            // MCAP's sequence is 32 bits; the message's own (64-bit) is in its bytes.
            sequence: count.messages as u32,
            log_time: log_time_ns,
            publish_time: publish_time_ns,
        };
        self.writer
            .write_to_known_channel(&header, bytes)
            .map_err(write_error(&self.partial))
    }

    /// Writes a stack message `T` on its raw channel.
    pub fn write_raw<T: RawMessage>(
        &mut self,
        channel: ChannelId,
        log_time_ns: u64,
        message: &T,
    ) -> Result<(), RecordingError> {
        self.encode_and_write(channel, log_time_ns, message.publish_time_ns(), |buffer| {
            message.encode(buffer);
            Ok(())
        })
    }

    /// Writes a Foxglove message.
    pub fn write_foxglove<M: foxglove::Encode>(
        &mut self,
        channel: ChannelId,
        log_time_ns: u64,
        message: &M,
    ) -> Result<(), RecordingError> {
        self.encode_and_write(channel, log_time_ns, log_time_ns, |buffer| {
            message.encode(buffer).map_err(|e| e.to_string())
        })
    }

    /// Encodes a message into the reused buffer with `encode` (its error: why not), then
    /// writes it.
    fn encode_and_write(
        &mut self,
        channel: ChannelId,
        log_time_ns: u64,
        publish_time_ns: u64,
        encode: impl FnOnce(&mut Vec<u8>) -> Result<(), String>,
    ) -> Result<(), RecordingError> {
        let mut buffer = std::mem::take(&mut self.buffer);
        buffer.clear();
        let written = encode(&mut buffer)
            .map_err(|message| RecordingError::Encode {
                path: self.partial.clone(),
                schema: self.channels[channel.index].schema.clone(),
                message,
            })
            .and_then(|()| self.write_bytes(channel, log_time_ns, publish_time_ns, &buffer));
        self.buffer = buffer;
        written
    }

    /// Ends the chunk in progress and hands everything to the OS: a recorder killed after
    /// this leaves a file readable up to here.
    pub fn flush(&mut self) -> Result<(), RecordingError> {
        self.writer.flush().map_err(write_error(&self.partial))
    }

    pub fn counts(&self) -> &[ChannelCount] {
        &self.channels
    }

    /// Writes the summary and index and renames the file to its final name.
    pub fn finish(mut self) -> Result<(PathBuf, Vec<ChannelCount>), RecordingError> {
        self.writer.finish().map_err(write_error(&self.partial))?;
        let mut file = self.writer.into_inner();
        std::io::Write::flush(&mut file).map_err(|source| RecordingError::Create {
            path: self.partial.clone(),
            source,
        })?;
        drop(file);
        std::fs::rename(&self.partial, &self.path).map_err(|source| RecordingError::Rename {
            from: self.partial.clone(),
            to: self.path.clone(),
            source,
        })?;
        Ok((self.path, self.channels))
    }
}
