//! 2-D convolution, for the perception front end's backbone and heads.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, DType, Layout, Shape, Storage, Tensor};
use rand::Rng;
use rayon::prelude::*;

use super::params::{Init, Scope};
use crate::error::{AttributeError, Result};

/// A square 2-D convolution over NCHW input, as PyTorch's `nn.Conv2d` (no groups or
/// dilation): variables `weight` (out, in, k, k) and `bias` (out), both uniform in
/// ±1/√(in·k·k).
///
/// On the CPU, [`Conv2d::forward`] runs as an explicit im2col (`Im2Col`, a custom op with
/// its own backward pass, col2im) followed by candle's matrix product, so that both halves
/// of the backward pass are matrix products too, and adds the bias through `ChannelBias`,
/// whose gradient is a sum over contiguous rows (candle's backward of a broadcast add sums
/// over the batch and both spatial axes at once, one strided index at a time). candle
/// 0.11's own convolution sends the input gradient through `conv_transpose2d`, a direct
/// loop with no GEMM, about 6× the forward's cost on this CPU (CANDLE-NOTES); a training
/// step of the front end takes about half the time this way. The forward numbers are
/// candle's `conv2d`'s, bit for bit (the tests check it); the gradients agree with
/// candle's to rounding. Other devices and dtypes, and 1 × 1 kernels with a stride or
/// padding, go through candle's `conv2d`.
///
/// A trap of candle 0.11 found here, which only that fallback still has: with stride 2,
/// the input gradient of an input whose height and width differ in parity (9 × 10, say)
/// comes back one column short and the backward pass fails with a shape mismatch.
#[derive(Clone, Debug)]
pub struct Conv2d {
    w: Tensor,
    b: Tensor,
    stride: usize,
    padding: usize,
    /// A [frozen](Conv2d::frozen) layer's weight in the patch order (out, ky·kx·in) and
    /// its bias, laid out once instead of every frame.
    patch: Option<(Tensor, Vec<f32>)>,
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
            patch: None,
        })
    }

    /// A snapshot for inference: copies of the weight and bias outside any gradient graph,
    /// with the weight also kept in the patch order of [`Conv2d::forward_inference`] (the
    /// same values, so the same bits), which that path otherwise lays out on every call
    /// (about 9% of a front-end frame, measured). Later updates of the original's variables
    /// do not reach it.
    pub fn frozen(&self) -> Result<Conv2d> {
        let mut frozen = Conv2d {
            w: self.w.copy()?.detach(),
            b: self.b.copy()?.detach(),
            stride: self.stride,
            padding: self.padding,
            patch: None,
        };
        frozen.patch = with_cpu_f32(&frozen.b, <[f32]>::to_vec)?
            .map(|bias| -> Result<(Tensor, Vec<f32>)> {
                Ok((frozen.patch_weight()?.detach(), bias))
            })
            .transpose()?;
        Ok(frozen)
    }

    /// Output channels.
    pub fn out_channels(&self) -> usize {
        self.w.dims()[0]
    }

    /// `x` (n, in, h, w) to (n, out, h', w'), with the gradient graph (see the type's docs
    /// for how it runs).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.check_input(x.dims())?;
        let cout = self.out_channels();
        let on_cpu = x.device().is_cpu() && x.dtype() == DType::F32;
        let Some(g) = self.geometry(x.dims()).filter(|_| on_cpu) else {
            let y = x.conv2d(&self.w, self.padding, self.stride, 1, 1)?;
            return Ok(y.broadcast_add(&self.b.reshape((1, cout, 1, 1))?)?);
        };
        let n = x.dims()[0];
        let cols = if g.k == 1 {
            // A 1 × 1 convolution at stride 1 is the product itself.
            x.reshape((n, g.cin, g.hw()))?
        } else {
            x.contiguous()?.apply_op1(Im2Col(g))?
        };
        let y = self
            .patch_weight()?
            .broadcast_matmul(&cols)?
            .apply_op2(&self.b, ChannelBias)?;
        Ok(y.reshape((n, cout, g.oh, g.ow))?)
    }

    /// Refuses an input that is not (n, in, h, w) or is smaller than the kernel (where
    /// candle's own size arithmetic would underflow).
    fn check_input(&self, dims: &[usize]) -> Result<()> {
        let [_, cin, k, _] = *self.w.dims() else {
            unreachable!("a convolution's weight is (out, in, k, k)")
        };
        if dims.len() != 4 || dims[1] != cin {
            return Err(AttributeError::Mismatch(format!(
                "a convolution of {cin} input channels wants (n, {cin}, h, w), got {dims:?}"
            )));
        }
        let p = self.padding;
        if dims[2] + 2 * p < k || dims[3] + 2 * p < k {
            return Err(AttributeError::Mismatch(format!(
                "a {k} × {k} kernel with padding {p} needs an input of at least {m} × {m}, got {} × {}",
                dims[2],
                dims[3],
                m = k - 2 * p,
            )));
        }
        Ok(())
    }

    /// The patch geometry of an input of `dims` (n, in, h, w) that
    /// [`check_input`](Conv2d::check_input) accepted, `None` where this layer runs as
    /// candle's `conv2d`: a 1 × 1 kernel with a stride or padding, which candle runs through
    /// another algorithm whose bits a product of patches does not reproduce.
    fn geometry(&self, dims: &[usize]) -> Option<Geometry> {
        let [_, cin, k, _] = *self.w.dims() else {
            unreachable!("a convolution's weight is (out, in, k, k)")
        };
        let (s, p) = (self.stride, self.padding);
        let other_algorithm = k == 1 && (s != 1 || p != 0);
        (!other_algorithm).then(|| Geometry::new(cin, dims[2], dims[3], k, s, p))
    }

    /// The weight (out, in, ky, kx) as (out, ky·kx·in): the order of the patch rows.
    fn patch_weight(&self) -> Result<Tensor> {
        let [cout, cin, k, _] = *self.w.dims() else {
            unreachable!("a convolution's weight is (out, in, k, k)")
        };
        Ok(self.w.permute((0, 2, 3, 1))?.reshape((cout, k * k * cin))?)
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
    /// matrix product with the same inner dimension. gemm 0.19 blocks that dimension by its
    /// length, the product's other sizes and the cache sizes, never by the thread count,
    /// and for the front end's shapes candle's tiles and these products block it alike: so
    /// every output is candle's, as the tests check against candle's `conv2d` at those
    /// shapes (other shapes may differ in their last bits). Inputs that are not contiguous
    /// `f32` on the CPU, and 1 × 1 kernels with a stride or padding, fall back to
    /// `forward`.
    pub fn forward_inference(&self, x: &Tensor, relu: bool) -> Result<Tensor> {
        if let Some(y) = self.inference_path(x, relu)? {
            return Ok(y);
        }
        let y = self.forward(&x.detach())?;
        Ok(if relu { y.relu()? } else { y })
    }

    /// [`Conv2d::forward_inference`]'s own path, `None` where it falls back.
    fn inference_path(&self, x: &Tensor, relu: bool) -> Result<Option<Tensor>> {
        self.check_input(x.dims())?;
        let Some(g) = self.geometry(x.dims()) else {
            return Ok(None);
        };
        let (k, cout) = (g.k, self.out_channels());
        let laid_out;
        let (weight, bias) = match &self.patch {
            Some((w, b)) => (w, b.as_slice()),
            None => {
                let Some(bias) = with_cpu_f32(&self.b, <[f32]>::to_vec)? else {
                    return Ok(None);
                };
                laid_out = (self.patch_weight()?.detach(), bias);
                (&laid_out.0, laid_out.1.as_slice())
            }
        };
        let (kk, hw) = (g.kk(), g.hw());
        let device = x.device();
        // One image: its patches, the product, the bias and the ReLU.
        let one = |img: &[f32]| -> Result<Vec<f32>> {
            let cols = if k == 1 {
                // A 1 × 1 convolution is the product itself: (out, in) × (in, h·w).
                img.to_vec()
            } else {
                let mut cols = vec![0f32; kk * hw];
                g.patches(img, &mut cols);
                cols
            };
            let y = weight.matmul(&Tensor::from_vec(cols, (kk, hw), device)?)?;
            let mut out = Vec::with_capacity(cout * hw);
            with_cpu_f32(&y, |y| {
                for (row, &b) in y.chunks_exact(hw).zip(bias) {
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
            let images = input.par_chunks_exact(g.image_len());
            let parts = images.map(one).collect::<Result<Vec<_>>>()?;
            Ok(parts.concat())
        })?;
        out.map(|out| {
            Ok(Tensor::from_vec(
                out?,
                (x.dims()[0], cout, g.oh, g.ow),
                device,
            )?)
        })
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

/// How a k × k kernel at stride `s` and padding `p` reads a (cin, h, w) image whose output
/// is oh × ow.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Geometry {
    cin: usize,
    h: usize,
    w: usize,
    k: usize,
    s: usize,
    p: usize,
    oh: usize,
    ow: usize,
}

impl Geometry {
    /// The geometry of a kernel that fits the padded image (`h + 2p ≥ k`, `w + 2p ≥ k`).
    fn new(cin: usize, h: usize, w: usize, k: usize, s: usize, p: usize) -> Geometry {
        let (oh, ow) = ((h + 2 * p - k) / s + 1, (w + 2 * p - k) / s + 1);
        Geometry {
            cin,
            h,
            w,
            k,
            s,
            p,
            oh,
            ow,
        }
    }

    /// Rows of the patch matrix: k·k·cin.
    fn kk(&self) -> usize {
        self.k * self.k * self.cin
    }

    /// Columns of the patch matrix: oh·ow.
    fn hw(&self) -> usize {
        self.oh * self.ow
    }

    /// Values of one input image.
    fn image_len(&self) -> usize {
        self.cin * self.h * self.w
    }

    /// Calls `f(row, c, x0, first, last, oy)` for every stretch of the patch matrix that
    /// reads the image: patch row `row` = (ky·k + kx)·cin + c, output row `oy`, output
    /// columns `first..last`, reading input channel `c`'s values from index `x0` of the
    /// channel on, at stride `s`. The other entries read the padding (zero).
    fn for_each_stretch(&self, mut f: impl FnMut(usize, usize, usize, usize, usize, usize)) {
        let Geometry {
            cin,
            h,
            w,
            k,
            s,
            p,
            oh,
            ow,
        } = *self;
        for ky in 0..k {
            for kx in 0..k {
                // The output columns whose input column ox·s + kx − p lies inside the image.
                let first = p.saturating_sub(kx).div_ceil(s);
                let last = (w + p).saturating_sub(kx).div_ceil(s).min(ow);
                if first >= last {
                    continue;
                }
                for c in 0..cin {
                    let row = (ky * k + kx) * cin + c;
                    for oy in 0..oh {
                        let Some(iy) = (oy * s + ky).checked_sub(p).filter(|&iy| iy < h) else {
                            continue;
                        };
                        f(row, c, iy * w + first * s + kx - p, first, last, oy);
                    }
                }
            }
        }
    }

    /// Writes the patch matrix of one image into `cols` (k·k·cin, oh·ow), which must be
    /// zero where the kernel reads the padding (a fresh zeroed buffer).
    fn patches(&self, img: &[f32], cols: &mut [f32]) {
        let (hw, plane, s, ow) = (self.hw(), self.h * self.w, self.s, self.ow);
        self.for_each_stretch(|row, c, x0, first, last, oy| {
            let chan = &img[c * plane..(c + 1) * plane];
            let dst = &mut cols[row * hw + oy * ow + first..row * hw + oy * ow + last];
            if s == 1 {
                dst.copy_from_slice(&chan[x0..x0 + dst.len()]);
            } else {
                for (d, &v) in dst.iter_mut().zip(chan[x0..].iter().step_by(s)) {
                    *d = v;
                }
            }
        });
    }

    /// The adjoint of [`Geometry::patches`] (col2im): adds every entry of the patch matrix
    /// `cols` to the image value it was read from, into `img` (zeroed by the caller).
    fn add_patches(&self, cols: &[f32], img: &mut [f32]) {
        let (hw, plane, s, ow) = (self.hw(), self.h * self.w, self.s, self.ow);
        self.for_each_stretch(|row, c, x0, first, last, oy| {
            let chan = &mut img[c * plane..(c + 1) * plane];
            let src = &cols[row * hw + oy * ow + first..row * hw + oy * ow + last];
            for (j, &v) in src.iter().enumerate() {
                chan[x0 + j * s] += v;
            }
        });
    }
}

/// The contiguous `f32` values of a custom op's CPU input.
fn cpu_values<'a>(
    storage: &'a CpuStorage,
    layout: &Layout,
    op: &str,
) -> candle_core::Result<&'a [f32]> {
    let Some((start, end)) = layout.contiguous_offsets() else {
        candle_core::bail!("{op} wants a contiguous input");
    };
    Ok(&storage.as_slice::<f32>()?[start..end])
}

/// The images of a batch in parallel: `input` is a run of images of `in_len` values each,
/// and `f(image, out)` writes each one's `out_len` values into a zeroed buffer. Returns the
/// number of images and their outputs, in order.
fn per_image(
    op: &str,
    input: &[f32],
    in_len: usize,
    out_len: usize,
    f: impl Fn(&[f32], &mut [f32]) + Sync,
) -> candle_core::Result<(usize, Vec<f32>)> {
    let n = input.len() / in_len;
    if n * in_len != input.len() {
        candle_core::bail!("{op}: {} values are not images of {in_len}", input.len());
    }
    let mut out = vec![0f32; n * out_len];
    out.par_chunks_mut(out_len)
        .zip(input.par_chunks(in_len))
        .for_each(|(dst, src)| f(src, dst));
    Ok((n, out))
}

/// im2col as a candle op with a backward pass: (n, cin, h, w) to the patch matrices
/// (n, k·k·cin, oh·ow) of [`Geometry::patches`], the images in parallel. Its gradient is
/// [`Col2Im`].
#[derive(Clone, Copy, Debug)]
struct Im2Col(Geometry);

impl CustomOp1 for Im2Col {
    fn name(&self) -> &'static str {
        "ddn-im2col"
    }

    fn cpu_fwd(
        &self,
        storage: &CpuStorage,
        layout: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let g = self.0;
        let input = cpu_values(storage, layout, self.name())?;
        let (n, cols) = per_image(
            self.name(),
            input,
            g.image_len(),
            g.kk() * g.hw(),
            |img, dst| g.patches(img, dst),
        )?;
        Ok((CpuStorage::F32(cols), Shape::from((n, g.kk(), g.hw()))))
    }

    fn bwd(
        &self,
        _arg: &Tensor,
        _res: &Tensor,
        grad_res: &Tensor,
    ) -> candle_core::Result<Option<Tensor>> {
        Ok(Some(grad_res.contiguous()?.apply_op1(Col2Im(self.0))?))
    }
}

