//! Tests of the learned agent's parts on tiny models.

#![allow(clippy::unwrap_used)]

use std::sync::Arc;

use candle_core::{Device, Tensor};
use ddn_attribute::nn::missing_gradients;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::model::{ACTIONS, BOX_FEATURES, DdnPolicy, PolicyConfig, START_ACTION, StepBatch};
use super::store::{
    FeatureStore, SHARD_TRAJECTORIES, SlotStorage, Slots, StoreShape, StoredTrajectory,
    build_store, build_store_shard, read_shard, shard_path, to_f16_bits, write_shard,
};
use super::train::{
    PolicyTrainConfig, PolicyTrainer, batch_tensors, load_policy, offline_scores, save_policy,
};

fn tiny_cfg() -> PolicyConfig {
    PolicyConfig {
        slot_dim: 6,
        demand_dim: 5,
        global_dim: 3,
        k: 4,
        d_model: 8,
        heads: 2,
        fusion_layers: 1,
        ffn_dim: 16,
        action_dim: 4,
        lstm_hidden: 8,
        lstm_layers: 2,
        dropout: 0.1,
        blocked_move: false,
        proposal_depth: false,
        words: None,
        aux_in_view: false,
    }
}

/// [`tiny_cfg`] reading blocked moves and the proposals' depth.
fn tiny_blocked_cfg() -> PolicyConfig {
    PolicyConfig {
        blocked_move: true,
        proposal_depth: true,
        ..tiny_cfg()
    }
}

#[test]
fn a_blocked_move_is_its_own_previous_action() {
    use super::model::BLOCKED_MOVE;
    use ddn_sim_bridge::Action;
    let cfg = tiny_blocked_cfg();
    assert_eq!(cfg.previous_actions(), ACTIONS + 2);
    assert_eq!(cfg.previous_action(Action::MoveAhead, false), BLOCKED_MOVE);
    assert_eq!(cfg.previous_action(Action::MoveAhead, true), 0);
    // A look past the limit fails too, but only a blocked move is told apart.
    assert_eq!(
        cfg.previous_action(Action::LookUp, false),
        Action::LookUp.index()
    );
    let old = tiny_cfg();
    assert_eq!(old.previous_actions(), ACTIONS + 1);
    assert_eq!(old.previous_action(Action::MoveAhead, false), 0);
    // A configuration written before the field existed reads as without it.
    let mut json = serde_json::to_value(&old).unwrap();
    json.as_object_mut().unwrap().remove("blocked_move");
    let back: PolicyConfig = serde_json::from_value(json).unwrap();
    assert_eq!(back, old);
    let (_, params) =
        DdnPolicy::init(&cfg, &Device::Cpu, &mut ChaCha8Rng::seed_from_u64(3)).unwrap();
    assert_eq!(
        params.get("action_embedding").unwrap().dims(),
        &[ACTIONS + 2, cfg.action_dim]
    );
}

#[test]
fn only_a_policy_with_proposal_depth_reads_the_depth_column() {
    let dev = Device::Cpu;
    let data = store(1, 7);
    let steps = batch_tensors(&data, &[0], 1.0, &dev).unwrap().steps;
    // The same steps with every proposal's depth moved.
    let shifted = {
        let (n, k, w) = steps.boxes.dims3().unwrap();
        let mut v: Vec<f32> = steps.boxes.flatten_all().unwrap().to_vec1().unwrap();
        for row in v.chunks_mut(w) {
            row[BOX_FEATURES - 1] += 1.0;
        }
        StepBatch {
            boxes: Tensor::from_vec(v, (n, k, w), &dev).unwrap(),
            ..steps.clone()
        }
    };
    let encode = |cfg: &PolicyConfig, b: &StepBatch| -> Vec<f32> {
        let (p, _) = DdnPolicy::init(cfg, &dev, &mut ChaCha8Rng::seed_from_u64(4)).unwrap();
        p.encode::<ChaCha8Rng>(b, None)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap()
    };
    let without = tiny_cfg();
    assert_eq!(without.box_inputs(), BOX_FEATURES - 1);
    // Written as before the field existed, so earlier run folders keep their identity.
    let json = serde_json::to_value(&without).unwrap();
    assert!(json.get("proposal_depth").is_none() && json.get("blocked_move").is_some());
    assert_eq!(encode(&without, &steps), encode(&without, &shifted));
    let with = tiny_blocked_cfg();
    assert_eq!(with.box_inputs(), BOX_FEATURES);
    assert_ne!(encode(&with, &steps), encode(&with, &shifted));
    let (_, params) = DdnPolicy::init(&with, &dev, &mut ChaCha8Rng::seed_from_u64(4)).unwrap();
    assert_eq!(
        params.get("token.0.weight").unwrap().dims(),
        &[with.d_model, with.slot_dim + BOX_FEATURES]
    );
    // A configuration written before the field existed reads as without it.
    let mut json = serde_json::to_value(&with).unwrap();
    json.as_object_mut().unwrap().remove("proposal_depth");
    let back: PolicyConfig = serde_json::from_value(json).unwrap();
    assert!(!back.proposal_depth && back.blocked_move);
}

