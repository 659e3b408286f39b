//! # ddn-sim-bridge
//!
//! The environment side of Demand-Driven Navigation (DDN): the `Simulator` trait (actions,
//! poses, observations, step outcomes, in plain Rust types without candle), the embedded
//! simulator that reproduces AI2-THOR's navigation semantics as DDN uses them (procedural
//! ProcTHOR-like houses, the ProcTHOR house-JSON loader, a CPU renderer, reachability and the
//! A* expert, episodes), and later the bridge to a real AI2-THOR process behind the same trait.
//!
//! It depends on `ddn-dataset` (object types, demands) and `ddn-metrics` (boxes and the facts
//! a judge needs); `ddn-policy` drives it.
//!
//! **Status:** not built yet. This crate holds no simulator today; nothing in it pretends to
//! work. The design is issue #3 (simulator) and issue #4 (experts, episodes) of the tracker.
#![warn(missing_docs)]
