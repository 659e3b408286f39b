//! CLIP encoders, for users who have the weights: [`ClipEncoder`] loads a CLIP checkpoint in
//! the Hugging Face layout (`config.json`, `model.safetensors`, `tokenizer.json`; the
//! ViT-B/32 of the paper is `openai/clip-vit-base-patch32`) on candle-transformers' CLIP, and
//! embeds image crops ([`ObjectEncoder`] over [`RgbImage`]) and texts ([`TextEncoder`]) into
//! CLIP's shared space, unit length. [`ClipCrops`] puts it where the learned crop head was:
//! the proposals and global feature of any [`Perception`], each proposal's embedding replaced
//! by CLIP's embedding of its crop (the paper's DETR boxes + CLIP features).
//!
//! Loading checks every tensor of the checkpoint against the layout the config implies
//! ([`expected_tensors`]) before building the model, so a missing, misnamed or misshapen
//! tensor is an error that names it (and the unexpected names beside it), never a silent
//! random initialisation.
//!
//! Pre-processing follows CLIP's: the shorter side resized to the model's image size, the
//! centre cropped square, CLIP's channel means and deviations (bilinear resizing, where
//! CLIP's processor is bicubic). Texts are tokenised one by one (no padding) with the
//! tokenizer's own start and end tokens; CLIP pools at the end token, the highest id of its
//! vocabulary, as candle-transformers' text model assumes.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use candle_transformers::models::clip::{
    ClipConfig, ClipModel, div_l2_norm, text_model::Activation, text_model::ClipTextConfig,
    vision_model::ClipVisionConfig,
};
use ddn_attribute::{AttributeError, ObjectEncoder, TextEncoder};
use ddn_metrics::BBox;
use serde::Deserialize;
use tokenizers::Tokenizer;

use crate::error::{GroundingError, Result};
use crate::image::RgbImage;
use crate::perception::{Percept, Perception};

/// CLIP's per-channel pixel means (RGB, on a 0–1 scale).
pub const CLIP_MEAN: [f32; 3] = [0.481_454_66, 0.457_827_5, 0.408_210_73];
/// CLIP's per-channel pixel deviations.
pub const CLIP_STD: [f32; 3] = [0.268_629_54, 0.261_302_6, 0.275_777_1];

#[derive(Deserialize)]
struct JText {
    hidden_size: Option<usize>,
    intermediate_size: Option<usize>,
    num_attention_heads: Option<usize>,
    num_hidden_layers: Option<usize>,
    max_position_embeddings: Option<usize>,
    vocab_size: Option<usize>,
    hidden_act: Option<String>,
}

#[derive(Deserialize)]
struct JVision {
    hidden_size: Option<usize>,
    intermediate_size: Option<usize>,
    num_attention_heads: Option<usize>,
    num_hidden_layers: Option<usize>,
    image_size: Option<usize>,
    patch_size: Option<usize>,
    num_channels: Option<usize>,
    hidden_act: Option<String>,
}

#[derive(Deserialize)]
struct JConfig {
    projection_dim: Option<usize>,
    text_config: JText,
    vision_config: JVision,
}

/// The widths of a CLIP checkpoint, read from its `config.json` (fields it omits take the
/// ViT-B/32 values, as Hugging Face's defaults do).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ClipShape {
    /// Text width.
    pub text_dim: usize,
    /// Text MLP width.
    pub text_mlp: usize,
    /// Text heads.
    pub text_heads: usize,
    /// Text layers.
    pub text_layers: usize,
    /// Text positions (77).
    pub text_positions: usize,
    /// Vocabulary size.
    pub vocab: usize,
    /// Vision width.
    pub vision_dim: usize,
    /// Vision MLP width.
    pub vision_mlp: usize,
    /// Vision heads.
    pub vision_heads: usize,
    /// Vision layers.
    pub vision_layers: usize,
    /// Input image side (224).
    pub image_size: usize,
    /// Patch side (32).
    pub patch_size: usize,
    /// Image channels (3).
    pub channels: usize,
    /// The shared space's dimension (512).
    pub projection_dim: usize,
}