fn shape() -> StoreShape {
    StoreShape {
        k: 4,
        slot_dim: 6,
        global_dim: 3,
        demand_dim: 5,
    }
}

/// A trajectory whose label depends on its slot features (so a policy can learn it): the
/// expert turns left when the first slot's first feature is positive, else moves ahead,
/// and ends with Done. Some steps have no proposals at all.
fn trajectory(rng: &mut ChaCha8Rng, id: usize) -> StoredTrajectory {
    let s = shape();
    let len = rng.random_range(3..9);
    let mut slots = Vec::new();
    let mut boxes = Vec::new();
    let mut labels = Vec::new();
    for step in 0..len {
        let real = if step % 4 == 3 {
            0
        } else {
            rng.random_range(1..=s.k)
        };
        let mut f = vec![0f32; s.k * s.slot_dim];
        let mut b = vec![0f32; s.k * BOX_FEATURES];
        for j in 0..real {
            for v in &mut f[j * s.slot_dim..(j + 1) * s.slot_dim] {
                *v = rng.random_range(-1.0..1.0);
            }
            b[j * BOX_FEATURES..(j + 1) * BOX_FEATURES].copy_from_slice(&[
                0.1,
                0.1,
                0.5,
                0.6,
                rng.random_range(0.05..1.0),
                0.3,
                0.4 + 0.1 * j as f32,
            ]);
        }
        labels.push(if step + 1 == len {
            5
        } else if real > 0 && f[0] > 0.0 {
            1
        } else {
            0
        });
        slots.extend(to_f16_bits(&f));
        boxes.extend(b);
    }
    let prev = std::iter::once(START_ACTION as u8)
        .chain(labels[..len - 1].iter().copied())
        .collect();
    StoredTrajectory {
        id: format!("t/{id}"),
        demand: (0..s.demand_dim)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect(),
        labels,
        prev,
        slots: slots.into(),
        boxes,
        // The last step's scene says "here" (its first global feature is 3), so Done is
        // learnable.
        global: (0..len * s.global_dim)
            .map(|i| {
                if i == (len - 1) * s.global_dim {
                    3.0
                } else {
                    rng.random_range(-1.0..1.0)
                }
            })
            .collect(),
        in_view: None,
    }
}

fn store(n: usize, seed: u64) -> FeatureStore {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    FeatureStore {
        shape: shape(),
        trajectories: (0..n).map(|i| trajectory(&mut rng, i)).collect(),
    }
}

#[test]
fn every_variable_gets_a_gradient_through_the_sequence_and_the_lstm() {
    let dev = Device::Cpu;
    let mut data = store(5, 1);
    // A blocked move among the previous actions, as DAgger's rollouts record them.
    data.trajectories[0].prev[1] = super::model::BLOCKED_MOVE as u8;
    let (policy, params) =
        DdnPolicy::init(&tiny_blocked_cfg(), &dev, &mut ChaCha8Rng::seed_from_u64(0)).unwrap();
    let idx: Vec<usize> = (0..5).collect();
    let batch = batch_tensors(&data, &idx, 2.0, &dev).unwrap();
    let (b, t) = (batch.b, batch.t);
    let logits = policy
        .forward_sequences(
            &batch.steps,
            &batch.layout,
            b,
            t,
            Some(&mut ChaCha8Rng::seed_from_u64(3)),
        )
        .unwrap();
    assert_eq!(logits.dims(), [b, t, ACTIONS]);
    let logp = candle_nn::ops::log_softmax(&logits.reshape((b * t, ACTIONS)).unwrap(), 1).unwrap();
    let loss = (logp * batch.targets)
        .unwrap()
        .sum_all()
        .unwrap()
        .neg()
        .unwrap();
    let grads = loss.backward().unwrap();
    assert_eq!(
        missing_gradients(&params, &grads).unwrap(),
        Vec::<String>::new()
    );
}

