//! Criterion benches of ddn-policy: A* expert plans per second, rollout steps per second
//! with rendering (the FBE* baseline, which renders and maps every step), and labelled
//! frames per second for perception.

use std::hint::black_box;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use ddn_policy::eval::{EpisodeListConfig, HouseSet, make_episode_lists};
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

criterion_group!(all, benches, frames);
criterion_main!(all);
