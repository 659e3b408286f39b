//! The perception front end on a synthetic frame: proposals (box, objectness, a 384-d
//! text-space embedding) and the global feature. Untrained weights here; a trained
//! checkpoint comes from `ddn train perception`:
//! `cargo run --release -p ddn-grounding --example perceive`.

use ddn_grounding::{FrontEnd, FrontEndConfig, Perception, RgbImage};
use rand::SeedableRng;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let (fe, params) = FrontEnd::init(
        &FrontEndConfig::new(384),
        &candle_core::Device::Cpu,
        &mut rng,
    )?;
    // A 300 × 300 frame: a grey floor with a bright square on it.
    let (w, h) = (300u32, 300u32);
    let mut data = vec![90u8; (w * h * 3) as usize];
    for y in 120..180 {
        for x in 100..160 {
            let i = ((y * w + x) * 3) as usize;
            data[i..i + 3].copy_from_slice(&[220, 60, 40]);
        }
    }
    let frame = RgbImage::new(w, h, data)?;
    let t0 = std::time::Instant::now();
    let percept = fe.perceive(&frame)?;
    println!(
        "{} parameters; {} proposals (at most {}), global feature of {} in {:.1} ms",
        params.num_params(),
        percept.proposals.len(),
        fe.k(),
        percept.global.len(),
        t0.elapsed().as_secs_f64() * 1e3
    );
    for p in percept.proposals.iter().take(3) {
        println!(
            "  box {:?} objectness {:.3} embedding dim {}",
            p.bbox,
            p.objectness,
            p.embedding.len()
        );
    }
    Ok(())
}
