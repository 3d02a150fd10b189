//! The encoder's training layers as candle custom ops with their own backward passes, all
//! matrix products on the `gemm` crate (candle's own matrix kernel) one image per rayon task:
//! - [`conv_layer`]: a 3x3 convolution (padding 1, stride 1) with bias, and ReLU if asked,
//!   as the perception encoder runs it (`perception::conv::conv3x3`), as im2col + gemm;
//! - [`max_pool2`]: 2x2 max pooling, stride 2.
//!
//! Why: candle's conv2d computes its input gradient through conv_transpose2d, a direct
//! loop, and its weight gradient as a convolution with the batch as channels, and each
//! elementwise step (bias, ReLU, the pooling's mask) is a pass of its own over the batch's
//! activations; together they ran the encoder's training at about 3 GFLOP/s on this machine.
//! Here the backward pass of a layer is:
//! - the output gradient masked by the ReLU (where the output is positive), summed for the
//!   bias;
//! - the weight gradient, `grad x im2col(input)^T`, one matrix product per image, summed;
//! - the input gradient, a convolution of the masked gradient with the kernel flipped in
//!   space and its channels swapped (`w'[c, o, dy, dx] = w[o, c, 2 - dy, 2 - dx]`): im2col
//!   and one product again; skipped when the input needs no gradient (the image).
//!
//! `tools/learning/tests/conv_op.rs` checks values and every gradient against candle's
//! conv2d, ReLU and max_pool2d; `vocam bench conv` measures both in one run.

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp1, CustomOp3, Layout, Shape, Tensor};
use perception::conv::{ConvShape, im2col};
use rayon::prelude::*;

/// `x` [B, C, H, W] convolved with `weight` [O, C, 3, 3] (padding 1, stride 1), plus
/// `bias` [O], then ReLU if `relu`: [B, O, H, W], differentiable in all three.
pub fn conv_layer(
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    relu: bool,
) -> candle_core::Result<Tensor> {
    x.contiguous()?.apply_op3(
        &weight.contiguous()?,
        &bias.contiguous()?,
        ConvLayer { relu },
    )
}

/// 2x2 max pooling, stride 2, of `x` [B, C, H, W]: [B, C, H/2, W/2], an odd last row or
/// column dropped (as candle and the perception kernels do). The
/// gradient goes to the first largest of each window (candle splits it among ties, which
/// random activations do not have and zeros from a ReLU pass no gradient through anyway).
pub fn max_pool2(x: &Tensor) -> candle_core::Result<Tensor> {
    x.contiguous()?.apply_op1(MaxPool2)
}

#[derive(Debug, Clone, Copy)]
struct ConvLayer {
    relu: bool,
}

#[derive(Debug, Clone, Copy)]
struct MaxPool2;

/// The f32 values of a contiguous storage (the public functions make their inputs so).
fn values<'a>(
    storage: &'a CpuStorage,
    layout: &Layout,
    what: &str,
) -> candle_core::Result<&'a [f32]> {
    let CpuStorage::F32(v) = storage else {
        candle_core::bail!("vocam {what}: must be f32, is {:?}", storage.dtype())
    };
    let Some((start, end)) = layout.contiguous_offsets() else {
        candle_core::bail!("vocam {what}: must be contiguous")
    };
    Ok(&v[start..end])
}

fn host(t: &Tensor) -> candle_core::Result<Vec<f32>> {
    t.flatten_all()?.to_vec1::<f32>()
}

/// `dst (+)= lhs x rhs` for an m x k `lhs` and a k x n `rhs`, each matrix given as a slice
/// and its (column stride, row stride), as `gemm` takes them, so that a transposed matrix
/// is the same slice with its strides swapped.
#[allow(clippy::too_many_arguments)] // a matrix product's three matrices and their strides
fn product(
    (m, n, k): (usize, usize, usize),
    dst: &mut [f32],
    dst_strides: (isize, isize),
    accumulate: bool,
    lhs: &[f32],
    lhs_strides: (isize, isize),
    rhs: &[f32],
    rhs_strides: (isize, isize),
) {
    // The farthest element each matrix is addressed at must lie inside its slice.
    let reach = |rows: usize, cols: usize, (cs, rs): (isize, isize)| {
        (rows.saturating_sub(1)) as isize * rs + (cols.saturating_sub(1)) as isize * cs
    };
    assert!(reach(m, n, dst_strides) < dst.len() as isize || m * n == 0);
    assert!(reach(m, k, lhs_strides) < lhs.len() as isize || m * k == 0);
    assert!(reach(k, n, rhs_strides) < rhs.len() as isize || k * n == 0);
    // SAFETY: every matrix lies within its slice (checked above, strides non-negative),
    // and `dst` is borrowed mutably, so nothing else reads or writes it.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            dst_strides.0,
            dst_strides.1,
            accumulate,
            lhs.as_ptr(),
            lhs_strides.0,
            lhs_strides.1,
            rhs.as_ptr(),
            rhs_strides.0,
            rhs_strides.1,
            if accumulate { 1.0 } else { 0.0 },
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        )
    }
}

