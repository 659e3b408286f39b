//! Multi-head attention and pre-norm transformer blocks over (batch, tokens, dim) inputs: an
//! encoder block (self-attention) and a decoder block (self-attention, then cross-attention
//! over memory tokens).
//!
//! Masks follow the attention-mask convention of BERT tokenizers: a (batch, tokens) tensor
//! of any numeric dtype with 1 for a real token and 0 for padding ([`padding_mask`] builds
//! one from lengths). Padded keys get −1e9 added to their scores, so their softmax weight is
//! exactly 0 and what a padded token holds cannot reach the other tokens' outputs. A
//! query whose every key is padded attends uniformly (no NaN).
//!
//! Softmax is `candle_nn::ops::softmax`, never the fused `softmax_last_dim`, which carries no
//! gradient (CANDLE-NOTES, trap 1).

use candle_core::{D, DType, Device, Tensor};
use rand::Rng;

use super::layers::{Dropout, LayerNorm, Linear};
use super::params::Scope;
use crate::error::{AttributeError, Result};

/// The additive score of a padded key.
const MASKED: f64 = -1e9;

/// Up to this many (query, key) pairs per sequence, attention runs token by token (dot
/// products over the contiguous last axis, weighted sums of value tokens); above it, as two
/// batched matrix products. The loop is the op order the attribute module's two-token
/// encoder has always used, so its figures and checkpoints stay bit for bit; longer
/// sequences take the matrix products, which were never slower in a forward + backward
/// timing of a d = 128, 4-head block at 2–32 tokens on the 2-core machine (noisy, shared).
const TOKEN_LOOP_MAX_PAIRS: usize = 4;

/// A (batch, max_len) mask with 1 for the first `lengths[i]` tokens of row `i` and 0 after.
pub fn padding_mask(lengths: &[usize], max_len: usize, device: &Device) -> Result<Tensor> {
    let mut m = vec![0f32; lengths.len() * max_len];
    for (i, &l) in lengths.iter().enumerate() {
        if l > max_len {
            return Err(AttributeError::Mismatch(format!(
                "sequence {i} has {l} tokens, more than the {max_len} of the mask"
            )));
        }
        m[i * max_len..i * max_len + l].fill(1.0);
    }
    Ok(Tensor::from_vec(m, (lengths.len(), max_len), device)?)
}

/// A (batch, tokens) keep-mask to additive scores: 0 where kept, −1e9 where padded.
fn additive(mask: &Tensor, n: usize, t: usize) -> Result<Tensor> {
    if mask.dims() != [n, t] {
        return Err(AttributeError::Mismatch(format!(
            "a key mask of shape {:?} for {n} sequences of {t} tokens",
            mask.dims()
        )));
    }
    Ok(((mask.to_dtype(DType::F32)? - 1.0)? * -MASKED)?)
}

