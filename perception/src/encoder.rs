//! The image encoder: a CNN shaped like the paper's (3x3 convolutions with ReLU, 2x2 max
//! pooling after some of them, then two fully connected layers), scaled down to encode a
//! 64x64 RGB-D frame in about a millisecond on one core; a 128x128 frame enters it folded
//! into 2x2 pixel blocks ([`EncoderMeta::input_block`]) at about the same cost. Its
//! convolution layers' output is
//! the image embedding the vision QPNet reads, read out one of two ways ([`Readout`]):
//! flattened, or as learned keypoints (a spatial softmax per channel: where the channel
//! fires, the depth there and how strongly it fires). The fully connected head decodes the
//! target cube's position (and whether it is visible) from the embedding, for training the
//! convolutions and for monitoring.
//!
//! As in the planner's QPNet: an immutable [`Encoder`] (weights, shapes, normalisation)
//! and a preallocated [`EncoderData`] workspace; [`encode`] allocates nothing. The file is
//! safetensors with a `vocam` metadata header ([`EncoderMeta`]), checked at load.

use std::path::Path;

use serde::{Deserialize, Serialize};
use tensor_file::{TensorFileError, TensorReader, TensorWriter};

use crate::conv::{ConvShape, Kernel, conv3x3, dense, max_pool2};

pub const ENCODER_FORMAT: &str = "vocam.encoder/v1";
/// Input channels: R, G, B (0-1) and depth (m, 0 where the sensor had no return).
pub const INPUT_CHANNELS: usize = 4;
/// Head outputs: the cube's position (normalised) and a visibility logit.
pub const HEAD_OUTPUTS: usize = 4;

/// How the last convolution's output [C, h, w] becomes the embedding.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Readout {
    /// All C x h x w values (the files written before keypoints have this).
    #[default]
    Flatten,
    /// [`KEYPOINT_FEATURES`] values per channel, grouped by feature
    /// (`embedding[f * C + c]`): with p the softmax of the channel over its h x w cells
    /// and (u, v) the cell centres in [-1, 1] (x right, y down), E[u], E[v]; the depth
    /// there, d = E[nearest depth] / E[has depth] over the cells ([`depth_cells`]); d E[u], d E[v]; and the channel's largest value. The
    /// last convolution has no ReLU: its outputs are the logits, free to push the
    /// background down as well as the keypoint up. A
    /// position in the camera frame is then linear in (d u, d v, d), which keeps the head
    /// and the planner's network from having to learn the product. Parameter-free, as
    /// max pooling is: the convolutions learn where to fire.
    Keypoints,
}

/// Values per channel of [`Readout::Keypoints`].
pub const KEYPOINT_FEATURES: usize = 6;
/// Keeps the keypoint depth finite where a channel's cells have no depth return.
pub const KEYPOINT_DEPTH_EPS: f32 = 1e-6;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EncoderMeta {
    pub format: String,
    pub width: usize,
    pub height: usize,
    /// Side of the pixel blocks the frame is folded into before the first convolution
    /// (space to depth): a `b x b` block of the 4 input channels becomes `4 b^2` channels
    /// of one cell, so a 128x128 frame enters the convolutions as 16 x 64 x 64. The first
    /// layer then reads every pixel at the cost of a 64x64 network's. 1: no folding (the
    /// files written before it have none).
    #[serde(default = "one")]
    pub input_block: usize,
    /// Output channels of each convolution.
    pub channels: Vec<usize>,
    /// Convolutions (0-based) followed by a 2x2 max pool.
    pub pool_after: Vec<usize>,
    /// Width of the hidden fully connected layer.
    pub hidden: usize,
    /// How the convolutions' output becomes the embedding.
    #[serde(default)]
    pub readout: Readout,
    /// Per input channel: (x - mean) / std.
    pub input_mean: [f32; INPUT_CHANNELS],
    pub input_std: [f32; INPUT_CHANNELS],
    /// The cube position is `head[0..3] * position_std + position_mean` (world, m).
    pub position_mean: [f32; 3],
    pub position_std: [f32; 3],
    /// How it was trained (data set, epochs, seed, validation figures).
    pub training: serde_json::Value,
}

