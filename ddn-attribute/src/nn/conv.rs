//! 2-D convolution, for the perception front end's backbone and heads.

use candle_core::Tensor;
use rand::Rng;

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
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use candle_core::Device;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    use super::*;
    use crate::nn::Params;
    use crate::nn::test_util::{assert_all_grads, random};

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
