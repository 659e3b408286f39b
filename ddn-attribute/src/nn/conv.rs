//! 2-D convolution, for the perception front end's backbone and heads.

use candle_core::{DType, Storage, Tensor};
use rand::Rng;
use rayon::prelude::*;

use super::params::{Init, Scope};
use crate::error::{AttributeError, Result};

/// A square 2-D convolution over NCHW input, as PyTorch's `nn.Conv2d` (no groups or
/// dilation): variables `weight` (out, in, k, k) and `bias` (out), both uniform in
/// ±1/√(in·k·k). Its input gradient goes through candle's `conv_transpose2d`, about 6× the
/// forward's cost on this CPU (CANDLE-NOTES): keep early layers thin.
///
/// A trap of candle 0.11 found here: with stride 2, the input gradient of an input whose
/// height and width differ in parity (9 × 10, say) comes back one column short and the
/// backward pass fails with a shape mismatch; square inputs (all the front end uses) are
/// fine.
#[derive(Clone, Debug)]
pub struct Conv2d {
    w: Tensor,
    b: Tensor,
    stride: usize,
    padding: usize,
}

impl Conv2d {
    /// `cin` → `cout` channels, a `k` × `k` kernel, `stride`, and `(k - 1) / 2` padding (so
    /// stride 1 keeps the size and stride 2 halves it, rounding up).
    pub fn new(
        s: Scope<'_>,
        cin: usize,
        cout: usize,
        k: usize,
        stride: usize,
        rng: &mut (impl Rng + ?Sized),
    ) -> Result<Conv2d> {
        Conv2d::with_bias(s, cin, cout, k, stride, None, rng)
    }

    /// [`Conv2d::new`] with every bias set to `bias` instead of drawn (a detector's prior
    /// on its objectness logits, say); `None` draws it as `new` does.
    pub fn with_bias(
        mut s: Scope<'_>,
        cin: usize,
        cout: usize,
        k: usize,
        stride: usize,
        bias: Option<f32>,
        rng: &mut (impl Rng + ?Sized),
    ) -> Result<Conv2d> {
        if cin == 0 || cout == 0 || k == 0 || stride == 0 {
            return Err(AttributeError::Mismatch(format!(
                "a convolution needs positive sizes, got {cin} → {cout} channels, kernel {k}, stride {stride}"
            )));
        }
        let fan_in = cin * k * k;
        let w = s.decayed_var("weight", &[cout, cin, k, k], Init::fan_in(fan_in), rng)?;
        let init = bias.map_or(Init::fan_in(fan_in), Init::Const);
        let b = s.var("bias", &[cout], init, rng)?;
        Ok(Conv2d {
            w,
            b,
            stride,
            padding: (k - 1) / 2,
        })
    }

    /// Output channels.
    pub fn out_channels(&self) -> usize {
        self.w.dims()[0]
    }