/// Scaled dot-product attention of `q` (n, tq, h, dh), already scaled by 1/√dh, over `k`
/// and `v` (n, tk, h, dh), with an additive (n, tk) key mask; returns (n, tq, h, dh).
fn attend(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    mask: Option<&Tensor>,
    loop_max: usize,
) -> Result<Tensor> {
    let (_, tq, _, _) = q.dims4()?;
    let (_, tk, _, _) = k.dims4()?;
    if tq * tk <= loop_max {
        let token = |x: &Tensor, i: usize| -> Result<Tensor> {
            Ok(x.narrow(1, i, 1)?.squeeze(1)?.contiguous()?)
        };
        let ks = (0..tk).map(|j| token(k, j)).collect::<Result<Vec<_>>>()?; // (n, h, dh) each
        let vs = (0..tk).map(|j| token(v, j)).collect::<Result<Vec<_>>>()?;
        let mask = mask.map(|m| m.unsqueeze(1)).transpose()?; // (n, 1, tk)
        let mut outs = Vec::with_capacity(tq);
        for i in 0..tq {
            let qi = token(q, i)?;
            let scores = ks
                .iter()
                .map(|kj| Ok((&qi * kj)?.sum_keepdim(D::Minus1)?))
                .collect::<Result<Vec<_>>>()?;
            let mut scores = Tensor::cat(&scores, D::Minus1)?; // (n, h, tk)
            if let Some(m) = &mask {
                scores = scores.broadcast_add(m)?;
            }
            let attn = candle_nn::ops::softmax(&scores, D::Minus1)?;
            let mut o = attn.narrow(D::Minus1, 0, 1)?.broadcast_mul(&vs[0])?;
            for (j, vj) in vs.iter().enumerate().skip(1) {
                o = (o + attn.narrow(D::Minus1, j, 1)?.broadcast_mul(vj)?)?;
            }
            outs.push(o);
        }
        return Ok(Tensor::stack(&outs, 1)?);
    }
    let heads_first = |x: &Tensor| -> Result<Tensor> { Ok(x.transpose(1, 2)?.contiguous()?) };
    let (qh, kh, vh) = (heads_first(q)?, heads_first(k)?, heads_first(v)?); // (n, h, t, dh)
    let mut scores = qh.matmul(&kh.t()?)?; // (n, h, tq, tk)
    if let Some(m) = mask {
        scores = scores.broadcast_add(&m.unsqueeze(1)?.unsqueeze(1)?)?;
    }
    let attn = candle_nn::ops::softmax(&scores, D::Minus1)?;
    Ok(attn.matmul(&vh)?.transpose(1, 2)?.contiguous()?)
}

fn check_heads(d: usize, heads: usize) -> Result<()> {
    if heads == 0 || !d.is_multiple_of(heads) {
        return Err(AttributeError::InvalidConfig {
            field: "heads",
            value: heads.to_string(),
            expected: "a positive divisor of the model width",
        });
    }
    Ok(())
}

/// Multi-head self-attention: one fused `qkv` projection (d → 3d) and an output `proj`.
#[derive(Clone, Debug)]
pub struct SelfAttention {
    qkv: Linear,
    proj: Linear,
    heads: usize,
    loop_max: usize,
}

impl SelfAttention {
    /// Width `d`, `heads` heads (a divisor of `d`); variables `qkv.*` then `proj.*` in `s`.
    pub fn new(
        mut s: Scope<'_>,
        d: usize,
        heads: usize,
        rng: &mut (impl Rng + ?Sized),
    ) -> Result<SelfAttention> {
        check_heads(d, heads)?;
        let qkv = Linear::new(s.pp("qkv"), d, 3 * d, rng)?;
        let proj = Linear::new(s.pp("proj"), d, d, rng)?;
        Ok(SelfAttention {
            qkv,
            proj,
            heads,
            loop_max: TOKEN_LOOP_MAX_PAIRS,
        })
    }

    /// A snapshot for inference (see [`Linear::frozen`]).
    pub fn frozen(&self) -> Result<SelfAttention> {
        Ok(SelfAttention {
            qkv: self.qkv.frozen()?,
            proj: self.proj.frozen()?,
            heads: self.heads,
            loop_max: self.loop_max,
        })
    }

    /// `x` (n, t, d) to (n, t, d); `key_mask` (n, t) marks the real tokens.
    pub fn forward(&self, x: &Tensor, key_mask: Option<&Tensor>) -> Result<Tensor> {
        let (n, t, d) = x.dims3()?;
        let (h, dh) = (self.heads, d / self.heads);
        let mask = key_mask.map(|m| additive(m, n, t)).transpose()?;
        let qkv = self.qkv.forward(x)?.reshape((n, t, 3, h, dh))?;
        let q = (qkv.narrow(2, 0, 1)?.squeeze(2)? * (1.0 / (dh as f64).sqrt()))?;
        let k = qkv.narrow(2, 1, 1)?.squeeze(2)?;
        let v = qkv.narrow(2, 2, 1)?.squeeze(2)?;
        let mixed = attend(&q, &k, &v, mask.as_ref(), self.loop_max)?.reshape((n, t, d))?;
        self.proj.forward(&mixed)
    }
}

