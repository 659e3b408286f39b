//! Criterion benches of ddn-attribute: text-encoding throughput of all-MiniLM-L6-v2 (run
//! scripts/fetch-models.sh first; that bench is skipped without the weights) and training
//! throughput of the attribute module in demand-object pairs per second, split into forward,
//! forward + backward, and the whole step (with AdamW) to show where the time goes.

use std::hint::black_box;
use std::path::PathBuf;

use candle_core::{Device, Tensor};
use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use ddn_attribute::contrastive::{PairSet, info_nce};
use ddn_attribute::{
    AttributeConfig, AttributeModule, BertTextEncoder, Features, TextEncoder, TrainConfig, Trainer,
};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn encode(c: &mut Criterion) {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("..")
        .join(ddn_attribute::DEFAULT_MODEL_DIR);
    let enc = match BertTextEncoder::load(&dir, &Device::Cpu) {
        Ok(e) => e,
        Err(e) => {
            eprintln!("text encoder bench skipped: {e}");
            return;
        }
    };
    let ds = ddn_dataset::bundled().expect("bundled dataset");
    let texts: Vec<&str> = ds.demands().iter().map(|d| d.text.as_str()).collect();
    let mut g = c.benchmark_group("minilm_encode");
    g.sample_size(10);
    for batch in [1usize, 32, 128] {
        g.throughput(Throughput::Elements(batch as u64));
        g.bench_with_input(BenchmarkId::new("sentences", batch), &batch, |b, &n| {
            b.iter(|| black_box(enc.encode(&texts[..n]).expect("encode")))
        });
    }
    let names: Vec<String> = ds
        .demands()
        .iter()
        .flat_map(|d| d.lg.iter().cloned())
        .take(128)
        .collect();
    let names: Vec<&str> = names.iter().map(String::as_str).collect();
    g.throughput(Throughput::Elements(names.len() as u64));
    g.bench_function("object_names/128", |b| {
        b.iter(|| black_box(enc.encode(&names).expect("encode")))
    });
    g.finish();
}

/// 384-d random unit features standing in for MiniLM's, with the official LG data's shape:
/// 1,692 demands of 10 objects drawn from 8,000 names.
fn synthetic(rng: &mut ChaCha8Rng) -> (Features, PairSet, PairSet) {
    let table = |n: usize, rng: &mut ChaCha8Rng| {
        let v: Vec<f32> = (0..n * 384)
            .map(|_| rng.random_range(-1.0f32..1.0))
            .collect();
        ddn_attribute::l2_normalize(&Tensor::from_vec(v, (n, 384), &Device::Cpu).expect("tensor"))
            .expect("norm")
    };
    let features = Features {
        demands: table(1_933, rng),
        objects: table(8_000, rng),
    };
    let mut entries: Vec<(u32, Vec<u32>)> = (0..1_933u32)
        .map(|d| (d, (0..10).map(|_| rng.random_range(0..8_000u32)).collect()))
        .collect();
    let val = PairSet::new(entries.split_off(1_692));
    (features, PairSet::new(entries), val)
}

fn train(c: &mut Criterion) {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let (features, train, val) = synthetic(&mut rng);
    let cfg = TrainConfig::default();
    let pairs = (cfg.batch_demands
        * ddn_attribute::contrastive::pairs_per_anchor(cfg.neg_same_demand, cfg.neg_same_object))
        as u64;
    let mut g = c.benchmark_group("attribute_train");
    g.sample_size(10);
    g.throughput(Throughput::Elements(pairs));
    for preset in ["paper", "mlp"] {
        let model = AttributeConfig::preset(preset, 384, 384).expect("preset");
        let (module, _params) =
            AttributeModule::init(&model, &Device::Cpu, &mut rng).expect("module");
        let batch = train
            .sample(
                cfg.batch_demands,
                cfg.neg_same_demand,
                cfg.neg_same_object,
                &mut rng,
            )
            .expect("batch");
        let (d, o) = features.gather(&batch).expect("gather");
        g.bench_function(BenchmarkId::new("forward", preset), |b| {
            b.iter(|| black_box(module.forward_train(&d, &o, &mut rng).expect("forward")))
        });
        g.bench_function(BenchmarkId::new("forward_backward", preset), |b| {
            b.iter(|| {
                let y = module.forward_train(&d, &o, &mut rng).expect("forward");
                let loss = info_nce(&y, &batch, cfg.temperature).expect("loss");
                black_box(loss.backward().expect("backward"))
            })
        });
        let mut trainer = Trainer::new(
            model,
            TrainConfig {
                steps: 1_000_000,
                ..cfg.clone()
            },
            features.clone(),
            train.clone(),
            &val,
            "bench".into(),
        )
        .expect("trainer");
        g.bench_function(BenchmarkId::new("step", preset), |b| {
            b.iter(|| black_box(trainer.step().expect("step")))
        });
    }
    g.finish();
}

criterion_group!(benches, encode, train);
criterion_main!(benches);
