//! tensor-file: vocam's files of tensors (the QPNets, the encoder, the QPNet data sets, the
//! image sets): safetensors files whose own description is JSON under the metadata key
//! [`METADATA_KEY`]. One reader, [`TensorReader`], which checks every tensor's type, shape
//! and place in the file before reading it and reads tensor by tensor (a set of gigabytes
//! is never held whole beside what is made of it); one writer, [`write_tensors`], which
//! streams (and [`TensorWriter`] for tensors already in memory); and one error,
//! [`TensorFileError`], which names the file and what it is. What a file must hold (its
//! format string, its dimensions) is its owner's to check.
//!
//! Sizes and offsets come from the file: every one is checked before it is used, so a
//! truncated or forged file is an error naming it, never a panic or a huge allocation.

use std::collections::HashMap;
use std::io::{BufReader, Cursor, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use serde::Deserialize;
use serde::de::DeserializeOwned;

/// The metadata key under which a vocam file describes itself (JSON).
pub const METADATA_KEY: &str = "vocam";

/// The largest header read (a safetensors header is JSON: a few kilobytes here).
const MAX_HEADER_BYTES: u64 = 100 << 20;

/// The element types vocam's files hold.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dtype {
    U8,
    U16,
    F32,
    F64,
}

impl Dtype {
    /// The name safetensors gives it.
    pub fn name(self) -> &'static str {
        match self {
            Dtype::U8 => "U8",
            Dtype::U16 => "U16",
            Dtype::F32 => "F32",
            Dtype::F64 => "F64",
        }
    }

    pub fn size(self) -> usize {
        match self {
            Dtype::U8 => 1,
            Dtype::U16 => 2,
            Dtype::F32 => 4,
            Dtype::F64 => 8,
        }
    }
}