/// One image's `out` [O, N] = `weight` [O, K] x `col` [K, N], computed as
/// out^T = col^T weight^T so that the long side (the pixels) is gemm's rows.
fn conv_product(shape: &ConvShape, weight: &[f32], col: &[f32], out: &mut [f32]) {
    let (o, k, n) = (shape.out_channels, shape.patch(), shape.pixels());
    product(
        (n, o, k),
        out,
        (n as isize, 1),
        false,
        col,
        (n as isize, 1),
        weight,
        (k as isize, 1),
    );
}

impl CustomOp3 for ConvLayer {
    fn name(&self) -> &'static str {
        "vocam-conv-layer"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (batch, channels, height, width) = l1.shape().dims4()?;
        let (outputs, weight_channels, kh, kw) = l2.shape().dims4()?;
        if (weight_channels, kh, kw) != (channels, 3, 3) || l3.shape().dims() != [outputs] {
            candle_core::bail!(
                "vocam conv layer: weight {:?} and bias {:?} do not fit an input of {channels} channels",
                l2.shape().dims(),
                l3.shape().dims()
            );
        }
        let x = values(s1, l1, "conv layer input")?;
        let weight = values(s2, l2, "conv layer weight")?;
        let bias = values(s3, l3, "conv layer bias")?;
        let shape = ConvShape {
            in_channels: channels,
            out_channels: outputs,
            height,
            width,
        };
        let n = shape.pixels();
        let mut out = vec![0.0f32; batch * outputs * n];
        if !out.is_empty() {
            out.par_chunks_mut(outputs * n)
                .zip(x.par_chunks(channels * n))
                .for_each_init(
                    || vec![0.0f32; shape.patch() * n],
                    |col, (out, x)| {
                        im2col(&shape, x, col);
                        conv_product(&shape, weight, col, out);
                        for (row, &b) in out.chunks_exact_mut(n).zip(bias) {
                            for v in row {
                                *v += b;
                                if self.relu {
                                    *v = v.max(0.0);
                                }
                            }
                        }
                    },
                );
        }
        Ok((
            CpuStorage::F32(out),
            Shape::from((batch, outputs, height, width)),
        ))
    }

    fn bwd(
        &self,
        x: &Tensor,
        weight: &Tensor,
        _bias: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (batch, channels, height, width) = x.dims4()?;
        let outputs = weight.dim(0)?;
        let shape = ConvShape {
            in_channels: channels,
            out_channels: outputs,
            height,
            width,
        };
        // The input gradient's convolution: the output gradient in, the input's channels out.
        let back = ConvShape {
            in_channels: outputs,
            out_channels: channels,
            ..shape
        };
        let n = shape.pixels();
        let (xs, mut g) = (host(x)?, host(grad)?);
        if self.relu {
            let out = host(res)?;
            g.par_iter_mut().zip(out.par_iter()).for_each(|(g, &y)| {
                if y <= 0.0 {
                    *g = 0.0
                }
            });
        }
        let input_gradient = x.track_op();
        let flipped = if input_gradient {
            flipped_transposed(&host(weight)?, outputs, channels)
        } else {
            Vec::new()
        };
        let mut grad_x = vec![0.0f32; if input_gradient { xs.len() } else { 0 }];
        let (wlen, patch) = (outputs * shape.patch(), shape.patch().max(back.patch()));
        // Per rayon task: scratch im2col, weight and bias gradient sums.
        let per_image = |(mut col, mut gw, mut gb): (Vec<f32>, Vec<f32>, Vec<f32>),
                         (b, grad_x): (usize, Option<&mut [f32]>)| {
            let gi = &g[b * outputs * n..(b + 1) * outputs * n];
            for (sum, row) in gb.iter_mut().zip(gi.chunks_exact(n)) {
                *sum += row.iter().sum::<f32>();
            }
            let col_x = &mut col[..shape.patch() * n];
            im2col(&shape, &xs[b * channels * n..(b + 1) * channels * n], col_x);
            // gw [O, K] += g [O, N] x col^T [N, K]
            product(
                (outputs, shape.patch(), n),
                &mut gw,
                (1, shape.patch() as isize),
                true,
                gi,
                (1, n as isize),
                col_x,
                (n as isize, 1),
            );
            if let Some(grad_x) = grad_x {
                let col_g = &mut col[..back.patch() * n];
                im2col(&back, gi, col_g);
                conv_product(&back, &flipped, col_g, grad_x);
            }
            (col, gw, gb)
        };
        let init = || {
            (
                vec![0.0f32; patch * n],
                vec![0.0f32; wlen],
                vec![0.0f32; outputs],
            )
        };
        let sum = |(_, mut gw, mut gb): (Vec<f32>, Vec<f32>, Vec<f32>),
                   (_, w2, b2): (Vec<f32>, Vec<f32>, Vec<f32>)| {
            gw.iter_mut().zip(&w2).for_each(|(a, b)| *a += b);
            gb.iter_mut().zip(&b2).for_each(|(a, b)| *a += b);
            (Vec::new(), gw, gb)
        };
        let (_, gw, gb) = if input_gradient {
            grad_x
                .par_chunks_mut(channels * n)
                .enumerate()
                .map(|(b, gx)| (b, Some(gx)))
                .fold(init, per_image)
                .reduce(|| (Vec::new(), vec![0.0; wlen], vec![0.0; outputs]), sum)
        } else {
            (0..batch)
                .into_par_iter()
                .map(|b| (b, None))
                .fold(init, per_image)
                .reduce(|| (Vec::new(), vec![0.0; wlen], vec![0.0; outputs]), sum)
        };
        let device = x.device();
        let grad_x = if input_gradient {
            Some(Tensor::from_vec(grad_x, x.dims(), device)?)
        } else {
            None
        };
        Ok((
            grad_x,
            Some(Tensor::from_vec(gw, weight.dims(), device)?),
            Some(Tensor::from_vec(gb, outputs, device)?),
        ))
    }
}

