//! The integration tests of this crate, one module per area, linked into one
//! test binary (one link of the dependency set instead of one per file).

mod app_recordings;
mod architecture;
mod bench_latency;
mod bench_sim;
mod checkpoint_hostile;
mod common;
mod dataset_cli;
mod dataset_crash;
mod dataset_hostile;
mod dataset_interop;
mod dataset_lerobot;
mod dataset_tui_tmux;
mod rapier_patch;
mod robot_cli;
mod sim_env;
mod sim_franka;
mod teleop;
mod teleop_avp;
mod teleop_console;
mod teleop_faults;
mod teleop_franka;
mod teleop_hardware;
mod teleop_view;
mod train_cli;
mod train_core;
mod train_franka;
mod train_gail;