/// Multi-head cross-attention: queries from `x` (`q`, d → d), keys and values from memory
/// tokens (`kv`, d_memory → 2d), an output `proj`.
#[derive(Clone, Debug)]
pub struct CrossAttention {
    q: Linear,
    kv: Linear,
    proj: Linear,
    heads: usize,
    loop_max: usize,
}

impl CrossAttention {
    /// Query width `d`, memory width `d_memory`, `heads` heads (a divisor of `d`).
    pub fn new(
        mut s: Scope<'_>,
        d: usize,
        d_memory: usize,
        heads: usize,
        rng: &mut (impl Rng + ?Sized),
    ) -> Result<CrossAttention> {
        check_heads(d, heads)?;
        let q = Linear::new(s.pp("q"), d, d, rng)?;
        let kv = Linear::new(s.pp("kv"), d_memory, 2 * d, rng)?;
        let proj = Linear::new(s.pp("proj"), d, d, rng)?;
        Ok(CrossAttention {
            q,
            kv,
            proj,
            heads,
            loop_max: TOKEN_LOOP_MAX_PAIRS,
        })
    }

    /// `x` (n, tq, d) attending over `memory` (n, tm, d_memory) to (n, tq, d);
    /// `memory_mask` (n, tm) marks the real memory tokens.
    pub fn forward(
        &self,
        x: &Tensor,
        memory: &Tensor,
        memory_mask: Option<&Tensor>,
    ) -> Result<Tensor> {
        let (n, tq, d) = x.dims3()?;
        let (nm, tm, _) = memory.dims3()?;
        if nm != n {
            return Err(AttributeError::Mismatch(format!(
                "cross-attention of {n} query sequences over {nm} memory sequences"
            )));
        }
        let (h, dh) = (self.heads, d / self.heads);
        let mask = memory_mask.map(|m| additive(m, n, tm)).transpose()?;
        let q = (self.q.forward(x)?.reshape((n, tq, h, dh))? * (1.0 / (dh as f64).sqrt()))?;
        let kv = self.kv.forward(memory)?.reshape((n, tm, 2, h, dh))?;
        let k = kv.narrow(2, 0, 1)?.squeeze(2)?;
        let v = kv.narrow(2, 1, 1)?.squeeze(2)?;
        let mixed = attend(&q, &k, &v, mask.as_ref(), self.loop_max)?.reshape((n, tq, d))?;
        self.proj.forward(&mixed)
    }
}

/// A pre-norm transformer encoder block (PyTorch's `nn.TransformerEncoderLayer` with
/// `norm_first=True`, ReLU, `batch_first=True`), over any number of tokens:
/// `x + drop(attn(ln1 x))`, then `+ drop(ff2(relu(ff1(ln2 x))))`. Variables `ln1`, `qkv`,
/// `proj`, `ln2`, `ff1`, `ff2` in its scope. Unlike PyTorch there is no dropout inside the
/// attention weights or between `ff1` and `ff2`.
#[derive(Clone, Debug)]
pub struct TransformerBlock {
    ln1: LayerNorm,
    attn: SelfAttention,
    ln2: LayerNorm,
    ff1: Linear,
    ff2: Linear,
    dropout: Dropout,
}

