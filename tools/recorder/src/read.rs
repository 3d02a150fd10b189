//! Reading a recording front to back, whole or cut off: a recorder killed mid-run leaves no
//! summary or footer, and its file is read to its last complete message (the end it lacks
//! is reported, not an error).

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufReader;
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};

use mcap::sans_io::LinearReaderOptions;

#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    #[error("cannot open the recording {path}: {source}")]
    Open {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path} is not an MCAP recording (or is empty): {message}")]
    NotMcap { path: PathBuf, message: String },
}

/// One recorded message, borrowed from the reader.
pub struct Recorded<'a> {
    pub topic: &'a str,
    /// The schema's name ("" for a channel without a schema).
    pub schema: &'a str,
    pub message_encoding: &'a str,
    pub metadata: &'a BTreeMap<String, String>,
    pub log_time_ns: u64,
    pub publish_time_ns: u64,
    pub data: &'a [u8],
}

/// How a read ended.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ReadEnd {
    pub messages: u64,
    /// `None`: the file ended where a finished recording ends (its footer); otherwise why
    /// it stops where it does (a cut-off recording: an error mid-record, or whole records
    /// and no footer).
    pub cut_off: Option<String>,
    /// The visitor asked to stop before the end.
    pub stopped: bool,
}

/// Calls `visit` with every message of the recording at `path`, in file order, until it
/// returns `Break` or the file ends (whole or cut off).
pub fn for_each_message(
    path: &Path,
    mut visit: impl FnMut(&Recorded) -> ControlFlow<()>,
) -> Result<ReadEnd, ReadError> {
    let file = File::open(path).map_err(|source| ReadError::Open {
        path: path.to_path_buf(),
        source,
    })?;
    let reader = mcap::io::MessageReader::new_with_options(
        BufReader::with_capacity(1 << 20, file),
        LinearReaderOptions::default().with_skip_end_magic(true),
    );
    let mut end = ReadEnd {
        messages: 0,
        cut_off: None,
        stopped: false,
    };
    for message in reader {
        match message {
            Ok(m) => {
                end.messages += 1;
                let schema = m.channel.schema.as_ref();
                let recorded = Recorded {
                    topic: &m.channel.topic,
                    schema: schema.map_or("", |s| s.name.as_str()),
                    message_encoding: &m.channel.message_encoding,
                    metadata: &m.channel.metadata,
                    log_time_ns: m.log_time,
                    publish_time_ns: m.publish_time,
                    data: &m.data,
                };
                if visit(&recorded).is_break() {
                    end.stopped = true;
                    break;
                }
            }
            Err(e) if end.messages == 0 => {
                return Err(ReadError::NotMcap {
                    path: path.to_path_buf(),
                    message: e.to_string(),
                });
            }
            Err(e) => {
                end.cut_off = Some(e.to_string());
                break;
            }
        }
    }
    // The reader ends without an error where the file ends on a record's boundary, footer
    // or not: a recorder killed just after a flush leaves such a file. Only a footer says
    // the recording was finished.
    if end.cut_off.is_none() && !end.stopped && !ends_with_footer(path)? {
        end.cut_off = Some(
            "the file ends after a whole record, without the footer of a finished recording".into(),
        );
    }
    Ok(end)
}

/// The MCAP magic that opens and closes a recording.
const MAGIC: [u8; 8] = *b"\x89MCAP0\r\n";
/// A footer record: opcode, length (20) and its 20 bytes, before the closing magic.
const FOOTER_RECORD_LEN: u64 = 1 + 8 + 20;
const FOOTER_OPCODE: u8 = 0x02;

/// Whether the file at `path` ends with a footer record and the closing magic.
fn ends_with_footer(path: &Path) -> Result<bool, ReadError> {
    use std::io::{Read, Seek, SeekFrom};
    let open_error = |source| ReadError::Open {
        path: path.to_path_buf(),
        source,
    };
    let mut file = File::open(path).map_err(open_error)?;
    let len = file.metadata().map_err(open_error)?.len();
    let tail_len = FOOTER_RECORD_LEN + MAGIC.len() as u64;
    if len < MAGIC.len() as u64 + tail_len {
        return Ok(false);
    }
    let mut tail = [0u8; (FOOTER_RECORD_LEN as usize) + 8];
    file.seek(SeekFrom::End(-(tail_len as i64)))
        .map_err(open_error)?;
    file.read_exact(&mut tail).map_err(open_error)?;
    Ok(tail[0] == FOOTER_OPCODE
        && tail[1..9] == 20u64.to_le_bytes()
        && tail[FOOTER_RECORD_LEN as usize..] == MAGIC)
}

/// Per topic: schema name, message encoding and message count.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize)]
pub struct TopicCount {
    pub topic: String,
    pub schema: String,
    pub message_encoding: String,
    pub messages: u64,
    pub first_log_time_ns: u64,
    pub last_log_time_ns: u64,
}

/// Every topic of a recording with its count, sorted by topic.
pub fn topics(path: &Path) -> Result<(Vec<TopicCount>, ReadEnd), ReadError> {
    let mut topics: BTreeMap<String, TopicCount> = BTreeMap::new();
    let end = for_each_message(path, |m| {
        let t = topics
            .entry(m.topic.to_string())
            .or_insert_with(|| TopicCount {
                topic: m.topic.into(),
                schema: m.schema.into(),
                message_encoding: m.message_encoding.into(),
                first_log_time_ns: m.log_time_ns,
                ..TopicCount::default()
            });
        t.messages += 1;
        t.first_log_time_ns = t.first_log_time_ns.min(m.log_time_ns);
        t.last_log_time_ns = t.last_log_time_ns.max(m.log_time_ns);
        ControlFlow::Continue(())
    })?;
    Ok((topics.into_values().collect(), end))
}
