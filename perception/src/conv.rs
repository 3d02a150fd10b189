//! The encoder's layer kernels on one core, allocation-free on caller-owned buffers:
//! a 3x3 convolution (padding 1, stride 1, cross-correlation as in candle and PyTorch) as
//! im2col plus a matrix product, bias and ReLU (if asked) fused; 2x2 max pooling; a dense layer.
//!
//! The matrix product is plain Rust written so the compiler vectorises it: four output
//! channels at a time, each an axpy along the image row (contiguous). It is compiled twice,
//! for the baseline x86-64 and with AVX2 + FMA, and the faster one is chosen at run time
//! (`is_x86_feature_detected!`), as gemm and candle do; no thread pool is involved.
//! Training runs the same layer as a candle custom op on gemm (`learning::conv_op`), with
//! its own backward pass; the export check compares the two.

/// Which compiled kernel runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kernel {
    Baseline,
    #[cfg(target_arch = "x86_64")]
    Avx2Fma,
}

impl Kernel {
    /// The fastest kernel this CPU runs.
    pub fn detect() -> Self {
        #[cfg(target_arch = "x86_64")]
        if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
            return Kernel::Avx2Fma;
        }
        Kernel::Baseline
    }

    /// Its name in reports.
    pub fn name(self) -> &'static str {
        match self {
            Kernel::Baseline => "baseline x86-64",
            #[cfg(target_arch = "x86_64")]
            Kernel::Avx2Fma => "AVX2+FMA",
        }
    }
}

/// Shape of one convolution layer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConvShape {
    pub in_channels: usize,
    pub out_channels: usize,
    pub height: usize,
    pub width: usize,
}

impl ConvShape {
    /// Rows of its im2col matrix (in_channels x 9).
    pub fn patch(&self) -> usize {
        self.in_channels * 9
    }

    pub fn pixels(&self) -> usize {
        self.height * self.width
    }
}

/// `col[(c*9 + dy*3 + dx), y*W + x] = input[c, y + dy - 1, x + dx - 1]` (0 outside).
pub fn im2col(shape: &ConvShape, input: &[f32], col: &mut [f32]) {
    let (h, w) = (shape.height, shape.width);
    let n = h * w;
    for c in 0..shape.in_channels {
        let plane = &input[c * n..(c + 1) * n];
        for dy in 0..3 {
            for dx in 0..3 {
                let row = &mut col[(c * 9 + dy * 3 + dx) * n..(c * 9 + dy * 3 + dx + 1) * n];
                for y in 0..h {
                    let out = &mut row[y * w..(y + 1) * w];
                    let sy = y as isize + dy as isize - 1;
                    if sy < 0 || sy >= h as isize {
                        out.fill(0.0);
                        continue;
                    }
                    let src = &plane[sy as usize * w..(sy as usize + 1) * w];
                    // x + dx - 1 runs from dx - 1 to w + dx - 2: shift by one either way.
                    match dx {
                        0 => {
                            out[0] = 0.0;
                            out[1..].copy_from_slice(&src[..w - 1]);
                        }
                        1 => out.copy_from_slice(src),
                        _ => {
                            out[..w - 1].copy_from_slice(&src[1..]);
                            out[w - 1] = 0.0;
                        }
                    }
                }
            }
        }
    }
}

