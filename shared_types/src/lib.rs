//! Every message that crosses a process boundary in pickcell, and the catalogue of services that
//! carry them.
//!
//! This crate is data only: `#[repr(C)]` structs with stable iceoryx2 type names, so that a client
//! in another language (the iceoryx2 Python binding, C, C++) can attach to a running cell when it
//! declares the same type name, size and alignment. `docs/services.md` lists every field's offset.
//!
//! Conventions: SI units (metres, radians, seconds); timestamps are CLOCK_MONOTONIC nanoseconds
//! (`*_ns`); rigid transforms are row-major 4 × 4 matrices named `a_from_b` (they map coordinates
//! in frame `b` into frame `a`). Every derived message carries a [`StageStamp`]: the cycle id and
//! capture time of the frame it derives from, and its stage's start and end times.

pub mod catalogue;
mod messages;

pub use messages::*;

/// Row-major 4 × 4 identity, the neutral value for every `a_from_b` field.
pub const IDENTITY_4X4: [f64; 16] = [
    1.0, 0.0, 0.0, 0.0, //
    0.0, 1.0, 0.0, 0.0, //
    0.0, 0.0, 1.0, 0.0, //
    0.0, 0.0, 0.0, 1.0,
];
