//! The encoder's image data set on disk: RGB-D frames as the plant's camera renders them,
//! each labelled with the true position of the target cube. A safetensors file:
//! - `rgb` u8 [N, H, W, 3] and `depth_mm` u16 [N, H, W]: the frames' pixels as the camera
//!   publishes them ([`shm_schema::messages::pixel_format::RGB8_DEPTH_F32`]), the depth
//!   rounded to whole millimetres (0: no return) so that 100,000 frames of 128x128 take
//!   8 GB, not 11 (`vocam.images/v1` files, with `depth_m` f32, are still read);
//! - `cube_position` f32 [N, 3]: the cube's centre in world (m);
//! - `visible_fraction` f32 [N]: the share of the cube's image the arm or a distractor
//!   leaves visible (0: hidden or outside the image);
//! - `qpos` f32 [N, 7]: the arm's posture in the frame;
//! - metadata key `vocam` (JSON, [`ImageSetMeta`]).
//!
//! Written atomically and streamed; loading checks the format and every shape, naming the
//! file, and reads tensor by tensor, so neither holds the file whole beside the set.

use std::path::{Path, PathBuf};

use std::io::{Read, Seek, SeekFrom, Write};

use safetensors::tensor::Dtype;
use serde::{Deserialize, Serialize};

use realtime::report::write_atomically_with;

pub const IMAGE_SET_FORMAT: &str = "vocam.images/v2";
/// The earlier format, still read: depth as f32 metres (`depth_m`).
pub const IMAGE_SET_FORMAT_V1: &str = "vocam.images/v1";
const JOINTS: usize = shm_schema::messages::JOINTS;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ImageSetMeta {
    pub format: String,
    pub count: usize,
    pub width: usize,
    pub height: usize,
    pub seed: u64,
    /// The generator's settings (scene file, appearance ranges, distractors), for
    /// regeneration.
    pub generation: serde_json::Value,
}

/// Images in memory, row-major as on disk.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageSet {
    pub meta: ImageSetMeta,
    pub rgb: Vec<u8>,
    pub depth_m: Vec<f32>,
    pub cube_position: Vec<[f32; 3]>,
    pub visible_fraction: Vec<f32>,
    pub qpos: Vec<[f32; JOINTS]>,
}

#[derive(Debug, thiserror::Error)]
pub enum ImageSetError {
    #[error("cannot read image set {path}: {source}")]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot write image set {path}: {source}")]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("image set {path}: its metadata header is not readable: {source}")]
    Metadata {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    #[error("image set {path}: {why}")]
    Invalid { path: PathBuf, why: String },
}

impl ImageSet {
    pub fn pixels(&self) -> usize {
        self.meta.width * self.meta.height
    }

    /// Image `i`'s RGB bytes and depths.
    pub fn image(&self, i: usize) -> (&[u8], &[f32]) {
        let n = self.pixels();
        (
            &self.rgb[3 * n * i..3 * n * (i + 1)],
            &self.depth_m[n * i..n * (i + 1)],
        )
    }

    /// Writes the set to `path` (temporary file, then rename), streamed: nothing the size
    /// of the set is built in memory beside it. Depth is stored as whole millimetres.
    pub fn save(&self, path: &Path) -> Result<(), ImageSetError> {
        let (n, h, w) = (self.meta.count, self.meta.height, self.meta.width);
        let invalid = |why: String| ImageSetError::Invalid {
            path: path.to_path_buf(),
            why,
        };
        if self.rgb.len() != 3 * n * h * w
            || self.depth_m.len() != n * h * w
            || self.cube_position.len() != n
            || self.visible_fraction.len() != n
            || self.qpos.len() != n
        {
            return Err(invalid(format!(
                "the set's arrays do not hold {n} images of {w}x{h}"
            )));
        }
        let meta = ImageSetMeta {
            format: IMAGE_SET_FORMAT.into(),
            ..self.meta.clone()
        };
        let meta = serde_json::to_string(&meta).map_err(|source| ImageSetError::Metadata {
            path: path.to_path_buf(),
            source,
        })?;
        // Widest elements first: every tensor starts aligned to its element size.
        let tensors = [
            ("cube_position", Dtype::F32, vec![n, 3]),
            ("visible_fraction", Dtype::F32, vec![n]),
            ("qpos", Dtype::F32, vec![n, JOINTS]),
            ("depth_mm", Dtype::U16, vec![n, h, w]),
            ("rgb", Dtype::U8, vec![n, h, w, 3]),
        ];
        let header = safetensors_header(&tensors, &meta);
        let floats =
            |out: &mut dyn Write, v: &mut dyn Iterator<Item = f32>| -> std::io::Result<()> {
                write_chunked(out, v.map(f32::to_le_bytes))
            };
        write_atomically_with(path, |out| {
            out.write_all(&(header.len() as u64).to_le_bytes())?;
            out.write_all(&header)?;
            floats(out, &mut self.cube_position.iter().flatten().copied())?;
            floats(out, &mut self.visible_fraction.iter().copied())?;
            floats(out, &mut self.qpos.iter().flatten().copied())?;
            write_chunked(
                out,
                self.depth_m.iter().map(|&d| depth_to_mm(d).to_le_bytes()),
            )?;
            out.write_all(&self.rgb)
        })
        .map_err(|source| ImageSetError::Write {
            path: path.to_path_buf(),
            source,
        })
    }

