//! The integration tests of this crate, one module per area, linked into one
//! test binary (one link of the dependency set instead of one per file).

mod common;
mod kinematics;
mod panda;
