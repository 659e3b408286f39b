//! The perception interface: an RGB frame in, up to k object proposals out, each with an
//! embedding in the text encoder's space, plus a global feature of the frame.

use ddn_metrics::BBox;

use crate::image::RgbImage;

/// The paper's number of proposals a frame (DETR's top 16).
pub const DEFAULT_K: usize = 16;

/// One object proposal.
#[derive(Clone, Debug, PartialEq)]
pub struct Proposal {
    /// Its box in the frame's pixels.
    pub bbox: BBox,
    /// How sure the front end is that the box holds an object, in [0, 1].
    pub objectness: f32,
    /// An embedding in the text encoder's space (dimension [`Perception::dim`]), so it can
    /// stand where the attribute module expects an object name's feature.
    pub embedding: Vec<f32>,
    /// The front end's predicted log-depth (natural log of metres) of what the box holds:
    /// the median of its depth head's cells under the box's central half
    /// ([`crate::depth::box_log_depth`]). `None` from a front end without a depth head.
    pub log_depth: Option<f32>,
}

/// What perception makes of one frame.
#[derive(Clone, Debug, PartialEq)]
pub struct Percept {
    /// At most [`Perception::k`] proposals, best first.
    pub proposals: Vec<Proposal>,
    /// A feature of the whole frame (dimension [`Perception::global_dim`]).
    pub global: Vec<f32>,
}

/// A perception front end: frames to proposals and a global feature.
pub trait Perception {
    /// How it fails.
    type Error: std::error::Error + Send + Sync + 'static;

    /// The most proposals a frame.
    fn k(&self) -> usize;

    /// The dimension of proposal embeddings (the text encoder's).
    fn dim(&self) -> usize;

    /// The dimension of the global feature.
    fn global_dim(&self) -> usize;

    /// Perceives one frame.
    fn perceive(&self, image: &RgbImage) -> Result<Percept, Self::Error>;

    /// Perceives frames in a batch (by default one by one; learned front ends batch).
    fn perceive_batch(&self, images: &[RgbImage]) -> Result<Vec<Percept>, Self::Error> {
        images.iter().map(|i| self.perceive(i)).collect()
    }
}

impl<P: Perception + ?Sized> Perception for &P {
    type Error = P::Error;
    fn k(&self) -> usize {
        (**self).k()
    }
    fn dim(&self) -> usize {
        (**self).dim()
    }
    fn global_dim(&self) -> usize {
        (**self).global_dim()
    }
    fn perceive(&self, image: &RgbImage) -> Result<Percept, Self::Error> {
        (**self).perceive(image)
    }
    fn perceive_batch(&self, images: &[RgbImage]) -> Result<Vec<Percept>, Self::Error> {
        (**self).perceive_batch(images)
    }
}
