//! Integration tests of ddn-grounding: the front end learns boxes and type embeddings on
//! synthetic frames (coloured rectangles, no simulator).

#![allow(clippy::unwrap_used)]

mod clip;

use candle_core::{Device, Tensor};
use ddn_attribute::nn::{AdamW, AdamWConfig, l2_normalize};
use ddn_grounding::loss::{LossWeights, Target, grid_targets, losses};
use ddn_grounding::{DepthGrid, FrontEnd, FrontEndConfig, RgbImage};
use ddn_metrics::BBox;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

const TYPES: usize = 3;
const COLOURS: [[u8; 3]; TYPES] = [[220, 40, 40], [40, 200, 60], [50, 60, 230]];

/// A 64 × 64 grey frame with one or two rectangles; type = colour.
fn frame(rng: &mut ChaCha8Rng) -> (RgbImage, Vec<Target>) {
    let mut px = vec![128u8; 64 * 64 * 3];
    let mut targets = Vec::new();
    for _ in 0..rng.random_range(1..=2) {
        let t = rng.random_range(0..TYPES);
        let (w, h) = (rng.random_range(10..24), rng.random_range(10..24));
        let (x0, y0) = (rng.random_range(0..64 - w), rng.random_range(0..64 - h));
        for y in y0..y0 + h {
            for x in x0..x0 + w {
                px[3 * (y * 64 + x)..3 * (y * 64 + x) + 3].copy_from_slice(&COLOURS[t]);
            }
        }
        targets.push(Target {
            bbox: BBox::new(x0 as f32, y0 as f32, (x0 + w) as f32, (y0 + h) as f32),
            type_index: t,
        });
    }
    (RgbImage::new(64, 64, px).unwrap(), targets)
}

/// The frame's depth: 4 m of background, 1 m on its rectangles.
fn depth_of(targets: &[Target]) -> DepthGrid {
    let mut d = vec![4f32; 64 * 64];
    for t in targets {
        for y in t.bbox.y0 as usize..t.bbox.y1 as usize {
            for x in t.bbox.x0 as usize..t.bbox.x1 as usize {
                d[y * 64 + x] = 1.0;
            }
        }
    }
    DepthGrid::from_depth(&d, 64, 64, 32).unwrap()
}

#[test]
fn a_short_run_on_synthetic_frames_lowers_every_loss() {
    let cfg = FrontEndConfig {
        input: 64,
        widths: [8, 16, 16],
        neck: 8,
        dim: 8,
        k: 4,
        min_score: 0.05,
        nms_iou: 0.7,
        depth: true,
        stem_skip: false,
    };
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let (fe, params) = FrontEnd::init(&cfg, &Device::Cpu, &mut rng).unwrap();
    let table: Vec<f32> = (0..TYPES * 8)
        .map(|_| rng.random_range(-1.0f32..1.0))
        .collect();
    let phrases =
        l2_normalize(&Tensor::from_vec(table, (TYPES, 8), &Device::Cpu).unwrap()).unwrap();
    let data: Vec<_> = (0..16).map(|_| frame(&mut rng)).collect();
    let images: Vec<RgbImage> = data.iter().map(|d| d.0.clone()).collect();
    let targets: Vec<_> = data
        .iter()
        .map(|d| {
            let mut t = grid_targets(&cfg, 64.0, 64.0, &d.1);
            t.depth = Some(depth_of(&d.1).pooled(cfg.coarse_grid()).unwrap().log_depth);
            t
        })
        .collect();
    let x = fe.input_tensor(&images).unwrap();
    let mut opt = AdamW::new(
        AdamWConfig {
            lr: 3e-3,
            ..AdamWConfig::default()
        },
        &params,
    )
    .unwrap();
    let w = LossWeights::default();
    let first = losses(&fe, &fe.forward(&x).unwrap(), &targets, &phrases, &w).unwrap();
    for _ in 0..120 {
        let l = losses(&fe, &fe.forward(&x).unwrap(), &targets, &phrases, &w).unwrap();
        let grads = l.total.backward().unwrap();
        opt.step(&params, &grads, 3e-3).unwrap();
    }
    let last = losses(&fe, &fe.forward(&x).unwrap(), &targets, &phrases, &w).unwrap();
    assert!(
        last.heat < first.heat * 0.7,
        "heat {} → {}",
        first.heat,
        last.heat
    );
    assert!(
        last.boxes < first.boxes * 0.8,
        "boxes {} → {}",
        first.boxes,
        last.boxes
    );
    assert!(
        last.embedding < first.embedding * 0.8,
        "embedding {} → {}",
        first.embedding,
        last.embedding
    );
    assert!(
        last.depth < first.depth * 0.7,
        "depth {} → {}",
        first.depth,
        last.depth
    );
}