fn one() -> usize {
    1
}

impl EncoderMeta {
    /// The first convolution's input: (channels, height, width) after the frame is folded
    /// into [`EncoderMeta::input_block`]s.
    pub fn input_shape(&self) -> (usize, usize, usize) {
        let b = self.input_block.max(1);
        (INPUT_CHANNELS * b * b, self.height / b, self.width / b)
    }

    /// The convolutions' shapes, and the spatial size after the last one.
    pub fn conv_shapes(&self) -> (Vec<ConvShape>, usize, usize) {
        let (mut c, mut h, mut w) = self.input_shape();
        let mut shapes = Vec::with_capacity(self.channels.len());
        for (i, &out) in self.channels.iter().enumerate() {
            shapes.push(ConvShape {
                in_channels: c,
                out_channels: out,
                height: h,
                width: w,
            });
            c = out;
            if self.pool_after.contains(&i) {
                h /= 2;
                w /= 2;
            }
        }
        (shapes, h, w)
    }

    /// Length of the embedding.
    pub fn embedding_len(&self) -> usize {
        let (h, w) = self.feature_map();
        let channels = self.channels.last().copied().unwrap_or(0);
        match self.readout {
            Readout::Flatten => channels * h * w,
            Readout::Keypoints => KEYPOINT_FEATURES * channels,
        }
    }

    /// Whether convolution `i` is followed by a ReLU: all are but the last of a keypoint
    /// readout, whose outputs are the softmax's logits.
    pub fn relu_after(&self, i: usize) -> bool {
        !(self.readout == Readout::Keypoints && i + 1 == self.channels.len())
    }

    /// Height and width of the last convolution's output after its pooling (allocates
    /// nothing, unlike [`EncoderMeta::conv_shapes`]).
    pub fn feature_map(&self) -> (usize, usize) {
        let pools = (0..self.channels.len())
            .filter(|i| self.pool_after.contains(i))
            .count() as u32;
        let shrink = |x: usize| x.checked_shr(pools).unwrap_or(0);
        let (_, h, w) = self.input_shape();
        (shrink(h), shrink(w))
    }

    /// The keypoint cells' side in input pixels (the image over the last feature map).
    pub fn cell_size(&self) -> usize {
        self.height / self.feature_map().0.max(1)
    }
}

/// The keypoint cells' centres in [-1, 1]: (u, v) of cell `y * w + x` of an h x w map.
pub fn cell_centre(h: usize, w: usize, cell: usize) -> (f32, f32) {
    let (y, x) = (cell / w, cell % w);
    (
        (2 * x + 1) as f32 / w as f32 - 1.0,
        (2 * y + 1) as f32 / h as f32 - 1.0,
    )
}

/// Per keypoint cell of `meta`'s last feature map: the nearest valid depth (m) in its
/// block of input pixels, and 1 if it has one (else 0 and 0). Depth without a return (0,
/// or not finite) does not count. The nearest, not the mean: a small object's cells also
/// hold what lies behind it, metres farther. Training and the perception process both go
/// through this.
pub fn depth_cells(meta: &EncoderMeta, depth_m: &[f32], nearest: &mut [f32], has: &mut [f32]) {
    let size = meta.cell_size();
    let cells_w = meta.width / size;
    nearest.fill(f32::INFINITY);
    for y in 0..meta.height {
        for x in 0..meta.width {
            let d = depth_m[y * meta.width + x];
            if d > 0.0 && d.is_finite() {
                let cell = (y / size) * cells_w + x / size;
                nearest[cell] = nearest[cell].min(d);
            }
        }
    }
    for (n, h) in nearest.iter_mut().zip(has.iter_mut()) {
        (*n, *h) = if n.is_finite() { (*n, 1.0) } else { (0.0, 0.0) };
    }
}

