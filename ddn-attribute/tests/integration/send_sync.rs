//! Shared across threads: agents running in parallel hold one encoder, one cache and one
//! module between them. These calls fail to compile if a type loses `Send` or `Sync`.

use ddn_attribute::contrastive::{Batch, NameTable, PairSet};
use ddn_attribute::nn::{
    AdamW, CrossAttention, DecoderBlock, Dropout, LayerNorm, Linear, Lstm, LstmState, Mlp, Params,
    SelfAttention, TransformerBlock, checkpoint::Checkpoint,
};
use ddn_attribute::{
    AttributeConfig, AttributeData, AttributeModule, BertTextEncoder, CachedTextEncoder,
    EmbeddingCache, Features, TextObjectEncoder, TrainState, Trainer,
};

fn assert_send_sync<T: Send + Sync>() {}

#[test]
fn shared_types_are_send_and_sync() {
    // Encoders and caches.
    assert_send_sync::<BertTextEncoder>();
    assert_send_sync::<CachedTextEncoder<'static>>();
    assert_send_sync::<TextObjectEncoder<BertTextEncoder>>();
    assert_send_sync::<TextObjectEncoder<CachedTextEncoder<'static>>>();
    assert_send_sync::<TextObjectEncoder<&'static BertTextEncoder>>();
    assert_send_sync::<EmbeddingCache>();
    // The model, its data and its training.
    assert_send_sync::<AttributeModule>();
    assert_send_sync::<AttributeConfig>();
    assert_send_sync::<AttributeData>();
    assert_send_sync::<Features>();
    assert_send_sync::<PairSet>();
    assert_send_sync::<Batch>();
    assert_send_sync::<NameTable>();
    assert_send_sync::<Trainer>();
    assert_send_sync::<TrainState>();
    // The toolkit.
    assert_send_sync::<Params>();
    assert_send_sync::<AdamW>();
    assert_send_sync::<Linear>();
    assert_send_sync::<LayerNorm>();
    assert_send_sync::<Dropout>();
    assert_send_sync::<Mlp>();
    assert_send_sync::<SelfAttention>();
    assert_send_sync::<CrossAttention>();
    assert_send_sync::<TransformerBlock>();
    assert_send_sync::<DecoderBlock>();
    assert_send_sync::<Lstm>();
    assert_send_sync::<LstmState>();
    assert_send_sync::<Checkpoint>();
}

#[test]
fn one_cached_encoder_serves_several_threads() {
    use ddn_attribute::{Result, TextEncoder};
    use std::sync::atomic::{AtomicUsize, Ordering};

    /// A deterministic 3-d vector per text, counting what it encodes.
    struct Counting(AtomicUsize);
    impl TextEncoder for Counting {
        fn dim(&self) -> usize {
            3
        }
        fn encode(&self, texts: &[&str]) -> Result<Vec<Vec<f32>>> {
            self.0.fetch_add(texts.len(), Ordering::SeqCst);
            Ok(texts
                .iter()
                .map(|t| vec![t.len() as f32, 1.0, 0.0])
                .collect())
        }
    }
    let dir = tempfile::tempdir().unwrap();
    let enc = Counting(AtomicUsize::new(0));
    let cache = EmbeddingCache::open(dir.path().join("c.safetensors"), "counting", 3).unwrap();
    let shared = CachedTextEncoder::new(&enc, cache);
    let texts = ["cup", "mug", "kettle", "a cold drink"];
    std::thread::scope(|s| {
        let handles: Vec<_> = (0..4)
            .map(|i| {
                let shared = &shared;
                s.spawn(move || shared.encode(&[texts[i], texts[(i + 1) % 4]]).unwrap())
            })
            .collect();
        for (i, h) in handles.into_iter().enumerate() {
            let v = h.join().unwrap();
            assert_eq!(v[0][0], texts[i].len() as f32);
        }
    });
    // Each text was encoded once, whichever thread got to it first.
    assert_eq!(enc.0.load(Ordering::SeqCst), 4);
    assert_eq!(shared.encode(&texts).unwrap().len(), 4);
    assert_eq!(enc.0.load(Ordering::SeqCst), 4);
}