/// Why a tensor file could not be read or written. `what` says what the file is ("model",
/// "encoder", "data set", "image set").
#[derive(Debug, thiserror::Error)]
pub enum TensorFileError {
    #[error("cannot read {what} {path}: {source}")]
    Read {
        what: &'static str,
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot write {what} {path}: {source}")]
    Write {
        what: &'static str,
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{what} {path} is not a readable safetensors file (truncated or corrupt?): {why}")]
    NotSafetensors {
        what: &'static str,
        path: PathBuf,
        why: String,
    },
    #[error("{what} {path}: no '{METADATA_KEY}' metadata: not a vocam {what}")]
    NoMetadata { what: &'static str, path: PathBuf },
    #[error("{what} {path}: its metadata header is not readable: {source}")]
    Metadata {
        what: &'static str,
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    #[error("{what} {path}: no tensor '{name}'")]
    Missing {
        what: &'static str,
        path: PathBuf,
        name: String,
    },
    #[error("{what} {path}: tensor '{name}' is {found}, expected {expected}")]
    Shape {
        what: &'static str,
        path: PathBuf,
        name: String,
        found: String,
        expected: String,
    },
    #[error("{what} {path}: tensor '{name}': {why}")]
    Place {
        what: &'static str,
        path: PathBuf,
        name: String,
        why: String,
    },
    #[error("{what} {path}: tensor '{name}' holds NaN or infinite values (element {index})")]
    NotFinite {
        what: &'static str,
        path: PathBuf,
        name: String,
        index: usize,
    },
    /// The file reads, but what it holds is not a valid `what` (its metadata's format,
    /// sizes that do not agree, values out of range); or what is to be saved is not.
    #[error("{what} {path}: {why}")]
    Invalid {
        what: &'static str,
        path: PathBuf,
        why: String,
    },
}

impl TensorFileError {
    /// The [`TensorFileError::Invalid`] of the `what` at `path`, for each reason given.
    pub fn invalid<'a>(what: &'static str, path: &'a Path) -> impl Fn(String) -> Self + 'a {
        move |why| Self::Invalid {
            what,
            path: path.to_path_buf(),
            why,
        }
    }
}

/// A safetensors header: each tensor's type, shape and byte range in the data, and the
/// free-form metadata.
#[derive(Deserialize)]
struct Header {
    #[serde(rename = "__metadata__", default)]
    metadata: HashMap<String, String>,
    #[serde(flatten)]
    tensors: HashMap<String, Entry>,
}

#[derive(Deserialize)]
struct Entry {
    dtype: String,
    shape: Vec<usize>,
    data_offsets: [u64; 2],
}

/// An open tensor file, its header read and checked; tensors are read one at a time.
pub struct TensorReader<R = BufReader<std::fs::File>> {
    what: &'static str,
    path: PathBuf,
    source: R,
    len: u64,
    data_start: u64,
    header: Header,
}

impl TensorReader {
    /// Opens `path` (a `what`: "model", "data set", ...) and reads its header.
    pub fn open(what: &'static str, path: &Path) -> Result<Self, TensorFileError> {
        let read = |source| TensorFileError::Read {
            what,
            path: path.to_path_buf(),
            source,
        };
        let file = std::fs::File::open(path).map_err(read)?;
        let len = file.metadata().map_err(read)?.len();
        Self::new(what, path, BufReader::with_capacity(1 << 20, file), len)
    }
}

impl TensorReader<Cursor<Vec<u8>>> {
    /// The file's `bytes`, already read (`path` names it in errors).
    pub fn from_bytes(
        what: &'static str,
        path: &Path,
        bytes: Vec<u8>,
    ) -> Result<Self, TensorFileError> {
        let len = bytes.len() as u64;
        Self::new(what, path, Cursor::new(bytes), len)
    }
}

impl<R: Read + Seek> TensorReader<R> {
    fn new(
        what: &'static str,
        path: &Path,
        mut source: R,
        len: u64,
    ) -> Result<Self, TensorFileError> {
        let not_safetensors = |why: String| TensorFileError::NotSafetensors {
            what,
            path: path.to_path_buf(),
            why,
        };
        let mut header_len = [0u8; 8];
        source
            .read_exact(&mut header_len)
            .map_err(|_| not_safetensors("shorter than a safetensors header".into()))?;
        let header_len = u64::from_le_bytes(header_len);
        if header_len > MAX_HEADER_BYTES || 8 + header_len > len {
            return Err(not_safetensors(format!(
                "a header of {header_len} bytes in a file of {len}"
            )));
        }
        let mut header = vec![0u8; header_len as usize];
        source
            .read_exact(&mut header)
            .map_err(|source| TensorFileError::Read {
                what,
                path: path.to_path_buf(),
                source,
            })?;
        let header: Header = serde_json::from_slice(&header)
            .map_err(|e| not_safetensors(format!("its header: {e}")))?;
        Ok(Self {
            what,
            path: path.to_path_buf(),
            source,
            len,
            data_start: 8 + header_len,
            header,
        })
    }

    /// The file's own description (the JSON under [`METADATA_KEY`]).
    pub fn metadata<M: DeserializeOwned>(&self) -> Result<M, TensorFileError> {
        let json =
            self.header
                .metadata
                .get(METADATA_KEY)
                .ok_or_else(|| TensorFileError::NoMetadata {
                    what: self.what,
                    path: self.path.clone(),
                })?;
        serde_json::from_str(json).map_err(|source| TensorFileError::Metadata {
            what: self.what,
            path: self.path.clone(),
            source,
        })
    }

    /// Whether the file holds a tensor `name`.
    pub fn contains(&self, name: &str) -> bool {
        self.header.tensors.contains_key(name)
    }

    /// Tensor `name`'s shape.
    pub fn shape(&self, name: &str) -> Result<&[usize], TensorFileError> {
        Ok(&self.entry(name)?.shape)
    }

    fn entry(&self, name: &str) -> Result<&Entry, TensorFileError> {
        self.header
            .tensors
            .get(name)
            .ok_or_else(|| TensorFileError::Missing {
                what: self.what,
                path: self.path.clone(),
                name: name.into(),
            })
    }

    /// Tensor `name`'s bytes, after checking that it is `dtype` of `shape` and lies
    /// inside the file.
    pub fn bytes(
        &mut self,
        name: &str,
        dtype: Dtype,
        shape: &[usize],
    ) -> Result<Vec<u8>, TensorFileError> {
        let (what, len, data_start) = (self.what, self.len, self.data_start);
        let entry = self.entry(name)?;
        if entry.dtype != dtype.name() || entry.shape != shape {
            return Err(TensorFileError::Shape {
                what,
                path: self.path.clone(),
                name: name.into(),
                found: format!("{} {:?}", entry.dtype, entry.shape),
                expected: format!("{} {shape:?}", dtype.name()),
            });
        }
        let [begin, end] = entry.data_offsets;
        let size = shape
            .iter()
            .try_fold(dtype.size(), |acc, &d| acc.checked_mul(d))
            .filter(|&s| s as u64 <= len);
        let inside = data_start.checked_add(end).is_some_and(|last| last <= len);
        let Some(size) = size.filter(|&s| end >= begin && end - begin == s as u64 && inside) else {
            return Err(TensorFileError::Place {
                what,
                path: self.path.clone(),
                name: name.into(),
                why: format!(
                    "at bytes {begin}..{end} of the data, which must be {} bytes inside the file's {}: the file is truncated or corrupt",
                    size.map_or("more than the file holds".to_string(), |s| s.to_string()),
                    len.saturating_sub(data_start)
                ),
            });
        };
        let read = |source| TensorFileError::Read {
            what,
            path: self.path.clone(),
            source,
        };
        self.source
            .seek(SeekFrom::Start(data_start + begin))
            .map_err(read)?;
        let mut bytes = vec![0u8; size];
        self.source.read_exact(&mut bytes).map_err(read)?;
        Ok(bytes)
    }

    /// Tensor `name` as f32 values, checked finite.
    pub fn f32(&mut self, name: &str, shape: &[usize]) -> Result<Vec<f32>, TensorFileError> {
        let values: Vec<f32> = self
            .bytes(name, Dtype::F32, shape)?
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        self.finite(name, values.iter().map(|v| v.is_finite()))?;
        Ok(values)
    }

    /// Tensor `name` as f64 values, checked finite.
    pub fn f64(&mut self, name: &str, shape: &[usize]) -> Result<Vec<f64>, TensorFileError> {
        let values: Vec<f64> = self
            .bytes(name, Dtype::F64, shape)?
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")))
            .collect();
        self.finite(name, values.iter().map(|v| v.is_finite()))?;
        Ok(values)
    }

    /// Tensor `name` as u16 values.
    pub fn u16(&mut self, name: &str, shape: &[usize]) -> Result<Vec<u16>, TensorFileError> {
        Ok(self
            .bytes(name, Dtype::U16, shape)?
            .chunks_exact(2)
            .map(|c| u16::from_le_bytes([c[0], c[1]]))
            .collect())
    }

    fn finite(
        &self,
        name: &str,
        mut finite: impl Iterator<Item = bool>,
    ) -> Result<(), TensorFileError> {
        match finite.position(|f| !f) {
            None => Ok(()),
            Some(index) => Err(TensorFileError::NotFinite {
                what: self.what,
                path: self.path.clone(),
                name: name.into(),
                index,
            }),
        }
    }
}

/// One tensor of a file to write: its name, type and shape (its bytes follow in order).
#[derive(Debug, Clone, PartialEq)]
pub struct TensorSpec {
    pub name: String,
    pub dtype: Dtype,
    pub shape: Vec<usize>,
}

impl TensorSpec {
    pub fn new(name: impl Into<String>, dtype: Dtype, shape: Vec<usize>) -> Self {
        Self {
            name: name.into(),
            dtype,
            shape,
        }
    }

    /// Its size in bytes (None: beyond `usize`).
    fn bytes(&self) -> Option<usize> {
        self.shape
            .iter()
            .try_fold(self.dtype.size(), |acc, &d| acc.checked_mul(d))
    }
}

/// Counts what passes through to `inner`.
struct Counting<'a> {
    inner: &'a mut dyn Write,
    written: u64,
}

impl Write for Counting<'_> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.inner.write(buf)?;
        self.written += n as u64;
        Ok(n)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.inner.flush()
    }
}

/// Writes a `what` to `path` atomically (temporary file, then rename): the header of
/// `tensors`, laid out back to back in this order with `meta` under [`METADATA_KEY`],
/// then their bytes, which `data` streams in the same order. An error leaves `path` as it
/// was. Put the widest elements first to keep every tensor aligned to its element size.
pub fn write_tensors(
    what: &'static str,
    path: &Path,
    meta: &impl serde::Serialize,
    tensors: &[TensorSpec],
    data: impl FnOnce(&mut dyn Write) -> std::io::Result<()>,
) -> Result<(), TensorFileError> {
    let meta = serde_json::to_string(meta).map_err(|source| TensorFileError::Metadata {
        what,
        path: path.to_path_buf(),
        source,
    })?;
    let mut map = serde_json::Map::new();
    map.insert(
        "__metadata__".into(),
        serde_json::json!({ METADATA_KEY: meta }),
    );
    let shape_error = |t: &TensorSpec, found: String| TensorFileError::Shape {
        what,
        path: path.to_path_buf(),
        name: t.name.clone(),
        found,
        expected: "a tensor of its own name, of a size that fits in memory".into(),
    };
    let mut offset = 0usize;
    for t in tensors {
        if t.name == "__metadata__" || map.contains_key(&t.name) {
            return Err(shape_error(t, "named twice (or '__metadata__')".into()));
        }
        let size = t
            .bytes()
            .ok_or_else(|| shape_error(t, format!("{} {:?}", t.dtype.name(), t.shape)))?;
        map.insert(
            t.name.clone(),
            serde_json::json!({
                "dtype": t.dtype.name(),
                "shape": t.shape,
                "data_offsets": [offset, offset + size],
            }),
        );
        offset += size;
    }
    let mut header = serde_json::to_vec(&map).expect("a JSON map serialises");
    // safetensors pads its header with spaces to a multiple of 8 bytes.
    header.resize(header.len().next_multiple_of(8), b' ');
    // Exactly the bytes the header promises, or the file would be refused (or misread)
    // by every reader: checked before the rename makes it the file.
    let promised = offset as u64;
    realtime::report::write_atomically_with(path, |out| {
        out.write_all(&(header.len() as u64).to_le_bytes())?;
        out.write_all(&header)?;
        let mut counting = Counting {
            inner: out,
            written: 0,
        };
        data(&mut counting)?;
        if counting.written != promised {
            return Err(std::io::Error::other(format!(
                "{} bytes of tensor data written, the header says {promised}",
                counting.written
            )));
        }
        Ok(())
    })
    .map_err(|source| TensorFileError::Write {
        what,
        path: path.to_path_buf(),
        source,
    })
}

/// Tensors gathered in memory, then written with [`write_tensors`].
#[derive(Debug, Default)]
pub struct TensorWriter {
    specs: Vec<TensorSpec>,
    bytes: Vec<Vec<u8>>,
}

impl TensorWriter {
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds tensor `name` of `shape` holding `values` (as many as the shape says).
    pub fn f32(&mut self, name: impl Into<String>, shape: Vec<usize>, values: &[f32]) -> &mut Self {
        let bytes = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.push(TensorSpec::new(name, Dtype::F32, shape), bytes)
    }

