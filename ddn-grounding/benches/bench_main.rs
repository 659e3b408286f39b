//! Criterion benches of ddn-grounding: the learned front end on 300 × 300 frames, one at a
//! time (latency: resize, forward, decoding) and in batches of 32 (throughput), each also
//! with the box refiner attached (`_refined`), plus one
//! training step of a batch of 32 (forward, loss, backward, AdamW); the selectors at Done
//! (the trained classifier's `quick` size and the attribute argmax over 16 proposals) and
//! one selector training step of 64 frames; CLIP ViT-B/32 at its real widths (random weights
//! in the published layout, written at start-up: a few seconds and 600 MB of temporary disk)
//! on one crop, 16 crops and one text.
//!
//! The benches run under the allocator settings of the `ddn` binary (see `main`).
//!
//! One core: `RAYON_NUM_THREADS=1 cargo bench -p ddn-grounding -- front_end/one` (or
//! `-- selector`). Every core as the `ddn` binary runs them: set the variable to the core
//! count (`RAYON_NUM_THREADS=2` here); unset, candle re-reads `/proc/cpuinfo` on every
//! matrix product (see the crate docs).

use std::hint::black_box;

use candle_core::{Device, Tensor};
use criterion::{Criterion, Throughput, criterion_group};
use ddn_attribute::nn::{AdamW, AdamWConfig, l2_normalize};
use ddn_grounding::loss::{LossWeights, Target, grid_targets, losses};
use ddn_grounding::refine::{BoxRefiner, RefinerConfig};
use ddn_grounding::vg::{ExampleSet, ExampleShape, GroundingExample, selection_loss};
use ddn_grounding::{
    AttributeArgmax, Candidates, FrontEnd, FrontEndConfig, Percept, Perception, Proposal, RgbImage,
    Selector, VgConfig, VgModel,
};
use ddn_metrics::BBox;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A 300 × 300 frame of random rectangles on a grey ground, and their boxes.
fn frame(rng: &mut ChaCha8Rng) -> (RgbImage, Vec<Target>) {
    let s = 300usize;
    let mut px = vec![120u8; s * s * 3];
    let mut targets = Vec::new();
    for t in 0..6 {
        let (w, h) = (rng.random_range(10..120), rng.random_range(10..120));
        let (x0, y0) = (rng.random_range(0..s - w), rng.random_range(0..s - h));
        let c = [rng.random(), rng.random(), rng.random()];
        for y in y0..y0 + h {
            for x in x0..x0 + w {
                px[3 * (y * s + x)..3 * (y * s + x) + 3].copy_from_slice(&c);
            }
        }
        targets.push(Target {
            bbox: BBox::new(x0 as f32, y0 as f32, (x0 + w) as f32, (y0 + h) as f32),
            type_index: t,
        });
    }
    (RgbImage::new(300, 300, px).expect("image"), targets)
}