impl ClipShape {
    fn from_config(c: &JConfig, path: &Path) -> Result<ClipShape> {
        let t = ClipTextConfig::vit_base_patch32();
        let v = ClipVisionConfig::vit_base_patch32();
        for act in [&c.text_config.hidden_act, &c.vision_config.hidden_act]
            .into_iter()
            .flatten()
        {
            if act != "quick_gelu" {
                return Err(bad(
                    path,
                    format!(
                        "hidden_act {act:?}: candle-transformers' CLIP runs quick_gelu (the OpenAI checkpoints' activation) only"
                    ),
                ));
            }
        }
        let s = ClipShape {
            text_dim: c.text_config.hidden_size.unwrap_or(t.embed_dim),
            text_mlp: c
                .text_config
                .intermediate_size
                .unwrap_or(t.intermediate_size),
            text_heads: c
                .text_config
                .num_attention_heads
                .unwrap_or(t.num_attention_heads),
            text_layers: c
                .text_config
                .num_hidden_layers
                .unwrap_or(t.num_hidden_layers),
            text_positions: c
                .text_config
                .max_position_embeddings
                .unwrap_or(t.max_position_embeddings),
            vocab: c.text_config.vocab_size.unwrap_or(t.vocab_size),
            vision_dim: c.vision_config.hidden_size.unwrap_or(v.embed_dim),
            vision_mlp: c
                .vision_config
                .intermediate_size
                .unwrap_or(v.intermediate_size),
            vision_heads: c
                .vision_config
                .num_attention_heads
                .unwrap_or(v.num_attention_heads),
            vision_layers: c
                .vision_config
                .num_hidden_layers
                .unwrap_or(v.num_hidden_layers),
            image_size: c.vision_config.image_size.unwrap_or(v.image_size),
            patch_size: c.vision_config.patch_size.unwrap_or(v.patch_size),
            channels: c.vision_config.num_channels.unwrap_or(v.num_channels),
            projection_dim: c.projection_dim.unwrap_or(t.projection_dim),
        };
        let checks = [
            (
                s.text_dim.is_multiple_of(s.text_heads.max(1)) && s.text_heads > 0,
                "text hidden_size must be a multiple of num_attention_heads",
            ),
            (
                s.vision_dim.is_multiple_of(s.vision_heads.max(1)) && s.vision_heads > 0,
                "vision hidden_size must be a multiple of num_attention_heads",
            ),
            (
                s.patch_size > 0 && s.image_size.is_multiple_of(s.patch_size.max(1)),
                "image_size must be a multiple of patch_size",
            ),
            (
                s.text_dim > 0 && s.vision_dim > 0 && s.projection_dim > 0 && s.vocab > 0,
                "widths must be positive",
            ),
        ];
        if let Some((_, why)) = checks.iter().find(|(ok, _)| !ok) {
            return Err(bad(path, (*why).to_owned()));
        }
        Ok(s)
    }

    fn candle(&self) -> ClipConfig {
        ClipConfig {
            text_config: ClipTextConfig {
                vocab_size: self.vocab,
                embed_dim: self.text_dim,
                activation: Activation::QuickGelu,
                intermediate_size: self.text_mlp,
                max_position_embeddings: self.text_positions,
                pad_with: None,
                num_hidden_layers: self.text_layers,
                num_attention_heads: self.text_heads,
                projection_dim: self.projection_dim,
            },
            vision_config: ClipVisionConfig {
                embed_dim: self.vision_dim,
                activation: Activation::QuickGelu,
                intermediate_size: self.vision_mlp,
                num_hidden_layers: self.vision_layers,
                num_attention_heads: self.vision_heads,
                projection_dim: self.projection_dim,
                num_channels: self.channels,
                image_size: self.image_size,
                patch_size: self.patch_size,
            },
            logit_scale_init_value: 2.6592,
            image_size: self.image_size,
        }
    }
}

