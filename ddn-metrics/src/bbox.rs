//! Axis-aligned boxes in image pixels and their IoU.

use serde::{Deserialize, Serialize};

/// An axis-aligned box in image pixels, half-open: it covers columns `x0..x1` and rows
/// `y0..y1`, so a one-pixel detection at (u, v) is `(u, v, u + 1, v + 1)` and the area is
/// `(x1 - x0) * (y1 - y0)`. AI2-THOR's `instance_detections2D` gives inclusive corners; use
/// [`BBox::from_inclusive`] for those.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct BBox {
    /// Left edge.
    pub x0: f32,
    /// Top edge.
    pub y0: f32,
    /// Right edge (exclusive).
    pub x1: f32,
    /// Bottom edge (exclusive).
    pub y1: f32,
}

impl BBox {
    /// A box from its edges. Edges given in the wrong order are swapped, so every box has
    /// `x0 <= x1` and `y0 <= y1`.
    pub fn new(x0: f32, y0: f32, x1: f32, y1: f32) -> Self {
        BBox {
            x0: x0.min(x1),
            y0: y0.min(y1),
            x1: x0.max(x1),
            y1: y0.max(y1),
        }
    }

    /// A box from inclusive pixel corners (the first and last covered column and row), as a
    /// segmentation mask's extent or AI2-THOR's detections give them.
    pub fn from_inclusive(min_x: u32, min_y: u32, max_x: u32, max_y: u32) -> Self {
        BBox::new(
            min_x as f32,
            min_y as f32,
            max_x as f32 + 1.0,
            max_y as f32 + 1.0,
        )
    }

    /// Width in pixels.
    pub fn width(&self) -> f32 {
        (self.x1 - self.x0).max(0.0)
    }

    /// Height in pixels.
    pub fn height(&self) -> f32 {
        (self.y1 - self.y0).max(0.0)
    }

    /// Area in square pixels.
    pub fn area(&self) -> f32 {
        self.width() * self.height()
    }

    /// The overlap of two boxes, if it has positive area.
    pub fn intersection(&self, other: &BBox) -> Option<BBox> {
        let b = BBox {
            x0: self.x0.max(other.x0),
            y0: self.y0.max(other.y0),
            x1: self.x1.min(other.x1),
            y1: self.y1.min(other.y1),
        };
        (b.x1 > b.x0 && b.y1 > b.y0).then_some(b)
    }

    /// Intersection over union, in `[0, 1]`; 0 when the union has no area (degenerate boxes
    /// never match anything, themselves included).
    ///
    /// ```
    /// use ddn_metrics::BBox;
    /// let a = BBox::new(0.0, 0.0, 10.0, 10.0);
    /// let b = BBox::new(5.0, 0.0, 15.0, 10.0);
    /// assert!((a.iou(&b) - 50.0 / 150.0).abs() < 1e-6);
    /// assert_eq!(a.iou(&a), 1.0);
    /// ```
    pub fn iou(&self, other: &BBox) -> f32 {
        let inter = self.intersection(other).map_or(0.0, |b| b.area());
        let union = self.area() + other.area() - inter;
        if union > 0.0 && union.is_finite() {
            (inter / union).clamp(0.0, 1.0)
        } else {
            0.0
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inclusive_corners() {
        let b = BBox::from_inclusive(3, 4, 3, 4);
        assert_eq!(b.area(), 1.0);
        assert_eq!(BBox::from_inclusive(0, 0, 9, 4).area(), 50.0);
    }

    #[test]
    fn disjoint_and_touching_boxes() {
        let a = BBox::new(0.0, 0.0, 2.0, 2.0);
        assert_eq!(a.iou(&BBox::new(2.0, 0.0, 4.0, 2.0)), 0.0);
        assert_eq!(a.iou(&BBox::new(5.0, 5.0, 6.0, 6.0)), 0.0);
        let empty = BBox::new(1.0, 1.0, 1.0, 5.0);
        assert_eq!(empty.iou(&empty), 0.0);
        assert_eq!(BBox::new(2.0, 2.0, 0.0, 0.0), a);
    }
}