fn benches(c: &mut Criterion) {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let cfg = FrontEndConfig::new(384);
    let (fe, params) = FrontEnd::init(&cfg, &Device::Cpu, &mut rng).expect("front end");
    let frames: Vec<(RgbImage, Vec<Target>)> = (0..32).map(|_| frame(&mut rng)).collect();
    let images: Vec<RgbImage> = frames.iter().map(|f| f.0.clone()).collect();

    // The front end as the agents perceive with it: a frozen snapshot (the same bits).
    let frozen = fe.frozen().expect("frozen front end");
    let mut g = c.benchmark_group("front_end");
    g.sample_size(20);
    g.throughput(Throughput::Elements(1));
    g.bench_function("one_300px_frame", |b| {
        b.iter(|| black_box(frozen.perceive(&images[0]).expect("percept")))
    });
    g.bench_function("resize_300px_to_input", |b| {
        let side = cfg.input as u32;
        b.iter(|| black_box(images[0].resize(side, side).expect("resize")))
    });
    g.throughput(Throughput::Elements(32));
    g.bench_function("batch_of_32_300px_frames", |b| {
        b.iter(|| black_box(frozen.perceive_batch(&images).expect("percepts")))
    });
    // With the default box refiner attached (random weights: the same work), which
    // crops and refines every proposal of a frame (16 here).
    let (refiner, _) = BoxRefiner::init(
        &RefinerConfig::default(),
        &Device::Cpu,
        &mut ChaCha8Rng::seed_from_u64(7),
    )
    .expect("refiner");
    let refined = fe
        .clone()
        .with_refiner(Some(refiner))
        .frozen()
        .expect("frozen front end");
    let n = refined
        .perceive(&images[0])
        .expect("percept")
        .proposals
        .len();
    assert!(n >= 12, "only {n} proposals to refine");
    let boxes: Vec<BBox> = refined
        .perceive(&images[0])
        .expect("percept")
        .proposals
        .iter()
        .map(|p| p.bbox)
        .collect();
    let r = refined.refiner().expect("refiner");
    g.throughput(Throughput::Elements(1));
    g.bench_function("refiner_alone_on_a_frame", |b| {
        b.iter(|| black_box(r.refine(&[(&images[0], boxes.clone())]).expect("refined")))
    });
    g.bench_function("one_300px_frame_refined", |b| {
        b.iter(|| black_box(refined.perceive(&images[0]).expect("percept")))
    });
    g.throughput(Throughput::Elements(32));
    g.bench_function("batch_of_32_300px_frames_refined", |b| {
        b.iter(|| black_box(refined.perceive_batch(&images).expect("percepts")))
    });
    g.finish();

    let mut g = c.benchmark_group("front_end_training");
    g.sample_size(10);
    g.throughput(Throughput::Elements(32));
    let table: Vec<f32> = (0..109 * 384)
        .map(|_| rng.random_range(-1.0f32..1.0))
        .collect();
    let phrases = l2_normalize(&Tensor::from_vec(table, (109, 384), &Device::Cpu).expect("t"))
        .expect("phrases");
    let small: Vec<RgbImage> = images
        .iter()
        .map(|i| {
            i.resize(cfg.input as u32, cfg.input as u32)
                .expect("resize")
        })
        .collect();
    // The default front end has the depth head: every frame gets a log-depth target (a
    // ramp down the rows, a floor receding), so every variable has a gradient.
    let cells = cfg.coarse_grid();
    let ramp: Vec<f32> = (0..cells * cells)
        .map(|i| 1.5 - (i / cells) as f32 / cells as f32)
        .collect();
    let targets: Vec<_> = frames
        .iter()
        .map(|f| {
            let mut t = grid_targets(&cfg, 300.0, 300.0, &f.1);
            t.depth = cfg.depth.then(|| ramp.clone());
            t
        })
        .collect();
    let mut opt = AdamW::new(AdamWConfig::default(), &params).expect("adamw");
    let w = LossWeights::default();
    g.bench_function("step_batch_of_32", |b| {
        b.iter(|| {
            let x = fe.input_tensor(&small).expect("input");
            let l =
                losses(&fe, &fe.forward(&x).expect("heads"), &targets, &phrases, &w).expect("loss");
            let grads = l.total.backward().expect("backward");
            opt.step(&params, &grads, 1e-4).expect("step");
        })
    });
    g.finish();
    selector_benches(c, &mut rng);
}