#[test]
fn a_paused_run_resumes_to_the_same_bits_and_a_damaged_or_foreign_checkpoint_is_refused() {
    use ddn_grounding::train::{PerceptionTrainConfig, PerceptionTrainer, TrainingSet};
    let cfg = FrontEndConfig {
        input: 32,
        widths: [4, 8, 8],
        neck: 4,
        dim: 8,
        k: 4,
        min_score: 0.05,
        nms_iou: 0.7,
        depth: true,
        stem_skip: false,
    };
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let table: Vec<f32> = (0..TYPES * 8)
        .map(|_| rng.random_range(-1.0f32..1.0))
        .collect();
    let phrases =
        l2_normalize(&Tensor::from_vec(table, (TYPES, 8), &Device::Cpu).unwrap()).unwrap();
    let frames: Vec<_> = (0..12).map(|_| frame(&mut rng)).collect();
    let depth: Vec<DepthGrid> = frames.iter().map(|f| depth_of(&f.1)).collect();
    let data = || {
        TrainingSet::new(&cfg, &frames, "synthetic-12".into())
            .unwrap()
            .with_depth(&cfg, &depth)
            .unwrap()
    };
    assert!(
        TrainingSet::new(&cfg, &frames, "x".into())
            .unwrap()
            .with_depth(&cfg, &depth[..3])
            .unwrap_err()
            .to_string()
            .contains("3 depth grids for 12 training frames")
    );
    let tc = PerceptionTrainConfig {
        steps: 8,
        batch: 4,
        lr: 2e-3,
        warmup: 2,
        seed: 1,
    };
    let mut straight = PerceptionTrainer::new(&cfg, tc.clone(), data(), phrases.clone()).unwrap();
    while !straight.finished() {
        straight.step().unwrap();
    }
    let dir = tempfile::tempdir().unwrap();
    let ck = dir.path().join("checkpoint.safetensors");
    let mut first = PerceptionTrainer::new(&cfg, tc.clone(), data(), phrases.clone()).unwrap();
    for _ in 0..3 {
        first.step().unwrap();
    }
    first.save_checkpoint(&ck).unwrap();
    let mut resumed = PerceptionTrainer::new(&cfg, tc.clone(), data(), phrases.clone()).unwrap();
    resumed.resume(&ck).unwrap();
    assert_eq!(resumed.steps_done(), 3);
    while !resumed.finished() {
        resumed.step().unwrap();
    }
    assert_eq!(resumed.log(), straight.log());
    assert!(resumed.log().iter().all(|e| e.depth > 0.0));
    assert_eq!(
        resumed.params().export().unwrap(),
        straight.params().export().unwrap()
    );
    // Other settings: refused, naming them.
    let other = PerceptionTrainConfig {
        seed: 2,
        ..tc.clone()
    };
    let mut t = PerceptionTrainer::new(&cfg, other, data(), phrases.clone()).unwrap();
    let e = t.resume(&ck).unwrap_err().to_string();
    assert!(e.contains("train_config"), "{e}");
    // The trained front end loads for inference, with its D and k checked.
    use ddn_grounding::train::{load_front_end, load_front_end_for};
    let fe = load_front_end_for(&ck, &Device::Cpu, 8, 4).unwrap();
    assert_eq!(fe.config(), &cfg);
    let e = load_front_end_for(&ck, &Device::Cpu, 384, 4)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("8-d embeddings and k = 4") && e.contains("384-d"),
        "{e}"
    );
    assert!(load_front_end_for(&ck, &Device::Cpu, 8, 16).is_err());
    let e = load_front_end(&dir.path().join("missing.safetensors"), &Device::Cpu)
        .unwrap_err()
        .to_string();
    assert!(e.contains("missing.safetensors"), "{e}");
    the_refiner_beside_a_checkpoint_is_loaded_with_it(&ck, &frames);
    // A model of another embedding dimension does not resume it.
    let other_model = FrontEndConfig {
        dim: 6,
        ..cfg.clone()
    };
    let phrases6 =
        l2_normalize(&Tensor::from_vec(vec![0.5f32; TYPES * 6], (TYPES, 6), &Device::Cpu).unwrap())
            .unwrap();
    let mut t = PerceptionTrainer::new(&other_model, tc.clone(), data(), phrases6).unwrap();
    let e = t.resume(&ck).unwrap_err().to_string();
    assert!(e.contains("model_config"), "{e}");
    // Six flipped bytes in the weights: the checksum catches them.
    let mut bytes = std::fs::read(&ck).unwrap();
    let n = bytes.len();
    for b in &mut bytes[n - 6..] {
        *b ^= 0x5a;
    }
    std::fs::write(&ck, bytes).unwrap();
    let mut t = PerceptionTrainer::new(&cfg, tc, data(), phrases).unwrap();
    let e = t.resume(&ck).unwrap_err().to_string();
    assert!(e.contains("checksum"), "{e}");
}

