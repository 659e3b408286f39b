//! A plain RGB image: what perception reads, from any source (the embedded simulator's
//! frames, AI2-THOR's, photos).

use crate::error::{GroundingError, Result};

/// An RGB image, row-major, three bytes a pixel.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RgbImage {
    width: u32,
    height: u32,
    data: Vec<u8>,
}

impl RgbImage {
    /// An image of `width` × `height` pixels from `data` (`3 · width · height` bytes). An
    /// empty image, or a buffer of another length, is an error naming both sizes.
    pub fn new(width: u32, height: u32, data: Vec<u8>) -> Result<RgbImage> {
        if width == 0 || height == 0 {
            return Err(GroundingError::Image(format!(
                "{width}x{height} has no pixels; an image needs a positive width and height"
            )));
        }
        let want = 3 * width as usize * height as usize;
        if data.len() != want {
            return Err(GroundingError::Image(format!(
                "{width}x{height} RGB needs {want} bytes, the buffer has {}",
                data.len()
            )));
        }
        Ok(RgbImage {
            width,
            height,
            data,
        })
    }

    /// Width in pixels.
    pub fn width(&self) -> u32 {
        self.width
    }

    /// Height in pixels.
    pub fn height(&self) -> u32 {
        self.height
    }

    /// The bytes, row-major RGB.
    pub fn as_bytes(&self) -> &[u8] {
        &self.data
    }

    /// The pixel at column `x`, row `y`.
    pub fn pixel(&self, x: u32, y: u32) -> Option<[u8; 3]> {
        if x >= self.width || y >= self.height {
            return None;
        }
        let i = 3 * (y as usize * self.width as usize + x as usize);
        Some([self.data[i], self.data[i + 1], self.data[i + 2]])
    }

    /// The left–right mirror image.
    pub fn mirrored(&self) -> RgbImage {
        let w = self.width as usize;
        let mut data = Vec::with_capacity(self.data.len());
        for row in self.data.chunks_exact(3 * w.max(1)) {
            for px in row.chunks_exact(3).rev() {
                data.extend_from_slice(px);
            }
        }
        RgbImage {
            width: self.width,
            height: self.height,
            data,
        }
    }

    /// The image shrunk by an integer `factor` (each output pixel the mean of a
    /// `factor` × `factor` block; the right and bottom remainders are dropped): the cheap
    /// downscale perception uses before its network.
    pub fn downscale(&self, factor: u32) -> Result<RgbImage> {
        if factor == 0 || factor > self.width || factor > self.height {
            return Err(GroundingError::InvalidConfig {
                field: "downscale factor",
                value: factor.to_string(),
                expected: "a whole number from 1 to the image's smaller side",
            });
        }
        let (w, h) = (self.width / factor, self.height / factor);
        let f = factor as usize;
        let mut out = Vec::with_capacity(3 * w as usize * h as usize);
        for y in 0..h as usize {
            for x in 0..w as usize {
                let mut acc = [0u32; 3];
                for dy in 0..f {
                    let row = (y * f + dy) * self.width as usize;
                    for dx in 0..f {
                        let i = 3 * (row + x * f + dx);
                        for (c, a) in acc.iter_mut().enumerate() {
                            *a += u32::from(self.data[i + c]);
                        }
                    }
                }
                let n = (f * f) as u32;
                out.extend(acc.map(|a| ((a + n / 2) / n) as u8));
            }
        }
        RgbImage::new(w, h, out)
    }