#[test]
fn stepping_matches_the_sequence_forward_and_empty_frames_are_finite() {
    let dev = Device::Cpu;
    let data = store(1, 2);
    let (policy, _) =
        DdnPolicy::init(&tiny_cfg(), &dev, &mut ChaCha8Rng::seed_from_u64(0)).unwrap();
    let batch = batch_tensors(&data, &[0], 1.0, &dev).unwrap();
    let steps = batch.steps.clone();
    let seq: Vec<Vec<f32>> = policy
        .forward_sequences::<ChaCha8Rng>(&batch.steps, &batch.layout, batch.b, batch.t, None)
        .unwrap()
        .squeeze(0)
        .unwrap()
        .to_vec2()
        .unwrap();
    let mut state = policy.start_state(1).unwrap();
    for (i, row) in seq.iter().enumerate() {
        let one = |x: &Tensor| x.narrow(0, i, 1).unwrap();
        let batch = StepBatch {
            slots: one(&steps.slots),
            boxes: one(&steps.boxes),
            mask: one(&steps.mask),
            global: one(&steps.global),
            demand: one(&steps.demand),
            prev_action: one(&steps.prev_action),
        };
        let (logits, next) = policy.step(&batch, &state).unwrap();
        state = next;
        let got: Vec<f32> = logits.flatten_all().unwrap().to_vec1().unwrap();
        for (a, b) in got.iter().zip(row) {
            assert!(a.is_finite());
            assert!((a - b).abs() < 1e-5, "step {i}: {got:?} vs {row:?}");
        }
    }
    // Step 3 of every trajectory has no proposal: the "nothing" token keeps it finite.
    assert!(seq.len() > 3);
}

#[test]
fn shards_round_trip_and_refuse_other_inputs() {
    let dir = tempfile::tempdir().unwrap();
    let data = store(3, 4);
    let path = shard_path(dir.path(), 0);
    write_shard(&path, "id-a", shape(), &data.trajectories).unwrap();
    let (s, back) = read_shard(&path, "id-a").unwrap();
    assert_eq!(s, shape());
    assert_eq!(back, data.trajectories);
    let e = read_shard(&path, "id-b").unwrap_err().to_string();
    assert!(
        e.contains("shard-0000.safetensors") && e.contains("id-a") && e.contains("id-b"),
        "{e}"
    );
    // A damaged file names itself.
    std::fs::write(&path, b"not a shard").unwrap();
    let e = read_shard(&path, "id-a").unwrap_err().to_string();
    assert!(
        e.contains("shard-0000") && e.contains("not a feature shard"),
        "{e}"
    );
}

