//! Criterion benches of ddn-policy: A* expert plans per second, rollout steps per second
//! with rendering (the FBE* baseline, which renders and maps every step), and labelled
//! frames per second for perception.

use std::hint::black_box;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use ddn_policy::eval::{EpisodeListConfig, HouseSet, make_episode_lists};
use ddn_policy::learned::Proposals;
use ddn_policy::{FbeAgent, rollout};
use ddn_sim_bridge::{CameraConfig, Expert, ExpertConfig, SimConfig, targets_of};

fn benches(c: &mut Criterion) {
    let dataset = ddn_dataset::bundled().expect("dataset");
    let mut cfg = EpisodeListConfig::new(&dataset);
    cfg.per_setting = 16;
    cfg.houses_per_split = 16;
    let houses = HouseSet::generate(cfg.house_seeds(), &cfg.generator).expect("houses");
    let lists = make_episode_lists(&dataset, &cfg, &houses).expect("episodes");
    let episodes = &lists.episodes;

    let mut g = c.benchmark_group("expert");
    g.sample_size(10);
    g.throughput(Throughput::Elements(episodes.len() as u64));
    let mut expert = Expert::new(ExpertConfig::default()).expect("expert");
    g.bench_function("astar_plans", |b| {
        b.iter(|| {
            for e in episodes {
                let p = houses.get(&e.house).expect("house");
                let t = targets_of(&p.house, &e.satisfying_types);
                black_box(expert.plan(p, e.start, &t).ok());
            }
        })
    });
    g.finish();

    let mut g = c.benchmark_group("rollout");
    g.sample_size(10);
    let cam = CameraConfig::default();
    let cfg = SimConfig {
        camera: cam,
        render: true,
    };
    let few: Vec<_> = episodes.iter().take(8).collect();
    let mut sims: Vec<_> = few
        .iter()
        .map(|e| houses.simulator(&e.house, cfg).expect("sim"))
        .collect();
    let steps: u64 = few
        .iter()
        .zip(&mut sims)
        .map(|(e, sim)| {
            rollout(sim, e, &mut FbeAgent::new(cam, 0), 0, false)
                .expect("rollout")
                .actions
                .len() as u64
        })
        .sum();
    g.throughput(Throughput::Elements(steps));
    g.bench_function("fbe_steps_rendered_300", |b| {
        b.iter(|| {
            for (e, sim) in few.iter().zip(&mut sims) {
                black_box(rollout(sim, e, &mut FbeAgent::new(cam, 0), 0, false).expect("rollout"));
            }
        })
    });
    g.finish();
}

/// Labelled frames for perception: render, detect, label (both cores).
fn frames(c: &mut Criterion) {
    use ddn_policy::frames::{FrameConfig, sample_frames};
    let houses = HouseSet::generate(
        (0..8).map(|i| ddn_sim_bridge::HouseSplit::Train.seed(i)),
        &Default::default(),
    )
    .expect("houses");
    let mut g = c.benchmark_group("frames");
    g.sample_size(10);
    for size in [128u32, 300] {
        let mut cfg = FrameConfig::new(ddn_sim_bridge::HouseSplit::Train);
        cfg.camera = CameraConfig::with_size(size, size);
        cfg.houses = 8;
        g.throughput(Throughput::Elements(64));
        g.bench_function(format!("labelled_64_at_{size}"), |b| {
            b.iter(|| black_box(sample_frames(&houses, &cfg, 64).expect("frames")))
        });
    }
    g.finish();
}

