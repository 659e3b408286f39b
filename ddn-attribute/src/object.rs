//! Object encoders: what turns an object (its name now, an image crop later) into the
//! feature the attribute module takes.

use std::cell::RefCell;

use crate::cache::EmbeddingCache;
use crate::error::Result;
use crate::text::TextEncoder;

/// Objects to feature vectors in one space. The text encoder takes names; a visual encoder
/// (a later stage of DDN) takes image crops aligned to the same space, so nothing here
/// assumes the object is text.
pub trait ObjectEncoder {
    /// What is encoded: `str` for names, an image type for crops.
    type Object: ?Sized;

    /// The feature dimension.
    fn dim(&self) -> usize;

    /// Features of `objects`, one vector each, in order.
    fn encode_objects(&self, objects: &[&Self::Object]) -> Result<Vec<Vec<f32>>>;
}

impl<T: ObjectEncoder + ?Sized> ObjectEncoder for &T {
    type Object = T::Object;
    fn dim(&self) -> usize {
        (**self).dim()
    }
    fn encode_objects(&self, objects: &[&Self::Object]) -> Result<Vec<Vec<f32>>> {
        (**self).encode_objects(objects)
    }
}

impl<T: ObjectEncoder + ?Sized> ObjectEncoder for Box<T> {
    type Object = T::Object;
    fn dim(&self) -> usize {
        (**self).dim()
    }
    fn encode_objects(&self, objects: &[&Self::Object]) -> Result<Vec<Vec<f32>>> {
        (**self).encode_objects(objects)
    }
}

/// An object's name through a text encoder ("arm chair" for `ArmChair`; see
/// `ddn_dataset::ObjectType::phrase`).
#[derive(Debug)]
pub struct TextObjectEncoder<E> {
    text: E,
}

impl<E: TextEncoder> TextObjectEncoder<E> {
    /// Wraps `text`.
    pub fn new(text: E) -> Self {
        TextObjectEncoder { text }
    }
}

impl<E: TextEncoder> ObjectEncoder for TextObjectEncoder<E> {
    type Object = str;
    fn dim(&self) -> usize {
        self.text.dim()
    }
    fn encode_objects(&self, objects: &[&str]) -> Result<Vec<Vec<f32>>> {
        self.text.encode(objects)
    }
}

/// A text encoder behind an [`EmbeddingCache`]: texts already cached are not encoded again.
pub struct CachedTextEncoder<'a> {
    encoder: &'a dyn TextEncoder,
    cache: RefCell<EmbeddingCache>,
}

impl std::fmt::Debug for CachedTextEncoder<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CachedTextEncoder")
            .field("cached", &self.cache.borrow().len())
            .finish_non_exhaustive()
    }
}

impl<'a> CachedTextEncoder<'a> {
    /// `encoder` behind `cache`.
    pub fn new(encoder: &'a dyn TextEncoder, cache: EmbeddingCache) -> Self {
        CachedTextEncoder {
            encoder,
            cache: RefCell::new(cache),
        }
    }

    /// Encodes what is missing of `texts` with a progress callback (see
    /// [`EmbeddingCache::embed_with_progress`]).
    pub fn warm(&self, texts: &[&str], progress: &mut dyn FnMut(usize, usize)) -> Result<()> {
        self.cache
            .borrow_mut()
            .embed_with_progress(self.encoder, texts, progress)
            .map(|_| ())
    }

    /// Writes the cache if it changed.
    pub fn save(&self) -> Result<()> {
        self.cache.borrow_mut().save()
    }
}

impl TextEncoder for CachedTextEncoder<'_> {
    fn dim(&self) -> usize {
        self.encoder.dim()
    }
    fn encode(&self, texts: &[&str]) -> Result<Vec<Vec<f32>>> {
        self.cache.borrow_mut().embed(self.encoder, texts)
    }
}