#[test]
fn a_shard_of_the_format_before_the_proposals_depth_reads_with_depth_zero() {
    use safetensors::tensor::{Dtype, SafeTensors, TensorView};
    let dir = tempfile::tempdir().unwrap();
    let data = store(2, 8);
    let path = shard_path(dir.path(), 0);
    write_shard(&path, "id-a", shape(), &data.trajectories).unwrap();
    // The same shard as the previous release wrote it: six box features, format /2.
    let bytes = std::fs::read(&path).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let (_, header) = SafeTensors::read_metadata(&bytes).unwrap();
    let mut meta = header.metadata().clone().unwrap();
    meta.insert("format".to_owned(), "ddn-features/2".to_owned());
    let boxes = st.tensor("boxes").unwrap();
    let six: Vec<u8> = boxes
        .data()
        .chunks(4 * BOX_FEATURES)
        .flat_map(|b| b[..4 * (BOX_FEATURES - 1)].to_vec())
        .collect();
    let mut dims = boxes.shape().to_vec();
    dims[2] = BOX_FEATURES - 1;
    let mut tensors = vec![(
        "boxes".to_owned(),
        TensorView::new(Dtype::F32, dims, &six).unwrap(),
    )];
    for (name, t) in st.tensors() {
        if name != "boxes" {
            tensors.push((name, t));
        }
    }
    std::fs::write(
        &path,
        safetensors::serialize(tensors, Some(meta.clone())).unwrap(),
    )
    .unwrap();
    let (_, back) = read_shard(&path, "id-a").unwrap();
    for (b, t) in back.iter().zip(&data.trajectories) {
        for (got, want) in b
            .boxes
            .chunks(BOX_FEATURES)
            .zip(t.boxes.chunks(BOX_FEATURES))
        {
            assert_eq!(got[..BOX_FEATURES - 1], want[..BOX_FEATURES - 1]);
            assert_eq!(got[BOX_FEATURES - 1], 0.0);
        }
        assert_eq!(b.slots, t.slots);
    }
    // Any other format is named.
    meta.insert("format".to_owned(), "ddn-features/9".to_owned());
    let tensors: Vec<(String, TensorView<'_>)> = st.tensors();
    std::fs::write(&path, safetensors::serialize(tensors, Some(meta)).unwrap()).unwrap();
    let e = read_shard(&path, "id-a").unwrap_err().to_string();
    assert!(
        e.contains("ddn-features/9") && e.contains("ddn-features/3"),
        "{e}"
    );
}

#[test]
fn a_store_is_built_once_and_resumed_shard_by_shard() {
    let dir = tempfile::tempdir().unwrap();
    let n = SHARD_TRAJECTORIES + 5;
    let data = store(n, 5);
    let calls = std::sync::atomic::AtomicUsize::new(0);
    let compute = |r: std::ops::Range<usize>| {
        calls.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        Ok(data.trajectories[r].to_vec())
    };
    let build = || {
        build_store(
            dir.path(),
            "x",
            shape(),
            n,
            SlotStorage::Memory,
            &compute,
            &|_| {},
        )
    };
    let a = build().unwrap();
    assert_eq!(calls.load(std::sync::atomic::Ordering::SeqCst), 2);
    // Lose the second shard (an interrupted precompute): only it is computed again.
    std::fs::remove_file(shard_path(dir.path(), 1)).unwrap();
    let b = build().unwrap();
    assert_eq!(calls.load(std::sync::atomic::Ordering::SeqCst), 3);
    assert_eq!(a.trajectories, b.trajectories);
    assert_eq!(a.trajectories, data.trajectories);
    let e = build_store(
        dir.path(),
        "y",
        shape(),
        n,
        SlotStorage::Disk,
        &compute,
        &|_| {},
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("made from other inputs"), "{e}");
}

/// The store of `n` trajectories already in `dir`, read without computing anything.
fn found_store(dir: &std::path::Path, n: usize, storage: SlotStorage) -> FeatureStore {
    let never = |_: std::ops::Range<usize>| -> crate::error::Result<Vec<StoredTrajectory>> {
        panic!("every file is there")
    };
    build_store(dir, "x", shape(), n, storage, &never, &|_| {}).unwrap()
}

#[test]
fn slots_left_on_disk_give_the_held_store_batch_for_batch() {
    let dir = tempfile::tempdir().unwrap();
    let n = SHARD_TRAJECTORIES + 7;
    let data = store(n, 8);
    let compute = |r: std::ops::Range<usize>| Ok(data.trajectories[r].to_vec());
    // Computed on disk (written, then read back from the file) and found on disk.
    let computed = build_store(
        dir.path(),
        "x",
        shape(),
        n,
        SlotStorage::Disk,
        &compute,
        &|_| {},
    )
    .unwrap();
    let found = found_store(dir.path(), n, SlotStorage::Disk);
    let held = found_store(dir.path(), n, SlotStorage::Memory);
    for store in [&computed, &found] {
        assert!(store.trajectories.iter().all(|t| !t.slots.is_held()));
        assert_eq!(store.trajectories, data.trajectories);
    }
    assert!(held.trajectories.iter().all(|t| t.slots.is_held()));
    for (t, want) in found.trajectories.iter().zip(&data.trajectories) {
        assert_eq!(t.slots.len(), want.slots.len());
        assert_eq!(t.slots.held().unwrap(), want.slots);
        assert_eq!(t.slots.bits().unwrap(), want.slots.bits().unwrap());
    }
    // A batch across both shards is the same tensors, bit for bit.
    let idx = [3, SHARD_TRAJECTORIES + 6, 0, SHARD_TRAJECTORIES];
    let dev = Device::Cpu;
    let (a, b) = (
        batch_tensors(&held, &idx, 2.0, &dev).unwrap(),
        batch_tensors(&found, &idx, 2.0, &dev).unwrap(),
    );
    let bits = |t: &Tensor| -> Vec<u32> {
        t.flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
            .into_iter()
            .map(f32::to_bits)
            .collect()
    };
    assert_eq!(bits(&a.steps.slots), bits(&b.steps.slots));
    assert_eq!(bits(&a.steps.boxes), bits(&b.steps.boxes));
    assert_eq!(bits(&a.targets), bits(&b.targets));
    assert_eq!(a.weight.to_bits(), b.weight.to_bits());
    // A shard cut short under an open store: its batch names the file.
    let path = shard_path(dir.path(), 1);
    std::fs::OpenOptions::new()
        .write(true)
        .open(&path)
        .unwrap()
        .set_len(100)
        .unwrap();
    let e = batch_tensors(&found, &[SHARD_TRAJECTORIES + 6], 2.0, &dev)
        .unwrap_err()
        .to_string();
    assert!(e.contains("shard-0001.safetensors"), "{e}");
    // Its first shard still reads, and values equal across storage.
    batch_tensors(&found, &[0], 2.0, &dev).unwrap();
    assert_eq!(Slots::from(vec![1u16, 2, 3]), Slots::Memory(vec![1, 2, 3]));
}

#[test]
fn a_store_built_in_shards_is_the_unsharded_store_file_for_file() {
    let (whole, parts) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let n = 3 * SHARD_TRAJECTORIES + 5;
    let data = store(n, 5);
    let compute = |r: std::ops::Range<usize>| Ok(data.trajectories[r].to_vec());
    let a = build_store(
        whole.path(),
        "x",
        shape(),
        n,
        SlotStorage::Memory,
        &compute,
        &|_| {},
    )
    .unwrap();
    let mut held = 0;
    for s in crate::shard::Shard::all(3) {
        held += build_store_shard(parts.path(), "x", shape(), n, s, &compute, &|_| {}).unwrap();
    }
    assert_eq!(held, n);
    for i in 0..4 {
        let (x, y) = (shard_path(whole.path(), i), shard_path(parts.path(), i));
        assert_eq!(
            std::fs::read(x).unwrap(),
            std::fs::read(y).unwrap(),
            "file {i}"
        );
    }
    // Reading the sharded folder computes nothing.
    let b = found_store(parts.path(), n, SlotStorage::Disk);
    assert_eq!(a.trajectories, b.trajectories);
}

fn train_cfg() -> PolicyTrainConfig {
    PolicyTrainConfig {
        epochs: 30,
        batch: 8,
        lr: 1e-2,
        warmup: 2,
        seed: 9,
        inflection_weighting: true,
        aux_weight: 0.0,
    }
}

#[test]
fn a_blocked_move_needs_a_policy_with_the_collision_bit() {
    let dev = Device::Cpu;
    let mut data = store(3, 2);
    data.trajectories[1].prev[2] = super::model::BLOCKED_MOVE as u8;
    let e = PolicyTrainer::new(&tiny_cfg(), train_cfg(), data.clone(), "fp".into(), &dev)
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains(&format!("trajectory {} step 2", data.trajectories[1].id))
            && e.contains("blocked_move"),
        "{e}"
    );
    PolicyTrainer::new(&tiny_blocked_cfg(), train_cfg(), data, "fp".into(), &dev).unwrap();
}