/// Every tensor a CLIP checkpoint of `shape` holds in the Hugging Face layout, with its
/// shape (`position_ids` buffers, which some checkpoints carry, are not required).
pub fn expected_tensors(shape: &ClipShape) -> BTreeMap<String, Vec<usize>> {
    let mut m = BTreeMap::new();
    let mut layers = |prefix: &str, n: usize, d: usize, mlp: usize| {
        for i in 0..n {
            let p = format!("{prefix}.encoder.layers.{i}");
            for proj in ["q_proj", "k_proj", "v_proj", "out_proj"] {
                m.insert(format!("{p}.self_attn.{proj}.weight"), vec![d, d]);
                m.insert(format!("{p}.self_attn.{proj}.bias"), vec![d]);
            }
            for ln in ["layer_norm1", "layer_norm2"] {
                m.insert(format!("{p}.{ln}.weight"), vec![d]);
                m.insert(format!("{p}.{ln}.bias"), vec![d]);
            }
            m.insert(format!("{p}.mlp.fc1.weight"), vec![mlp, d]);
            m.insert(format!("{p}.mlp.fc1.bias"), vec![mlp]);
            m.insert(format!("{p}.mlp.fc2.weight"), vec![d, mlp]);
            m.insert(format!("{p}.mlp.fc2.bias"), vec![d]);
        }
    };
    layers(
        "text_model",
        shape.text_layers,
        shape.text_dim,
        shape.text_mlp,
    );
    layers(
        "vision_model",
        shape.vision_layers,
        shape.vision_dim,
        shape.vision_mlp,
    );
    let (t, v) = (shape.text_dim, shape.vision_dim);
    let patches = (shape.image_size / shape.patch_size.max(1)).pow(2);
    for (name, dims) in [
        (
            "text_model.embeddings.token_embedding.weight",
            vec![shape.vocab, t],
        ),
        (
            "text_model.embeddings.position_embedding.weight",
            vec![shape.text_positions, t],
        ),
        ("text_model.final_layer_norm.weight", vec![t]),
        ("text_model.final_layer_norm.bias", vec![t]),
        ("vision_model.embeddings.class_embedding", vec![v]),
        (
            "vision_model.embeddings.patch_embedding.weight",
            vec![v, shape.channels, shape.patch_size, shape.patch_size],
        ),
        (
            "vision_model.embeddings.position_embedding.weight",
            vec![patches + 1, v],
        ),
        ("vision_model.pre_layrnorm.weight", vec![v]),
        ("vision_model.pre_layrnorm.bias", vec![v]),
        ("vision_model.post_layernorm.weight", vec![v]),
        ("vision_model.post_layernorm.bias", vec![v]),
        ("visual_projection.weight", vec![shape.projection_dim, v]),
        ("text_projection.weight", vec![shape.projection_dim, t]),
        ("logit_scale", vec![]),
    ] {
        m.insert(name.to_owned(), dims);
    }
    m
}