    /// Adds tensor `name` of `shape` holding `values` (as many as the shape says).
    pub fn f64(&mut self, name: impl Into<String>, shape: Vec<usize>, values: &[f64]) -> &mut Self {
        let bytes = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.push(TensorSpec::new(name, Dtype::F64, shape), bytes)
    }

    fn push(&mut self, spec: TensorSpec, bytes: Vec<u8>) -> &mut Self {
        self.specs.push(spec);
        self.bytes.push(bytes);
        self
    }

    /// Writes the tensors as a `what` to `path`, with `meta` (see [`write_tensors`]).
    pub fn write(
        &self,
        what: &'static str,
        path: &Path,
        meta: &impl serde::Serialize,
    ) -> Result<(), TensorFileError> {
        for (spec, bytes) in self.specs.iter().zip(&self.bytes) {
            if spec.bytes() != Some(bytes.len()) {
                return Err(TensorFileError::Shape {
                    what,
                    path: path.to_path_buf(),
                    name: spec.name.clone(),
                    found: format!("{} bytes", bytes.len()),
                    expected: format!("{} {:?}", spec.dtype.name(), spec.shape),
                });
            }
        }
        write_tensors(what, path, meta, &self.specs, |out| {
            self.bytes.iter().try_for_each(|b| out.write_all(b))
        })
    }
}
