//! # ddn-policy
//!
//! The agents of Demand-Driven Navigation (DDN): the `Agent` trait, the baselines (random,
//! the A*-following oracle, frontier-based exploration), the learned policy (a transformer
//! over per-object attribute tokens queried by the demand and the global image feature,
//! then an LSTM) trained by imitation of A* experts, and the rollout loop that turns an
//! episode into a `ddn-metrics` episode record.
//!
//! It depends on `ddn-sim-bridge`, `ddn-attribute`, `ddn-grounding` and `ddn-metrics`.
//!
//! **Status:** not built yet; nothing in it pretends to work. The design is issue #4 of the
//! tracker.
#![warn(missing_docs)]
