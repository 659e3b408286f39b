//! A CPU rasteriser: RGB, depth and instance ids per pixel, from the agent's camera.
//!
//! The scene is triangles: floors and ceilings (room polygons), walls as zero-thickness
//! two-sided quads cut around their openings, and every object as the coloured boxes of its
//! [`crate::shapes`]. Each frame transforms the triangles of the objects whose bounding sphere
//! meets the view frustum, clips them at the near plane and rasterises them with a depth
//! buffer (1/z interpolated in screen space, which is exact for perspective). Shading is flat:
//! a fixed light direction, so faces of one box differ in brightness.
//!
//! Camera (AI2-THOR's, as DDN sets it): eye 1.576 m above the floor, vertical field of view
//! 90°, square pixels, positive horizon looks down. Depth is the distance along the camera's
//! forward axis, in metres, as AI2-THOR's depth frames give it.
//!
//! The parts: `camera` ([`CameraConfig`]), `mesh` (the [`Scene`]: a house's triangles and
//! boxes, grouped per instance for culling) and `raster` (the [`Renderer`]: culling, near
//! clipping, rasterising). The frames it fills, [`Frame`] and [`Detection`], live in
//! [`crate::frame`] beside the rest of the simulator's vocabulary and are re-exported here.

mod camera;
mod mesh;
mod raster;

pub use camera::CameraConfig;
pub use mesh::{Instance, Scene};
pub use raster::{IdWindow, Renderer};

pub use crate::frame::{Detection, Frame};