/// col2im, [`Im2Col`]'s adjoint: patch matrices (n, k·k·cin, oh·ow) to the images
/// (n, cin, h, w) their entries were read from, each entry added where it was read. Its
/// gradient is [`Im2Col`].
#[derive(Clone, Copy, Debug)]
struct Col2Im(Geometry);

impl CustomOp1 for Col2Im {
    fn name(&self) -> &'static str {
        "ddn-col2im"
    }

    fn cpu_fwd(
        &self,
        storage: &CpuStorage,
        layout: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let g = self.0;
        let cols = cpu_values(storage, layout, self.name())?;
        let (n, img) = per_image(
            self.name(),
            cols,
            g.kk() * g.hw(),
            g.image_len(),
            |src, dst| g.add_patches(src, dst),
        )?;
        Ok((CpuStorage::F32(img), Shape::from((n, g.cin, g.h, g.w))))
    }

    fn bwd(
        &self,
        _arg: &Tensor,
        _res: &Tensor,
        grad_res: &Tensor,
    ) -> candle_core::Result<Option<Tensor>> {
        Ok(Some(grad_res.contiguous()?.apply_op1(Im2Col(self.0))?))
    }
}

/// `y` (n, c, m) plus a bias `b` (c) on every channel's row, as `broadcast_add` (the same
/// bits), with a gradient for `b` summed along contiguous rows.
#[derive(Clone, Copy, Debug)]
struct ChannelBias;