impl TransformerBlock {
    /// Width `d`, `heads` heads, feed-forward width `ffn_dim`, dropout probability `dropout`.
    pub fn new(
        mut s: Scope<'_>,
        d: usize,
        heads: usize,
        ffn_dim: usize,
        dropout: f32,
        rng: &mut (impl Rng + ?Sized),
    ) -> Result<TransformerBlock> {
        let dropout = Dropout::new(dropout)?;
        let ln1 = LayerNorm::new(s.pp("ln1"), d)?;
        let attn = SelfAttention::new(s.reborrow(), d, heads, rng)?;
        let ln2 = LayerNorm::new(s.pp("ln2"), d)?;
        let ff1 = Linear::new(s.pp("ff1"), d, ffn_dim, rng)?;
        let ff2 = Linear::new(s.pp("ff2"), ffn_dim, d, rng)?;
        Ok(TransformerBlock {
            ln1,
            attn,
            ln2,
            ff1,
            ff2,
            dropout,
        })
    }

    /// `x` (n, t, d) to (n, t, d), without dropout and without padding.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_t::<rand_chacha::ChaCha8Rng>(x, None, None)
    }

    /// A snapshot for inference (see [`Linear::frozen`]).
    pub fn frozen(&self) -> Result<TransformerBlock> {
        Ok(TransformerBlock {
            ln1: self.ln1.frozen()?,
            attn: self.attn.frozen()?,
            ln2: self.ln2.frozen()?,
            ff1: self.ff1.frozen()?,
            ff2: self.ff2.frozen()?,
            dropout: self.dropout,
        })
    }

    /// With a key padding mask (n, t) and, in training, dropout masks from `rng` (attention
    /// output first, then feed-forward output).
    pub fn forward_t<R: Rng + ?Sized>(
        &self,
        x: &Tensor,
        key_mask: Option<&Tensor>,
        mut rng: Option<&mut R>,
    ) -> Result<Tensor> {
        let a = self.attn.forward(&self.ln1.forward(x)?, key_mask)?;
        let x = (x + self.dropout.forward_t(&a, rng.as_deref_mut())?)?;
        let y = self
            .ff2
            .forward(&self.ff1.forward(&self.ln2.forward(&x)?)?.relu()?)?;
        let y = self.dropout.forward_t(&y, rng)?;
        Ok((x + y)?)
    }
}

/// A pre-norm transformer decoder block (PyTorch's `nn.TransformerDecoderLayer` with
/// `norm_first=True`, ReLU, no causal mask): self-attention over the query tokens, then
/// cross-attention from them over memory tokens (a policy's query token over its
/// observation tokens), then the feed-forward block, each as a residual. Variables `ln1`,
/// `self_attn.{qkv,proj}`, `ln2`, `cross_attn.{q,kv,proj}`, `ln3`, `ff1`, `ff2`. The memory
/// is used as given (normalise it upstream, as the encoder's final norm does in PyTorch).
#[derive(Clone, Debug)]
pub struct DecoderBlock {
    ln1: LayerNorm,
    self_attn: SelfAttention,
    ln2: LayerNorm,
    cross_attn: CrossAttention,
    ln3: LayerNorm,
    ff1: Linear,
    ff2: Linear,
    dropout: Dropout,
}

impl DecoderBlock {
    /// Query width `d`, memory width `d_memory`, `heads` heads, feed-forward width `ffn_dim`.
    pub fn new(
        mut s: Scope<'_>,
        d: usize,
        d_memory: usize,
        heads: usize,
        ffn_dim: usize,
        dropout: f32,
        rng: &mut (impl Rng + ?Sized),
    ) -> Result<DecoderBlock> {
        let dropout = Dropout::new(dropout)?;
        let ln1 = LayerNorm::new(s.pp("ln1"), d)?;
        let self_attn = SelfAttention::new(s.pp("self_attn"), d, heads, rng)?;
        let ln2 = LayerNorm::new(s.pp("ln2"), d)?;
        let cross_attn = CrossAttention::new(s.pp("cross_attn"), d, d_memory, heads, rng)?;
        let ln3 = LayerNorm::new(s.pp("ln3"), d)?;
        let ff1 = Linear::new(s.pp("ff1"), d, ffn_dim, rng)?;
        let ff2 = Linear::new(s.pp("ff2"), ffn_dim, d, rng)?;
        Ok(DecoderBlock {
            ln1,
            self_attn,
            ln2,
            cross_attn,
            ln3,
            ff1,
            ff2,
            dropout,
        })
    }

