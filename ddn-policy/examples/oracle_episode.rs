//! Draws one episode in a generated house and runs the A*-following oracle on it through the
//! same rollout loop every agent uses: `cargo run --release -p ddn-policy --example oracle_episode`.

use std::sync::Arc;

use ddn_policy::{OracleAgent, rollout};
use ddn_sim_bridge::{
    EmbeddedSim, Expert, ExpertConfig, GeneratorConfig, HouseRef, PreparedHouse, SimConfig,
};
use rand::SeedableRng;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let dataset = ddn_dataset::bundled()?;
    let seed = 3;
    let house = Arc::new(ddn_sim_bridge::generate_house(
        seed,
        &GeneratorConfig::default(),
    )?);
    let prepared = PreparedHouse::new(house.clone())?;
    let mut expert = Expert::new(ExpertConfig::default())?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let episode = (0..50)
        .find_map(|k| {
            ddn_sim_bridge::draw_episode(
                format!("demo/{k}"),
                ddn_metrics::Setting::SeenHouseSeenInstruction,
                HouseRef::Seed(seed),
                &prepared,
                &dataset,
                &mut expert,
                &mut rng,
            )
            .ok()
        })
        .ok_or("no satisfiable episode in 50 draws")?;
    let cfg = SimConfig {
        render: false,
        ..SimConfig::default()
    };
    let mut sim = EmbeddedSim::new(cfg, prepared)?;
    let out = rollout(&mut sim, &episode, &mut OracleAgent::new(), 0, false)?;
    let score = ddn_metrics::Judge::DDN.score(&out.record);
    println!(
        "{:?} in house {seed}: {} steps, navigation {}, selection {}, SPL {:.2}",
        episode.demand, out.record.steps, score.navigation, score.selection, score.spl
    );
    Ok(())
}
