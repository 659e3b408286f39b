//! Criterion benches of ddn-attribute: text-encoding throughput of all-MiniLM-L6-v2 (run
//! scripts/fetch-models.sh first; the bench is skipped without the weights).

use std::hint::black_box;
use std::path::PathBuf;

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use ddn_attribute::{BertTextEncoder, TextEncoder};

fn encode(c: &mut Criterion) {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("..")
        .join(ddn_attribute::DEFAULT_MODEL_DIR);
    let enc = match BertTextEncoder::load(&dir) {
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
    g.finish();
}

criterion_group!(benches, encode);
criterion_main!(benches);
