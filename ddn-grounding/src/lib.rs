//! # ddn-grounding
//!
//! The visual-grounding step of Demand-Driven Navigation (DDN): when the agent calls Done,
//! a classifier over the candidate boxes of the final frame (their attribute features under
//! the demand) picks the box that satisfies the demand; `ddn-metrics` then judges it
//! (IoU > 0.5 with a satisfying object's box).
//!
//! It depends on `ddn-attribute` (features) and `ddn-metrics` (boxes).
//!
//! **Status:** not built yet; nothing in it pretends to work.
#![warn(missing_docs)]