/// The [`Readout::Keypoints`] embedding of `features` [C, h, w] (see there).
fn keypoints(
    channels: usize,
    h: usize,
    w: usize,
    features: &[f32],
    depth_nearest: &[f32],
    depth_has: &[f32],
    out: &mut [f32],
) {
    let cells = h * w;
    for c in 0..channels {
        let map = &features[c * cells..(c + 1) * cells];
        let largest = map.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let (mut z, mut u, mut v, mut s, mut n) = (0.0f32, 0.0f32, 0.0f32, 0.0f32, 0.0f32);
        for (cell, &x) in map.iter().enumerate() {
            let e = (x - largest).exp();
            let (cu, cv) = cell_centre(h, w, cell);
            z += e;
            u += e * cu;
            v += e * cv;
            s += e * depth_nearest[cell];
            n += e * depth_has[cell];
        }
        let (u, v) = (u / z, v / z);
        let d = (s / z) / (n / z + KEYPOINT_DEPTH_EPS);
        for (f, value) in [u, v, d, d * u, d * v, largest].into_iter().enumerate() {
            out[f * channels + c] = value;
        }
    }
}

/// Why an encoder file could not be read or written (its `Invalid`: what it holds is not valid).
pub type EncoderError = TensorFileError;

/// What an encoder is called in errors.
const WHAT: &str = "encoder";

/// One layer's weights, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Layer {
    pub weight: Vec<f32>,
    pub bias: Vec<f32>,
}

/// The immutable encoder.
#[derive(Debug, Clone, PartialEq)]
pub struct Encoder {
    pub meta: EncoderMeta,
    /// Convolutions: weight [out, in, 3, 3].
    pub convs: Vec<Layer>,
    /// Head: [hidden, embedding] then [HEAD_OUTPUTS, hidden].
    pub fc1: Layer,
    pub fc2: Layer,
    /// [`shm_schema::messages::content_hash`] of the file it was loaded from (0 if built
    /// in memory).
    pub file_hash: u64,
    shapes: Vec<ConvShape>,
    kernel: Kernel,
}

/// What [`encode`] makes of one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Decoded {
    /// The cube's position in world (m).
    pub position: [f64; 3],
    /// Probability that the cube is visible.
    pub visible: f32,
}

/// Preallocated buffers for [`encode`].
#[derive(Debug, Clone)]
pub struct EncoderData {
    input: Vec<f32>,
    activations: [Vec<f32>; 2],
    col: Vec<f32>,
    /// The last frame's embedding.
    pub embedding: Vec<f32>,
    /// Per keypoint cell: nearest valid depth and whether there is one ([`depth_cells`]).
    depth_nearest: Vec<f32>,
    depth_has: Vec<f32>,
    hidden: Vec<f32>,
    head: [f32; HEAD_OUTPUTS],
}

impl EncoderData {
    pub fn new(encoder: &Encoder) -> Self {
        let m = &encoder.meta;
        let largest = encoder
            .shapes
            .iter()
            .map(|s| s.pixels() * s.in_channels.max(s.out_channels))
            .max()
            .unwrap_or(0);
        let col = encoder
            .shapes
            .iter()
            .map(|s| s.patch() * s.pixels())
            .max()
            .unwrap_or(0);
        let (h, w) = m.feature_map();
        let cells = h * w;
        Self {
            input: vec![0.0; INPUT_CHANNELS * m.width * m.height],
            activations: [vec![0.0; largest], vec![0.0; largest]],
            col: vec![0.0; col],
            embedding: vec![0.0; m.embedding_len()],
            depth_nearest: vec![0.0; cells],
            depth_has: vec![0.0; cells],
            hidden: vec![0.0; m.hidden],
            head: [0.0; HEAD_OUTPUTS],
        }
    }

