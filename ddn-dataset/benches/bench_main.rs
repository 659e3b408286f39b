//! Criterion benches of ddn-dataset: building the bundled dataset, statistics, and loading
//! the official folder when it is beside the repository.

use std::hint::black_box;
use std::path::PathBuf;

use criterion::{Criterion, criterion_group, criterion_main};
use ddn_dataset::DatasetStats;

fn bundled(c: &mut Criterion) {
    c.bench_function("bundled_parse_and_validate", |b| {
        b.iter(|| ddn_dataset::bundled().map(|d| black_box(d.demands().len())))
    });
    let ds = ddn_dataset::bundled().expect("bundled dataset");
    c.bench_function("stats_bundled", |b| {
        b.iter(|| DatasetStats::of(black_box(&ds)))
    });
}

fn official(c: &mut Criterion) {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/ddn-official-dataset");
    if !dir.join("instruction.json").is_file() {
        eprintln!(
            "official dataset not found at {}; bench skipped",
            dir.display()
        );
        return;
    }
    let mut group = c.benchmark_group("official");
    group.sample_size(10);
    group.bench_function("load_with_checks", |b| {
        b.iter(|| ddn_dataset::official::load(black_box(&dir)).map(|(d, _)| d.demands().len()))
    });
    group.finish();
}

criterion_group!(benches, bundled, official);
criterion_main!(benches);
