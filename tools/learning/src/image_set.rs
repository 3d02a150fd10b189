//! The encoder's image data set on disk: RGB-D frames as the plant's camera renders them,
//! each labelled with the true position of the target cube. A safetensors file:
//! - `rgb` u8 [N, H, W, 3] and `depth_m` f32 [N, H, W]: the frames' pixels as the camera
//!   publishes them ([`shm_schema::messages::pixel_format::RGB8_DEPTH_F32`]);
//! - `cube_position` f32 [N, 3]: the cube's centre in world (m);
//! - `visible_fraction` f32 [N]: the share of the cube's image the arm or a distractor
//!   leaves visible (0: hidden or outside the image);
//! - `qpos` f32 [N, 7]: the arm's posture in the frame;
//! - metadata key `vocam` (JSON, [`ImageSetMeta`]).
//!
//! Written atomically; loading checks the format and every shape, naming the file.

use std::path::{Path, PathBuf};

use safetensors::SafeTensorError;
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};

use realtime::report::write_atomically;

pub const IMAGE_SET_FORMAT: &str = "vocam.images/v1";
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
    #[error(
        "image set {path} is not a readable safetensors file (truncated or corrupt?): {source}"
    )]
    Corrupt {
        path: PathBuf,
        #[source]
        source: SafeTensorError,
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

    /// Writes the set to `path` (temporary file, then rename).
    pub fn save(&self, path: &Path) -> Result<(), ImageSetError> {
        let (n, h, w) = (self.meta.count, self.meta.height, self.meta.width);
        let invalid = |why: String| ImageSetError::Invalid {
            path: path.to_path_buf(),
            why,
        };
        let f32_bytes = |v: &mut dyn Iterator<Item = f32>| -> Vec<u8> {
            v.flat_map(|x| x.to_le_bytes()).collect()
        };
        let depth = f32_bytes(&mut self.depth_m.iter().copied());
        let cube = f32_bytes(&mut self.cube_position.iter().flatten().copied());
        let visible = f32_bytes(&mut self.visible_fraction.iter().copied());
        let qpos = f32_bytes(&mut self.qpos.iter().flatten().copied());
        fn view(dtype: Dtype, shape: Vec<usize>, bytes: &[u8]) -> Result<TensorView<'_>, String> {
            TensorView::new(dtype, shape, bytes).map_err(|e| e.to_string())
        }
        let views = [
            (
                "rgb",
                view(Dtype::U8, vec![n, h, w, 3], &self.rgb).map_err(invalid)?,
            ),
            (
                "depth_m",
                view(Dtype::F32, vec![n, h, w], &depth).map_err(invalid)?,
            ),
            (
                "cube_position",
                view(Dtype::F32, vec![n, 3], &cube).map_err(invalid)?,
            ),
            (
                "visible_fraction",
                view(Dtype::F32, vec![n], &visible).map_err(invalid)?,
            ),
            (
                "qpos",
                view(Dtype::F32, vec![n, JOINTS], &qpos).map_err(invalid)?,
            ),
        ];
        let meta = serde_json::to_string(&self.meta).map_err(|source| ImageSetError::Metadata {
            path: path.to_path_buf(),
            source,
        })?;
        let header = std::collections::HashMap::from([("vocam".to_string(), meta)]);
        let bytes =
            safetensors::serialize(views, Some(header)).map_err(|e| invalid(e.to_string()))?;
        write_atomically(path, &bytes).map_err(|source| ImageSetError::Write {
            path: path.to_path_buf(),
            source,
        })
    }

    pub fn load(path: &Path) -> Result<Self, ImageSetError> {
        let bytes = std::fs::read(path).map_err(|source| ImageSetError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        let invalid = |why: String| ImageSetError::Invalid {
            path: path.to_path_buf(),
            why,
        };
        let corrupt = |source| ImageSetError::Corrupt {
            path: path.to_path_buf(),
            source,
        };
        let tensors = SafeTensors::deserialize(&bytes).map_err(corrupt)?;
        let (_, header) = SafeTensors::read_metadata(&bytes).map_err(corrupt)?;
        let meta_json = header
            .metadata()
            .as_ref()
            .and_then(|m| m.get("vocam"))
            .ok_or_else(|| invalid("no 'vocam' metadata: not a vocam image set".into()))?;
        let meta: ImageSetMeta =
            serde_json::from_str(meta_json).map_err(|source| ImageSetError::Metadata {
                path: path.to_path_buf(),
                source,
            })?;
        if meta.format != IMAGE_SET_FORMAT {
            return Err(invalid(format!(
                "format '{}', this build reads '{IMAGE_SET_FORMAT}'",
                meta.format
            )));
        }
        let (n, h, w) = (meta.count, meta.height, meta.width);
        let tensor = |name: &str, dtype: Dtype, shape: Vec<usize>| {
            let t = tensors
                .tensor(name)
                .map_err(|e| invalid(format!("tensor '{name}': {e}")))?;
            if t.dtype() != dtype || t.shape() != shape.as_slice() {
                return Err(invalid(format!(
                    "tensor '{name}' is {:?} {:?}, expected {dtype:?} {shape:?} (metadata: {n} images of {w}x{h})",
                    t.dtype(),
                    t.shape()
                )));
            }
            Ok(t.data().to_vec())
        };
        let floats = |b: Vec<u8>| -> Vec<f32> {
            b.chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect()
        };
        let rgb = tensor("rgb", Dtype::U8, vec![n, h, w, 3])?;
        let depth_m = floats(tensor("depth_m", Dtype::F32, vec![n, h, w])?);
        let cube = floats(tensor("cube_position", Dtype::F32, vec![n, 3])?);
        let visible_fraction = floats(tensor("visible_fraction", Dtype::F32, vec![n])?);
        let qpos = floats(tensor("qpos", Dtype::F32, vec![n, JOINTS])?);
        if let Some(bad) = depth_m.iter().position(|d| !d.is_finite() || *d < 0.0) {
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
            meta,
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