    /// `x` (n, tq, d) over `memory` (n, tm, d_memory) to (n, tq, d), without dropout;
    /// `memory_mask` (n, tm) marks the real memory tokens.
    pub fn forward(
        &self,
        x: &Tensor,
        memory: &Tensor,
        memory_mask: Option<&Tensor>,
    ) -> Result<Tensor> {
        self.forward_t::<rand_chacha::ChaCha8Rng>(x, None, memory, memory_mask, None)
    }

    /// With masks for the query tokens (`x_mask`, (n, tq)) and the memory tokens, and in
    /// training dropout masks from `rng` (after self-attention, cross-attention, feed-forward).
    pub fn forward_t<R: Rng + ?Sized>(
        &self,
        x: &Tensor,
        x_mask: Option<&Tensor>,
        memory: &Tensor,
        memory_mask: Option<&Tensor>,
        mut rng: Option<&mut R>,
    ) -> Result<Tensor> {
        let a = self.self_attn.forward(&self.ln1.forward(x)?, x_mask)?;
        let x = (x + self.dropout.forward_t(&a, rng.as_deref_mut())?)?;
        let c = self
            .cross_attn
            .forward(&self.ln2.forward(&x)?, memory, memory_mask)?;
        let x = (&x + self.dropout.forward_t(&c, rng.as_deref_mut())?)?;
        let y = self
            .ff2
            .forward(&self.ff1.forward(&self.ln3.forward(&x)?)?.relu()?)?;
        let y = self.dropout.forward_t(&y, rng)?;
        Ok((x + y)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::Params;
    use crate::nn::test_util::{assert_all_grads, random};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn block(d: usize, heads: usize, rng: &mut ChaCha8Rng) -> (TransformerBlock, Params) {
        let mut p = Params::new(&Device::Cpu);
        let b = TransformerBlock::new(p.pp("b"), d, heads, 2 * d, 0.1, rng).unwrap();
        (b, p)
    }

    fn values(t: &Tensor) -> Vec<f32> {
        t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
    }

    /// The two-token block the attribute module used before the toolkit (module.rs at
    /// 3909526), kept verbatim as the bit-for-bit reference of the N-token block at t = 2.
    fn reference_two_token(
        b: &TransformerBlock,
        x: &Tensor,
        rng: Option<&mut ChaCha8Rng>,
    ) -> Tensor {
        let mut rng = rng;
        let (n, t, d) = x.dims3().unwrap();
        let (h, dh) = (b.attn.heads, d / b.attn.heads);
        let flat = b.ln1.forward(x).unwrap().reshape((n * t, d)).unwrap();
        let qkv = b
            .attn
            .qkv
            .forward(&flat)
            .unwrap()
            .reshape((n, t, 3, h, dh))
            .unwrap();
        let q = (qkv.narrow(2, 0, 1).unwrap().squeeze(2).unwrap() * (1.0 / (dh as f64).sqrt()))
            .unwrap();
        let k = qkv.narrow(2, 1, 1).unwrap().squeeze(2).unwrap();
        let v = qkv.narrow(2, 2, 1).unwrap().squeeze(2).unwrap();
        let token = |x: &Tensor, i: usize| {
            x.narrow(1, i, 1)
                .unwrap()
                .squeeze(1)
                .unwrap()
                .contiguous()
                .unwrap()
        };
        let ks: Vec<Tensor> = (0..t).map(|j| token(&k, j)).collect();
        let vs: Vec<Tensor> = (0..t).map(|j| token(&v, j)).collect();
        let mut outs = Vec::new();
        for i in 0..t {
            let qi = token(&q, i);
            let scores: Vec<Tensor> = ks
                .iter()
                .map(|kj| (&qi * kj).unwrap().sum_keepdim(D::Minus1).unwrap())
                .collect();
            let attn =
                candle_nn::ops::softmax(&Tensor::cat(&scores, D::Minus1).unwrap(), D::Minus1)
                    .unwrap();
            let mut o = attn
                .narrow(D::Minus1, 0, 1)
                .unwrap()
                .broadcast_mul(&vs[0])
                .unwrap();
            for (j, vj) in vs.iter().enumerate().skip(1) {
                o = (o + attn
                    .narrow(D::Minus1, j, 1)
                    .unwrap()
                    .broadcast_mul(vj)
                    .unwrap())
                .unwrap();
            }
            outs.push(o);
        }
        let mixed = Tensor::stack(&outs, 1)
            .unwrap()
            .reshape((n * t, d))
            .unwrap();
        let attn_out = b
            .dropout
            .forward_t(&b.attn.proj.forward(&mixed).unwrap(), rng.as_deref_mut())
            .unwrap();
        let x = (x + attn_out.reshape((n, t, d)).unwrap()).unwrap();
        let y = b.ln2.forward(&x).unwrap().reshape((n * t, d)).unwrap();
        let y = b
            .ff2
            .forward(&b.ff1.forward(&y).unwrap().relu().unwrap())
            .unwrap();
        let y = b.dropout.forward_t(&y, rng).unwrap();
        (x + y.reshape((n, t, d)).unwrap()).unwrap()
    }

    #[test]
    fn two_tokens_compute_the_bits_of_the_old_block() {
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let (b, _) = block(16, 4, &mut rng);
        let x = random(&[7, 2, 16], &mut rng);
        assert_eq!(
            values(&b.forward(&x).unwrap()),
            values(&reference_two_token(&b, &x, None))
        );
        let new = b
            .forward_t(&x, None, Some(&mut ChaCha8Rng::seed_from_u64(9)))
            .unwrap();
        let old = reference_two_token(&b, &x, Some(&mut ChaCha8Rng::seed_from_u64(9)));
        assert_eq!(values(&new), values(&old));
    }

    #[test]
    fn token_loop_and_matmul_paths_agree() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let (b, _) = block(12, 3, &mut rng);
        for t in [1, 2, 3, 5, 9] {
            let x = random(&[4, t, 12], &mut rng);
            let mask = padding_mask(&[t, 1, t.div_ceil(2), t], t, &Device::Cpu).unwrap();
            let mut looped = b.clone();
            looped.attn.loop_max = usize::MAX;
            let mut batched = b.clone();
            batched.attn.loop_max = 0;
            for m in [None, Some(&mask)] {
                let a = values(&looped.forward_t::<ChaCha8Rng>(&x, m, None).unwrap());
                let c = values(&batched.forward_t::<ChaCha8Rng>(&x, m, None).unwrap());
                for (u, v) in a.iter().zip(&c) {
                    assert!((u - v).abs() < 1e-5, "t = {t}: {u} vs {v}");
                }
            }
        }
    }

    #[test]
    fn shapes_gradients_and_heads_check() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let (b, p) = block(8, 2, &mut rng);
        for t in [2, 6] {
            let x = random(&[3, t, 8], &mut rng);
            let mask = padding_mask(&[t, t - 1, 1], t, &Device::Cpu).unwrap();
            let y = b.forward_t(&x, Some(&mask), Some(&mut rng)).unwrap();
            assert_eq!(y.dims(), &[3, t, 8]);
            assert_all_grads(&p, &y);
        }
        let mut q = Params::new(&Device::Cpu);
        let e = TransformerBlock::new(q.root(), 8, 3, 16, 0.0, &mut rng)
            .unwrap_err()
            .to_string();
        assert!(e.contains("heads") && e.contains('3'), "{e}");
    }