/// Writes a CLIP folder of random weights in the published layout at the widths of `shape`
/// (its vocabulary becomes `words` plus `[UNK]`, `<|startoftext|>` and `<|endoftext|>`,
/// the end token last as in CLIP's), with a word-level `tokenizer.json`: a stand-in that the
/// real loading code reads as it reads a downloaded checkpoint, for testing pipelines that
/// take CLIP without the weights. Seeded: the same seed writes the same files.
pub fn write_random_checkpoint(
    dir: &Path,
    shape: &ClipShape,
    words: &[&str],
    seed: u64,
) -> Result<()> {
    use rand::{RngExt, SeedableRng};
    let shape = ClipShape {
        vocab: words.len() + 3,
        ..shape.clone()
    };
    std::fs::create_dir_all(dir).map_err(|e| bad(dir, e.to_string()))?;
    let config = serde_json::json!({
        "projection_dim": shape.projection_dim,
        "text_config": {"hidden_size": shape.text_dim, "intermediate_size": shape.text_mlp,
            "num_attention_heads": shape.text_heads, "num_hidden_layers": shape.text_layers,
            "max_position_embeddings": shape.text_positions, "vocab_size": shape.vocab,
            "hidden_act": "quick_gelu"},
        "vision_config": {"hidden_size": shape.vision_dim, "intermediate_size": shape.vision_mlp,
            "num_attention_heads": shape.vision_heads, "num_hidden_layers": shape.vision_layers,
            "image_size": shape.image_size, "patch_size": shape.patch_size,
            "num_channels": shape.channels, "hidden_act": "quick_gelu"}
    });
    let config_path = dir.join("config.json");
    std::fs::write(&config_path, config.to_string())
        .map_err(|e| bad(&config_path, e.to_string()))?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let device = Device::Cpu;
    let mut tensors = std::collections::HashMap::new();
    for (name, dims) in expected_tensors(&shape) {
        let n: usize = dims.iter().product();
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
        tensors.insert(name, Tensor::from_vec(data, dims, &device)?);
    }
    let weights = dir.join("model.safetensors");
    candle_core::safetensors::save(&tensors, &weights)?;
    let mut vocab: std::collections::HashMap<String, u32> = std::collections::HashMap::new();
    vocab.insert("[UNK]".into(), 0);
    vocab.insert("<|startoftext|>".into(), 1);
    for (i, w) in words.iter().enumerate() {
        vocab.insert((*w).to_owned(), i as u32 + 2);
    }
    let eot = words.len() as u32 + 2;
    vocab.insert("<|endoftext|>".into(), eot);
    let tokenizer_path = dir.join("tokenizer.json");
    let tb = |e: &dyn std::fmt::Display| bad(&tokenizer_path, e.to_string());
    let model = tokenizers::models::wordlevel::WordLevel::builder()
        .vocab(vocab.into_iter().collect())
        .unk_token("[UNK]".into())
        .build()
        .map_err(|e| tb(&e))?;
    let mut tok = Tokenizer::new(model);
    tok.with_pre_tokenizer(Some(tokenizers::pre_tokenizers::whitespace::Whitespace {}));
    let post = tokenizers::processors::template::TemplateProcessing::builder()
        .try_single("<|startoftext|> $A <|endoftext|>")
        .map_err(|e| tb(&e))?
        .special_tokens(vec![("<|startoftext|>", 1), ("<|endoftext|>", eot)])
        .build()
        .map_err(|e| tb(&e))?;
    tok.with_post_processor(Some(post));
    tok.save(&tokenizer_path, false).map_err(|e| tb(&e))?;
    Ok(())
}

fn bad(path: &Path, message: String) -> GroundingError {
    GroundingError::Model(AttributeError::BadModel {
        path: path.to_owned(),
        message,
    })
}

/// A CLIP model: image crops and texts into one space.
pub struct ClipEncoder {
    model: ClipModel,
    tokenizer: Tokenizer,
    shape: ClipShape,
    device: Device,
    id: String,
}

impl std::fmt::Debug for ClipEncoder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ClipEncoder")
            .field("id", &self.id)
            .field("shape", &self.shape)
            .finish_non_exhaustive()
    }
}

fn need(dir: &Path, name: &'static str) -> Result<PathBuf> {
    let p = dir.join(name);
    if p.is_file() {
        Ok(p)
    } else {
        Err(bad(
            &p,
            "not found: a CLIP folder holds config.json, model.safetensors and tokenizer.json (Hugging Face's openai/clip-vit-base-patch32 layout)".to_owned(),
        ))
    }
}

