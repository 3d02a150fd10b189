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

use std::io::Write;
use std::path::Path;

use serde::{Deserialize, Serialize};
use tensor_file::{Dtype, TensorFileError, TensorReader, TensorSpec, write_tensors};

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

/// Why an image set file could not be read or written (its `Invalid`: what it holds is not valid).
pub type ImageSetError = TensorFileError;

/// What an image set is called in errors.
const WHAT: &str = "image set";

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
        let invalid = TensorFileError::invalid(WHAT, path);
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
        // Widest elements first: every tensor starts aligned to its element size.
        let tensors = [
            TensorSpec::new("cube_position", Dtype::F32, vec![n, 3]),
            TensorSpec::new("visible_fraction", Dtype::F32, vec![n]),
            TensorSpec::new("qpos", Dtype::F32, vec![n, JOINTS]),
            TensorSpec::new("depth_mm", Dtype::U16, vec![n, h, w]),
            TensorSpec::new("rgb", Dtype::U8, vec![n, h, w, 3]),
        ];
        let floats =
            |out: &mut dyn Write, v: &mut dyn Iterator<Item = f32>| -> std::io::Result<()> {
                write_chunked(out, v.map(f32::to_le_bytes))
            };
        write_tensors(WHAT, path, &meta, &tensors, |out| {
            floats(out, &mut self.cube_position.iter().flatten().copied())?;
            floats(out, &mut self.visible_fraction.iter().copied())?;
            floats(out, &mut self.qpos.iter().flatten().copied())?;
            write_chunked(
                out,
                self.depth_m.iter().map(|&d| depth_to_mm(d).to_le_bytes()),
            )?;
            out.write_all(&self.rgb)
        })?;
        Ok(())
    }

    /// Reads a set written by [`ImageSet::save`] (or an older `vocam.images/v1` file, its
    /// depth in f32 metres), tensor by tensor from the file: the file is never held in
    /// memory whole beside the set.
    pub fn load(path: &Path) -> Result<Self, ImageSetError> {
        let invalid = TensorFileError::invalid(WHAT, path);
        let mut file = TensorReader::open(WHAT, path)?;
        let meta: ImageSetMeta = file.metadata()?;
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
        let rgb = file.bytes("rgb", Dtype::U8, &[n, h, w, 3])?;
        let depth_m: Vec<f32> = if depth_in_mm {
            file.u16("depth_mm", &[n, h, w])?
                .into_iter()
                .map(|mm| mm as f32 * 1e-3)
                .collect()
        } else {
            file.f32("depth_m", &[n, h, w])?
        };
        let cube = file.f32("cube_position", &[n, 3])?;
        let visible_fraction = file.f32("visible_fraction", &[n])?;
        let qpos = file.f32("qpos", &[n, JOINTS])?;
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