    /// The network's input of the last frame, normalised, as [`frame_input`] lays it out:
    /// [4, H, W], or [4 b^2, H / b, W / b] folded into blocks.
    pub fn input(&self) -> &[f32] {
        &self.input
    }
}

/// The normalised network input of one frame, from the camera's interleaved RGB bytes
/// and depths (`pixel_format::RGB8_DEPTH_F32`): channel-major [4, H, W], or with an
/// [`EncoderMeta::input_block`] b > 1 folded to [4 b^2, H / b, W / b], channel
/// `(c * b + dy) * b + dx` holding pixel (b y + dy, b x + dx) of colour/depth channel c.
/// Training and the perception process both go through this.
pub fn frame_input(meta: &EncoderMeta, rgb: &[u8], depth_m: &[f32], out: &mut [f32]) {
    let b = meta.input_block.max(1);
    let (_, h, w) = meta.input_shape();
    let cells = h * w;
    for y in 0..h * b {
        let (cy, dy) = (y / b, y % b);
        for x in 0..w * b {
            let (cx, dx) = (x / b, x % b);
            let p = y * meta.width + x;
            let cell = cy * w + cx;
            for c in 0..INPUT_CHANNELS {
                let raw = if c < 3 {
                    rgb[3 * p + c] as f32 / 255.0
                } else {
                    depth_m[p]
                };
                let channel = (c * b + dy) * b + dx;
                out[channel * cells + cell] = (raw - meta.input_mean[c]) / meta.input_std[c];
            }
        }
    }
}

/// Encodes one frame (`rgb` and `depth_m` of `width * height` pixels): the embedding is
/// left in `data.embedding`, the decoded cube returned. Allocation-free.
pub fn encode(encoder: &Encoder, data: &mut EncoderData, rgb: &[u8], depth_m: &[f32]) -> Decoded {
    frame_input(&encoder.meta, rgb, depth_m, &mut data.input);
    let [a, b] = &mut data.activations;
    let mut current: &mut Vec<f32> = a;
    let mut next: &mut Vec<f32> = b;
    let last = encoder.shapes.len() - 1;
    for (i, (shape, layer)) in encoder.shapes.iter().zip(&encoder.convs).enumerate() {
        let input: &[f32] = if i == 0 { &data.input } else { current };
        conv3x3(
            encoder.kernel,
            shape,
            &layer.weight,
            &layer.bias,
            input,
            &mut data.col,
            encoder.meta.relu_after(i),
            next,
        );
        std::mem::swap(&mut current, &mut next);
        if encoder.meta.pool_after.contains(&i) {
            max_pool2(shape.out_channels, shape.height, shape.width, current, next);
            std::mem::swap(&mut current, &mut next);
        }
        if i == last {
            let m = &encoder.meta;
            match m.readout {
                Readout::Flatten => {
                    let len = data.embedding.len();
                    data.embedding.copy_from_slice(&current[..len]);
                }
                Readout::Keypoints => {
                    let (h, w) = m.feature_map();
                    depth_cells(m, depth_m, &mut data.depth_nearest, &mut data.depth_has);
                    keypoints(
                        shape.out_channels,
                        h,
                        w,
                        current,
                        &data.depth_nearest,
                        &data.depth_has,
                        &mut data.embedding,
                    );
                }
            }
        }
    }
    dense(
        &encoder.fc1.weight,
        &encoder.fc1.bias,
        &data.embedding,
        true,
        &mut data.hidden,
    );
    dense(
        &encoder.fc2.weight,
        &encoder.fc2.bias,
        &data.hidden,
        false,
        &mut data.head,
    );
    let m = &encoder.meta;
    Decoded {
        position: std::array::from_fn(|k| {
            (data.head[k] * m.position_std[k] + m.position_mean[k]) as f64
        }),
        visible: 1.0 / (1.0 + (-data.head[3]).exp()),
    }
}