#[test]
fn training_lowers_the_loss_and_resumes_bit_for_bit() {
    let dev = Device::Cpu;
    let data = store(24, 6);
    let mut a =
        PolicyTrainer::new(&tiny_cfg(), train_cfg(), data.clone(), "fp".into(), &dev).unwrap();
    let before = offline_scores(a.policy(), &data, &dev).unwrap().loss;
    while !a.finished() {
        a.step().unwrap();
    }
    let scores = offline_scores(a.policy(), &data, &dev).unwrap();
    let (after, acc) = (scores.loss, scores.accuracy);
    assert!(scores.recall[5] > 0.5, "{scores:?}");
    assert!(after < before * 0.8, "loss {before} -> {after}");
    assert!(acc > 0.5, "accuracy {acc}");

    // Pause half way, save, resume in a new trainer: the same bits at the end.
    let dir = tempfile::tempdir().unwrap();
    let ck = dir.path().join("checkpoint.safetensors");
    // b and c share one store (as DAgger's rounds do) instead of each holding a copy.
    let shared = Arc::new(data.clone());
    let on_shared = || {
        PolicyTrainer::new(
            &tiny_cfg(),
            train_cfg(),
            Arc::clone(&shared),
            "fp".into(),
            &dev,
        )
        .unwrap()
    };
    let mut b = on_shared();
    let half = b.total_steps() / 2;
    while b.steps_done() < half {
        b.step().unwrap();
    }
    b.save_checkpoint(&ck).unwrap();
    let mut c = on_shared();
    assert!(std::ptr::eq(b.data(), &*shared) && std::ptr::eq(c.data(), &*shared));
    // A trainer turned into its policy lets go of the store, and its weights are its own.
    let (_, b_params) = b.into_policy();
    assert_eq!(Arc::strong_count(&shared), 2);
    assert_ne!(b_params.export().unwrap(), a.params().export().unwrap());
    c.resume(&ck).unwrap();
    while !c.finished() {
        c.step().unwrap();
    }
    assert_eq!(a.params().export().unwrap(), c.params().export().unwrap());
    assert_eq!(a.log(), c.log());

    // Another data fingerprint or config is refused, naming the file.
    let mut d =
        PolicyTrainer::new(&tiny_cfg(), train_cfg(), data.clone(), "other".into(), &dev).unwrap();
    let e = d.resume(&ck).unwrap_err().to_string();
    assert!(
        e.contains("checkpoint.safetensors") && e.contains("fingerprint"),
        "{e}"
    );

    // The weights alone load back to the same outputs.
    let w = dir.path().join("best.safetensors");
    save_policy(&w, a.policy().config(), a.params()).unwrap();
    let loaded = load_policy(&w, &dev).unwrap();
    assert_eq!(offline_scores(&loaded, &data, &dev).unwrap().loss, after);
    let e = load_policy(&ck, &dev).unwrap_err().to_string();
    assert!(e.contains("checkpoint.safetensors"), "{e}");
}