/// 16 proposals with 384-d embeddings and 512-d attribute features.
fn candidates_of(rng: &mut ChaCha8Rng) -> (Percept, Vec<f32>, Vec<f32>, Vec<f32>) {
    let mut v = |n: usize| -> Vec<f32> { (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect() };
    let percept = Percept {
        proposals: (0..16)
            .map(|i| Proposal {
                bbox: BBox::new(i as f32 * 10.0, 20.0, i as f32 * 10.0 + 40.0, 90.0),
                objectness: 0.5,
                embedding: v(384),
                log_depth: None,
            })
            .collect(),
        global: v(64),
    };
    (percept, v(16 * 512), v(16), v(384))
}

fn selector_benches(c: &mut Criterion, rng: &mut ChaCha8Rng) {
    let cfg = VgConfig::quick(384, 512, 384, 64, 16);
    let (vg, params) = VgModel::init(&cfg, &Device::Cpu, rng).expect("selector");
    let (percept, attributes, scores, demand) = candidates_of(rng);
    let cand = Candidates {
        demand: &demand,
        percept: &percept,
        attributes: &attributes,
        scores: &scores,
        width: 300,
        height: 300,
    };
    let mut g = c.benchmark_group("selector");
    g.throughput(Throughput::Elements(1));
    g.bench_function("vg_quick_16_proposals", |b| {
        b.iter(|| black_box(vg.select(&cand).expect("select")))
    });
    g.bench_function("attribute_argmax_16_proposals", |b| {
        b.iter(|| black_box(AttributeArgmax.select(&cand).expect("select")))
    });
    // The abstaining selector of the learned stop (box depth in its tokens, as trained).
    let abstaining = VgConfig {
        abstain: true,
        box_depth: true,
        ..cfg.clone()
    };
    let (stop, _) = VgModel::init(&abstaining, &Device::Cpu, rng).expect("selector");
    g.bench_function("vg_abstain_16_proposals", |b| {
        b.iter(|| black_box(stop.select(&cand).expect("select")))
    });
    let (tokens, _) = cand.token_inputs(16, false).expect("tokens");
    let shape = ExampleShape {
        k: 16,
        token_dim: cfg.token_dim(),
        demand_dim: 384,
        global_dim: 64,
    };
    let examples = (0..64)
        .map(|i| GroundingExample {
            id: format!("b/{i}"),
            demand: demand.clone(),
            tokens: tokens.clone(),
            n: 16,
            global: percept.global.clone(),
            positives: (0..16).map(|j| f32::from(u8::from(j == i % 16))).collect(),
        })
        .collect();
    let set = ExampleSet::new(shape, examples).expect("set");
    let idx: Vec<usize> = (0..64).collect();
    let mut opt = AdamW::new(AdamWConfig::default(), &params).expect("adamw");
    g.throughput(Throughput::Elements(64));
    g.sample_size(20);
    g.bench_function("training_step_64_frames", |b| {
        b.iter(|| {
            let (batch, positives) = set.batch(&idx, &Device::Cpu).expect("batch");
            let logits = vg
                .logits(&batch, Some(&mut ChaCha8Rng::seed_from_u64(3)))
                .expect("logits");
            let loss = selection_loss(&logits, &positives)
                .expect("loss")
                .mean_all()
                .expect("mean");
            let grads = loss.backward().expect("backward");
            opt.step(&params, &grads, 1e-4).expect("step");
        })
    });
    g.finish();
}

/// CLIP ViT-B/32 at its real widths (random weights in the published layout, written to a
/// temporary folder): one 224 × 224 crop, a frame's 16 crops in one batch, one short text.
fn clip_benches(c: &mut Criterion) {
    use ddn_attribute::TextEncoder;
    use ddn_grounding::clip::{ClipEncoder, ClipShape, write_random_checkpoint};
    let dir = std::env::temp_dir().join(format!("ddn-bench-clip-{}", std::process::id()));
    let shape = ClipShape {
        text_dim: 512,
        text_mlp: 2048,
        text_heads: 8,
        text_layers: 12,
        text_positions: 77,
        vocab: 0,
        vision_dim: 768,
        vision_mlp: 3072,
        vision_heads: 12,
        vision_layers: 12,
        image_size: 224,
        patch_size: 32,
        channels: 3,
        projection_dim: 512,
    };
    let words = ["i", "am", "thirsty", "need", "a", "cup"];
    write_random_checkpoint(&dir, &shape, &words, 1).expect("write the checkpoint");
    let clip = ClipEncoder::load(&dir, &Device::Cpu).expect("load");
    let _ = std::fs::remove_dir_all(&dir);
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let (image, targets) = frame(&mut rng);
    let crops: Vec<RgbImage> = (0..16)
        .map(|i| {
            let b = targets[i % targets.len()].bbox;
            ddn_grounding::clip::crop(&image, &b).expect("crop")
        })
        .collect();
    let refs: Vec<&RgbImage> = crops.iter().collect();
    let mut g = c.benchmark_group("clip_vit_b32");
    g.sample_size(10);
    g.throughput(Throughput::Elements(1));
    g.bench_function("one_crop", |b| {
        b.iter(|| black_box(clip.encode_images(&refs[..1]).expect("encode")))
    });
    g.throughput(Throughput::Elements(16));
    g.bench_function("16_crops", |b| {
        b.iter(|| black_box(clip.encode_images(&refs).expect("encode")))
    });
    g.throughput(Throughput::Elements(1));
    g.bench_function("one_text", |b| {
        b.iter(|| black_box(clip.encode(&["i am thirsty"]).expect("encode")))
    });
    g.finish();
}

criterion_group!(benches_group, benches, clip_benches);

/// glibc's allocation thresholds as the `ddn` binary sets them at start (ddn-cli's
/// `keep_freed_memory`): freed buffers are reused instead of mapped and zeroed afresh by
/// the kernel on every frame.
const BINARY_MALLOC: &str =
    "glibc.malloc.mmap_threshold=67108864:glibc.malloc.trim_threshold=268435456";

/// Runs the benches under the `ddn` binary's allocator settings: on glibc, unless
/// `GLIBC_TUNABLES` is already set (set it to anything, e.g. `GLIBC_TUNABLES=none`, to
/// measure glibc's defaults), the bench runs itself again with [`BINARY_MALLOC`], which
/// glibc reads only at a process's start.
fn main() {
    if cfg!(all(target_os = "linux", target_env = "gnu"))
        && std::env::var_os("GLIBC_TUNABLES").is_none()
    {
        let me = std::env::current_exe().expect("the bench's own path");
        let status = std::process::Command::new(me)
            .args(std::env::args_os().skip(1))
            .env("GLIBC_TUNABLES", BINARY_MALLOC)
            .status()
            .expect("the bench, run again");
        std::process::exit(status.code().unwrap_or(1));
    }
    benches_group();
    Criterion::default().configure_from_args().final_summary();
}