impl CustomOp2 for ChannelBias {
    fn name(&self) -> &'static str {
        "ddn-channel-bias"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (y, b) = (
            cpu_values(s1, l1, self.name())?,
            cpu_values(s2, l2, self.name())?,
        );
        let &[_, c, m] = l1.dims() else {
            candle_core::bail!("{}: wants (n, c, m), got {:?}", self.name(), l1.dims());
        };
        if b.len() != c {
            candle_core::bail!("{}: {} biases for {c} channels", self.name(), b.len());
        }
        let mut out = Vec::with_capacity(y.len());
        for (row, &bias) in y.chunks_exact(m).zip(b.iter().cycle()) {
            out.extend(row.iter().map(|&v| v + bias));
        }
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        _y: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        Ok((Some(grad.clone()), Some(grad.sum(2)?.sum(0)?)))
    }
}

/// `x` (n, c, h, w) to (n, c, 2h, 2w), each value repeated over a 2 × 2 block (nearest
/// neighbour), with a gradient that sums each block. On the CPU it is a custom op whose
/// forward copies rows and whose backward sums blocks in one pass (candle's own
/// `upsample_nearest2d` overwrites, instead of adding to, a gradient its input already has
/// from another path; a broadcast's backward sums one strided index at a time); elsewhere
/// a broadcast. The values are the same either way.
pub fn upsample2(x: &Tensor) -> Result<Tensor> {
    let (n, c, h, w) = x.dims4()?;
    if x.device().is_cpu() && x.dtype() == DType::F32 {
        return Ok(x.contiguous()?.apply_op1(Up2)?);
    }
    Ok(x.reshape((n, c, h, 1, w, 1))?
        .broadcast_as((n, c, h, 2, w, 2))?
        .reshape((n, c, 2 * h, 2 * w))?)
}

