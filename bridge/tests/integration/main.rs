//! The integration tests of this crate, one module per area, linked into one
//! test binary (one link of the dependency set instead of one per file).

#[path = "support/app_recording.rs"]
mod app_recording;
mod avp_interop;
#[path = "support/avp_server.rs"]
mod avp_server;
mod common;
#[path = "support/figures.rs"]
mod figures;
mod fuzz;
mod mcap_log;
mod tracking;
mod zenoh_interop;