    /// The image resampled to `width` × `height` by area averaging: each output pixel is
    /// the mean of the input pixels its footprint covers (weighted by the overlap), so
    /// small objects fade rather than vanish when the image shrinks.
    pub fn resize(&self, width: u32, height: u32) -> Result<RgbImage> {
        if width == 0 || height == 0 {
            return Err(GroundingError::InvalidConfig {
                field: "resize",
                value: format!("{width}x{height}"),
                expected: "a positive width and height",
            });
        }
        let (cols, rows) = self.area_spans(width, height);
        // Every column span padded to the longest with weights of 0 (a term of +0 leaves a
        // sum of non-negative terms as it was, bit for bit), so that the pixels of an
        // output row run in lockstep over slices of one length.
        let span = cols.iter().map(|(_, w)| w.len()).max().unwrap_or(1);
        let starts: Vec<usize> = cols.iter().map(|(c0, _)| *c0).collect();
        // Every input pixel as four lanes of f32 (the fourth 0), converted once, each row
        // followed by pixels of 0 that padded weights may reach.
        let (w_in, stride) = (self.width as usize, self.width as usize + span.max(4));
        let mut quads = vec![[0f32; 4]; stride * self.height as usize];
        for (qrow, prow) in quads
            .chunks_exact_mut(stride)
            .zip(self.data.chunks_exact(3 * w_in))
        {
            for (q, p) in qrow.iter_mut().zip(prow.chunks_exact(3)) {
                *q = [f32::from(p[0]), f32::from(p[1]), f32::from(p[2]), 0.0];
            }
        }
        // Spans of up to four (every downscale by less than 3) as arrays of four, whose
        // loop the compiler unrolls; longer ones as slices.
        let short: Vec<[f32; 4]> = if span <= 4 {
            cols.iter()
                .map(|(_, cw)| {
                    let mut w = [0f32; 4];
                    for (w, v) in w.iter_mut().zip(padded(cw, 4)) {
                        *w = v;
                    }
                    w
                })
                .collect()
        } else {
            Vec::new()
        };
        let long: Vec<f32> = if span > 4 {
            cols.iter().flat_map(|(_, cw)| padded(cw, span)).collect()
        } else {
            Vec::new()
        };
        let mut out = Vec::with_capacity(3 * width as usize * height as usize);
        let mut acc = vec![[0f32; 4]; width as usize];
        for (r0, rw) in &rows {
            // Each pixel's sum in the order its weights are listed: rows, then columns,
            // each term (row weight × column weight) × value, the three channels side by
            // side in one vector. A footprint row runs across the whole output row before
            // the next, so the pixels' sums (each its own chain of additions) overlap
            // instead of waiting on one another.
            acc.fill([0.0; 4]);
            for (dr, &wr) in rw.iter().enumerate() {
                let row = &quads[(r0 + dr) * stride..(r0 + dr + 1) * stride];
                if span <= 4 {
                    accumulate_row(&mut acc, row, &starts, &short, wr);
                } else {
                    accumulate_row(&mut acc, row, &starts, long.chunks_exact(span), wr);
                }
            }
            for a in &acc {
                out.extend([round_to_u8(a[0]), round_to_u8(a[1]), round_to_u8(a[2])]);
            }
        }
        RgbImage::new(width, height, out)
    }

    /// The area-averaging weights of a resize to `width` × `height`: the columns' spans,
    /// then the rows' ([`area_spans`]).
    fn area_spans(&self, width: u32, height: u32) -> (Spans, Spans) {
        let (sw, sh) = (
            self.width as f32 / width as f32,
            self.height as f32 / height as f32,
        );
        (
            area_spans(width, sw, self.width),
            area_spans(height, sh, self.height),
        )
    }
}

/// Per output pixel of one axis: the first input pixel it reads and the weights of the
/// input pixels from there on.
type Spans = Vec<(usize, Vec<f32>)>;

/// The area-averaging weights of a resize along one axis: per output pixel, the first
/// input pixel its footprint (`scale` input pixels wide) covers and the normalised
/// overlap of each input pixel from there on.
fn area_spans(n_out: u32, scale: f32, n_in: u32) -> Spans {
    (0..n_out)
        .map(|o| {
            let (a, b) = (o as f32 * scale, (o as f32 + 1.0) * scale);
            let first = a.floor() as usize;
            let last = (b.ceil() as usize).min(n_in as usize).max(first + 1);
            let w: Vec<f32> = (first..last)
                .map(|i| ((i + 1) as f32).min(b) - (i as f32).max(a))
                .map(|w| w.max(0.0))
                .collect();
            let total: f32 = w.iter().sum::<f32>().max(f32::MIN_POSITIVE);
            (first, w.into_iter().map(|x| x / total).collect())
        })
        .collect()
}

/// The weights `w` followed by zeros, `n` in all.
fn padded(w: &[f32], n: usize) -> impl Iterator<Item = f32> + '_ {
    (0..n).map(move |i| w.get(i).copied().unwrap_or(0.0))
}

/// Adds one footprint row of weight `wr` to every output pixel of a row: pixel `j` reads
/// `row[starts[j]..]` under the column weights `wts[j]`, in order.
fn accumulate_row<W: AsRef<[f32]>>(
    acc: &mut [[f32; 4]],
    row: &[[f32; 4]],
    starts: &[usize],
    wts: impl IntoIterator<Item = W>,
    wr: f32,
) {
    for ((a, &c0), w) in acc.iter_mut().zip(starts).zip(wts) {
        let w = w.as_ref();
        let mut sum = *a;
        for (q, &wc) in row[c0..c0 + w.len()].iter().zip(w) {
            let wrc = wr * wc;
            for (s, &v) in sum.iter_mut().zip(q) {
                *s += wrc * v;
            }
        }
        *a = sum;
    }
}