/// [`upsample2`] on the CPU; its gradient is [`Down2Sum`].
#[derive(Clone, Copy, Debug)]
struct Up2;

impl CustomOp1 for Up2 {
    fn name(&self) -> &'static str {
        "ddn-up2"
    }

    fn cpu_fwd(
        &self,
        storage: &CpuStorage,
        layout: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let v = cpu_values(storage, layout, self.name())?;
        let &[n, c, h, w] = layout.dims() else {
            candle_core::bail!(
                "{}: wants (n, c, h, w), got {:?}",
                self.name(),
                layout.dims()
            );
        };
        let mut out = Vec::with_capacity(4 * v.len());
        // An empty tensor (w = 0) has no rows to copy.
        for row in v.chunks_exact(w.max(1)) {
            let start = out.len();
            out.extend(row.iter().flat_map(|&a| [a, a]));
            out.extend_from_within(start..);
        }
        Ok((CpuStorage::F32(out), Shape::from((n, c, 2 * h, 2 * w))))
    }

    fn bwd(
        &self,
        _arg: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<Option<Tensor>> {
        Ok(Some(grad.contiguous()?.apply_op1(Down2Sum)?))
    }
}

/// [`Up2`]'s adjoint: (n, c, 2h, 2w) to (n, c, h, w), the sum of each 2 × 2 block. Its
/// gradient is [`Up2`].
#[derive(Clone, Copy, Debug)]
struct Down2Sum;

