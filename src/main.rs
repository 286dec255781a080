//! The `fieldmap` binary: parse, run, print errors with their whole context chain.

use std::process::ExitCode;

use clap::{CommandFactory, FromArgMatches};

/// Huge pages for the large grids' vectors (`fieldmap::alloc`'s docs: half the run time of a big
/// tile went to page faults).
#[global_allocator]
static GLOBAL: fieldmap::alloc::HugePages = fieldmap::alloc::HugePages;

fn main() -> ExitCode {
    let matches = fieldmap_cli::Cli::command().get_matches();
    if let Some((verb, msg)) = fieldmap_cli::ignored_flags(&matches) {
        // The error with the verb's own usage line.
        let mut cmd = fieldmap_cli::Cli::command();
        cmd.build();
        let sub = cmd
            .find_subcommand_mut("map")
            .and_then(|m| m.find_subcommand_mut(verb))
            .expect("map's verbs exist");
        sub.error(clap::error::ErrorKind::ArgumentConflict, msg)
            .exit();
    }
    let cli = fieldmap_cli::Cli::from_arg_matches(&matches).unwrap_or_else(|e| e.exit());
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
            ExitCode::from(exit_code(&e))
        }
    }
}

/// The exit status of a failed run (README, "Exit codes"), from the first library or I/O error
/// in the chain: 65 (EX_DATAERR) for malformed input data, 66 (EX_NOINPUT) for an input that does
/// not exist, 2 for parameters out of their domain (as clap for a bad command line), 1 for the
/// rest (I/O, GPU, …), 75 (EX_TEMPFAIL) for a tile job whose tiles must run another round before
/// it merges; a chain of messages only is the command line's own checks (`--bounds takes
/// 4 numbers`): 2. 130 is the shell's for Ctrl-C, which ends a run by the signal.
fn exit_code(e: &anyhow::Error) -> u8 {
    use fieldmap::error::Error;
    for cause in e.chain() {
        match cause.downcast_ref::<Error>() {
            Some(Error::Parse { .. }) => return 65,
            Some(Error::Io { error, .. }) if error.kind() == std::io::ErrorKind::NotFound => {
                return 66;
            }
            Some(Error::Param(_) | Error::Grid(_)) => return 2,
            Some(Error::Pending(_)) => return 75,
            Some(_) => return 1,
            None if cause.is::<std::io::Error>() => return 1,
            None => {}
        }
    }
    2
}

use fieldmap::cli as fieldmap_cli;
