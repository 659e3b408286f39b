//! The attribute module on stand-in features (no weights needed): two objects under one
//! demand, and how close their attribute features are before training:
//! `cargo run --release -p ddn-attribute --example attribute_features`.
//! With the text encoder fetched (`ddn models fetch`), the inputs would be MiniLM
//! embeddings of the demand and the object names.

use candle_core::{Device, Tensor};
use ddn_attribute::{AttributeConfig, AttributeModule};
use rand::SeedableRng;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let device = Device::Cpu;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2023);
    let cfg = AttributeConfig::paper(384, 384);
    let (module, params) = AttributeModule::init(&cfg, &device, &mut rng)?;
    println!("paper attribute module: {} parameters", params.num_params());
    let demand = Tensor::randn(0f32, 1.0, (1, 384), &device)?;
    let objects = Tensor::randn(0f32, 1.0, (2, 384), &device)?;
    let feats = module.forward(&demand.repeat((2, 1))?, &objects)?;
    let v = feats.to_vec2::<f32>()?;
    let dot: f32 = v[0].iter().zip(&v[1]).map(|(a, b)| a * b).sum();
    let norm = |x: &[f32]| x.iter().map(|a| a * a).sum::<f32>().sqrt();
    println!(
        "attribute features {:?}; cosine of the two objects under the demand: {:.3}",
        feats.dims(),
        dot / (norm(&v[0]) * norm(&v[1]))
    );
    Ok(())
}