impl Encoder {
    /// Checks the layers against `meta` and prepares the kernels.
    pub fn from_parts(
        meta: EncoderMeta,
        convs: Vec<Layer>,
        fc1: Layer,
        fc2: Layer,
    ) -> Result<Self, String> {
        if meta.width < 2 || meta.height < 2 || meta.channels.is_empty() {
            return Err(format!(
                "image {}x{} with {} convolutions: needs at least 2x2 and one",
                meta.width,
                meta.height,
                meta.channels.len()
            ));
        }
        let b = meta.input_block;
        if !(1..=4).contains(&b) || !meta.width.is_multiple_of(b) || !meta.height.is_multiple_of(b)
        {
            return Err(format!(
                "input_block {b}: must be 1 to 4 and divide the {}x{} image",
                meta.width, meta.height
            ));
        }
        if let Some(c) = meta.channels.iter().find(|c| **c == 0 || **c % 4 != 0) {
            return Err(format!(
                "channels {:?}: {c} is not a positive multiple of 4",
                meta.channels
            ));
        }
        let (shapes, h, w) = meta.conv_shapes();
        if h == 0 || w == 0 {
            return Err(format!(
                "pool_after {:?} pools a {}x{} image to nothing",
                meta.pool_after, meta.width, meta.height
            ));
        }
        if meta.readout == Readout::Keypoints
            && (h * meta.cell_size() != meta.height || w * meta.cell_size() != meta.width)
        {
            return Err(format!(
                "keypoint readout: the {}x{} image is not whole cells of the {h}x{w} feature map",
                meta.width, meta.height
            ));
        }
        let finite = |v: &[f32]| v.iter().all(|x| x.is_finite());
        if !(finite(&meta.input_mean)
            && finite(&meta.position_mean)
            && meta
                .input_std
                .iter()
                .chain(&meta.position_std)
                .all(|s| s.is_finite() && *s > 0.0))
        {
            return Err("normalisation constants must be finite, standard deviations > 0".into());
        }
        if convs.len() != shapes.len() {
            return Err(format!(
                "{} convolution layers, metadata says {}",
                convs.len(),
                shapes.len()
            ));
        }
        let check = |name: String, layer: &Layer, rows: usize, cols: usize| {
            if layer.weight.len() != rows * cols || layer.bias.len() != rows {
                Err(format!(
                    "{name}: weight {} and bias {} values, expected {rows}x{cols} and {rows}",
                    layer.weight.len(),
                    layer.bias.len()
                ))
            } else if !finite(&layer.weight) || !finite(&layer.bias) {
                Err(format!("{name}: not finite"))
            } else {
                Ok(())
            }
        };
        for (i, (s, l)) in shapes.iter().zip(&convs).enumerate() {
            check(format!("conv{i}"), l, s.out_channels, s.patch())?;
        }
        check("fc1".into(), &fc1, meta.hidden, meta.embedding_len())?;
        check("fc2".into(), &fc2, HEAD_OUTPUTS, meta.hidden)?;
        Ok(Self {
            meta,
            convs,
            fc1,
            fc2,
            file_hash: 0,
            shapes,
            kernel: Kernel::detect(),
        })
    }

