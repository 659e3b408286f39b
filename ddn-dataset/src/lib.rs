//! # ddn-dataset
//!
//! The language side of Demand-Driven Navigation (DDN, Wang et al., NeurIPS 2023): the
//! vocabulary of 109 object types, demand instructions with their world-grounding (WG:
//! demand → satisfying object types) and language-grounding (LG: demand → free-text object
//! names) mappings, and the splits — *seen* instructions train the navigation policy, *unseen*
//! ones test it, and three attribute splits train, validate and test the attribute module.
//!
//! It sits at the bottom of the ddn workspace: `ddn-attribute` learns the demand-conditioned
//! attribute space from the LG mappings of [`Split::AttributeTrain`], `ddn-sim-bridge` places
//! [`ObjectType`]s in houses and samples episodes whose demand is satisfiable there, and
//! `ddn-metrics` judges an episode against the WG mapping. The crate needs no candle.
//!
//! Two sources of data:
//! - [`bundled()`]: a default dataset written by the ddn developers and compiled in
//!   (original sentences; see [`bundled`](mod@bundled)).
//! - [`official::load`]: the official DDN dataset folder, with every consistency check and a
//!   [`Quirk`] for each oddity it holds; [`official::export`] writes any dataset in that layout.
//!
//! ```
//! use ddn_dataset::{ObjectType, Split};
//!
//! let ds = ddn_dataset::bundled()?;
//! let thirsty = ds
//!     .demands()
//!     .iter()
//!     .filter(|d| d.is_satisfied_by(ObjectType::Cup))
//!     .count();
//! assert!(thirsty >= 10);
//! assert_eq!(ds.split(Split::Unseen).count(), 300);
//! // The inverse index is what the official answer.json holds.
//! let inv = ds.inverse();
//! assert!(inv.demands_of(ObjectType::Cup).len() >= 10);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
#![deny(missing_docs)]

pub mod bundled;
mod dataset;
mod error;
pub mod generate;
pub mod hash;
pub mod io;
mod json;
mod object;
pub mod official;
mod stats;

pub use bundled::bundled;
pub use dataset::{Dataset, Demand, DemandId, InverseIndex, Quirk, Split, SplitSizes, Splits};
pub use error::{DatasetError, Result};
pub use object::{NUM_OBJECT_TYPES, ObjectType, camel_to_phrase};
pub use stats::{DatasetStats, STOP_WORDS, SplitCount};