/// `out[o, p] = relu(bias[o] + sum_k weight[o, k] * col[k, p])` for the layer `shape`,
/// four output channels at a time (`out_channels` is a multiple of 4, checked at load).
#[inline(always)]
fn conv_product_body(
    shape: &ConvShape,
    weight: &[f32],
    bias: &[f32],
    col: &[f32],
    relu: bool,
    out: &mut [f32],
) {
    let (k_len, n) = (shape.patch(), shape.pixels());
    for (block, rows) in out.chunks_exact_mut(4 * n).enumerate() {
        let o = 4 * block;
        let (r0, rest) = rows.split_at_mut(n);
        let (r1, rest) = rest.split_at_mut(n);
        let (r2, r3) = rest.split_at_mut(n);
        r0.fill(bias[o]);
        r1.fill(bias[o + 1]);
        r2.fill(bias[o + 2]);
        r3.fill(bias[o + 3]);
        for k in 0..k_len {
            let x = &col[k * n..(k + 1) * n];
            let w = [
                weight[o * k_len + k],
                weight[(o + 1) * k_len + k],
                weight[(o + 2) * k_len + k],
                weight[(o + 3) * k_len + k],
            ];
            let lanes = r0
                .iter_mut()
                .zip(r1.iter_mut())
                .zip(r2.iter_mut())
                .zip(r3.iter_mut());
            for ((((a, b), c), d), xi) in lanes.zip(x) {
                *a += w[0] * xi;
                *b += w[1] * xi;
                *c += w[2] * xi;
                *d += w[3] * xi;
            }
        }
        if relu {
            for v in rows.iter_mut() {
                *v = v.max(0.0);
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn conv_product_avx2(
    shape: &ConvShape,
    weight: &[f32],
    bias: &[f32],
    col: &[f32],
    relu: bool,
    out: &mut [f32],
) {
    conv_product_body(shape, weight, bias, col, relu, out)
}

/// A 3x3 convolution with bias, and ReLU if `relu`: `input` [in_channels, H, W] to `out`
/// [out_channels, H, W]; `weight` is [out_channels, in_channels, 3, 3]; `col` is scratch
/// of `shape.patch() * shape.pixels()` values.
#[allow(clippy::too_many_arguments)] // the layer's parts and caller-owned buffers
pub fn conv3x3(
    kernel: Kernel,
    shape: &ConvShape,
    weight: &[f32],
    bias: &[f32],
    input: &[f32],
    col: &mut [f32],
    relu: bool,
    out: &mut [f32],
) {
    let col = &mut col[..shape.patch() * shape.pixels()];
    im2col(shape, input, col);
    let out = &mut out[..shape.out_channels * shape.pixels()];
    match kernel {
        Kernel::Baseline => conv_product_body(shape, weight, bias, col, relu, out),
        // SAFETY: `Kernel::Avx2Fma` is only made by `detect` on a CPU with AVX2 and FMA.
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx2Fma => unsafe { conv_product_avx2(shape, weight, bias, col, relu, out) },
    }
}

/// 2x2 max pooling, stride 2 (odd last rows and columns dropped, as candle does):
/// [channels, H, W] to [channels, H/2, W/2].
pub fn max_pool2(channels: usize, height: usize, width: usize, input: &[f32], out: &mut [f32]) {
    let (h2, w2) = (height / 2, width / 2);
    for c in 0..channels {
        let plane = &input[c * height * width..(c + 1) * height * width];
        for y in 0..h2 {
            let (a, b) = (
                &plane[2 * y * width..(2 * y + 1) * width],
                &plane[(2 * y + 1) * width..(2 * y + 2) * width],
            );
            for x in 0..w2 {
                out[c * h2 * w2 + y * w2 + x] =
                    a[2 * x].max(a[2 * x + 1]).max(b[2 * x]).max(b[2 * x + 1]);
            }
        }
    }
}

/// `out[r] = bias[r] + weight[r, :] . input`, ReLU if `relu`; `weight` row-major
/// [out.len(), input.len()].
pub fn dense(weight: &[f32], bias: &[f32], input: &[f32], relu: bool, out: &mut [f32]) {
    let cols = input.len();
    for (r, o) in out.iter_mut().enumerate() {
        let row = &weight[r * cols..(r + 1) * cols];
        let mut lanes = [0.0f32; 8];
        for (wk, xk) in row.chunks_exact(8).zip(input.chunks_exact(8)) {
            for l in 0..8 {
                lanes[l] += wk[l] * xk[l];
            }
        }
        let tail = cols / 8 * 8;
        let mut sum: f32 = bias[r] + lanes.iter().sum::<f32>();
        for (a, b) in row[tail..].iter().zip(&input[tail..]) {
            sum += a * b;
        }
        *o = if relu { sum.max(0.0) } else { sum };
    }
}
