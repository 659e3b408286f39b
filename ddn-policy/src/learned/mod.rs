//! The learned DDN agent: the policy network ([`model`]), what it reads each step
//! ([`features`]), the feature store its training reads ([`store`]), behaviour cloning
//! ([`train`]), the data it learns from and the closed-loop checks ([`prepare`]: expert
//! trajectories through the encoders, DAgger rollouts, validation episodes), the agent
//! that runs it in evaluation ([`agent`]), the visual-grounding selector's frames and
//! wrapper ([`grounding`]), and a modular agent that keeps the method's recognition and
//! walks by a map instead of the policy ([`explore`], beyond the paper).
//!
//! Each step, the frame goes through the perception front end (k = 16 proposals with
//! 384-d text-space embeddings and a global feature: 64 pooled features and, with the
//! depth head, 16 values of predicted log-depth); each proposal's embedding goes
//! with the demand's MiniLM feature through the attribute module to a 512-d attribute
//! feature (L2-normalised), and its attribute score (the cosine with the attribute feature
//! of the demand's own text in the object slot) is computed. The policy turns each proposal
//! into a token, fuses the tokens, reads them with a query made of the demand and the global
//! feature, and feeds the result with the previous action to a 2-layer LSTM and a six-way
//! head. The previous action tells a blocked MoveAhead from one that moved
//! ([`PolicyConfig::blocked_move`]), and [`prepare::Behaviour`] summarises how an agent
//! moves (blocked moves, positions visited), which is how the policy that walked into
//! walls was found.
//!
//! **What is frozen.** The text encoder, the front end and the attribute module are frozen
//! during policy training; only the policy learns. The paper fine-tunes everything, but on
//! this CPU the encoders cost far more than the policy (the front end's backward pass alone
//! is about 6× its forward), so their outputs are computed once per trajectory step into a
//! [`store`] and every epoch reads them back. Consequences for the ablations: *w/o attr
//! pretrain* is a randomly initialised attribute module that also stays frozen, so it
//! measures what the contrastive pretraining puts into the features (not how well the
//! policy could train the module from scratch); *w/o attr transformer* uses a frozen
//! pretrained `mlp` module; *no attribute module* feeds the frozen embeddings themselves;
//! *w/o text encoder* ([`words`]) replaces the demand feature the policy's query reads with
//! a learned MLP over a bag of the training instructions' words, trained with the policy,
//! while the attribute module keeps reading the text feature (the paper's BERT feeds the
//! policy, its attribute module reads CLIP's text tower), so it trains on the method's own
//! feature store.
//!
//! **Beyond the paper: the in-view head** ([`PolicyConfig::aux_in_view`]). Behaviour
//! cloning labels the Done decision once a trajectory, at its last step. An auxiliary head
//! on each step's fused output predicts whether an object that satisfies the demand shows
//! in the frame ([`prepare::in_view_labels`]: at least [`prepare::IN_VIEW_PIXELS`] pixels of
//! the simulator's instance ids, any distance), trained by binary cross-entropy beside the
//! actions ([`train::PolicyTrainConfig::aux_weight`]), so every step teaches the fusion
//! what the Done decision and the approach need to see. The targets are privileged and
//! exist in training only; acting never reads the head. Its weights are drawn after all
//! others, so every other weight of a seed is that of the same policy without it.
//!
//! **Beyond the paper: the Done gate** ([`agent::DoneGate`]). At acting time only, a
//! policy's Done can be made to stand only where the frame holds a proposal of high enough
//! attribute score (and, with a depth head, near enough by its predicted depth); a refused
//! Done becomes the policy's most likely move. A gate may also set a Done probability at
//! which the agent stops although a move is more likely (`p=`: a policy imitating one Done
//! a trajectory from few trajectories may never make Done its argmax). It reads the
//! agent's own perception and the policy's own output, no privileged fact, and its
//! thresholds are chosen with `ddn validate --done-gate`.
//!
//! **Sizes.** Preset `quick`: tokens of 64, one fusion layer, LSTM of 128 (0.39 M
//! parameters); `paper`: tokens of 128, two fusion layers, LSTM of 256 (1.54 M). The paper's
//! policy is wider, but a behaviour-cloning step of 16 trajectories costs about 0.2 s
//! (quick) on this CPU and the data are a few thousand trajectories, so the narrow
//! widths keep a run within minutes while keeping every stage of the architecture.

pub mod agent;
pub mod explore;
pub mod features;
pub mod grounding;
pub mod model;
pub mod prepare;
pub mod store;
pub mod train;
pub mod words;

pub use agent::{
    Acting, DdnAgent, DdnModels, DemandFeatures, DemandTable, DoneGate, done_probability,
};
pub use explore::{ExploreAgent, ExploreConfig, ExploreModels};
pub use features::{SlotKind, StepEncoder, StepFeatures};
pub use grounding::{Grounded, Grounder, LearnedStop, Proposals};
pub use model::{DdnPolicy, PolicyConfig, StepBatch, WordsConfig};
pub use words::Vocabulary;

#[cfg(test)]
mod tests;
