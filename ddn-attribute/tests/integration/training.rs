//! The attribute module's training loop: resume, config checks, learning, and the whole
//! pipeline on the bundled dataset with the real text encoder.

use std::path::Path;

use candle_core::{Device, Tensor};
use ddn_attribute::contrastive::PairSet;
use ddn_attribute::eval::{self, Space};
use ddn_attribute::{
    AttributeConfig, AttributeData, AttributeModule, BEST_FILE, Backbone, BertTextEncoder,
    CHECKPOINT_FILE, Features, LOG_FILE, LogEntry, TextEncoder, TextObjectEncoder, TrainConfig,
    Trainer,
};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::model_dir;

fn tiny_model() -> AttributeConfig {
    AttributeConfig {
        demand_dim: 16,
        object_dim: 16,
        d_model: 16,
        backbone: Backbone::Transformer {
            layers: 2,
            heads: 2,
            ffn_dim: 32,
        },
        head_hidden: 32,
        out_dim: 16,
        dropout: 0.1,
    }
}

fn tiny_train(steps: usize) -> TrainConfig {
    TrainConfig {
        steps,
        batch_demands: 8,
        neg_same_demand: 2,
        neg_same_object: 2,
        warmup_steps: 2,
        val_every: 3,
        val_batches: 2,
        ..TrainConfig::default()
    }
}

/// Synthetic structure: 12 "themes"; demand d belongs to theme d % 12 and is satisfied by
/// the 4 objects of its theme (and one random other). Features are a theme direction plus
/// noise, so there is something to learn.
fn synthetic() -> (Features, PairSet, PairSet) {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let themes: Vec<Vec<f32>> = (0..12)
        .map(|_| (0..16).map(|_| rng.random_range(-1.0f32..1.0)).collect())
        .collect();
    let noisy = |v: &[f32], rng: &mut ChaCha8Rng| -> Vec<f32> {
        v.iter()
            .map(|x| x + rng.random_range(-0.5f32..0.5))
            .collect()
    };
    let n_demands = 60;
    let n_objects = 48;
    let dem: Vec<f32> = (0..n_demands)
        .flat_map(|d| noisy(&themes[d % 12], &mut rng))
        .collect();
    let obj: Vec<f32> = (0..n_objects)
        .flat_map(|o| noisy(&themes[o / 4], &mut rng))
        .collect();
    let features = Features {
        demands: Tensor::from_vec(dem, (n_demands, 16), &Device::Cpu).unwrap(),
        objects: Tensor::from_vec(obj, (n_objects, 16), &Device::Cpu).unwrap(),
    };
    let mut entries: Vec<(u32, Vec<u32>)> = (0..n_demands as u32)
        .map(|d| {
            let t = d % 12;
            let mut o: Vec<u32> = (0..4).map(|k| t * 4 + k).collect();
            o.push(rng.random_range(0..n_objects as u32));
            (d, o)
        })
        .collect();
    let val = PairSet::new(entries.split_off(48));
    (features, PairSet::new(entries), val)
}

fn trainer(steps: usize) -> Trainer {
    let (f, train, val) = synthetic();
    Trainer::new(
        tiny_model(),
        tiny_train(steps),
        f,
        train,
        &val,
        "synthetic".into(),
    )
    .unwrap()
}

fn weights(t: &Trainer) -> Vec<(String, Vec<f32>)> {
    t.params()
        .export()
        .unwrap()
        .into_iter()
        .map(|(k, (_, v))| (k, v))
        .collect()
}

#[test]
fn a_resumed_run_takes_the_same_steps_bit_for_bit() {
    let dir = tempfile::tempdir().unwrap();
    let straight = dir.path().join("straight");
    let paused = dir.path().join("paused");
    let mut a = trainer(8);
    a.run(&straight, None, &mut |_, _| {}).unwrap();
    assert!(a.finished());

    let mut b = trainer(8);
    b.run(&paused, Some(4), &mut |_, _| {}).unwrap();
    assert_eq!(b.state().step, 4);
    drop(b);
    // A new process: fresh trainer, resumed from the pause's checkpoint.
    let mut c = trainer(8);
    c.resume(&paused.join(CHECKPOINT_FILE)).unwrap();
    assert_eq!(c.state().step, 4);
    c.run(&paused, None, &mut |_, _| {}).unwrap();

    assert_eq!(weights(&a), weights(&c));
    let losses = |t: &Trainer| -> Vec<(f32, Option<f32>)> {
        t.state()
            .history
            .iter()
            .map(|e| (e.train_loss, e.val_loss))
            .collect()
    };
    assert_eq!(losses(&a), losses(&c));
    assert_eq!(
        a.state().best.map(|b| (b.0, b.1)),
        c.state().best.map(|b| (b.0, b.1))
    );
}

/// A log entry's numbers as bits, elapsed time left out.
fn entry_bits(e: &LogEntry) -> (usize, u32, u64, u64, Option<u32>) {
    (
        e.step,
        e.train_loss.to_bits(),
        e.lr.to_bits(),
        e.grad_norm.to_bits(),
        e.val_loss.map(f32::to_bits),
    )
}