/// The learned agent on 300 × 300 frames at its real sizes (weights drawn at random, which
/// gives the worst case of 16 proposals a frame): the step encoder (front end and the
/// paper attribute module over 16 proposals), one policy step of each preset, the whole
/// agent step, and a behaviour-cloning step of 16 trajectories of 15 steps.
fn learned(c: &mut Criterion) {
    use candle_core::Device;
    use ddn_attribute::{AttributeConfig, AttributeModule};
    use ddn_grounding::{FrontEnd, FrontEndConfig};
    use ddn_policy::learned::agent::step_batch;
    use ddn_policy::learned::store::{
        FeatureStore, SlotStorage, StoreShape, StoredTrajectory, build_store, to_f16_bits,
    };
    use ddn_policy::learned::train::{PolicyTrainConfig, PolicyTrainer, batch_tensors};
    use ddn_policy::learned::{
        DdnAgent, DdnModels, DdnPolicy, DemandTable, PolicyConfig, StepEncoder,
    };
    use ddn_policy::{Agent, Task};
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use std::sync::Arc;

    let dev = Device::Cpu;
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let (fe, _) = FrontEnd::init(&FrontEndConfig::new(384), &dev, &mut rng).expect("front end");
    // With the default box refiner, as `ddn train perception` trains it (its own seed, so
    // the other weights are those of the bench before it).
    let refiner = ddn_grounding::refine::BoxRefiner::init(
        &ddn_grounding::refine::RefinerConfig::default(),
        &dev,
        &mut ChaCha8Rng::seed_from_u64(7),
    )
    .expect("refiner")
    .0;
    let fe = fe.with_refiner(Some(refiner));
    let (module, _) =
        AttributeModule::init(&AttributeConfig::paper(384, 384), &dev, &mut rng).expect("module");
    let enc = StepEncoder::new(fe, Some(module), &dev).expect("encoder");
    let houses = HouseSet::generate(
        [ddn_sim_bridge::HouseSplit::Test.seed(0)],
        &Default::default(),
    )
    .expect("house");
    let house = ddn_sim_bridge::HouseRef::Seed(ddn_sim_bridge::HouseSplit::Test.seed(0));
    let mut sim = houses
        .simulator(
            &house,
            SimConfig {
                camera: CameraConfig::default(),
                render: false,
            },
        )
        .expect("sim");
    use ddn_sim_bridge::Simulator;
    let nav = &houses.get(&house).expect("house").nav;
    let (w, h, ox, oz) = nav.extent();
    let (ix, iz) = (0..w as i32 * h as i32)
        .map(|i| {
            (
                ox + w as i32 / 2 + i % w as i32 - w as i32 / 2,
                oz + i / w as i32,
            )
        })
        .find(|&(x, z)| nav.is_free(x, z))
        .expect("a free node");
    let pose = ddn_sim_bridge::Pose {
        ix,
        iz,
        yaw: 0,
        horizon: 0,
    };
    let mut obs = sim
        .reset(&ddn_sim_bridge::EpisodeStart {
            pose,
            max_steps: 100,
        })
        .expect("reset");
    obs.frame = Some(sim.current_frame().expect("frame"));
    let image = ddn_policy::frames::rgb_image(obs.frame.as_ref().expect("frame")).expect("image");
    let demand: Vec<f32> = (0..384)
        .map(|i| ((i * 7) % 13) as f32 / 13.0 - 0.5)
        .collect();

    let mut g = c.benchmark_group("learned");
    g.sample_size(20);
    g.throughput(Throughput::Elements(1));
    g.bench_function("step_encoder_300", |b| {
        b.iter(|| {
            black_box(
                enc.encode(std::slice::from_ref(&image), &demand)
                    .expect("features"),
            )
        })
    });
    let features = enc
        .encode(std::slice::from_ref(&image), &demand)
        .expect("features")
        .remove(0);
    for preset in ["quick", "paper"] {
        let cfg = PolicyConfig::preset(preset, 512, 384, enc.global_dim(), 16).expect("preset");
        let (policy, _) = DdnPolicy::init(&cfg, &dev, &mut rng).expect("policy");
        let state = policy.start_state(1).expect("state");
        g.bench_function(format!("policy_step_{preset}"), |b| {
            b.iter(|| {
                let batch = step_batch(&features, &demand, 0, 16, &dev).expect("batch");
                black_box(policy.step(&batch, &state).expect("step"))
            })
        });
    }
    let cfg = PolicyConfig::quick(512, 384, enc.global_dim(), 16);
    let (policy, _) = DdnPolicy::init(&cfg, &dev, &mut rng).expect("policy");
    let mut table = DemandTable::default();
    table.0.insert("I am thirsty.".into(), demand.clone());
    let models = Arc::new(
        DdnModels::new(
            enc,
            Proposals::Learned,
            policy,
            Arc::new(table),
            None,
            dev.clone(),
        )
        .expect("models"),
    );
    let mut agent = DdnAgent::new("ddn", models.clone());
    agent
        .reset(&Task {
            demand: "I am thirsty.",
            oracle: None,
        })
        .expect("reset");
    g.bench_function("agent_step_quick_300", |b| {
        b.iter(|| black_box(agent.act(&obs).expect("act")))
    });
    // The explorer's step (perception, the map from predicted depth, the frontier path and
    // the policy beside it for p=), past its first turn on the spot: acting on one frame
    // over and over, its map stays that of the frame's view (a Done test no frame passes).
    for (name, config) in [
        ("explore_step_300", "depth=0.01,approach=0.7"),
        ("explore_step_policy_300", "depth=0.01,p=0.5,approach=0.7"),
    ] {
        let config: ddn_policy::learned::ExploreConfig = config.parse().expect("config");
        let explorer = Arc::new(
            ddn_policy::learned::ExploreModels::new(
                models.clone(),
                None,
                CameraConfig::default(),
                config,
            )
            .expect("explorer"),
        );
        let mut agent = ddn_policy::learned::ExploreAgent::new("ddn-explore", explorer, 0);
        agent
            .reset(&Task {
                demand: "I am thirsty.",
                oracle: None,
            })
            .expect("reset");
        for _ in 0..16 {
            agent.act(&obs).expect("act");
        }
        g.bench_function(name, |b| {
            b.iter(|| black_box(agent.act(&obs).expect("act")))
        });
    }
    g.finish();

    let shape = StoreShape {
        k: 16,
        slot_dim: 512,
        global_dim: 64,
        demand_dim: 384,
    };
    let trajectories = (0..16)
        .map(|i| {
            let n = 15;
            let slots: Vec<f32> = (0..n * 16 * 512)
                .map(|_| rng.random_range(-0.1f32..0.1))
                .collect();
            StoredTrajectory {
                id: format!("t/{i}"),
                demand: demand.clone(),
                labels: (0..n).map(|j| (j % 6) as u8).collect(),
                prev: (0..n).map(|j| ((j + 5) % 7) as u8).collect(),
                slots: to_f16_bits(&slots).into(),
                // x0, y0, x1, y1, objectness, score and log-depth (BOX_FEATURES).
                boxes: (0..n * 16)
                    .flat_map(|_| [0.1, 0.1, 0.4, 0.5, 0.3, 0.2, 0.5])
                    .collect(),
                global: vec![0.1; n * 64],
                in_view: None,
            }
        })
        .collect();
    let store = FeatureStore {
        shape,
        trajectories,
    };
    // A batch's inputs assembled from held slots and from slots read out of the store's
    // shard files (the page cache serves them: the files were just written).
    let dir = tempfile::tempdir().expect("tempdir");
    let on_disk = build_store(
        dir.path(),
        "bench",
        shape,
        store.trajectories.len(),
        SlotStorage::Disk,
        &|r| Ok(store.trajectories[r].to_vec()),
        &|_| {},
    )
    .expect("store");
    let idx: Vec<usize> = (0..16).collect();
    let mut g = c.benchmark_group("learned_batch");
    g.throughput(Throughput::Elements(16 * 15));
    for (name, s) in [("held", &store), ("disk", &on_disk)] {
        g.bench_function(format!("batch_16x15_slots_{name}"), |b| {
            b.iter(|| black_box(batch_tensors(s, &idx, 2.0, &dev).expect("batch")))
        });
    }
    g.finish();

    let mut g = c.benchmark_group("learned_training");
    g.sample_size(10);
    g.throughput(Throughput::Elements(16 * 15));
    for preset in ["quick", "paper"] {
        let cfg = PolicyConfig::preset(preset, 512, 384, 64, 16).expect("preset");
        let tc = PolicyTrainConfig {
            epochs: 1_000_000,
            batch: 16,
            lr: 1e-3,
            warmup: 0,
            seed: 1,
            inflection_weighting: true,
            aux_weight: 0.0,
        };
        let mut trainer =
            PolicyTrainer::new(&cfg, tc, store.clone(), "bench".into(), &dev).expect("trainer");
        g.bench_function(format!("bc_step_16x15_{preset}"), |b| {
            b.iter(|| black_box(trainer.step().expect("step")))
        });
    }
    g.finish();
}

criterion_group!(all, benches, frames, learned);
criterion_main!(all);