/// `w'[c, o, dy, dx] = w[o, c, 2 - dy, 2 - dx]`, [C, O, 3, 3]: the kernel whose convolution
/// of an output gradient is the input gradient.
fn flipped_transposed(w: &[f32], outputs: usize, channels: usize) -> Vec<f32> {
    let mut flipped = vec![0.0f32; w.len()];
    for o in 0..outputs {
        for c in 0..channels {
            for tap in 0..9 {
                flipped[(c * outputs + o) * 9 + (8 - tap)] = w[(o * channels + c) * 9 + tap];
            }
        }
    }
    flipped
}

/// The index in its plane of the first largest value of the 2x2 window at (y, x) of the
/// pooled map.
fn window_argmax(plane: &[f32], width: usize, y: usize, x: usize) -> usize {
    let at = [
        2 * y * width + 2 * x,
        2 * y * width + 2 * x + 1,
        (2 * y + 1) * width + 2 * x,
        (2 * y + 1) * width + 2 * x + 1,
    ];
    at.into_iter()
        .reduce(|best, i| if plane[i] > plane[best] { i } else { best })
        .expect("four cells")
}

impl CustomOp1 for MaxPool2 {
    fn name(&self) -> &'static str {
        "vocam-max-pool2"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let (batch, channels, height, width) = l.shape().dims4()?;
        let x = values(s, l, "max pool input")?;
        let (h2, w2) = (height / 2, width / 2);
        let mut out = vec![0.0f32; batch * channels * h2 * w2];
        if !out.is_empty() {
            out.par_chunks_mut(h2 * w2)
                .zip(x.par_chunks(height * width))
                .for_each(|(out, plane)| {
                    for y in 0..h2 {
                        for xx in 0..w2 {
                            out[y * w2 + xx] = plane[window_argmax(plane, width, y, xx)];
                        }
                    }
                });
        }
        Ok((CpuStorage::F32(out), Shape::from((batch, channels, h2, w2))))
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, grad: &Tensor) -> candle_core::Result<Option<Tensor>> {
        let (_, _, height, width) = x.dims4()?;
        let (h2, w2) = (height / 2, width / 2);
        let (xs, g) = (host(x)?, host(grad)?);
        let mut grad_x = vec![0.0f32; xs.len()];
        if !grad_x.is_empty() {
            grad_x
                .par_chunks_mut(height * width)
                .zip(xs.par_chunks(height * width))
                .zip(g.par_chunks(h2 * w2))
                .for_each(|((gx, plane), g)| {
                    for y in 0..h2 {
                        for xx in 0..w2 {
                            gx[window_argmax(plane, width, y, xx)] = g[y * w2 + xx];
                        }
                    }
                });
        }
        Ok(Some(Tensor::from_vec(grad_x, x.dims(), x.device())?))
    }
}
