//! The `fieldmap` binary: parse, run, print errors with their whole context chain.

use std::process::ExitCode;

use clap::Parser;

fn main() -> ExitCode {
    let cli = fieldmap_cli::Cli::parse();
    match fieldmap_cli::run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            // A closed pipe (`fieldmap info | head`) is not an error, as for any Unix tool.
            if e.chain().any(|c| {
                c.downcast_ref::<std::io::Error>()
                    .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
            }) {
                return ExitCode::SUCCESS;
            }
            eprintln!("error: {e:#}");
            ExitCode::from(2)
        }
    }
}

use fieldmap::cli as fieldmap_cli;
