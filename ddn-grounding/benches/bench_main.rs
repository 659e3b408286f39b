//! Criterion benches of ddn-grounding: the learned front end on 300 × 300 frames, one at a
//! time (latency: resize, forward, decoding) and in batches of 32 (throughput), plus one
//! training step of a batch of 32 (forward, loss, backward, AdamW).
//!
//! One core: `RAYON_NUM_THREADS=1 cargo bench -p ddn-grounding -- front_end/one`.

use std::hint::black_box;

use candle_core::{Device, Tensor};
use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use ddn_attribute::nn::{AdamW, AdamWConfig, l2_normalize};
use ddn_grounding::loss::{LossWeights, Target, grid_targets, losses};
use ddn_grounding::{FrontEnd, FrontEndConfig, Perception, RgbImage};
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

    let mut g = c.benchmark_group("front_end");
    g.sample_size(20);
    g.throughput(Throughput::Elements(1));
    g.bench_function("one_300px_frame", |b| {
        b.iter(|| black_box(fe.perceive(&images[0]).expect("percept")))
    });
    g.throughput(Throughput::Elements(32));
    g.bench_function("batch_of_32_300px_frames", |b| {
        b.iter(|| black_box(fe.perceive_batch(&images).expect("percepts")))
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
    let targets: Vec<_> = frames
        .iter()
        .map(|f| grid_targets(&cfg, 300.0, 300.0, &f.1))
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
}

criterion_group!(benches_group, benches);
criterion_main!(benches_group);
