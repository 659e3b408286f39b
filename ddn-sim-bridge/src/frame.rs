//! What a rendered view holds: [`Frame`] (RGB, depth, instance ids) and the per-object
//! [`Detection`]s read from it. They are the simulator's vocabulary, beside
//! [`crate::Observation`]; [`crate::render`] fills them.

use ddn_metrics::BBox;

use crate::render::CameraConfig;

/// One rendered view.
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// RGB, row-major, 3 bytes per pixel.
    pub rgb: Vec<u8>,
    /// Depth along the view axis in metres (infinite where nothing was drawn).
    pub depth: Vec<f32>,
    /// Instance id per pixel (0: none); see [`Scene::instance`](crate::render::Scene::instance).
    pub ids: Vec<u16>,
    /// Ids `1..=objects` are objects.
    pub objects: u16,
}

/// An object's presence in a frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Detection {
    /// Index into `house.objects`.
    pub object: usize,
    /// Pixels it covers.
    pub pixels: u32,
    /// Its box (half-open pixel extents), AI2-THOR's `instance_detections2D`.
    pub bbox: BBox,
}

impl Frame {
    /// An empty frame of the camera's size.
    pub fn new(cam: &CameraConfig) -> Frame {
        let n = (cam.width * cam.height) as usize;
        Frame {
            width: cam.width,
            height: cam.height,
            rgb: vec![0; 3 * n],
            depth: vec![f32::INFINITY; n],
            ids: vec![0; n],
            objects: 0,
        }
    }

    /// Every object with at least one pixel, with its pixel count and box, in object order.
    pub fn detections(&self) -> Vec<Detection> {
        let n = self.objects as usize;
        let mut acc = vec![PixelBox::default(); n + 1];
        let w = self.width as usize;
        for (row, line) in self.ids.chunks_exact(w).enumerate() {
            for (col, &id) in line.iter().enumerate() {
                let id = id as usize;
                if id == 0 || id > n {
                    continue;
                }
                acc[id].add(col as u32, row as u32);
            }
        }
        acc.iter()
            .enumerate()
            .skip(1)
            .filter_map(|(id, a)| a.detection(id - 1))
            .collect()
    }
}

/// The pixel count and inclusive extents of one id's pixels, gathered pixel by pixel.
#[derive(Clone, Copy, Debug)]
pub(crate) struct PixelBox {
    pixels: u32,
    lo: [u32; 2],
    hi: [u32; 2],
}

impl Default for PixelBox {
    fn default() -> Self {
        PixelBox {
            pixels: 0,
            lo: [u32::MAX; 2],
            hi: [0; 2],
        }
    }
}

impl PixelBox {
    /// Counts the pixel at column `x`, row `y`.
    #[inline]
    pub(crate) fn add(&mut self, x: u32, y: u32) {
        self.pixels += 1;
        self.lo = [self.lo[0].min(x), self.lo[1].min(y)];
        self.hi = [self.hi[0].max(x), self.hi[1].max(y)];
    }

    /// The detection of `object` (its box half-open), or `None` without pixels.
    pub(crate) fn detection(&self, object: usize) -> Option<Detection> {
        (self.pixels > 0).then(|| Detection {
            object,
            pixels: self.pixels,
            bbox: BBox::from_inclusive(self.lo[0], self.lo[1], self.hi[0], self.hi[1]),
        })
    }
}
