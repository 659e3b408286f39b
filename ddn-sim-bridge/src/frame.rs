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
        // (pixels, min x, min y, max x, max y)
        let mut acc = vec![(0u32, u32::MAX, u32::MAX, 0u32, 0u32); n + 1];
        let w = self.width as usize;
        for (row, line) in self.ids.chunks_exact(w).enumerate() {
            for (col, &id) in line.iter().enumerate() {
                let id = id as usize;
                if id == 0 || id > n {
                    continue;
                }
                let a = &mut acc[id];
                a.0 += 1;
                a.1 = a.1.min(col as u32);
                a.2 = a.2.min(row as u32);
                a.3 = a.3.max(col as u32);
                a.4 = a.4.max(row as u32);
            }
        }
        acc.iter()
            .enumerate()
            .skip(1)
            .filter(|(_, a)| a.0 > 0)
            .map(|(id, a)| Detection {
                object: id - 1,
                pixels: a.0,
                bbox: BBox::from_inclusive(a.1, a.2, a.3, a.4),
            })
            .collect()
    }
}
