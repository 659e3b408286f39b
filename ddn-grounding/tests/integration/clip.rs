//! The CLIP encoders on small random weights written here in the published checkpoint's
//! layout (openai/clip-vit-base-patch32's tensor names and shapes, smaller widths), with a
//! word-level tokenizer.json: loading, both encoders, crops in perception, and the errors for
//! a missing, misnamed or misshapen tensor.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{Device, Tensor};
use ddn_attribute::{ObjectEncoder, TextEncoder};
use ddn_grounding::clip::{ClipCrops, ClipEncoder, crop};
use ddn_grounding::{FrontEnd, FrontEndConfig, Perception, RgbImage};
use ddn_metrics::BBox;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

const WORDS: [&str; 6] = ["a", "red", "cup", "soft", "bed", "chair"];
const TEXT: usize = 32;
const VISION: usize = 48;
const PROJ: usize = 24;
const IMAGE: usize = 32;
const PATCH: usize = 16;

/// Tensor names and shapes.
type Layout = Vec<(String, Vec<usize>)>;

/// The tensors of openai/clip-vit-base-patch32, at the widths above, written out by name.
fn layout() -> Layout {
    let vocab = WORDS.len() + 3;
    let mut v: Layout = vec![
        (
            "text_model.embeddings.token_embedding.weight".into(),
            vec![vocab, TEXT],
        ),
        (
            "text_model.embeddings.position_embedding.weight".into(),
            vec![77, TEXT],
        ),
        ("text_model.final_layer_norm.weight".into(), vec![TEXT]),
        ("text_model.final_layer_norm.bias".into(), vec![TEXT]),
        (
            "vision_model.embeddings.class_embedding".into(),
            vec![VISION],
        ),
        (
            "vision_model.embeddings.patch_embedding.weight".into(),
            vec![VISION, 3, PATCH, PATCH],
        ),
        (
            "vision_model.embeddings.position_embedding.weight".into(),
            vec![(IMAGE / PATCH).pow(2) + 1, VISION],
        ),
        ("vision_model.pre_layrnorm.weight".into(), vec![VISION]),
        ("vision_model.pre_layrnorm.bias".into(), vec![VISION]),
        ("vision_model.post_layernorm.weight".into(), vec![VISION]),
        ("vision_model.post_layernorm.bias".into(), vec![VISION]),
        ("visual_projection.weight".into(), vec![PROJ, VISION]),
        ("text_projection.weight".into(), vec![PROJ, TEXT]),
        ("logit_scale".into(), vec![]),
    ];
    for (tower, d) in [("text_model", TEXT), ("vision_model", VISION)] {
        for i in 0..2 {
            let p = format!("{tower}.encoder.layers.{i}");
            for proj in ["q_proj", "k_proj", "v_proj", "out_proj"] {
                v.push((format!("{p}.self_attn.{proj}.weight"), vec![d, d]));
                v.push((format!("{p}.self_attn.{proj}.bias"), vec![d]));
            }
            for ln in ["layer_norm1", "layer_norm2"] {
                v.push((format!("{p}.{ln}.weight"), vec![d]));
                v.push((format!("{p}.{ln}.bias"), vec![d]));
            }
            v.push((format!("{p}.mlp.fc1.weight"), vec![2 * d, d]));
            v.push((format!("{p}.mlp.fc1.bias"), vec![2 * d]));
            v.push((format!("{p}.mlp.fc2.weight"), vec![d, 2 * d]));
            v.push((format!("{p}.mlp.fc2.bias"), vec![d]));
        }
    }
    // A buffer some checkpoints carry.
    v.push(("text_model.embeddings.position_ids".into(), vec![1, 77]));
    v
}

/// Writes a CLIP folder: config.json and tokenizer.json by the library's stand-in writer,
/// then the weights again from this file's own tensor list (names written out here, so the
/// loader's layout is checked against an independent one); `edit` may change that list.
fn write_clip(dir: &Path, edit: impl FnOnce(&mut Layout)) {
    let shape = ddn_grounding::clip::ClipShape {
        text_dim: TEXT,
        text_mlp: 2 * TEXT,
        text_heads: 4,
        text_layers: 2,
        text_positions: 77,
        vocab: 0,
        vision_dim: VISION,
        vision_mlp: 2 * VISION,
        vision_heads: 4,
        vision_layers: 2,
        image_size: IMAGE,
        patch_size: PATCH,
        channels: 3,
        projection_dim: PROJ,
    };
    ddn_grounding::clip::write_random_checkpoint(dir, &shape, &WORDS, 5).unwrap();
    let mut tensors = layout();
    edit(&mut tensors);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let dev = Device::Cpu;
    let map: HashMap<String, Tensor> = tensors
        .into_iter()
        .map(|(name, shape)| {
            let n: usize = shape.iter().product();
            let t = if name.ends_with("position_ids") {
                Tensor::arange(0i64, n as i64, &dev)
                    .unwrap()
                    .reshape(shape)
                    .unwrap()
            } else {
                let ones = name.contains("norm") && name.ends_with(".weight");
                let data: Vec<f32> = (0..n)
                    .map(|_| {
                        if ones {
                            1.0
                        } else {
                            rng.random_range(-0.2f32..0.2)
                        }
                    })
                    .collect();
                Tensor::from_vec(data, shape, &dev).unwrap()
            };
            (name, t)
        })
        .collect();
    candle_core::safetensors::save(&map, dir.join("model.safetensors")).unwrap();
}

fn picture(seed: u8, w: u32, h: u32) -> RgbImage {
    let data = (0..3 * w * h)
        .map(|i| (i as u8).wrapping_mul(seed).wrapping_add(seed))
        .collect();
    RgbImage::new(w, h, data).unwrap()
}

