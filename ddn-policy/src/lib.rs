//! # ddn-policy
//!
//! The agents of Demand-Driven Navigation (DDN) and the loop that runs them: the [`Agent`]
//! trait (reset with the demand, act on observations, name a box at Done; each may fail with
//! the agent's own error type), the baselines
//! ([`RandomAgent`], the A*-following [`OracleAgent`] and frontier-based exploration with an
//! oracle recognizer, [`FbeAgent`], the paper's FBE*), the [`rollout`] loop that turns an
//! episode into a `ddn-metrics` record, the fixed episode lists ([`episodes`]), the evaluation
//! runner ([`eval`]): generic over the simulator (a factory makes one per episode's house),
//! parallel (rayon), deterministic for a seed, and resumable, in a locked run folder that
//! records what produced it ([`run`]), expert trajectories for imitation learning
//! ([`trajectory`]), labelled frames for training perception ([`frames`]), and the learned
//! DDN agent ([`learned`]): the policy network over attribute features of the perception
//! front end's proposals, its feature store, behaviour cloning and DAgger, and the
//! [`learned::DdnAgent`] that runs it with no privileged facts.
//!
//! Privileged facts are opt-in: only an agent whose [`Agent::privileged`] is true (the
//! starred baselines) is given [`Task::oracle`].
//!
//! It depends on `ddn-sim-bridge` (the simulator, episodes, the A* expert), `ddn-metrics`,
//! `ddn-attribute` (the attribute module and the neural-network toolkit) and
//! `ddn-grounding` (perception).
//!
//! ```
//! use std::sync::Arc;
//! use ddn_policy::{OracleAgent, rollout};
//! use ddn_sim_bridge::{EmbeddedSim, Expert, ExpertConfig, GeneratorConfig, HouseRef, PreparedHouse, SimConfig};
//!
//! let dataset = ddn_dataset::bundled()?;
//! let house = Arc::new(ddn_sim_bridge::generate_house(3, &GeneratorConfig::default())?);
//! let prepared = PreparedHouse::new(house.clone())?;
//! let mut expert = Expert::new(ExpertConfig::default())?;
//! let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(1);
//! let episode = (0..50)
//!     .find_map(|k| {
//!         ddn_sim_bridge::draw_episode(format!("demo/{k}"), ddn_metrics::Setting::SeenHouseSeenInstruction,
//!             HouseRef::Seed(3), &prepared, &dataset, &mut expert, &mut rng).ok()
//!     })
//!     .expect("a satisfiable episode");
//! let mut sim = EmbeddedSim::new(SimConfig { render: false, ..SimConfig::default() }, prepared)?;
//! let out = rollout(&mut sim, &episode, &mut OracleAgent::new(), 0, false)?;
//! let score = ddn_metrics::Judge::DDN.score(&out.record);
//! assert!(score.navigation);
//! assert!((score.spl - 1.0).abs() < 1e-6); // the oracle walks the shortest path
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
#![warn(missing_docs)]

mod agent;
mod baselines;
pub mod episodes;
mod error;
pub mod eval;
pub mod frames;
pub mod learned;
pub mod map;
mod rollout;
pub mod run;
pub mod shard;
pub mod trajectory;

pub use agent::{Agent, Oracle, Task};
pub use baselines::{FbeAgent, OracleAgent, OracleStop, RandomAgent};
pub use error::{PolicyError, Result};
pub use rollout::{Rollout, RolloutError, rollout};