#[test]
fn a_store_of_other_sizes_and_bad_configs_are_refused() {
    let dev = Device::Cpu;
    let mut cfg = tiny_cfg();
    cfg.slot_dim = 7;
    let e = PolicyTrainer::new(&cfg, train_cfg(), store(2, 1), "fp".into(), &dev)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("slots 6") && e.contains("7"), "{e}");
    let mut cfg = tiny_cfg();
    cfg.heads = 3;
    let e = DdnPolicy::init(&cfg, &dev, &mut ChaCha8Rng::seed_from_u64(0))
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("heads 3"), "{e}");
    assert!(PolicyConfig::preset("huge", 1, 1, 1, 1).is_err());
}

/// `data` with each trajectory's demand input the bag of an instruction that decides its
/// labels ("go left": RotateLeft at every step, "go ahead": MoveAhead) and no previous
/// action to copy, so only a policy that reads the words can imitate it.
fn worded(mut data: FeatureStore) -> (FeatureStore, super::words::Vocabulary) {
    let texts: Vec<&str> = (0..data.trajectories.len())
        .map(|i| if i % 2 == 0 { "Go left." } else { "go ahead" })
        .collect();
    let vocab = super::words::Vocabulary::from_texts(texts.iter().copied()).unwrap();
    for (t, text) in data.trajectories.iter_mut().zip(&texts) {
        let label = if text.contains("left") { 1 } else { 0 };
        t.labels = vec![label; t.labels.len()];
        t.prev = vec![START_ACTION as u8; t.labels.len()];
    }
    let ids: Vec<String> = data.trajectories.iter().map(|t| t.id.clone()).collect();
    let pairs: Vec<(&str, &str)> = ids.iter().map(String::as_str).zip(texts).collect();
    vocab.bag_store(&mut data, &pairs).unwrap();
    assert_eq!(data.shape.demand_dim, vocab.len());
    // The store's order is checked.
    let mut swapped = pairs.clone();
    swapped.swap(0, 1);
    let e = vocab
        .bag_store(&mut data.clone(), &swapped)
        .unwrap_err()
        .to_string();
    assert!(e.contains("other trajectories"), "{e}");
    (data, vocab)
}

/// A policy reading bags of `vocabulary` words, wider than [`tiny_cfg`]: at tokens of 8 the
/// policy often fails to learn a label from its demand input at all (the loss stays at
/// ln 2 for 200 epochs, text feature or words alike), at 32 it learns it every time.
fn tiny_words_cfg(vocab: &super::words::Vocabulary) -> PolicyConfig {
    PolicyConfig {
        d_model: 32,
        ffn_dim: 64,
        lstm_hidden: 32,
        words: Some(vocab.config(16)),
        ..tiny_blocked_cfg()
    }
}

