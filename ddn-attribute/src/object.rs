//! Object encoders: what turns an object (its name now, an image crop later) into the
//! feature the attribute module takes.

use std::sync::{PoisonError, RwLock};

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
///
/// `Send + Sync`, so agents on several threads can share one: lookups of cached texts take
/// a read lock and run side by side; encoding what is missing takes the write lock (the
/// encoder itself already uses every core).
pub struct CachedTextEncoder<'a> {
    encoder: &'a (dyn TextEncoder + Sync),
    cache: RwLock<EmbeddingCache>,
}

impl std::fmt::Debug for CachedTextEncoder<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CachedTextEncoder")
            .field("cached", &self.read().len())
            .finish_non_exhaustive()
    }
}

impl<'a> CachedTextEncoder<'a> {
    /// `encoder` behind `cache`.
    pub fn new(encoder: &'a (dyn TextEncoder + Sync), cache: EmbeddingCache) -> Self {
        CachedTextEncoder {
            encoder,
            cache: RwLock::new(cache),
        }
    }

    // A panic while holding the lock leaves the cache consistent (each text's row and index
    // entry are added together), so a poisoned lock is used as is.
    fn read(&self) -> std::sync::RwLockReadGuard<'_, EmbeddingCache> {
        self.cache.read().unwrap_or_else(PoisonError::into_inner)
    }

    fn write(&self) -> std::sync::RwLockWriteGuard<'_, EmbeddingCache> {
        self.cache.write().unwrap_or_else(PoisonError::into_inner)
    }

    /// Encodes what is missing of `texts` with a progress callback (see
    /// [`EmbeddingCache::embed_with_progress`]).
    pub fn warm(&self, texts: &[&str], progress: &mut dyn FnMut(usize, usize)) -> Result<()> {
        self.write()
            .embed_with_progress(self.encoder, texts, progress)
            .map(|_| ())
    }

    /// Writes the cache if it changed.
    pub fn save(&self) -> Result<()> {
        self.write().save()
    }
}

impl TextEncoder for CachedTextEncoder<'_> {
    fn dim(&self) -> usize {
        self.encoder.dim()
    }
    fn encode(&self, texts: &[&str]) -> Result<Vec<Vec<f32>>> {
        {
            let cache = self.read();
            // A cache of another dimension falls through to `embed`, which says so.
            if cache.dim() == self.encoder.dim()
                && let Some(hit) = cache.lookup(texts)
            {
                return Ok(hit);
            }
        }
        self.write().embed(self.encoder, texts)
    }
}
