//! Labelled frames for training and measuring perception: first-person views at random
//! reachable poses (every heading and horizon) in a set of houses, each with the boxes of
//! the objects in view, from the simulator's instance ids (ground truth, never an agent's
//! input). This is where the simulator and ddn-grounding's plain images meet.

use ddn_dataset::ObjectType;
use ddn_dataset::hash::splitmix;
use ddn_grounding::{DepthGrid, RgbImage};
use ddn_metrics::BBox;
use ddn_sim_bridge::action::{HORIZON_MAX_DEG, HORIZON_MIN_DEG, LOOK_DEG, YAWS};
use ddn_sim_bridge::{
    CameraConfig, EpisodeStart, Frame, HouseRef, HouseSplit, Pose, SimConfig, Simulator,
};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::episodes::HouseSet;
use crate::error::{PolicyError, Result};

/// The simulator's frame as a plain RGB image.
pub fn rgb_image(frame: &Frame) -> Result<RgbImage> {
    RgbImage::new(frame.width, frame.height, frame.rgb.clone())
        .map_err(|e| PolicyError::Episodes(format!("frame to image: {e}")))
}

/// One object in a labelled frame.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LabelledBox {
    /// Its box in the frame.
    pub bbox: BBox,
    /// Its type.
    pub object_type: ObjectType,
    /// Its pixels in the frame.
    pub pixels: u32,
    /// Its id in the house.
    pub object_id: String,
}

/// A frame with its ground truth.
#[derive(Clone, Debug, PartialEq)]
pub struct LabelledFrame {
    /// The house.
    pub house: HouseRef,
    /// Where the camera stood.
    pub pose: Pose,
    /// The picture.
    pub image: RgbImage,
    /// The objects with at least [`FrameConfig::min_pixels`] pixels, in object order.
    pub objects: Vec<LabelledBox>,
    /// The renderer's depth as mean log-depth on a [`FrameConfig::depth_cells`]² grid (the
    /// front end's depth target).
    pub depth: DepthGrid,
}

/// Cells a side of a labelled frame's depth grid by default: a multiple of the front end's
/// stride-8 grid at its 128-pixel input (16) and of the 4 × 4 pooling.
pub const DEPTH_GRID: usize = 32;

/// A frame's depth as a [`DEPTH_GRID`]² grid.
pub fn depth_grid(frame: &Frame) -> Result<DepthGrid> {
    depth_grid_of(frame, DEPTH_GRID)
}

/// A frame's depth as a `cells`² grid (at most the frame's smaller side).
pub fn depth_grid_of(frame: &Frame, cells: usize) -> Result<DepthGrid> {
    DepthGrid::from_depth(
        &frame.depth,
        frame.width as usize,
        frame.height as usize,
        cells.min(frame.width.min(frame.height) as usize),
    )
    .map_err(|e| PolicyError::Episodes(format!("frame depth: {e}")))
}

/// The depth grid for a front end whose stride-8 grid has `coarse` cells a side: the
/// smallest multiple of it of at least [`DEPTH_GRID`] cells (32 for the default 16).
pub fn depth_cells_for(coarse: usize) -> usize {
    let c = coarse.max(1);
    DEPTH_GRID.div_ceil(c) * c
}

fn is_default_depth_grid(cells: &usize) -> bool {
    *cells == DEPTH_GRID
}

fn default_depth_grid() -> usize {
    DEPTH_GRID
}

/// How frames are sampled.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct FrameConfig {
    /// The camera.
    pub camera: CameraConfig,
    /// Objects with fewer pixels are not labelled (too small to box reliably).
    pub min_pixels: u32,
    /// The house split (training houses for training, validation houses for choices, test
    /// houses for reported figures).
    pub split: HouseSplit,
    /// Houses of the split to draw from (its first seeds).
    pub houses: u64,
    /// Seed of the draw.
    pub seed: u64,
    /// Cells a side of each frame's depth grid ([`DEPTH_GRID`] unless a front end with
    /// another input needs a multiple of its own grid, [`depth_cells_for`]). Left out of
    /// the written config at the default, so older run identities still match.
    #[serde(
        default = "default_depth_grid",
        skip_serializing_if = "is_default_depth_grid"
    )]
    pub depth_cells: usize,
}

impl FrameConfig {
    /// 300 × 300 frames, objects of at least 50 pixels, 100 training houses, seed 0.
    pub fn new(split: HouseSplit) -> FrameConfig {
        FrameConfig {
            camera: CameraConfig::default(),
            min_pixels: 50,
            split,
            houses: 100,
            seed: 0,
            depth_cells: DEPTH_GRID,
        }
    }
}

/// Samples `n` labelled frames: frame `i` draws, from its own seeded stream, a house of
/// the split, a free lattice node, one of the 12 headings and one of the horizons, so the
/// frames do not depend on thread scheduling. `houses` must hold the split's first
/// `cfg.houses` seeds.
pub fn sample_frames(houses: &HouseSet, cfg: &FrameConfig, n: usize) -> Result<Vec<LabelledFrame>> {
    if cfg.houses == 0 {
        return Err(PolicyError::Episodes(
            "frame sampling needs at least one house".into(),
        ));
    }
    let sim_cfg = SimConfig {
        camera: cfg.camera,
        render: false,
    };
    let horizons: Vec<i8> = (HORIZON_MIN_DEG..=HORIZON_MAX_DEG)
        .step_by(LOOK_DEG as usize)
        .map(|h| h as i8)
        .collect();
    (0..n)
        .into_par_iter()
        .map(|i| {
            let mut rng = ChaCha8Rng::seed_from_u64(splitmix(cfg.seed, i as u64));
            let house = HouseRef::Seed(cfg.split.seed(rng.random_range(0..cfg.houses)));
            let prepared = houses.require(&house)?;
            let (w, h, ox, oz) = prepared.nav.extent();
            // Rejection sampling of a free node: the lattice of a valid house has one.
            let (ix, iz) = loop {
                let (ix, iz) = (
                    ox + rng.random_range(0..w as i32),
                    oz + rng.random_range(0..h as i32),
                );
                if prepared.nav.is_free(ix, iz) {
                    break (ix, iz);
                }
            };
            let pose = Pose {
                ix,
                iz,
                yaw: rng.random_range(0..YAWS) as u8,
                horizon: horizons[rng.random_range(0..horizons.len())],
            };
            let mut sim = houses.simulator(&house, sim_cfg)?;
            sim.reset(&EpisodeStart { pose, max_steps: 1 })?;
            let frame = sim.current_frame()?;
            let objects = frame
                .detections()
                .into_iter()
                .filter(|d| d.pixels >= cfg.min_pixels)
                .map(|d| {
                    let o = &sim.house().objects[d.object];
                    LabelledBox {
                        bbox: d.bbox,
                        object_type: o.object_type,
                        pixels: d.pixels,
                        object_id: o.id.clone(),
                    }
                })
                .collect();
            Ok(LabelledFrame {
                house,
                pose,
                image: rgb_image(&frame)?,
                objects,
                depth: depth_grid_of(&frame, cfg.depth_cells)?,
            })
        })
        .collect()
}