/// log.jsonl's lines with the elapsed time (the last field) cut off.
fn log_lines(dir: &Path) -> Vec<String> {
    std::fs::read_to_string(dir.join(LOG_FILE))
        .unwrap()
        .lines()
        .map(|l| {
            let (head, _) = l.split_once(",\"elapsed_s\":").unwrap();
            head.to_owned()
        })
        .collect()
}

#[test]
fn a_resumed_run_writes_the_same_log() {
    // Issue 10: the log of a run paused at step 13 and resumed differed from the straight
    // run's in the last digits of `lr` at steps 4 and 7 (0.0009970132996992903 read back as
    // …905): the state in the checkpoint went through serde_json's inexact float parser.
    let dir = tempfile::tempdir().unwrap();
    let (straight, paused) = (dir.path().join("straight"), dir.path().join("paused"));
    let mut a = trainer(30);
    a.run(&straight, None, &mut |_, _| {}).unwrap();
    let mut b = trainer(30);
    b.run(&paused, Some(13), &mut |_, _| {}).unwrap();
    drop(b);
    let mut c = trainer(30);
    c.resume(&paused.join(CHECKPOINT_FILE)).unwrap();
    c.run(&paused, None, &mut |_, _| {}).unwrap();
    let bits = |t: &Trainer| t.state().history.iter().map(entry_bits).collect::<Vec<_>>();
    assert_eq!(bits(&a), bits(&c));
    assert_eq!(
        a.state().best.map(|(s, v, _)| (s, v.to_bits())),
        c.state().best.map(|(s, v, _)| (s, v.to_bits()))
    );
    let (la, lc) = (log_lines(&straight), log_lines(&paused));
    assert_eq!(la.len(), 30);
    assert_eq!(la, lc);
}

#[test]
fn the_training_loop_keeps_its_bits() {
    // Pinned from the trainer before the nn toolkit (3909526): 8 steps of the tiny model on
    // the synthetic data. The values are f32/f64 bit patterns of each step's train loss, lr,
    // gradient norm and validation loss, and an FNV-64 of the final weights.
    let dir = tempfile::tempdir().unwrap();
    let mut a = trainer(8);
    a.run(dir.path(), None, &mut |_, _| {}).unwrap();
    let mut h = ddn_dataset::hash::FNV_OFFSET;
    for (k, v) in weights(&a) {
        h = ddn_dataset::hash::fnv64_words(h, k.as_bytes());
        let bytes: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
        h = ddn_dataset::hash::fnv64_words(h, &bytes);
    }
    let log: Vec<String> = a
        .state()
        .history
        .iter()
        .map(|e| {
            format!(
                "{:08x}/{:016x}/{:016x}/{:?}",
                e.train_loss.to_bits(),
                e.lr.to_bits(),
                e.grad_norm.to_bits(),
                e.val_loss.map(f32::to_bits)
            )
        })
        .collect();
    assert_eq!(
        log.join(" "),
        "4049ea44/3f40624dd2f1a9fc/4039265027ee5348/None 404db686/3f50624dd2f1a9fc/40373f6031462417/None \
         405b5456/3f50624dd2f1a9fc/403dd3c4f633ce0a/Some(1074372378) 400f460e/3f4eaec63a204c9e/40357b8fe36e3234/None \
         402af8fa/3f48fc504816f007/40350a91ee3ca7ba/None 403cb19a/3f413404ea4a8c15/4037e45f42dfa12a/Some(1073763724) \
         400be554/3f32d77318fc504a/4030a30f760063b5/None 404e3601/3f1dca1cd3a65c6e/403950436b8a6691/Some(1073672246)"
    );
    assert_eq!(format!("{h:016x}"), "42e12e2286f3d211");
}

#[test]
fn damaged_checkpoints_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let mut a = trainer(6);
    a.run(dir.path(), Some(3), &mut |_, _| {}).unwrap();
    for file in [CHECKPOINT_FILE, BEST_FILE] {
        let path = dir.path().join(file);
        let mut bytes = std::fs::read(&path).unwrap();
        // Six bytes of the weights: the tensor data follow the 8-byte length and the header.
        let data = 8 + u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        for i in 0..6 {
            bytes[data + 100 + 37 * i] ^= 0xff;
        }
        std::fs::write(&path, &bytes).unwrap();
        let e = AttributeModule::load(&path, &Device::Cpu).unwrap_err();
        assert!(
            matches!(e, ddn_attribute::AttributeError::Checksum { .. }),
            "{e}"
        );
        let msg = e.to_string();
        assert!(
            msg.contains(file) && msg.contains("damaged") && msg.contains("fnv64:"),
            "{msg}"
        );
    }
    let e = trainer(6)
        .resume(&dir.path().join(CHECKPOINT_FILE))
        .unwrap_err()
        .to_string();
    assert!(e.contains("damaged"), "{e}");
}

