//! Criterion benches of ddn-metrics: judging and aggregating episode records.

use std::hint::black_box;

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use ddn_metrics::{BBox, EpisodeRecord, Judge, ObjectFact, Setting, Summary};

/// A plausible record: three candidate objects, a 40-pose path. `i` varies the outcome.
fn record(i: u64) -> EpisodeRecord {
    let near = (i % 7) as f32 * 0.4;
    EpisodeRecord {
        episode_id: i.to_string(),
        setting: Setting::ALL[(i % 4) as usize],
        seed: i % 3,
        demand: "I am thirsty.".into(),
        satisfying_types: vec!["Cup".into(), "Mug".into(), "Bottle".into()],
        called_done: !i.is_multiple_of(5),
        steps: 40,
        objects: (0..3)
            .map(|k| ObjectFact {
                object_id: format!("Mug|{k}"),
                object_type: ["Mug", "Cup", "Bowl"][k].into(),
                distance_m: near + k as f32,
                in_frame: !(i + k as u64).is_multiple_of(3),
                bbox: Some(BBox::new(100.0, 100.0, 140.0, 150.0 + k as f32)),
            })
            .collect(),
        predicted_box: Some(BBox::new(98.0, 101.0, 141.0, 149.0)),
        path: (0..40)
            .map(|s| [0.25 * (s / 2) as f32, 0.25 * (s / 3) as f32])
            .collect(),
        shortest_path_m: 3.0,
        failure: None,
    }
}

fn aggregate(c: &mut Criterion) {
    let mut group = c.benchmark_group("aggregate");
    group.sample_size(10);
    for n in [10_000u64, 1_000_000] {
        let records: Vec<EpisodeRecord> = (0..n).map(record).collect();
        group.throughput(Throughput::Elements(n));
        group.bench_with_input(BenchmarkId::new("summary", n), &records, |b, r| {
            b.iter(|| Summary::from_records(black_box(r), Judge::DDN))
        });
    }
    group.finish();
}

fn score(c: &mut Criterion) {
    let r = record(1);
    c.bench_function("score_one_record", |b| {
        b.iter(|| Judge::DDN.score(black_box(&r)))
    });
}

criterion_group!(benches, aggregate, score);
criterion_main!(benches);