#[test]
fn a_policy_without_the_text_encoder_learns_from_the_words_through_its_own_mlp() {
    let dev = Device::Cpu;
    let (data, vocab) = worded(store(24, 6));
    let cfg = tiny_words_cfg(&vocab);
    assert_eq!(cfg.demand_input(), vocab.len());
    // Every variable gets a gradient, the words MLP's included.
    let (policy, params) = DdnPolicy::init(&cfg, &dev, &mut ChaCha8Rng::seed_from_u64(0)).unwrap();
    assert!(params.get("words.0.weight").is_some() && params.get("words.1.weight").is_some());
    let idx: Vec<usize> = (0..6).collect();
    let batch = batch_tensors(&data, &idx, 2.0, &dev).unwrap();
    let logits = policy
        .forward_sequences(
            &batch.steps,
            &batch.layout,
            batch.b,
            batch.t,
            Some(&mut ChaCha8Rng::seed_from_u64(3)),
        )
        .unwrap();
    let loss = (logits.reshape((batch.b * batch.t, ACTIONS)).unwrap() * &batch.targets)
        .unwrap()
        .sum_all()
        .unwrap();
    let grads = loss.backward().unwrap();
    assert_eq!(
        missing_gradients(&params, &grads).unwrap(),
        Vec::<String>::new()
    );
    // The other weights of a seed are those of the same policy reading the text feature.
    let plain_cfg = PolicyConfig {
        words: None,
        ..cfg.clone()
    };
    let (_, plain) = DdnPolicy::init(&plain_cfg, &dev, &mut ChaCha8Rng::seed_from_u64(0)).unwrap();
    let plain = plain.export().unwrap();
    let worded_params = params.export().unwrap();
    for (name, v) in &plain {
        assert_eq!(worded_params.get(name), Some(v), "{name}");
    }
    // A demand feature where the bags belong is refused, naming both widths.
    let e = PolicyTrainer::new(&cfg, train_cfg(), store(2, 1), "fp".into(), &dev)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("demand 5"), "{e}");
    let e = policy
        .encode::<ChaCha8Rng>(
            &batch_tensors(&store(1, 1), &[0], 1.0, &dev).unwrap().steps,
            None,
        )
        .unwrap_err()
        .to_string();
    assert!(
        e.contains(&format!("{}-d bags of words", vocab.len())),
        "{e}"
    );

    // The labels follow the instruction alone; the policy learns them from the bags.
    let long = PolicyTrainConfig {
        epochs: 60,
        ..train_cfg()
    };
    let mut t = PolicyTrainer::new(&cfg, long, data.clone(), "fp".into(), &dev).unwrap();
    while !t.finished() {
        t.step().unwrap();
    }
    let scores = offline_scores(t.policy(), &data, &dev).unwrap();
    assert!(scores.accuracy > 0.9, "{scores:?}");
    // With every bag emptied it cannot tell the instructions apart.
    let mut blank = data.clone();
    for tr in &mut blank.trajectories {
        tr.demand = vec![0.0; 3];
    }
    let blind = offline_scores(t.policy(), &blank, &dev).unwrap();
    assert!(
        blind.accuracy < scores.accuracy - 0.2,
        "{blind:?} {scores:?}"
    );
    // Written with its vocabulary size; read back the same.
    let json = serde_json::to_string(&cfg).unwrap();
    let words = format!(
        "\"words\":{{\"vocabulary\":3,\"hidden\":16,\"fingerprint\":\"{}\"}}",
        vocab.fingerprint()
    );
    assert!(json.contains(&words), "{json}");
    assert_eq!(serde_json::from_str::<PolicyConfig>(&json).unwrap(), cfg);
    assert!(
        serde_json::to_value(tiny_cfg())
            .unwrap()
            .get("words")
            .is_none()
    );
}

/// In-view targets for [`store`]: 1 where a step's second global feature is positive.
fn in_view_of(data: &FeatureStore) -> Vec<Vec<u8>> {
    let g = data.shape.global_dim;
    data.trajectories
        .iter()
        .map(|t| {
            (0..t.len())
                .map(|j| u8::from(t.global[j * g + 1] > 0.0))
                .collect()
        })
        .collect()
}