    /// `x` (n, in, h, w) to (n, out, h', w').
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims();
        if dims.len() != 4 || dims[1] != self.w.dims()[1] {
            return Err(AttributeError::Mismatch(format!(
                "a convolution of {} input channels wants (n, {}, h, w), got {dims:?}",
                self.w.dims()[1],
                self.w.dims()[1]
            )));
        }
        let y = x.conv2d(&self.w, self.padding, self.stride, 1, 1)?;
        let b = self.b.reshape((1, self.out_channels(), 1, 1))?;
        Ok(y.broadcast_add(&b)?)
    }

    /// The forward pass for inference, with the ReLU after it fused when `relu` is set:
    /// the numbers of [`Conv2d::forward`] (then `relu`), bit for bit, without a gradient
    /// graph and at a fraction of the cost on the CPU.
    ///
    /// candle 0.11 runs a 3 × 3 convolution as a tiled im2col whose patch matrix is built
    /// one element at a time, with a bounds check and a write strided by the tile's width
    /// for every element; for the small feature maps of the front end that costs more than
    /// the matrix product. Here the patch matrix of an image is built a row of the output
    /// at a time (a contiguous copy at stride 1, a gather at stride 2) in the order of
    /// candle's (kernel row, kernel column, input channel), and multiplied by candle's own
    /// matrix product with the same inner dimension. The product's summation order depends
    /// on that dimension alone, so every output is candle's, as the tests check against
    /// `forward`. Inputs that are not contiguous `f32` on the CPU, and 1 × 1 kernels with a
    /// stride or padding, fall back to `forward`.
    pub fn forward_inference(&self, x: &Tensor, relu: bool) -> Result<Tensor> {
        if let Some(y) = self.inference_path(x, relu)? {
            return Ok(y);
        }
        let y = self.forward(&x.detach())?;
        Ok(if relu { y.relu()? } else { y })
    }

    /// [`Conv2d::forward_inference`]'s own path, `None` where it falls back.
    fn inference_path(&self, x: &Tensor, relu: bool) -> Result<Option<Tensor>> {
        let dims = x.dims();
        let [cout, cin, k, _] = *self.w.dims() else {
            unreachable!("a convolution's weight is (out, in, k, k)")
        };
        let (s, p) = (self.stride, self.padding);
        // candle runs a 1 × 1 kernel with a stride or padding through another algorithm
        // (a full im2col, transposed), whose bits this path does not reproduce.
        let other_algorithm = k == 1 && (s != 1 || p != 0);
        let fits =
            dims.len() == 4 && dims[1] == cin && dims[2] + 2 * p >= k && dims[3] + 2 * p >= k;
        if other_algorithm || !fits {
            return Ok(None);
        }
        let Some(weight) = with_cpu_f32(&self.w, |w| {
            // (out, in, ky, kx) to (out, ky, kx, in): candle's order of the patch rows.
            let mut flat = Vec::with_capacity(w.len());
            for o in w.chunks_exact(cin * k * k) {
                for kyx in 0..k * k {
                    flat.extend((0..cin).map(|c| o[c * k * k + kyx]));
                }
            }
            flat
        })?
        else {
            return Ok(None);
        };
        let Some(bias) = with_cpu_f32(&self.b, <[f32]>::to_vec)? else {
            return Ok(None);
        };
        let (n, h, w) = (dims[0], dims[2], dims[3]);
        let (oh, ow) = ((h + 2 * p - k) / s + 1, (w + 2 * p - k) / s + 1);
        let (kk, hw) = (cin * k * k, oh * ow);
        let device = x.device();
        let weight = Tensor::from_vec(weight, (cout, kk), device)?;
        // One image: its patches, the product, the bias and the ReLU.
        let one = |img: &[f32]| -> Result<Vec<f32>> {
            let cols = if k == 1 {
                // A 1 × 1 convolution is the product itself: (out, in) × (in, h·w).
                img.to_vec()
            } else {
                patches(img, cin, h, w, k, s, p, oh, ow)
            };
            let y = weight.matmul(&Tensor::from_vec(cols, (kk, hw), device)?)?;
            let mut out = Vec::with_capacity(cout * hw);
            with_cpu_f32(&y, |y| {
                for (row, &b) in y.chunks_exact(hw).zip(&bias) {
                    if relu {
                        out.extend(row.iter().map(|&v| (v + b).max(0f32)));
                    } else {
                        out.extend(row.iter().map(|&v| v + b));
                    }
                }
            })?
            .ok_or_else(|| AttributeError::Mismatch("a product off the CPU".into()))?;
            Ok(out)
        };
        // The images of a batch in parallel (candle parallelises its own convolution over
        // them too); each image's numbers do not depend on the split.
        let out = with_cpu_f32(x, |input| -> Result<Vec<f32>> {
            let images = input.par_chunks_exact(cin * h * w);
            let parts = images.map(one).collect::<Result<Vec<_>>>()?;
            Ok(parts.concat())
        })?;
        out.map(|out| Ok(Tensor::from_vec(out?, (n, cout, oh, ow), device)?))
            .transpose()
    }
}

/// Runs `f` on the values of `t` when it is a contiguous `f32` tensor on the CPU (borrowed,
/// not copied); `None` otherwise.
pub fn with_cpu_f32<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> Result<Option<R>> {
    if t.dtype() != DType::F32 || !t.is_contiguous() {
        return Ok(None);
    }
    let (storage, layout) = t.storage_and_layout();
    let Storage::Cpu(cpu) = &*storage else {
        return Ok(None);
    };
    let start = layout.start_offset();
    let values = &cpu.as_slice::<f32>()?[start..start + t.elem_count()];
    Ok(Some(f(values)))
}

