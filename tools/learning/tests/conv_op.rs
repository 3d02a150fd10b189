//! The training layers (`learning::conv_op`) against candle's: the convolution layer
//! (conv2d, bias, ReLU) and the 2x2 max pooling give the same values forward and the same
//! gradients of input, weight and bias backward, and no input gradient is computed where
//! the input is a constant (the image).

use candle_core::{Device, Tensor, Var};
use learning::conv_op::{conv_layer, max_pool2};

fn random(shape: &[usize], seed: u64) -> Tensor {
    // A fixed pseudo-random fill (splitmix64), so that a failure repeats.
    let mut state = seed;
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n)
        .map(|_| {
            state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
            let mut z = state;
            z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
            z ^= z >> 31;
            (z >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0
        })
        .collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

fn largest_difference(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims());
    largest(&(a - b).unwrap())
}

fn largest(a: &Tensor) -> f32 {
    a.abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

/// (batch, in channels, out channels, height, width): non-square, odd sizes and channel
/// counts, so that a swapped axis, a dropped edge or a channel block shows.
const SHAPES: [(usize, usize, usize, usize, usize); 4] = [
    (3, 4, 8, 9, 13),
    (2, 8, 4, 16, 7),
    (5, 16, 12, 6, 6),
    (2, 3, 5, 5, 8),
];

/// candle's layer: conv2d, bias, ReLU if asked.
fn candle_layer(x: &Tensor, w: &Tensor, b: &Tensor, relu: bool) -> Tensor {
    let y = x
        .conv2d(w, 1, 1, 1, 1)
        .unwrap()
        .broadcast_add(&b.reshape((1, (), 1, 1)).unwrap())
        .unwrap();
    if relu { y.relu().unwrap() } else { y }
}

fn assert_close(what: &str, ours: &Tensor, reference: &Tensor) {
    let scale = largest(reference);
    let difference = largest_difference(ours, reference);
    assert!(
        difference <= 2e-5 * scale.max(1.0),
        "{what}: differs by {difference} (values up to {scale})"
    );
    assert!(scale > 0.05, "{what}: all but zero, nothing checked");
}

#[test]
fn the_training_layer_gives_candles_values_and_gradients() {
    for relu in [false, true] {
        for (k, &(b, c, o, h, w)) in SHAPES.iter().enumerate() {
            let seed = 10 * k as u64;
            let x = Var::from_tensor(&random(&[b, c, h, w], seed + 1)).unwrap();
            let weight = Var::from_tensor(&random(&[o, c, 3, 3], seed + 2)).unwrap();
            let bias = Var::from_tensor(&random(&[o], seed + 4)).unwrap();
            // The loss weights every output differently, so that each gradient entry is
            // checked, not only their sum.
            let r = random(&[b, o, h, w], seed + 3);
            let case = format!("{:?} relu {relu}", SHAPES[k]);

            let ours = conv_layer(&x, &weight, &bias, relu).unwrap();
            let reference = candle_layer(&x, &weight, &bias, relu);
            assert_close(&format!("{case} forward"), &ours, &reference);

            let grads = (&ours * &r).unwrap().sum_all().unwrap().backward().unwrap();
            let reference_grads = (&reference * &r)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            for (name, var) in [("input", &x), ("weight", &weight), ("bias", &bias)] {
                assert_close(
                    &format!("{case} {name} gradient"),
                    grads.get(var).expect("our gradient"),
                    reference_grads.get(var).expect("candle's gradient"),
                );
            }
        }
    }
}

#[test]
fn a_constant_input_gets_no_gradient() {
    // The image: no input gradient is computed, the others are.
    let x = random(&[2, 4, 8, 8], 7);
    let weight = Var::from_tensor(&random(&[8, 4, 3, 3], 8)).unwrap();
    let bias = Var::from_tensor(&random(&[8], 9)).unwrap();
    let grads = conv_layer(&x, &weight, &bias, true)
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    assert!(grads.get(&x).is_none());
    let reference_grads = candle_layer(&x, &weight, &bias, true)
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    assert_close(
        "weight gradient",
        grads.get(&weight).unwrap(),
        reference_grads.get(&weight).unwrap(),
    );
}

/// The pooling's values are candle's; its gradient is the true one, the output gradient at
/// each window's largest input and 0 elsewhere. candle 0.11's max_pool2d backward scales
/// that by the share of the window that is largest (1/4 for a single largest), a quarter
/// of the true gradient: the check below says so, and fails if an upgrade changes it.
#[test]
fn the_pooling_gives_candles_values_and_the_true_gradient() {
    for (b, c, h, w) in [(3, 5, 8, 6), (2, 4, 7, 5)] {
        check_pooling(b, c, h, w);
    }
}

/// An odd last row or column is dropped, as candle drops it.
fn check_pooling(b: usize, c: usize, h: usize, w: usize) {
    let x = Var::from_tensor(&random(&[b, c, h, w], 11)).unwrap();
    let r = random(&[b, c, h / 2, w / 2], 12);
    let ours = max_pool2(&x).unwrap();
    let reference = x.max_pool2d(2).unwrap();
    assert_close("pooled values", &ours, &reference);
    let g = (&ours * &r).unwrap().sum_all().unwrap().backward().unwrap();
    let g = g.get(&x).unwrap();

    let (xs, rs) = (
        x.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
        r.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
    );
    let mut truth = vec![0.0f32; xs.len()];
    for plane in 0..b * c {
        for y in 0..h / 2 {
            for xx in 0..w / 2 {
                let cells = [(0, 0), (0, 1), (1, 0), (1, 1)]
                    .map(|(dy, dx)| plane * h * w + (2 * y + dy) * w + 2 * xx + dx);
                let best = cells
                    .into_iter()
                    .reduce(|a, i| if xs[i] > xs[a] { i } else { a })
                    .unwrap();
                truth[best] = rs[plane * (h / 2) * (w / 2) + y * (w / 2) + xx];
            }
        }
    }
    let truth = Tensor::from_vec(truth, (b, c, h, w), &Device::Cpu).unwrap();
    assert_close("pooling gradient", g, &truth);

    if h.is_multiple_of(2) && w.is_multiple_of(2) {
        // (On odd sizes candle's backward upsamples by a non-integer factor: not compared.)
        let g_candle = (&reference * &r)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        assert_close(
            "candle's pooling gradient, times 4",
            &(g_candle.get(&x).unwrap() * 4.0).unwrap(),
            &truth,
        );
    }
}

#[test]
fn shapes_the_layers_cannot_run_are_refused_with_the_reason() {
    let x = random(&[1, 4, 6, 6], 1);
    let wrong = random(&[8, 5, 3, 3], 3);
    let bias = random(&[8], 4);
    let error = conv_layer(&x, &wrong, &bias, true).unwrap_err();
    assert!(error.to_string().contains("do not fit"), "{error}");
}