impl ClipEncoder {
    /// Loads the CLIP checkpoint in `dir` onto `device`, checking every tensor first.
    pub fn load(dir: impl AsRef<Path>, device: &Device) -> Result<ClipEncoder> {
        let dir = dir.as_ref();
        let config_path = need(dir, "config.json")?;
        let weights_path = need(dir, "model.safetensors")?;
        let tokenizer_path = need(dir, "tokenizer.json")?;
        let text =
            std::fs::read_to_string(&config_path).map_err(|e| bad(&config_path, e.to_string()))?;
        let cfg: JConfig = serde_json::from_str(&text).map_err(|e| {
            bad(
                &config_path,
                format!(
                    "line {}, column {}: {e} (a CLIP config has text_config and vision_config)",
                    e.line(),
                    e.column()
                ),
            )
        })?;
        let shape = ClipShape::from_config(&cfg, &config_path)?;
        let tokenizer = Tokenizer::from_file(&tokenizer_path)
            .map_err(|e| bad(&tokenizer_path, e.to_string()))?;
        let bytes = std::fs::read(&weights_path).map_err(|e| bad(&weights_path, e.to_string()))?;
        check_tensors(&bytes, &shape, &weights_path)?;
        let h = ddn_dataset::hash::fnv64_words(
            ddn_dataset::hash::fnv64_words(ddn_dataset::hash::FNV_OFFSET, text.as_bytes()),
            &bytes,
        );
        let name = dir
            .file_name()
            .map_or_else(|| "clip".to_owned(), |n| n.to_string_lossy().into_owned());
        let vb = VarBuilder::from_buffered_safetensors(bytes, DType::F32, device)
            .map_err(|e| bad(&weights_path, e.to_string()))?;
        let model =
            ClipModel::new(vb, &shape.candle()).map_err(|e| bad(&weights_path, e.to_string()))?;
        Ok(ClipEncoder {
            model,
            tokenizer,
            shape,
            device: device.clone(),
            id: format!("{name}@{h:016x}"),
        })
    }

    /// Its widths.
    pub fn shape(&self) -> &ClipShape {
        &self.shape
    }

    /// The folder's name and a hash of its config and weights, for caches and run folders.
    pub fn id(&self) -> &str {
        &self.id
    }

    /// CLIP's input tensor of one image: the shorter side resized to the image size, the
    /// centre cropped, normalised; (3, S, S).
    pub fn pixels(&self, image: &RgbImage) -> Vec<f32> {
        let s = self.shape.image_size;
        let (w, h) = (image.width() as f32, image.height() as f32);
        let scale = s as f32 / w.min(h);
        // The square of the scaled image's centre, mapped back to source pixels.
        let (ox, oy) = ((w * scale - s as f32) / 2.0, (h * scale - s as f32) / 2.0);
        let mut out = vec![0f32; 3 * s * s];
        let data = image.as_bytes();
        let iw = image.width() as usize;
        let at = |x: usize, y: usize, c: usize| f32::from(data[3 * (y * iw + x) + c]) / 255.0;
        for y in 0..s {
            let sy = ((y as f32 + 0.5 + oy) / scale - 0.5).clamp(0.0, h - 1.0);
            let (y0, fy) = (sy.floor() as usize, sy.fract());
            let y1 = (y0 + 1).min(image.height() as usize - 1);
            for x in 0..s {
                let sx = ((x as f32 + 0.5 + ox) / scale - 0.5).clamp(0.0, w - 1.0);
                let (x0, fx) = (sx.floor() as usize, sx.fract());
                let x1 = (x0 + 1).min(iw - 1);
                for c in 0..3 {
                    let v = (at(x0, y0, c) * (1.0 - fx) + at(x1, y0, c) * fx) * (1.0 - fy)
                        + (at(x0, y1, c) * (1.0 - fx) + at(x1, y1, c) * fx) * fy;
                    out[(c * s + y) * s + x] = (v - CLIP_MEAN[c]) / CLIP_STD[c];
                }
            }
        }
        out
    }