    /// The same network for frames `block` times larger on each side, folded into
    /// `block x block` pixel blocks ([`EncoderMeta::input_block`]): the first convolution's
    /// weight for each pixel of a block is the old weight over `block^2`, so on a frame
    /// whose blocks are uniform it computes exactly what `self` computes on the frame
    /// shrunk by block means. The start for training at a finer picture without
    /// losing what was learned at the coarser one. Only an unfolded encoder folds.
    pub fn folded_for_larger_frames(&self, block: usize) -> Result<Self, String> {
        if self.meta.input_block != 1 {
            return Err(format!(
                "the encoder is already folded (input_block {})",
                self.meta.input_block
            ));
        }
        let meta = EncoderMeta {
            width: self.meta.width * block,
            height: self.meta.height * block,
            input_block: block,
            ..self.meta.clone()
        };
        let mut convs = self.convs.clone();
        let first = &self.shapes[0];
        let (outputs, inputs, taps) = (first.out_channels, first.in_channels, 9);
        let folded_inputs = inputs * block * block;
        let scale = 1.0 / (block * block) as f32;
        let mut weight = vec![0.0; outputs * folded_inputs * taps];
        for o in 0..outputs {
            for c in 0..inputs {
                let old = &self.convs[0].weight[(o * inputs + c) * taps..][..taps];
                for sub in 0..block * block {
                    let channel = c * block * block + sub;
                    weight[(o * folded_inputs + channel) * taps..][..taps]
                        .iter_mut()
                        .zip(old)
                        .for_each(|(w, v)| *w = v * scale);
                }
            }
        }
        convs[0].weight = weight;
        Self::from_parts(meta, convs, self.fc1.clone(), self.fc2.clone())
            .map(|e| e.with_kernel(self.kernel))
    }

    /// The same encoder running `kernel` (to compare kernels).
    pub fn with_kernel(mut self, kernel: Kernel) -> Self {
        self.kernel = kernel;
        self
    }

    pub fn kernel(&self) -> Kernel {
        self.kernel
    }

    /// Its layers with their names and shapes as the file stores them.
    pub fn tensors(&self) -> Vec<(String, Vec<usize>, &Layer)> {
        let mut named = Vec::new();
        for (i, (s, l)) in self.shapes.iter().zip(&self.convs).enumerate() {
            named.push((
                format!("conv{i}"),
                vec![s.out_channels, s.in_channels, 3, 3],
                l,
            ));
        }
        named.push((
            "fc1".into(),
            vec![self.meta.hidden, self.meta.embedding_len()],
            &self.fc1,
        ));
        named.push((
            "fc2".into(),
            vec![HEAD_OUTPUTS, self.meta.hidden],
            &self.fc2,
        ));
        named
    }

    /// Writes the encoder to `path` (temporary file, then rename).
    pub fn save(&self, path: &Path) -> Result<(), EncoderError> {
        let mut file = TensorWriter::new();
        for (name, shape, layer) in self.tensors() {
            let rows = shape[0];
            file.f32(format!("{name}.weight"), shape, &layer.weight)
                .f32(format!("{name}.bias"), vec![rows], &layer.bias);
        }
        file.write(WHAT, path, &self.meta)?;
        Ok(())
    }

    pub fn load(path: &Path) -> Result<Self, EncoderError> {
        let bytes = std::fs::read(path).map_err(|source| TensorFileError::Read {
            what: WHAT,
            path: path.to_path_buf(),
            source,
        })?;
        let invalid = TensorFileError::invalid(WHAT, path);
        let file_hash = shm_schema::messages::content_hash(&bytes);
        let mut file = TensorReader::from_bytes(WHAT, path, bytes)?;
        let meta: EncoderMeta = file.metadata()?;
        if meta.format != ENCODER_FORMAT {
            return Err(invalid(format!(
                "format '{}', this build reads '{ENCODER_FORMAT}'",
                meta.format
            )));
        }
        // The shapes are the file's own; `from_parts` checks them against the metadata.
        let mut layer = |name: &str| -> Result<Layer, EncoderError> {
            let mut read = |name: String| -> Result<Vec<f32>, EncoderError> {
                let shape = file.shape(&name)?.to_vec();
                file.f32(&name, &shape)
            };
            Ok(Layer {
                weight: read(format!("{name}.weight"))?,
                bias: read(format!("{name}.bias"))?,
            })
        };
        let convs = (0..meta.channels.len())
            .map(|i| layer(&format!("conv{i}")))
            .collect::<Result<Vec<_>, _>>()?;
        let (fc1, fc2) = (layer("fc1")?, layer("fc2")?);
        let mut encoder = Self::from_parts(meta, convs, fc1, fc2).map_err(invalid)?;
        encoder.file_hash = file_hash;
        Ok(encoder)
    }
}
