//! Criterion benches of ddn-sim-bridge: steps without rendering, rendered frames at 300×300
//! and 128×128, house generation, and the per-house preparation (lattice + triangles).

use std::hint::black_box;
use std::sync::Arc;

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use ddn_sim_bridge::{
    Action, CameraConfig, EmbeddedSim, GeneratorConfig, HouseSplit, PreparedHouse, SimConfig,
    Simulator, conformance, generate_house,
};

fn setup(seed: u64) -> (PreparedHouse, ddn_sim_bridge::Pose) {
    let house = Arc::new(generate_house(seed, &GeneratorConfig::default()).expect("house"));
    let start = conformance::a_start(&house).expect("start");
    (PreparedHouse::new(house).expect("prepared"), start.pose)
}

/// A walk that keeps moving: forward, turning when blocked, looking around now and then.
const WALK: [Action; 8] = [
    Action::MoveAhead,
    Action::MoveAhead,
    Action::RotateRight,
    Action::MoveAhead,
    Action::LookDown,
    Action::MoveAhead,
    Action::LookUp,
    Action::RotateLeft,
];

fn steps(c: &mut Criterion) {
    let (prepared, pose) = setup(5);
    let mut sim = EmbeddedSim::new(SimConfig {
        render: false,
        ..SimConfig::default()
    })
    .expect("sim");
    let mut g = c.benchmark_group("step_no_render");
    const N: u64 = 10_000;
    g.throughput(Throughput::Elements(N));
    g.bench_function("10k_steps", |b| {
        b.iter(|| {
            sim.reset_prepared(&prepared, pose, u32::MAX)
                .expect("reset");
            for k in 0..N as usize {
                let out = sim.step(WALK[k % WALK.len()]).expect("step");
                black_box(out.success);
            }
        })
    });
    g.finish();
}

fn frames(c: &mut Criterion) {
    let (prepared, pose) = setup(5);
    let mut g = c.benchmark_group("render_frame");
    for size in [300u32, 128] {
        let cam = CameraConfig::with_size(size, size);
        let mut sim = EmbeddedSim::new(SimConfig {
            camera: cam,
            render: true,
        })
        .expect("sim");
        sim.reset_prepared(&prepared, pose, u32::MAX)
            .expect("reset");
        g.throughput(Throughput::Elements(1));
        g.bench_with_input(BenchmarkId::new("rgb_depth_ids", size), &size, |b, _| {
            let mut k = 0usize;
            b.iter(|| {
                // Every step renders a new pose (rotations always change the view).
                let a = if k.is_multiple_of(3) {
                    Action::MoveAhead
                } else {
                    Action::RotateRight
                };
                k += 1;
                let out = sim.step(a).expect("step");
                black_box(out.observation.frame.map(|f| f.ids[0]));
            })
        });
    }
    g.finish();
}

fn houses(c: &mut Criterion) {
    let cfg = GeneratorConfig::default();
    let mut g = c.benchmark_group("house");
    g.throughput(Throughput::Elements(1));
    let mut i = 0u64;
    g.bench_function("generate", |b| {
        b.iter(|| {
            i += 1;
            black_box(generate_house(HouseSplit::Train.seed(i % 1000), &cfg).expect("house"))
        })
    });
    let houses: Vec<_> = (0..16)
        .map(|s| Arc::new(generate_house(s, &cfg).expect("house")))
        .collect();
    let mut j = 0usize;
    g.bench_function("prepare_lattice_and_scene", |b| {
        b.iter(|| {
            j += 1;
            black_box(PreparedHouse::new(houses[j % houses.len()].clone()).expect("prepared"))
        })
    });
    g.finish();
}

criterion_group!(benches, steps, frames, houses);
criterion_main!(benches);