    /// Unit-length CLIP embeddings of `images`.
    pub fn encode_images(&self, images: &[&RgbImage]) -> Result<Vec<Vec<f32>>> {
        if images.is_empty() {
            return Ok(Vec::new());
        }
        let s = self.shape.image_size;
        let mut out = Vec::with_capacity(images.len());
        for chunk in images.chunks(16) {
            let flat: Vec<f32> = chunk.iter().flat_map(|i| self.pixels(i)).collect();
            let x = Tensor::from_vec(flat, (chunk.len(), 3, s, s), &self.device)?;
            let f = div_l2_norm(&self.model.get_image_features(&x)?)?;
            out.extend(f.to_vec2::<f32>()?);
        }
        Ok(out)
    }

    /// Unit-length CLIP embeddings of `texts`.
    pub fn encode_texts(&self, texts: &[&str]) -> Result<Vec<Vec<f32>>> {
        let mut out = Vec::with_capacity(texts.len());
        for t in texts {
            let enc = self
                .tokenizer
                .encode(*t, true)
                .map_err(|e| GroundingError::Model(AttributeError::Tokenizer(e.to_string())))?;
            let mut ids = enc.get_ids().to_vec();
            if ids.is_empty() {
                return Err(GroundingError::Input(format!("{t:?} has no tokens")));
            }
            // Keep the end token when truncating to CLIP's 77 positions.
            if ids.len() > self.shape.text_positions {
                let last = ids[ids.len() - 1];
                ids.truncate(self.shape.text_positions);
                ids[self.shape.text_positions - 1] = last;
            }
            if let Some(bad) = ids.iter().find(|&&i| i as usize >= self.shape.vocab) {
                return Err(GroundingError::Input(format!(
                    "token id {bad} of {t:?} is outside the model's vocabulary of {}: the tokenizer is not this model's",
                    self.shape.vocab
                )));
            }
            let n = ids.len();
            let x = Tensor::from_vec(ids, (1, n), &self.device)?;
            let f = div_l2_norm(&self.model.get_text_features(&x)?)?;
            out.extend(f.to_vec2::<f32>()?);
        }
        Ok(out)
    }
}

/// Checks the checkpoint's tensors against the layout: every expected name there with its
/// shape, and no unexpected one except `position_ids` buffers.
fn check_tensors(bytes: &[u8], shape: &ClipShape, path: &Path) -> Result<()> {
    let st = safetensors::SafeTensors::deserialize(bytes)
        .map_err(|e| bad(path, format!("not a safetensors file: {e}")))?;
    let found: BTreeMap<String, Vec<usize>> = st
        .tensors()
        .into_iter()
        .map(|(n, v)| (n, v.shape().to_vec()))
        .collect();
    let expected = expected_tensors(shape);
    let unexpected: Vec<&str> = found
        .keys()
        .filter(|n| !expected.contains_key(*n) && !n.ends_with("position_ids"))
        .map(String::as_str)
        .collect();
    let beside = if unexpected.is_empty() {
        String::new()
    } else {
        let shown: Vec<&str> = unexpected.iter().take(5).copied().collect();
        format!(
            "; the file has {} unexpected tensor{} ({}{})",
            unexpected.len(),
            if unexpected.len() == 1 { "" } else { "s" },
            shown.join(", "),
            if unexpected.len() > 5 { ", …" } else { "" }
        )
    };
    for (name, dims) in &expected {
        match found.get(name) {
            None => {
                return Err(bad(
                    path,
                    format!("missing tensor {name} (shape {dims:?}) of the CLIP layout{beside}"),
                ));
            }
            Some(d) if d != dims => {
                return Err(bad(
                    path,
                    format!("tensor {name} has shape {d:?}, config.json implies {dims:?}"),
                ));
            }
            Some(_) => {}
        }
    }
    if !unexpected.is_empty() {
        return Err(bad(path, format!("not the CLIP layout{beside}")));
    }
    Ok(())
}

impl ObjectEncoder for ClipEncoder {
    type Object = RgbImage;

    fn dim(&self) -> usize {
        self.shape.projection_dim
    }

    fn encode_objects(&self, objects: &[&RgbImage]) -> ddn_attribute::Result<Vec<Vec<f32>>> {
        self.encode_images(objects).map_err(into_attribute)
    }
}