#[test]
fn a_run_folder_refuses_other_settings() {
    let dir = tempfile::tempdir().unwrap();
    let mut a = trainer(6);
    a.run(dir.path(), Some(3), &mut |_, _| {}).unwrap();
    let (f, train, val) = synthetic();
    let mut other = tiny_train(6);
    other.optimizer.lr = 5e-4;
    let mut b = Trainer::new(tiny_model(), other, f, train, &val, "synthetic".into()).unwrap();
    let e = b
        .resume(&dir.path().join(CHECKPOINT_FILE))
        .unwrap_err()
        .to_string();
    assert!(e.contains("train_config") && e.contains("new --out"), "{e}");
    // Not a checkpoint at all.
    let junk = dir.path().join("junk.safetensors");
    std::fs::write(&junk, b"not safetensors").unwrap();
    let e = b.resume(&junk).unwrap_err().to_string();
    assert!(e.contains("junk.safetensors"), "{e}");
}

#[test]
fn training_lowers_the_validation_loss_and_best_weights_load() {
    let dir = tempfile::tempdir().unwrap();
    let (f, train, val) = synthetic();
    let mut cfg = tiny_train(30);
    cfg.optimizer.lr = 5e-3;
    let mut t = Trainer::new(tiny_model(), cfg, f, train, &val, "synthetic".into()).unwrap();
    let before = t.validate().unwrap();
    t.run(dir.path(), None, &mut |_, _| {}).unwrap();
    let (best_step, best, _) = t.state().best.unwrap();
    assert!(best < 0.8 * before, "val loss {before} -> {best}");
    assert!((best_step > 0 && best_step % 3 == 0) || best_step == 30);
    // best.safetensors reproduces a module; at the best step it equals the trainer's.
    let loaded = AttributeModule::load(dir.path().join(BEST_FILE), &Device::Cpu).unwrap();
    assert_eq!(loaded.config(), &tiny_model());
    let x = Tensor::ones((3, 16), candle_core::DType::F32, &Device::Cpu).unwrap();
    let y = loaded.forward(&x, &x).unwrap();
    assert_eq!(y.dims(), &[3, 16]);
    if best_step == 30 {
        let z = t.module().forward(&x, &x).unwrap();
        assert_eq!(y.to_vec2::<f32>().unwrap(), z.to_vec2::<f32>().unwrap());
    }
}

fn exists(dir: &Path, f: &str) -> bool {
    dir.join(f).is_file()
}

#[test]
fn the_bundled_pipeline_with_minilm() {
    // The real encoder on the bundled dataset: feature tables, pair sets, a short training
    // run of a narrow module, and the evaluation on held-out demands.
    let enc = BertTextEncoder::load(model_dir(), &Device::Cpu).unwrap();
    let ds = ddn_dataset::bundled().unwrap();
    let objects = TextObjectEncoder::new(&enc);
    let data = AttributeData::build(&ds, &enc, &objects, "all-MiniLM-L6-v2", &Device::Cpu).unwrap();
    assert_eq!(data.train.len(), 364);
    assert_eq!(data.val.len(), 52);
    assert_eq!(data.test.len(), 105);
    assert_eq!(data.features.demands.dims(), &[ds.demands().len(), 384]);
    assert_eq!(data.type_features.dims(), &[109, 384]);
    assert!(data.fingerprint.contains("bundled") && data.fingerprint.contains("all-MiniLM-L6-v2"));
    // Every name in the object table is encoded as its canonical key.
    let one = enc
        .encode(&[data.object_names.texts()[0].as_str()])
        .unwrap();
    let row = data
        .features
        .objects
        .get(0)
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    assert!(ddn_attribute::cosine(&one[0], &row) > 0.9999);

    let raw = eval::ranking(Space::Raw, &data.test, &data.type_features).unwrap();
    let chance = eval::chance(&data.test, 109).unwrap();
    assert!(
        raw.map > 2.0 * chance.map,
        "raw {raw:?} vs chance {chance:?}"
    );

    let mut cfg = AttributeConfig::paper(384, 384);
    cfg.d_model = 32;
    cfg.backbone = Backbone::Transformer {
        layers: 2,
        heads: 2,
        ffn_dim: 64,
    };
    cfg.head_hidden = 64;
    cfg.out_dim = 64;
    let tc = TrainConfig {
        steps: 12,
        batch_demands: 32,
        warmup_steps: 2,
        val_every: 6,
        val_batches: 2,
        ..TrainConfig::default()
    };
    let mut t = Trainer::new(
        cfg,
        tc,
        data.features.clone(),
        data.train.clone(),
        &data.val,
        data.fingerprint.clone(),
    )
    .unwrap();
    let before = t.validate().unwrap();
    let dir = tempfile::tempdir().unwrap();
    t.run(dir.path(), None, &mut |_, _| {}).unwrap();
    assert!(exists(dir.path(), CHECKPOINT_FILE) && exists(dir.path(), BEST_FILE));
    let after = t.state().best.unwrap().1;
    assert!(after < before, "val loss {before} -> {after}");
    let trained = eval::ranking(
        Space::Attribute(t.module()),
        &data.test,
        &data.type_features,
    )
    .unwrap();
    assert_eq!(
        (trained.demands, trained.queries),
        (raw.demands, raw.queries)
    );
    assert!(trained.map > chance.map, "{trained:?}");
}