/// A box refiner trained on the frames' true boxes and saved beside the front end's
/// checkpoint `ck`: loading the front end attaches it, and its file joins the front end's.
fn the_refiner_beside_a_checkpoint_is_loaded_with_it(
    ck: &std::path::Path,
    frames: &[(RgbImage, Vec<ddn_grounding::loss::Target>)],
) {
    use ddn_grounding::Perception;
    use ddn_grounding::refine::{
        RefinerConfig, RefinerFrame, RefinerSet, RefinerTrainConfig, RefinerTrainer,
    };
    use ddn_grounding::train::{
        front_end_files, load_front_end, load_front_end_alone, refiner_path,
    };
    assert_eq!(front_end_files(ck), vec![ck.to_owned()]);
    let fe = load_front_end(ck, &Device::Cpu).unwrap();
    assert!(fe.refiner().is_none());
    let rf: Vec<RefinerFrame<'_>> = frames
        .iter()
        .map(|(image, t)| RefinerFrame {
            image,
            truth: t.iter().map(|t| t.bbox).collect(),
            proposals: Vec::new(),
        })
        .collect();
    let model = RefinerConfig::tiny();
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let set = RefinerSet::build(&model, &rf, 2, &mut rng, "synthetic".into()).unwrap();
    let tc = RefinerTrainConfig {
        steps: 3,
        batch: 8,
        ..RefinerTrainConfig::default()
    };
    let mut t = RefinerTrainer::new(&model, tc, set, &Device::Cpu).unwrap();
    while !t.finished() {
        t.step().unwrap();
    }
    let path = refiner_path(ck);
    t.save_checkpoint(&path).unwrap();
    assert_eq!(front_end_files(ck), vec![ck.to_owned(), path.clone()]);
    let with = load_front_end(ck, &Device::Cpu).unwrap();
    assert_eq!(with.refiner().unwrap().config(), &model);
    assert!(
        load_front_end_alone(ck, &Device::Cpu)
            .unwrap()
            .refiner()
            .is_none()
    );
    // Batched perceiving refines as one frame at a time does, and moves the boxes.
    let images: Vec<RgbImage> = frames.iter().take(3).map(|f| f.0.clone()).collect();
    let batch = with.perceive_batch(&images).unwrap();
    for (img, p) in images.iter().zip(&batch) {
        assert_eq!(&with.perceive(img).unwrap(), p);
    }
    let plain = fe.perceive_batch(&images).unwrap();
    let boxes = |ps: &[ddn_grounding::Percept]| -> Vec<ddn_metrics::BBox> {
        ps.iter()
            .flat_map(|p| p.proposals.iter().map(|q| q.bbox))
            .collect()
    };
    assert_ne!(boxes(&batch), boxes(&plain));
    assert_eq!(
        with.frozen().unwrap().perceive_batch(&images).unwrap(),
        batch
    );
    std::fs::remove_file(&path).unwrap();
}