/// `v.round().clamp(0.0, 255.0) as u8`, exactly, without the call to the C library's
/// `roundf` that `f32::round` compiles to (a sixth of a resize's time): the truncation,
/// plus one where the fraction is at least a half (halves away from zero, as `round`).
/// Negative values and NaN give 0, as there.
fn round_to_u8(v: f32) -> u8 {
    let t = v as u32; // truncates; saturates below 0 and above u32::MAX, NaN to 0
    let up = v - t as f32 >= 0.5;
    (t + u32::from(up)).min(255) as u8
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    /// The resize's sums as first written (the weights are the resize's own): the reference
    /// the faster loop must match byte for byte.
    fn resize_reference(img: &RgbImage, width: u32, height: u32) -> Vec<u8> {
        let (cols, rows) = img.area_spans(width, height);
        let mut out = Vec::new();
        for (r0, rw) in &rows {
            for (c0, cw) in &cols {
                let mut acc = [0f32; 3];
                for (dr, wr) in rw.iter().enumerate() {
                    let row = (r0 + dr) * img.width as usize;
                    for (dc, wc) in cw.iter().enumerate() {
                        let i = 3 * (row + c0 + dc);
                        for (c, a) in acc.iter_mut().enumerate() {
                            *a += wr * wc * f32::from(img.data[i + c]);
                        }
                    }
                }
                out.extend(acc.map(|a| a.round().clamp(0.0, 255.0) as u8));
            }
        }
        out
    }

    #[test]
    fn resize_keeps_its_bytes() {
        let mut state = 12345u32;
        let mut byte = || {
            state = state.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            (state >> 24) as u8
        };
        for (w, h, ow, oh) in [
            (300, 300, 128, 128),
            (300, 225, 128, 96),
            (7, 5, 3, 4),
            (5, 9, 11, 2),
        ] {
            let img = RgbImage::new(w, h, (0..3 * w * h).map(|_| byte()).collect()).unwrap();
            let got = img.resize(ow, oh).unwrap();
            assert!(
                got.as_bytes() == resize_reference(&img, ow, oh),
                "{w}x{h} to {ow}x{oh}"
            );
        }
        // Flat images of every value, and the rounding's edge cases.
        for v in [0u8, 1, 127, 128, 254, 255] {
            let img = RgbImage::new(300, 300, vec![v; 3 * 300 * 300]).unwrap();
            assert!(img.resize(128, 128).unwrap().as_bytes() == resize_reference(&img, 128, 128));
        }
        for v in [
            -3.0f32,
            -0.5,
            0.0,
            0.49999997,
            0.5,
            1.5,
            2.5,
            254.5,
            255.4,
            300.0,
            f32::NAN,
        ] {
            assert_eq!(round_to_u8(v), v.round().clamp(0.0, 255.0) as u8, "{v}");
        }
    }

    #[test]
    fn sizes_are_checked() {
        assert!(RgbImage::new(0, 3, vec![]).is_err());
        let e = RgbImage::new(2, 2, vec![0; 11]).unwrap_err().to_string();
        assert!(e.contains("needs 12 bytes") && e.contains("has 11"), "{e}");
        let img = RgbImage::new(2, 1, vec![1, 2, 3, 4, 5, 6]).unwrap();
        assert_eq!(img.pixel(1, 0), Some([4, 5, 6]));
        assert_eq!(img.pixel(2, 0), None);
    }

    #[test]
    fn mirroring_reverses_each_row() {
        let img = RgbImage::new(2, 2, (0..12).collect()).unwrap();
        let m = img.mirrored();
        assert_eq!(m.as_bytes(), &[3, 4, 5, 0, 1, 2, 9, 10, 11, 6, 7, 8]);
        assert_eq!(m.mirrored(), img);
    }

    #[test]
    fn downscale_averages_blocks() {
        // 4x2 image: left block all 10, right block 0 and 255.
        let mut d = Vec::new();
        for y in 0..2 {
            for x in 0..4 {
                let v = if x < 2 {
                    10
                } else if (x + y) % 2 == 0 {
                    0
                } else {
                    255
                };
                d.extend([v, v, v]);
            }
        }
        let img = RgbImage::new(4, 2, d).unwrap();
        let s = img.downscale(2).unwrap();
        assert_eq!((s.width(), s.height()), (2, 1));
        assert_eq!(s.pixel(0, 0), Some([10; 3]));
        assert_eq!(s.pixel(1, 0), Some([128; 3]));
        assert!(img.downscale(0).is_err() && img.downscale(3).is_err());
    }

    #[test]
    fn resize_averages_areas() {
        let img = RgbImage::new(4, 2, (0..24).map(|i| (i * 10) as u8).collect()).unwrap();
        // Halving by area equals the 2×2 block mean.
        assert_eq!(img.resize(2, 1).unwrap(), img.downscale(2).unwrap());
        // Same size: unchanged.
        assert_eq!(img.resize(4, 2).unwrap(), img);
        // 300 → 128 keeps a flat colour flat.
        let flat = RgbImage::new(300, 300, vec![77; 270_000]).unwrap();
        let s = flat.resize(128, 128).unwrap();
        assert!(s.as_bytes().iter().all(|&b| b == 77));
        assert!(img.resize(0, 1).is_err());
    }
}