    #[test]
    fn a_padding_mask_really_masks() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let (b, _) = block(8, 2, &mut rng);
        for t in [3, 7] {
            let lengths = [t, 2, 1];
            let mask = padding_mask(&lengths, t, &Device::Cpu).unwrap();
            let x = random(&[3, t, 8], &mut rng);
            // Other values in every padded slot.
            let keep = mask.unsqueeze(2).unwrap().broadcast_as((3, t, 8)).unwrap();
            let noise = (random(&[3, t, 8], &mut rng) * 100.0).unwrap();
            let x2 = (&x + (noise * (1.0 - &keep).unwrap()).unwrap()).unwrap();
            assert_ne!(values(&x), values(&x2));
            let y = b.forward_t::<ChaCha8Rng>(&x, Some(&mask), None).unwrap();
            let y2 = b.forward_t::<ChaCha8Rng>(&x2, Some(&mask), None).unwrap();
            for (i, &l) in lengths.iter().enumerate() {
                let real = |y: &Tensor| values(&y.get(i).unwrap().narrow(0, 0, l).unwrap());
                assert_eq!(real(&y), real(&y2), "t = {t}, row {i}");
            }
            // Without the mask the padded slots do reach the real tokens.
            let u = b.forward(&x).unwrap();
            let u2 = b.forward(&x2).unwrap();
            assert_ne!(
                values(&u.get(1).unwrap().narrow(0, 0, 2).unwrap()),
                values(&u2.get(1).unwrap().narrow(0, 0, 2).unwrap())
            );
        }
        assert!(padding_mask(&[4], 3, &Device::Cpu).is_err());
        let bad = padding_mask(&[1, 1], 3, &Device::Cpu).unwrap();
        assert!(
            b.forward_t::<ChaCha8Rng>(&random(&[3, 3, 8], &mut rng), Some(&bad), None)
                .is_err()
        );
    }

    #[test]
    fn decoder_block_attends_over_memory() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let mut p = Params::new(&Device::Cpu);
        let b = DecoderBlock::new(p.pp("dec"), 8, 6, 2, 16, 0.1, &mut rng).unwrap();
        let names: Vec<&str> = p.vars().keys().map(String::as_str).collect();
        assert!(
            names.contains(&"dec.cross_attn.kv.weight")
                && names.contains(&"dec.self_attn.qkv.weight")
        );
        assert!(p.get("dec.cross_attn.kv.weight").unwrap().dims() == [16, 6]);
        for (tq, tm) in [(1, 5), (2, 12)] {
            let x = random(&[3, tq, 8], &mut rng);
            let mem = random(&[3, tm, 6], &mut rng);
            let lengths = [tm, 2, 1];
            let mask = padding_mask(&lengths, tm, &Device::Cpu).unwrap();
            let y = b
                .forward_t(&x, None, &mem, Some(&mask), Some(&mut rng))
                .unwrap();
            assert_eq!(y.dims(), &[3, tq, 8]);
            assert_all_grads(&p, &y);
            // Padded memory does not matter; real memory does.
            let keep = mask.unsqueeze(2).unwrap().broadcast_as((3, tm, 6)).unwrap();
            let noise = (random(&[3, tm, 6], &mut rng) * 50.0).unwrap();
            let padded_changed = (&mem + (&noise * (1.0 - &keep).unwrap()).unwrap()).unwrap();
            let real_changed = (&mem + (&noise * &keep).unwrap()).unwrap();
            let base = values(&b.forward(&x, &mem, Some(&mask)).unwrap());
            assert_eq!(
                base,
                values(&b.forward(&x, &padded_changed, Some(&mask)).unwrap())
            );
            assert_ne!(
                base,
                values(&b.forward(&x, &real_changed, Some(&mask)).unwrap())
            );
        }
        let e = b
            .forward(
                &random(&[2, 1, 8], &mut rng),
                &random(&[3, 4, 6], &mut rng),
                None,
            )
            .unwrap_err()
            .to_string();
        assert!(e.contains("memory"), "{e}");
    }
}
