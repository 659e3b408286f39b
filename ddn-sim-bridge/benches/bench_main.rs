//! Criterion benches of ddn-sim-bridge: steps without rendering, rendered frames at 300×300
//! and 128×128, house generation, and the per-house preparation (lattice + triangles).

use std::hint::black_box;
use std::sync::Arc;

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use ddn_sim_bridge::{
    Action, CameraConfig, EmbeddedSim, EpisodeStart, Frame, GeneratorConfig, HouseSplit,
    PreparedHouse, Renderer, SimConfig, Simulator, conformance, generate_house,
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
    let mut sim = EmbeddedSim::new(
        SimConfig {
            render: false,
            ..SimConfig::default()
        },
        prepared,
    )
    .expect("sim");
    let mut g = c.benchmark_group("step_no_render");
    const N: u64 = 10_000;
    g.throughput(Throughput::Elements(N));
    g.bench_function("10k_steps", |b| {
        b.iter(|| {
            sim.reset(&EpisodeStart {
                pose,
                max_steps: u32::MAX,
            })
            .expect("reset");
            for k in 0..N as usize {
                let out = sim.step(WALK[k % WALK.len()]).expect("step");
                black_box(out.success());
            }
        })
    });
    g.finish();
}

/// A fixed tour of 48 poses through the house (a walk with turns and looks), so every run
/// renders the same mix of views whatever the number of iterations.
fn tour(prepared: &PreparedHouse, start: ddn_sim_bridge::Pose) -> Vec<ddn_sim_bridge::Pose> {
    let mut sim = EmbeddedSim::new(
        SimConfig {
            render: false,
            ..SimConfig::default()
        },
        prepared.clone(),
    )
    .expect("sim");
    sim.reset(&EpisodeStart {
        pose: start,
        max_steps: u32::MAX,
    })
    .expect("reset");
    let mut poses = Vec::new();
    let mut k = 0usize;
    while poses.len() < 48 {
        let out = sim.step(WALK[k % WALK.len()]).expect("step");
        if !out.success() && WALK[k % WALK.len()] == Action::MoveAhead {
            sim.step(Action::RotateRight).expect("step");
        }
        poses.push(sim.pose().expect("pose"));
        k += 1;
    }
    poses
}

fn frames(c: &mut Criterion) {
    let (prepared, pose) = setup(5);
    let poses = tour(&prepared, pose);
    let mut g = c.benchmark_group("render_frame");
    for (size, culling) in [(300u32, true), (128, true), (300, false), (128, false)] {
        let cam = CameraConfig::with_size(size, size);
        let mut renderer = Renderer::new(cam).expect("renderer");
        renderer.set_occlusion_culling(culling);
        let mut frame = Frame::new(&cam);
        let name = if culling {
            "rgb_depth_ids"
        } else {
            "rgb_depth_ids_no_culling"
        };
        g.throughput(Throughput::Elements(1));
        g.bench_with_input(BenchmarkId::new(name, size), &size, |b, _| {
            let mut k = 0usize;
            b.iter(|| {
                renderer.render(&prepared.scene, &poses[k % poses.len()], &mut frame);
                k += 1;
                black_box(frame.ids[0])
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

/// The expert's work: whole A* searches (goal tests included) to random object types, and
/// one goal test alone (ids only, at the expert's 64×64, inside a target's rectangle).
fn expert(c: &mut Criterion) {
    use ddn_sim_bridge::{Expert, ExpertConfig, targets_of};
    let mut searches = Vec::new();
    for seed in 0..8u64 {
        let (prepared, start) = setup(HouseSplit::Train.seed(seed));
        let types = prepared.house.object_types();
        for k in 0..5 {
            let t = types[(k * 7 + seed as usize) % types.len()];
            searches.push((prepared.clone(), start, targets_of(&prepared.house, &[t])));
        }
    }
    let mut g = c.benchmark_group("expert");
    g.throughput(Throughput::Elements(1));
    let mut ex = Expert::new(ExpertConfig::default()).expect("expert");
    let mut i = 0usize;
    g.bench_function("plan", |b| {
        b.iter(|| {
            let (prepared, start, targets) = &searches[i % searches.len()];
            i += 1;
            black_box(ex.plan(prepared, *start, targets).is_ok())
        })
    });
    // A goal test from the start pose of each search, at the first target's rectangle.
    let cam = ExpertConfig::default().camera;
    let mut renderer = Renderer::new(cam).expect("renderer");
    let tests: Vec<_> = searches
        .iter()
        .filter_map(|(prepared, start, targets)| {
            let o = &prepared.house.objects[*targets.first()?];
            let r = 0.5 * (o.size[0].powi(2) + o.size[1].powi(2) + o.size[2].powi(2)).sqrt();
            let rect = renderer.sphere_rect(start, o.center, r)?;
            Some((prepared.clone(), *start, rect))
        })
        .collect();
    let mut j = 0usize;
    g.bench_function("goal_test_ids_64", |b| {
        b.iter(|| {
            let (prepared, pose, rect) = &tests[j % tests.len()];
            j += 1;
            black_box(renderer.render_ids(&prepared.scene, pose, *rect).rect())
        })
    });
    g.finish();
}

criterion_group!(benches, steps, frames, houses, expert);
criterion_main!(benches);
