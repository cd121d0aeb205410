//! The matcher stage (Kaipa et al. §4.1).
pub mod features;
pub mod model;
