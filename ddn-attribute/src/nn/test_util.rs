//! Helpers of the toolkit's unit tests.

use candle_core::{Device, Tensor};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::Params;

/// A CPU tensor of `shape` with values uniform in (−1, 1) from `rng`.
pub(crate) fn random(shape: &[usize], rng: &mut ChaCha8Rng) -> Tensor {
    let n = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

/// The bits of every value of an f32 tensor, for checks that two paths agree exactly.
pub(crate) fn bits(t: &Tensor) -> Vec<u32> {
    let v = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    v.into_iter().map(f32::to_bits).collect()
}

/// CANDLE-NOTES trap 1: after one backward pass of a loss that weighs every value of `y`
/// by a fixed random factor, every variable of `params` has a non-zero gradient.
pub(crate) fn assert_all_grads(params: &Params, y: &Tensor) {
    let r = random(y.dims(), &mut ChaCha8Rng::seed_from_u64(99));
    let loss = (y * r).unwrap().sum_all().unwrap();
    let grads = loss.backward().unwrap();
    assert!(!params.vars().is_empty());
    let missing = super::missing_gradients(params, &grads).unwrap();
    assert!(missing.is_empty(), "no or zero gradient for {missing:?}");
}