/// A small front end that proposes every box (no score floor, no suppression).
fn small_front_end() -> FrontEndConfig {
    FrontEndConfig {
        input: 32,
        widths: [4, 8, 8],
        neck: 4,
        dim: 6,
        k: 5,
        min_score: 0.0,
        nms_iou: 1.0,
        depth: true,
        stem_skip: false,
    }
}

#[test]
fn clip_loads_the_published_layout_and_embeds_texts_and_crops() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("clip-vit-b32-small");
    write_clip(&path, |_| {});
    let clip = ClipEncoder::load(&path, &Device::Cpu).unwrap();
    assert!(clip.id().starts_with("clip-vit-b32-small@"));
    assert_eq!(TextEncoder::dim(&clip), PROJ);
    assert_eq!(ObjectEncoder::dim(&clip), PROJ);
    let t = clip
        .encode(&["a red cup", "a soft bed", "a red cup"])
        .unwrap();
    assert_eq!(t.len(), 3);
    for v in &t {
        assert_eq!(v.len(), PROJ);
        assert!((v.iter().map(|x| x * x).sum::<f32>() - 1.0).abs() < 1e-4);
    }
    assert_eq!(t[0], t[2]);
    assert_ne!(t[0], t[1]);
    // Images of any size and aspect: the centre square at the model's size.
    let (a, b) = (picture(3, 40, 20), picture(7, 17, 31));
    let e = clip.encode_objects(&[&a, &b, &a]).unwrap();
    assert_eq!(e.len(), 3);
    assert_eq!(e[0], e[2]);
    assert_ne!(e[0], e[1]);
    assert!((e[1].iter().map(|x| x * x).sum::<f32>() - 1.0).abs() < 1e-4);
    let c = crop(&a, &BBox::new(5.0, 2.0, 9.0, 30.0)).unwrap();
    assert_eq!((c.width(), c.height()), (4, 18));
    // In perception: the learned front end's boxes, CLIP's crop embeddings.
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let (fe, _) = FrontEnd::init(&small_front_end(), &Device::Cpu, &mut rng).unwrap();
    let frame = picture(11, 64, 64);
    let plain = fe.perceive(&frame).unwrap();
    let crops = ClipCrops::new(fe, clip);
    assert_eq!(crops.dim(), PROJ);
    let p = crops.perceive(&frame).unwrap();
    assert_eq!(p.global, plain.global);
    assert_eq!(p.proposals.len(), plain.proposals.len());
    for (q, r) in p.proposals.iter().zip(&plain.proposals) {
        assert_eq!((q.bbox, q.objectness), (r.bbox, r.objectness));
        let want = crops
            .clip()
            .encode_images(&[&crop(&frame, &q.bbox).unwrap()])
            .unwrap();
        // The same up to float rounding (a batch of crops, or one).
        let d = q
            .embedding
            .iter()
            .zip(&want[0])
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(d < 1e-5, "{d}");
    }
}

#[test]
fn clip_names_a_missing_misnamed_or_misshapen_tensor() {
    let dir = tempfile::tempdir().unwrap();
    let load = |name: &str, edit: &dyn Fn(&mut Layout)| {
        let p = dir.path().join(name);
        write_clip(&p, |t| edit(t));
        ClipEncoder::load(&p, &Device::Cpu).unwrap_err().to_string()
    };
    let e = load("missing", &|t| {
        t.retain(|(n, _)| n != "visual_projection.weight")
    });
    assert!(
        e.contains("model.safetensors") && e.contains("missing tensor visual_projection.weight"),
        "{e}"
    );
    let e = load("misnamed", &|t| {
        for (n, _) in t.iter_mut() {
            *n = n.replace("pre_layrnorm", "pre_layernorm");
        }
    });
    assert!(
        e.contains("missing tensor vision_model.pre_layrnorm")
            && e.contains("unexpected")
            && e.contains("vision_model.pre_layernorm.bias"),
        "{e}"
    );
    let e = load("misshapen", &|t| {
        for (n, s) in t.iter_mut() {
            if n == "text_projection.weight" {
                *s = vec![PROJ + 1, TEXT];
            }
        }
    });
    assert!(
        e.contains("text_projection.weight has shape [25, 32], config.json implies [24, 32]"),
        "{e}"
    );
    let empty = dir.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let e = ClipEncoder::load(&empty, &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(e.contains("config.json") && e.contains("not found"), "{e}");
}

#[test]
fn clip_random_checkpoints_load_and_are_seeded() {
    let dir = tempfile::tempdir().unwrap();
    let shape = ddn_grounding::clip::ClipShape {
        text_dim: 16,
        text_mlp: 32,
        text_heads: 2,
        text_layers: 1,
        text_positions: 77,
        vocab: 0,
        vision_dim: 16,
        vision_mlp: 32,
        vision_heads: 2,
        vision_layers: 1,
        image_size: 32,
        patch_size: 16,
        channels: 3,
        projection_dim: 8,
    };
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    for p in [&a, &b] {
        ddn_grounding::clip::write_random_checkpoint(p, &shape, &["red", "cup"], 9).unwrap();
    }
    for f in ["config.json", "model.safetensors", "tokenizer.json"] {
        assert_eq!(
            std::fs::read(a.join(f)).unwrap(),
            std::fs::read(b.join(f)).unwrap(),
            "{f}"
        );
    }
    let clip = ClipEncoder::load(&a, &Device::Cpu).unwrap();
    assert_eq!(clip.shape().vocab, 5);
    assert_eq!(clip.encode(&["red cup", "a blue cup"]).unwrap()[1].len(), 8);
}
