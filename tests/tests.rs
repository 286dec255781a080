//! The one integration-test binary (one link instead of many): each module is one area.

mod bags;
mod cli;
mod common;
mod dynamic;
mod jobs;
mod log_errors;
mod methods;
mod output_formats;
mod parity;
mod real_logs;
mod robot;
mod shaders;
