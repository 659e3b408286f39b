//! # ddn-attribute
//!
//! The core idea of Demand-Driven Navigation (DDN): a demand-conditioned attribute space.
//! A pretrained text encoder (all-MiniLM-L6-v2 through candle) embeds demands and object
//! names; the attribute module maps (demand feature, object feature) to an attribute feature
//! and is trained by demand-conditioned contrastive learning (InfoNCE) on the language-grounding
//! mappings of `ddn-dataset`'s attribute-train split. Because object features live in a space
//! shared by text and images, the same module later applies to object crops seen in the scene.
//!
//! It depends on `ddn-dataset`; `ddn-grounding` and `ddn-policy` consume its features.
//!
//! **Status:** not built yet. This crate holds no encoder and no module today; nothing in it
//! pretends to work. The design is issue #5 of the tracker.
#![warn(missing_docs)]
