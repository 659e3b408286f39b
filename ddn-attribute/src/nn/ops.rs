//! Small tensor helpers.

use candle_core::{D, DType, Device, Tensor};

use crate::error::{AttributeError, Result};

/// Rows scaled to unit L2 norm (over the last axis; norms below 1e-12 count as 1e-12).
pub fn l2_normalize(x: &Tensor) -> Result<Tensor> {
    let norm = x
        .sqr()?
        .sum_keepdim(D::Minus1)?
        .sqrt()?
        .clamp(1e-12, f64::MAX)?;
    Ok(x.broadcast_div(&norm)?)
}

/// A (rows, dim) f32 tensor on `device` from row vectors of one length.
pub fn rows_tensor(rows: &[Vec<f32>], dim: usize, device: &Device) -> Result<Tensor> {
    let mut flat = Vec::with_capacity(rows.len() * dim);
    for (i, r) in rows.iter().enumerate() {
        if r.len() != dim {
            return Err(AttributeError::Mismatch(format!(
                "row {i} has {} values, want {dim}",
                r.len()
            )));
        }
        flat.extend_from_slice(r);
    }
    Ok(Tensor::from_vec(flat, (rows.len(), dim), device)?.to_dtype(DType::F32)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_and_norms() {
        let t = rows_tensor(&[vec![3.0, 4.0], vec![0.0, 0.0]], 2, &Device::Cpu).unwrap();
        assert_eq!(
            l2_normalize(&t).unwrap().to_vec2::<f32>().unwrap(),
            [[0.6, 0.8], [0.0, 0.0]]
        );
        let e = rows_tensor(&[vec![1.0], vec![1.0, 2.0]], 1, &Device::Cpu)
            .unwrap_err()
            .to_string();
        assert!(e.contains("row 1 has 2 values, want 1"), "{e}");
    }
}