#[test]
fn the_in_view_head_gets_gradients_and_learns_its_targets() {
    use super::train::{in_view_loss, in_view_targets, offline_scores_and_in_view};
    let dev = Device::Cpu;
    let data = store(24, 6);
    let labels = in_view_of(&data);
    let cfg = PolicyConfig {
        d_model: 32,
        ffn_dim: 64,
        lstm_hidden: 32,
        aux_in_view: true,
        ..tiny_blocked_cfg()
    };
    // Every variable gets a gradient from the two losses, the head's included.
    let (policy, params) = DdnPolicy::init(&cfg, &dev, &mut ChaCha8Rng::seed_from_u64(0)).unwrap();
    assert_eq!(params.get("aux_in_view.weight").unwrap().dims(), &[1, 32]);
    let idx: Vec<usize> = (0..6).collect();
    let batch = batch_tensors(&data, &idx, 2.0, &dev).unwrap();
    let (logits, aux) = policy
        .forward_with_aux(
            &batch.steps,
            &batch.layout,
            batch.b,
            batch.t,
            Some(&mut ChaCha8Rng::seed_from_u64(3)),
        )
        .unwrap();
    let aux = aux.unwrap();
    assert_eq!(aux.dims(), &[batch.valid]);
    let y = in_view_targets(&labels, &idx, &dev).unwrap();
    let loss = ((logits.reshape((batch.b * batch.t, ACTIONS)).unwrap() * &batch.targets)
        .unwrap()
        .sum_all()
        .unwrap()
        + in_view_loss(&aux, &y).unwrap())
    .unwrap();
    let grads = loss.backward().unwrap();
    assert_eq!(
        missing_gradients(&params, &grads).unwrap(),
        Vec::<String>::new()
    );
    // The loss is the binary cross-entropy, computed stably.
    let x = Tensor::new(&[-40f32, -1.0, 0.0, 2.0, 40.0], &dev).unwrap();
    let t = Tensor::new(&[0f32, 1.0, 1.0, 0.0, 1.0], &dev).unwrap();
    let naive: f32 = [
        (-40f32, 0f32),
        (-1.0, 1.0),
        (0.0, 1.0),
        (2.0, 0.0),
        (40.0, 1.0),
    ]
    .iter()
    .map(|&(x, t)| {
        let p = 1.0 / (1.0 + (-f64::from(x)).exp());
        -(f64::from(t) * p.max(1e-300).ln() + (1.0 - f64::from(t)) * (1.0 - p).max(1e-300).ln())
            as f32
    })
    .sum::<f32>()
        / 5.0;
    let stable = in_view_loss(&x, &t).unwrap().to_scalar::<f32>().unwrap();
    assert!((stable - naive).abs() < 1e-4, "{stable} {naive}");
    // The other weights of a seed are those of the same policy without the head, and a
    // configuration without it is written as before.
    let plain_cfg = PolicyConfig {
        aux_in_view: false,
        ..cfg.clone()
    };
    let (plain_policy, plain) =
        DdnPolicy::init(&plain_cfg, &dev, &mut ChaCha8Rng::seed_from_u64(0)).unwrap();
    let with = params.export().unwrap();
    for (name, v) in &plain.export().unwrap() {
        assert_eq!(with.get(name), Some(v), "{name}");
    }
    assert!(
        serde_json::to_value(&plain_cfg)
            .unwrap()
            .get("aux_in_view")
            .is_none()
    );
    assert_eq!(
        offline_scores_and_in_view(&plain_policy, &data, Some(&labels), &dev)
            .unwrap()
            .1,
        None
    );

    // The head and its loss go together; the targets must fit the data.
    let weighted = PolicyTrainConfig {
        aux_weight: 1.0,
        epochs: 60,
        ..train_cfg()
    };
    for (model, tc) in [(&cfg, train_cfg()), (&plain_cfg, weighted.clone())] {
        let e = PolicyTrainer::new(model, tc, data.clone(), "fp".into(), &dev)
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("go together"), "{e}");
    }
    let mut short = labels.clone();
    short[3].pop();
    let e = PolicyTrainer::new(&cfg, weighted.clone(), data.clone(), "fp".into(), &dev)
        .unwrap()
        .with_in_view(short)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("trajectory t/3"), "{e}");
    let mut no_targets =
        PolicyTrainer::new(&cfg, weighted.clone(), data.clone(), "fp".into(), &dev).unwrap();
    assert!(
        no_targets
            .step()
            .unwrap_err()
            .to_string()
            .contains("with_in_view")
    );

    // Trained, the head tells the in-view steps from the others far above the majority.
    let mut t = PolicyTrainer::new(&cfg, weighted, data.clone(), "fp".into(), &dev)
        .unwrap()
        .with_in_view(labels.clone())
        .unwrap();
    let first = t.step().unwrap();
    assert!(first.aux_loss.is_some());
    while !t.finished() {
        t.step().unwrap();
    }
    let s = offline_scores_and_in_view(t.policy(), &data, Some(&labels), &dev)
        .unwrap()
        .1
        .unwrap();
    let majority = s.positives.max(1.0 - s.positives);
    assert!(s.accuracy > majority + 0.2, "{s:?}");
    assert!(t.log().last().unwrap().aux_loss.unwrap() < first.aux_loss.unwrap());
}

#[test]
fn shards_keep_in_view_targets_and_refuse_a_mix() {
    let dir = tempfile::tempdir().unwrap();
    let mut data = store(3, 5);
    for t in &mut data.trajectories {
        t.in_view = Some((0..t.len()).map(|i| (i % 2) as u8).collect());
    }
    let path = shard_path(dir.path(), 0);
    write_shard(&path, "id", shape(), &data.trajectories).unwrap();
    let (_, back) = read_shard(&path, "id").unwrap();
    assert_eq!(back, data.trajectories);
    // Targets of the wrong length, or some trajectories with and some without, are refused.
    let mut short = data.trajectories.clone();
    short[1].in_view.as_mut().unwrap().pop();
    let e = write_shard(&path, "id", shape(), &short)
        .unwrap_err()
        .to_string();
    assert!(e.contains(&short[1].id), "{e}");
    let mut mixed = data.trajectories.clone();
    mixed[2].in_view = None;
    let e = write_shard(&path, "id", shape(), &mixed)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("2 of its 3 trajectories have in-view targets"),
        "{e}"
    );
    // The shard on disk is still the one written first.
    assert_eq!(read_shard(&path, "id").unwrap().1, data.trajectories);
}
