//! The domain of the cell, below every stage: what the stages exchange and reason about, with no
//! processes, no shared memory and no configuration. The matcher, the gate, the planner, the arm
//! and the supervisor all build on it, so none of them needs another stage's crate:
//!
//! - [`cloud`]: a view of one frame's points as every stage reads it;
//! - [`model`]: the part model as perception uses it (surface samples, sharp and silhouette
//!   edges, the collision mesh);
//! - [`grid`]: exact nearest-point queries over a frame's points (the scene index the scorer
//!   asks);
//! - [`visibility`]: what the camera would see of a part in a posture (the matcher's score and
//!   the gate's evidence);
//! - [`gripper`]: the parallel-jaw gripper's geometry;
//! - [`world`] and [`pick`]: the true scene as collision geometry and a pick executed against it
//!   (the simulation's ground truth, shared by the planner's check and the simulated arm);
//! - [`finepos`]: fine-positioning characterisations (§6.2) and the choice of strategy.
//!
//! The small accessors the stages call per pixel or per model point are `#[inline]`: they used to
//! live in the crate that calls them, and without it they would not be inlined across crates.

pub mod cloud;
pub mod finepos;
pub mod footprint;
pub mod grid;
pub mod gripper;
pub mod model;
pub mod pick;
pub mod support;
pub mod visibility;
pub mod world;
