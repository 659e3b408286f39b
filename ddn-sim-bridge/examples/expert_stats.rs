//! Plans expert trajectories to random object types in generated houses and prints the
//! expert's work counters: `cargo run --release -p ddn-sim-bridge --example expert_stats`.

use std::sync::Arc;

use ddn_sim_bridge::{
    Expert, ExpertConfig, GeneratorConfig, PreparedHouse, generate_house, targets_of,
};
use rand::{RngExt, SeedableRng};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut expert = Expert::new(ExpertConfig::default())?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let t0 = std::time::Instant::now();
    let mut plans = 0;
    for seed in 0..40u64 {
        let house = Arc::new(generate_house(seed, &GeneratorConfig::default())?);
        let prepared = PreparedHouse::new(house.clone())?;
        let start = ddn_sim_bridge::conformance::a_start(&house)?.pose;
        let types = house.object_types();
        for _ in 0..5 {
            let t = types[rng.random_range(0..types.len())];
            if expert
                .plan(&prepared, start, &targets_of(&house, &[t]))
                .is_ok()
            {
                plans += 1;
            }
        }
    }
    let s = expert.stats();
    println!(
        "{} searches ({plans} plans) in {:.2} s: {:.0} expansions and {:.1} goal renders per search",
        s.searches,
        t0.elapsed().as_secs_f64(),
        s.expansions as f64 / s.searches as f64,
        s.renders as f64 / s.searches as f64
    );
    Ok(())
}
