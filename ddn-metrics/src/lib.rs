//! # ddn-metrics
//!
//! How Demand-Driven Navigation (DDN) is judged. The simulator reports facts about the end
//! of an episode — which objects have pixels in the final frame, how far their centres are,
//! their boxes — in an [`EpisodeRecord`]; this crate turns them into the paper's numbers:
//!
//! - **navigation success**: Done was called while some object that satisfies the demand
//!   has at least one pixel in the frame and its centre within 1.5 m (planar distance);
//! - **selection success**: navigation success, and the predicted box has IoU > 0.5 with the
//!   box of one of those objects;
//! - **SPL** (Anderson et al. 2018): S · ℓ / max(ℓ, p) with planar path lengths;
//! - **NSR / NSPL / SSR** per setting (seen or unseen houses × seen or unseen instructions),
//!   as mean and sample standard deviation over seeds, in the paper's table layout;
//! - **paired comparisons** of two agents on the same episodes ([`paired`]): B − A with a
//!   95% interval and the exact McNemar test on the episodes only one of them solved.
//!
//! Types match exactly by default; [`TypeMatch::OfficialSubstring`] reproduces the
//! official code's substring rule for comparisons with published numbers.
//!
//! The crate has no dependency on the rest of ddn: `ddn-sim-bridge` fills records,
//! `ddn-policy` produces them in its rollout loop, `ddn-cli` prints and writes the tables.
//!
//! ```
//! use ddn_metrics::{BBox, EpisodeRecord, Judge, ObjectFact, ResultsTable, Setting, Summary};
//!
//! let record = EpisodeRecord {
//!     episode_id: "0".into(),
//!     setting: Setting::UnseenHouseUnseenInstruction,
//!     seed: 0,
//!     demand: "I am thirsty.".into(),
//!     satisfying_types: vec!["Cup".into(), "Mug".into()],
//!     called_done: true,
//!     steps: 9,
//!     objects: vec![ObjectFact {
//!         object_id: "Mug|surface|3|7".into(),
//!         object_type: "Mug".into(),
//!         distance_m: 1.2,
//!         in_frame: true,
//!         bbox: Some(BBox::new(100.0, 120.0, 140.0, 170.0)),
//!     }],
//!     predicted_box: Some(BBox::new(102.0, 118.0, 141.0, 168.0)),
//!     path: vec![[0.0, 0.0], [0.0, 0.25], [0.0, 0.5], [0.0, 0.75]],
//!     shortest_path_m: 0.5,
//!     failure: None,
//! };
//! let score = Judge::DDN.score(&record);
//! assert!(score.navigation && score.selection);
//! assert!((score.spl - 0.5 / 0.75).abs() < 1e-6);
//!
//! let summary = Summary::from_records([&record], Judge::DDN)?;
//! let mut table = ResultsTable::default();
//! table.push("example", summary);
//! assert!(table.to_markdown().contains("100.00(-)"));
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
#![deny(missing_docs)]

mod aggregate;
mod bbox;
mod error;
pub mod paired;
mod record;

pub use aggregate::{MeanStd, ResultsTable, SeedRates, SettingSummary, Summary};
pub use bbox::BBox;
pub use error::{MetricsError, Result};
pub use record::{EpisodeRecord, EpisodeScore, Judge, ObjectFact, Setting, TypeMatch};