impl TextEncoder for ClipEncoder {
    fn dim(&self) -> usize {
        self.shape.projection_dim
    }

    fn encode(&self, texts: &[&str]) -> ddn_attribute::Result<Vec<Vec<f32>>> {
        self.encode_texts(texts).map_err(into_attribute)
    }
}

fn into_attribute(e: GroundingError) -> AttributeError {
    match e {
        GroundingError::Model(a) => a,
        GroundingError::Tensor(t) => AttributeError::from(t),
        other => AttributeError::Tokenizer(other.to_string()),
    }
}

/// The pixels of `bbox` in `image` (at least one pixel, clamped to the frame).
pub fn crop(image: &RgbImage, bbox: &BBox) -> Result<RgbImage> {
    let (w, h) = (image.width(), image.height());
    let x0 = (bbox.x0.max(0.0) as u32).min(w - 1);
    let y0 = (bbox.y0.max(0.0) as u32).min(h - 1);
    let x1 = (bbox.x1.ceil().max(0.0) as u32).clamp(x0 + 1, w);
    let y1 = (bbox.y1.ceil().max(0.0) as u32).clamp(y0 + 1, h);
    let data = image.as_bytes();
    let mut out = Vec::with_capacity(3 * ((x1 - x0) * (y1 - y0)) as usize);
    for y in y0..y1 {
        let row = 3 * (y * w) as usize;
        out.extend_from_slice(&data[row + 3 * x0 as usize..row + 3 * x1 as usize]);
    }
    RgbImage::new(x1 - x0, y1 - y0, out)
}

/// Replaces the embedding of every proposal of `percepts` (one per image of `images`) by
/// CLIP's embedding of its crop.
pub fn embed_crops(
    clip: &ClipEncoder,
    images: &[RgbImage],
    percepts: &mut [Percept],
) -> Result<()> {
    if images.len() != percepts.len() {
        return Err(GroundingError::Input(format!(
            "{} images for {} percepts",
            images.len(),
            percepts.len()
        )));
    }
    for (p, image) in percepts.iter_mut().zip(images) {
        let crops = p
            .proposals
            .iter()
            .map(|q| crop(image, &q.bbox))
            .collect::<Result<Vec<_>>>()?;
        let refs: Vec<&RgbImage> = crops.iter().collect();
        for (q, e) in p.proposals.iter_mut().zip(clip.encode_images(&refs)?) {
            q.embedding = e;
        }
    }
    Ok(())
}

/// A [`Perception`] whose proposal embeddings are CLIP's embeddings of their crops: the
/// boxes, objectness and global feature of `inner`, CLIP instead of the learned crop head.
#[derive(Debug)]
pub struct ClipCrops<P> {
    inner: P,
    clip: ClipEncoder,
}

impl<P> ClipCrops<P> {
    /// CLIP features on `inner`'s proposals.
    pub fn new(inner: P, clip: ClipEncoder) -> ClipCrops<P> {
        ClipCrops { inner, clip }
    }

    /// The CLIP model.
    pub fn clip(&self) -> &ClipEncoder {
        &self.clip
    }
}

impl<P: Perception<Error = GroundingError>> Perception for ClipCrops<P> {
    type Error = GroundingError;

    fn k(&self) -> usize {
        self.inner.k()
    }

    fn dim(&self) -> usize {
        self.clip.shape.projection_dim
    }

    fn global_dim(&self) -> usize {
        self.inner.global_dim()
    }

    fn perceive(&self, image: &RgbImage) -> Result<Percept> {
        Ok(self.perceive_batch(std::slice::from_ref(image))?.remove(0))
    }

    fn perceive_batch(&self, images: &[RgbImage]) -> Result<Vec<Percept>> {
        let mut percepts = self.inner.perceive_batch(images)?;
        embed_crops(&self.clip, images, &mut percepts)?;
        Ok(percepts)
    }
}
