//! Integration tests of ddn-attribute: the text encoder against its published reference.

// Test helpers outside #[test] functions unwrap too: a failure there is a test failure.
#![allow(clippy::unwrap_used)]

use std::path::PathBuf;

use candle_core::Device;

use ddn_attribute::{AttributeError, BertTextEncoder, TextEncoder, cosine};

mod send_sync;
mod training;

fn model_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("..")
        .join(ddn_attribute::DEFAULT_MODEL_DIR)
}

#[test]
fn minilm_matches_the_sentence_transformers_reference() {
    // Reference (the model card of sentence-transformers/all-MiniLM-L6-v2):
    //   model.encode(["The weather is lovely today.", "It's so sunny outside!",
    //                 "He drove to the stadium."]); model.similarity(e, e)
    //   -> [[1.0000, 0.6660, 0.1046], [0.6660, 1.0000, 0.1411], [0.1046, 0.1411, 1.0000]]
    // .ci/run fetches the weights (scripts/fetch-models.sh) before the tests.
    let enc = BertTextEncoder::load(model_dir(), &Device::Cpu).unwrap();
    assert_eq!(enc.dim(), 384);
    let e = enc
        .encode(&[
            "The weather is lovely today.",
            "It's so sunny outside!",
            "He drove to the stadium.",
        ])
        .unwrap();
    for v in &e {
        let n: f32 = v.iter().map(|x| x * x).sum::<f32>().sqrt();
        assert!((n - 1.0).abs() < 1e-5, "not unit length: {n}");
    }
    let s01 = cosine(&e[0], &e[1]);
    let s02 = cosine(&e[0], &e[2]);
    let s12 = cosine(&e[1], &e[2]);
    assert!((s01 - 0.6660).abs() < 5e-4, "{s01}");
    assert!((s02 - 0.1046).abs() < 5e-4, "{s02}");
    assert!((s12 - 0.1411).abs() < 5e-4, "{s12}");
}

#[test]
fn padding_does_not_change_an_embedding() {
    // A sentence alone and in a batch with a much longer one: mean pooling over the
    // attention mask must ignore the padding.
    let enc = BertTextEncoder::load(model_dir(), &Device::Cpu).unwrap();
    let alone = enc.encode(&["I am thirsty."]).unwrap();
    let batch = enc
        .encode(&["I am thirsty.", "I would like something cold and refreshing to drink after a very long walk in the sun."])
        .unwrap();
    assert!(cosine(&alone[0], &batch[0]) > 0.99999);
    assert!(enc.encode(&[]).unwrap().is_empty());
}

#[test]
fn a_missing_model_says_how_to_fetch_it() {
    let dir = std::env::temp_dir().join("ddn-no-model-here");
    let e = BertTextEncoder::load(&dir, &Device::Cpu).unwrap_err();
    assert!(matches!(e, AttributeError::MissingModel { .. }));
    assert!(e.to_string().contains("ddn models fetch"), "{e}");
}