/// The patch matrix of one (cin, h, w) image for a k × k kernel at stride `s` and padding
/// `p`: (k·k·cin, oh·ow), row (ky·k + kx)·cin + c holding input channel c shifted by the
/// kernel offset (ky, kx), zero where the kernel reads the padding.
#[allow(clippy::too_many_arguments)]
fn patches(
    img: &[f32],
    cin: usize,
    h: usize,
    w: usize,
    k: usize,
    s: usize,
    p: usize,
    oh: usize,
    ow: usize,
) -> Vec<f32> {
    let hw = oh * ow;
    let mut cols = vec![0f32; k * k * cin * hw];
    for ky in 0..k {
        for kx in 0..k {
            // The output columns whose input column ox·s + kx − p lies inside the image.
            let first = p.saturating_sub(kx).div_ceil(s);
            let last = (w + p).saturating_sub(kx).div_ceil(s).min(ow);
            if first >= last {
                continue;
            }
            for c in 0..cin {
                let row = ((ky * k + kx) * cin + c) * hw;
                let chan = &img[c * h * w..(c + 1) * h * w];
                for oy in 0..oh {
                    let Some(iy) = (oy * s + ky).checked_sub(p).filter(|&iy| iy < h) else {
                        continue;
                    };
                    let dst = &mut cols[row + oy * ow + first..row + oy * ow + last];
                    let x0 = iy * w + first * s + kx - p;
                    if s == 1 {
                        dst.copy_from_slice(&chan[x0..x0 + dst.len()]);
                    } else {
                        for (j, d) in dst.iter_mut().enumerate() {
                            *d = chan[x0 + j * s];
                        }
                    }
                }
            }
        }
    }
    cols
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use candle_core::Device;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    use super::*;
    use crate::nn::Params;
    use crate::nn::test_util::{assert_all_grads, bits, random};

    #[test]
    fn shapes_padding_and_gradients() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut p = Params::new(&Device::Cpu);
        let a = Conv2d::new(p.pp("a"), 3, 8, 3, 2, &mut rng).unwrap();
        let b = Conv2d::new(p.pp("b"), 8, 4, 1, 1, &mut rng).unwrap();
        let x = random(&[2, 3, 10, 10], &mut rng);
        let y = b.forward(&a.forward(&x).unwrap().relu().unwrap()).unwrap();
        assert_eq!(y.dims(), &[2, 4, 5, 5]);
        assert_all_grads(&p, &y);
        assert!(a.forward(&random(&[2, 4, 9, 9], &mut rng)).is_err());
        assert!(Conv2d::new(p.pp("c"), 3, 0, 3, 1, &mut rng).is_err());
    }

    #[test]
    fn inference_gives_the_bits_of_forward() {
        // The front end's layers at their real sizes (a 128 × 128 input), a batch of two,
        // plus odd shapes: not square, odd sides, a 5 × 5 kernel, a 1 × 1 kernel at stride 2.
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let mut p = Params::new(&Device::Cpu);
        let cases = [
            (3, 16, 3, 2, 128, 128),
            (16, 32, 3, 2, 64, 64),
            (32, 64, 3, 2, 32, 32),
            (64, 64, 3, 2, 16, 16),
            (64, 64, 3, 1, 8, 8),
            (64, 64, 3, 1, 16, 16),
            (96, 32, 1, 1, 32, 32),
            (32, 4, 1, 1, 32, 32),
            (5, 7, 3, 2, 9, 14),
            (5, 7, 3, 1, 13, 6),
            (4, 3, 5, 1, 7, 3),
            (4, 3, 1, 2, 7, 5),
        ];
        for (i, &(cin, cout, k, stride, h, w)) in cases.iter().enumerate() {
            let conv = Conv2d::new(p.pp(&format!("c{i}")), cin, cout, k, stride, &mut rng).unwrap();
            let x = random(&[2, cin, h, w], &mut rng);
            for relu in [false, true] {
                let want = conv.forward(&x).unwrap();
                let want = if relu { want.relu().unwrap() } else { want };
                let got = conv.forward_inference(&x, relu).unwrap();
                assert_eq!(got.dims(), want.dims(), "case {i}");
                assert!(
                    bits(&got) == bits(&want),
                    "case {i} (relu {relu}): other bits"
                );
            }
        }
        // Not contiguous: the fallback, the same numbers.
        let conv = Conv2d::new(p.pp("t"), 3, 2, 3, 1, &mut rng).unwrap();
        let x = random(&[1, 3, 6, 5], &mut rng).transpose(2, 3).unwrap();
        let (a, b) = (
            conv.forward(&x).unwrap(),
            conv.forward_inference(&x, false).unwrap(),
        );
        assert_eq!(
            a.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            b.flatten_all().unwrap().to_vec1::<f32>().unwrap()
        );
        assert!(
            conv.forward_inference(&random(&[1, 4, 6, 6], &mut rng), true)
                .is_err()
        );
    }

    #[test]
    fn a_centre_kernel_is_the_identity() {
        // A 3×3 kernel that is 1 at its centre, bias 0: output = input (padding 1).
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let mut p = Params::new(&Device::Cpu);
        let c = Conv2d::new(p.pp("c"), 1, 1, 3, 1, &mut rng).unwrap();
        let mut k = vec![0f32; 9];
        k[4] = 1.0;
        let mut values = crate::nn::FlatTensors::new();
        values.insert("c.weight".into(), (vec![1, 1, 3, 3], k));
        values.insert("c.bias".into(), (vec![1], vec![0.0]));
        p.import("", &values).unwrap();
        let x = random(&[1, 1, 4, 5], &mut rng);
        let y = c.forward(&x).unwrap();
        assert_eq!(
            y.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            x.flatten_all().unwrap().to_vec1::<f32>().unwrap()
        );
    }
}