    /// Reads a set written by [`ImageSet::save`] (or an older `vocam.images/v1` file, its
    /// depth in f32 metres), tensor by tensor from the file: the file is never held in
    /// memory whole beside the set.
    pub fn load(path: &Path) -> Result<Self, ImageSetError> {
        let read_error = |source| ImageSetError::Read {
            path: path.to_path_buf(),
            source,
        };
        let invalid = |why: String| ImageSetError::Invalid {
            path: path.to_path_buf(),
            why,
        };
        let mut file = std::io::BufReader::with_capacity(
            1 << 20,
            std::fs::File::open(path).map_err(read_error)?,
        );
        let file_len = file.get_ref().metadata().map_err(read_error)?.len();
        let mut len = [0u8; 8];
        file.read_exact(&mut len)
            .map_err(|_| invalid("shorter than a safetensors header: truncated?".into()))?;
        let header_len = u64::from_le_bytes(len);
        if header_len > (100 << 20) || 8 + header_len > file_len {
            return Err(invalid(format!(
                "a safetensors header of {header_len} bytes in a file of {file_len}: not a safetensors file, or truncated"
            )));
        }
        let mut header = vec![0u8; header_len as usize];
        file.read_exact(&mut header).map_err(read_error)?;
        let header: SafetensorsHeader = serde_json::from_slice(&header)
            .map_err(|e| invalid(format!("its safetensors header is not readable: {e}")))?;
        let meta_json = header
            .metadata
            .get("vocam")
            .ok_or_else(|| invalid("no 'vocam' metadata: not a vocam image set".into()))?;
        let meta: ImageSetMeta =
            serde_json::from_str(meta_json).map_err(|source| ImageSetError::Metadata {
                path: path.to_path_buf(),
                source,
            })?;
        let depth_in_mm = match meta.format.as_str() {
            IMAGE_SET_FORMAT => true,
            IMAGE_SET_FORMAT_V1 => false,
            other => {
                return Err(invalid(format!(
                    "format '{other}', this build reads '{IMAGE_SET_FORMAT}' and '{IMAGE_SET_FORMAT_V1}'"
                )));
            }
        };
        let (n, h, w) = (meta.count, meta.height, meta.width);
        let data_start = 8 + header_len;
        // Each tensor's bytes, after checking its type, shape and place in the file.
        let mut bytes_of = |name: &str, dtype: &str, shape: Vec<usize>, size: usize| {
            let t = header
                .tensors
                .get(name)
                .ok_or_else(|| invalid(format!("no tensor '{name}'")))?;
            let [begin, end] = t.data_offsets;
            if t.dtype != dtype || t.shape != shape {
                return Err(invalid(format!(
                    "tensor '{name}' is {} {:?}, expected {dtype} {shape:?} (metadata: {n} images of {w}x{h})",
                    t.dtype, t.shape
                )));
            }
            // Sizes and offsets come from the file: checked, never wrapped.
            let want = shape
                .iter()
                .try_fold(size, |acc, &d| acc.checked_mul(d))
                .filter(|&w| (w as u64) <= file_len);
            let inside = data_start
                .checked_add(end)
                .is_some_and(|last| last <= file_len);
            let fits = want.filter(|&w| end >= begin && end - begin == w as u64 && inside);
            let Some(want) = fits else {
                return Err(invalid(format!(
                    "tensor '{name}': bytes {begin}..{end} of the data, expected {} inside the file's {} (truncated?)",
                    want.map_or("more than the file holds".to_string(), |w| format!("{w}")),
                    file_len.saturating_sub(data_start)
                )));
            };
            file.seek(SeekFrom::Start(data_start + begin))
                .map_err(read_error)?;
            let mut bytes = vec![0u8; want];
            file.read_exact(&mut bytes).map_err(read_error)?;
            Ok(bytes)
        };
        let floats = |b: Vec<u8>| -> Vec<f32> {
            b.chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect()
        };
        let rgb = bytes_of("rgb", "U8", vec![n, h, w, 3], 1)?;
        let depth_m = if depth_in_mm {
            bytes_of("depth_mm", "U16", vec![n, h, w], 2)?
                .chunks_exact(2)
                .map(|c| u16::from_le_bytes([c[0], c[1]]) as f32 * 1e-3)
                .collect()
        } else {
            floats(bytes_of("depth_m", "F32", vec![n, h, w], 4)?)
        };
        let cube = floats(bytes_of("cube_position", "F32", vec![n, 3], 4)?);
        let visible_fraction = floats(bytes_of("visible_fraction", "F32", vec![n], 4)?);
        let qpos = floats(bytes_of("qpos", "F32", vec![n, JOINTS], 4)?);
        if let Some(bad) = depth_m
            .iter()
            .position(|d: &f32| !d.is_finite() || *d < 0.0)
        {
            return Err(invalid(format!(
                "depth_m of image {} is {} (must be finite and >= 0)",
                bad / (w * h),
                depth_m[bad]
            )));
        }
        if let Some(bad) = cube.iter().position(|c| !c.is_finite()) {
            return Err(invalid(format!(
                "cube_position of image {} is not finite",
                bad / 3
            )));
        }
        Ok(Self {
            meta: ImageSetMeta {
                format: IMAGE_SET_FORMAT.into(),
                ..meta
            },
            rgb,
            depth_m,
            cube_position: cube.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
            visible_fraction,
            qpos: qpos
                .chunks_exact(JOINTS)
                .map(|c| std::array::from_fn(|j| c[j]))
                .collect(),
        })
    }
}

/// A depth in metres as the file's whole millimetres: 0 (no return) stays 0, a depth
/// beyond 65.535 m saturates. The camera's noise (1 mm and more) dwarfs the rounding.
fn depth_to_mm(d: f32) -> u16 {
    (d * 1e3).round().clamp(0.0, u16::MAX as f32) as u16
}

/// Writes each item's bytes, gathered into 1 MiB chunks.
fn write_chunked<const B: usize>(
    out: &mut dyn Write,
    items: impl Iterator<Item = [u8; B]>,
) -> std::io::Result<()> {
    let mut chunk = Vec::with_capacity(1 << 20);
    for item in items {
        chunk.extend_from_slice(&item);
        if chunk.len() >= 1 << 20 {
            out.write_all(&chunk)?;
            chunk.clear();
        }
    }
    out.write_all(&chunk)
}

/// A safetensors file's header: each tensor's type, shape and byte range in the data,
/// and the free-form metadata.
#[derive(Deserialize)]
struct SafetensorsHeader {
    #[serde(rename = "__metadata__", default)]
    metadata: std::collections::HashMap<String, String>,
    #[serde(flatten)]
    tensors: std::collections::HashMap<String, SafetensorsEntry>,
}

#[derive(Deserialize)]
struct SafetensorsEntry {
    dtype: String,
    shape: Vec<usize>,
    data_offsets: [u64; 2],
}

/// The safetensors header (JSON, padded with spaces to 8 bytes) of `tensors` laid out
/// back to back in this order, with `vocam` metadata `meta`.
fn safetensors_header(tensors: &[(&str, Dtype, Vec<usize>)], meta: &str) -> Vec<u8> {
    let mut map = serde_json::Map::new();
    map.insert("__metadata__".into(), serde_json::json!({ "vocam": meta }));
    let mut offset = 0usize;
    for (name, dtype, shape) in tensors {
        let size = shape.iter().product::<usize>() * dtype.bitsize() / 8;
        map.insert(
            name.to_string(),
            serde_json::json!({
                "dtype": format!("{dtype:?}"),
                "shape": shape,
                "data_offsets": [offset, offset + size],
            }),
        );
        offset += size;
    }
    let mut header = serde_json::to_vec(&map).expect("a JSON map serialises");
    header.resize(header.len().div_ceil(8) * 8, b' ');
    header
}