impl CustomOp1 for Down2Sum {
    fn name(&self) -> &'static str {
        "ddn-down2-sum"
    }

    fn cpu_fwd(
        &self,
        storage: &CpuStorage,
        layout: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let v = cpu_values(storage, layout, self.name())?;
        let &[n, c, h2, w2] = layout.dims() else {
            candle_core::bail!(
                "{}: wants (n, c, h, w), got {:?}",
                self.name(),
                layout.dims()
            );
        };
        if h2 % 2 != 0 || w2 % 2 != 0 {
            candle_core::bail!("{}: odd sides {h2} × {w2}", self.name());
        }
        let mut out = Vec::with_capacity(v.len() / 4);
        for pair in v.chunks_exact((2 * w2).max(2)) {
            let (top, bottom) = pair.split_at(w2);
            out.extend(
                top.chunks_exact(2)
                    .zip(bottom.chunks_exact(2))
                    .map(|(t, b)| (t[0] + t[1]) + (b[0] + b[1])),
            );
        }
        Ok((CpuStorage::F32(out), Shape::from((n, c, h2 / 2, w2 / 2))))
    }

    fn bwd(
        &self,
        _arg: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<Option<Tensor>> {
        Ok(Some(grad.contiguous()?.apply_op1(Up2)?))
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
        // Smaller than the kernel: an error naming the sizes, not candle's underflow.
        let c5 = Conv2d::new(p.pp("c5"), 1, 1, 5, 1, &mut rng).unwrap();
        let err = c5.forward(&random(&[1, 1, 0, 3], &mut rng)).unwrap_err();
        assert!(
            err.to_string().contains("at least 1 × 1, got 0 × 3"),
            "{err}"
        );
        assert!(
            c5.forward_inference(&random(&[1, 1, 3, 0], &mut rng), false)
                .is_err()
        );
        assert!(Conv2d::new(p.pp("c"), 3, 0, 3, 1, &mut rng).is_err());
    }

    /// The front end's layers at their real sizes (a 128 × 128 input) plus odd shapes: not
    /// square, odd sides, a 5 × 5 kernel, a 1 × 1 kernel at stride 2 (candle's own path).
    const CASES: [(usize, usize, usize, usize, usize, usize); 12] = [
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

    /// candle's own convolution of the layer, the reference of both paths.
    fn candle_conv(conv: &Conv2d, x: &Tensor) -> Tensor {
        let b = conv.b.reshape((1, conv.out_channels(), 1, 1)).unwrap();
        x.conv2d(&conv.w, conv.padding, conv.stride, 1, 1)
            .unwrap()
            .broadcast_add(&b)
            .unwrap()
    }

    #[test]
    fn forward_and_inference_give_the_bits_of_candle() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let mut p = Params::new(&Device::Cpu);
        for (i, &(cin, cout, k, stride, h, w)) in CASES.iter().enumerate() {
            let conv = Conv2d::new(p.pp(&format!("c{i}")), cin, cout, k, stride, &mut rng).unwrap();
            let x = random(&[2, cin, h, w], &mut rng);
            let want = candle_conv(&conv, &x);
            let got = conv.forward(&x).unwrap();
            assert_eq!(got.dims(), want.dims(), "case {i}");
            assert!(bits(&got) == bits(&want), "case {i}: forward, other bits");
            for relu in [false, true] {
                let want = if relu {
                    want.relu().unwrap()
                } else {
                    want.clone()
                };
                let got = conv.forward_inference(&x, relu).unwrap();
                assert!(
                    bits(&got) == bits(&want),
                    "case {i} (relu {relu}): other bits"
                );
                // A frozen snapshot (its weights laid out once): the same bits.
                let frozen = conv.frozen().unwrap().forward_inference(&x, relu).unwrap();
                assert!(
                    bits(&frozen) == bits(&want),
                    "case {i} (relu {relu}): the frozen layer gives other bits"
                );
            }
        }
        // Not contiguous: the same numbers.
        let conv = Conv2d::new(p.pp("t"), 3, 2, 3, 1, &mut rng).unwrap();
        let x = random(&[1, 3, 6, 5], &mut rng).transpose(2, 3).unwrap();
        let want = bits(&candle_conv(&conv, &x));
        assert!(bits(&conv.forward(&x).unwrap()) == want);
        assert!(bits(&conv.forward_inference(&x, false).unwrap()) == want);
        assert!(
            conv.forward_inference(&random(&[1, 4, 6, 6], &mut rng), true)
                .is_err()
        );
    }

    #[test]
    fn a_frozen_layer_keeps_its_weights_when_the_original_trains() {
        let mut rng = ChaCha8Rng::seed_from_u64(13);
        let mut p = Params::new(&Device::Cpu);
        let conv = Conv2d::new(p.pp("f"), 3, 4, 3, 1, &mut rng).unwrap();
        let x = random(&[1, 3, 6, 6], &mut rng);
        let before = bits(&conv.forward_inference(&x, false).unwrap());
        let frozen = conv.frozen().unwrap();
        for v in p.vars().values() {
            v.set(&(v.as_tensor() * 2.0).unwrap()).unwrap();
        }
        assert!(bits(&conv.forward_inference(&x, false).unwrap()) != before);
        assert!(bits(&frozen.forward_inference(&x, false).unwrap()) == before);
    }

    #[test]
    fn gradients_agree_with_candles_convolution() {
        // Both paths' gradients of sum(y · r) for the input, the weight and the bias. Only
        // shapes candle's backward handles (its parity trap aside).
        let mut rng = ChaCha8Rng::seed_from_u64(12);
        let mut p = Params::new(&Device::Cpu);
        let cases = [
            (3, 8, 3, 2, 16, 16),
            (8, 6, 3, 1, 9, 9),
            (5, 7, 3, 2, 9, 13),
            (4, 3, 5, 1, 7, 6),
            (6, 4, 1, 1, 5, 5),
        ];
        for (i, &(cin, cout, k, stride, h, w)) in cases.iter().enumerate() {
            let conv = Conv2d::new(p.pp(&format!("g{i}")), cin, cout, k, stride, &mut rng).unwrap();
            let x = candle_core::Var::from_tensor(&random(&[3, cin, h, w], &mut rng)).unwrap();
            let r = random(conv.forward(&x).unwrap().dims(), &mut rng);
            let grads = |y: Tensor| {
                let g = (y * &r).unwrap().sum_all().unwrap().backward().unwrap();
                [x.as_tensor(), &conv.w, &conv.b].map(|t| {
                    g.get(t)
                        .unwrap()
                        .flatten_all()
                        .unwrap()
                        .to_vec1::<f32>()
                        .unwrap()
                })
            };
            let (ours, theirs) = (
                grads(conv.forward(&x).unwrap()),
                grads(candle_conv(&conv, &x)),
            );
            for (name, (a, b)) in ["input", "weight", "bias"]
                .iter()
                .zip(ours.iter().zip(&theirs))
            {
                assert_eq!(a.len(), b.len());
                let scale = b.iter().fold(1f32, |m, v| m.max(v.abs()));
                let worst = a.iter().zip(b).fold(0f32, |m, (a, b)| m.max((a - b).abs()));
                assert!(
                    worst <= 1e-5 * scale,
                    "case {i}, {name}: off by {worst} (scale {scale})"
                );
            }
        }
    }

    #[test]
    fn col2im_is_the_adjoint_of_im2col() {
        // <im2col(x), c> = <x, col2im(c)> for random x and c, for every stride, padding and
        // parity (9 × 10 at stride 2 is the shape candle's own backward fails on).
        let mut rng = ChaCha8Rng::seed_from_u64(13);
        for &(cin, h, w, k, s) in &[
            (3, 9, 10, 3, 2),
            (2, 7, 7, 3, 1),
            (4, 6, 5, 5, 2),
            (1, 3, 3, 3, 3),
        ] {
            let g = Geometry::new(cin, h, w, k, s, (k - 1) / 2);
            let x = random(&[2, cin, h, w], &mut rng);
            let c = random(&[2, g.kk(), g.hw()], &mut rng);
            let left = (x.apply_op1(Im2Col(g)).unwrap() * &c)
                .unwrap()
                .sum_all()
                .unwrap();
            let right = (&x * c.apply_op1(Col2Im(g)).unwrap())
                .unwrap()
                .sum_all()
                .unwrap();
            let (l, r) = (
                left.to_scalar::<f32>().unwrap(),
                right.to_scalar::<f32>().unwrap(),
            );
            assert!(
                (l - r).abs() <= 1e-4 * l.abs().max(1.0),
                "{g:?}: {l} vs {r}"
            );
        }
        // The parity candle's backward fails on trains here.
        let mut p = Params::new(&Device::Cpu);
        let conv = Conv2d::new(p.pp("odd"), 3, 4, 3, 2, &mut rng).unwrap();
        let y = conv.forward(&random(&[2, 3, 9, 10], &mut rng)).unwrap();
        assert_eq!(y.dims(), &[2, 4, 5, 5]);
        assert_all_grads(&p, &y);
    }

    #[test]
    fn upsampling_copies_and_adds_gradients_from_every_path() {
        let x = candle_core::Var::new(&[[[[1f32, 2.0], [3.0, 4.0]]]], &Device::Cpu).unwrap();
        let u = upsample2(x.as_tensor()).unwrap();
        let u_v: Vec<Vec<f32>> = u.get(0).unwrap().get(0).unwrap().to_vec2().unwrap();
        assert_eq!(u_v[1], vec![1.0, 1.0, 2.0, 2.0]);
        assert_eq!(u_v[2], vec![3.0, 3.0, 4.0, 4.0]);
        // Two paths into x: 1 from the sum of x, 4 from its four copies.
        let loss = (u.sum_all().unwrap() + x.as_tensor().sum_all().unwrap()).unwrap();
        let g = loss.backward().unwrap();
        let gx: Vec<f32> = g.get(&x).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(gx, vec![5.0; 4]);
        // The values of a broadcast, and its gradient under random weights.
        let mut rng = ChaCha8Rng::seed_from_u64(14);
        let x = candle_core::Var::from_tensor(&random(&[2, 3, 4, 5], &mut rng)).unwrap();
        let broadcast = x
            .reshape((2, 3, 4, 1, 5, 1))
            .unwrap()
            .broadcast_as((2, 3, 4, 2, 5, 2))
            .unwrap()
            .reshape((2, 3, 8, 10))
            .unwrap();
        let ours = upsample2(&x).unwrap();
        assert!(bits(&ours) == bits(&broadcast));
        let r = random(&[2, 3, 8, 10], &mut rng);
        let grad = |y: &Tensor| {
            let g = (y * &r).unwrap().sum_all().unwrap().backward().unwrap();
            g.get(&x)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
        };
        let (a, b) = (grad(&ours), grad(&broadcast));
        assert!(
            a.iter().zip(&b).all(|(a, b)| (a - b).abs() <= 1e-6),
            "{a:?} vs {b:?}"
        );
        // Empty sides stay empty.
        for dims in [(1, 2, 0, 3), (1, 2, 3, 0)] {
            let e = upsample2(&Tensor::zeros(dims, DType::F32, &Device::Cpu).unwrap()).unwrap();
            assert_eq!(e.dims4().unwrap(), (1, 2, 2 * dims.2, 2 * dims.3));
        }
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
