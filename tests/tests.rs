//! The one integration-test binary (one link instead of many): each module is one area.

mod log_errors;
mod output_formats;
