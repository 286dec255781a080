//! Progress of a run's long inner stages — hyperparameter fits, Newton steps, passes over `grf`'s
//! local maps — on the one bar the CLI shows for the run.
//!
//! Why a process-wide handle instead of a bar passed down: the stages sit several calls below the
//! CLI (fit → Newton → regression → local-map rows) in functions that tests and benches call too.
//! The CLI [`attach`]es its bar for the method stage; library code reports through [`stage`]
//! (no count: a spinner with the elapsed time) and [`pass`] (a count: a bar with an ETA). Without
//! an attached bar both do nothing (library use, tests, `--quiet`, stderr not a terminal: the bar
//! is hidden then). The handle is per thread: the stages report from the thread that runs the
//! method (their parallel parts do not report), and tests running side by side do not see each
//! other's bars.

use std::cell::RefCell;

use indicatif::{ProgressBar, ProgressStyle};

thread_local! {
    static BAR: RefCell<Option<ProgressBar>> = const { RefCell::new(None) };
}

/// While alive, [`stage`] and [`pass`] draw on the attached bar.
pub struct Attached(());

impl Drop for Attached {
    fn drop(&mut self) {
        BAR.with(|b| *b.borrow_mut() = None);
    }
}

/// Draw the inner stages on `bar` until the returned guard is dropped.
pub fn attach(bar: &ProgressBar) -> Attached {
    BAR.with(|b| *b.borrow_mut() = Some(bar.clone()));
    Attached(())
}

fn current() -> Option<ProgressBar> {
    BAR.with(|b| b.borrow().clone())
}

/// A stage without a count: `msg` beside a spinner and the time the bar has run.
pub fn stage(msg: impl Into<String>) {
    if let Some(bar) = current() {
        bar.set_style(
            ProgressStyle::with_template("{spinner} {msg} ({elapsed})").expect("static template"),
        );
        bar.set_message(msg.into());
        bar.enable_steady_tick(std::time::Duration::from_millis(250));
    }
}

/// A counted pass of `len` units: `msg`, a bar, the rate and an ETA. Returns the bar to advance
/// (hidden when none is attached).
pub fn pass(msg: impl Into<String>, len: u64, unit: &str) -> ProgressBar {
    let Some(bar) = current() else {
        return ProgressBar::hidden();
    };
    bar.set_style(
        ProgressStyle::with_template(&format!(
            "{{msg}} [{{bar:30}}] {{pos}}/{{len}} {unit} (eta {{eta}}, {{elapsed}} so far)"
        ))
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .progress_chars("=> "),
    );
    bar.set_position(0);
    bar.set_length(len);
    bar.set_message(msg.into());
    bar.reset_eta();
    bar
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn passes_draw_on_the_attached_bar_and_nothing_without_one() {
        // Without a bar: a hidden one.
        assert!(pass("x", 3, "rows").is_hidden());
        let bar = ProgressBar::hidden();
        {
            let _a = attach(&bar);
            let p = pass("grf regression 1", 7, "rows");
            p.inc(2);
            assert_eq!((bar.length(), bar.position()), (Some(7), 2));
            assert_eq!(bar.message(), "grf regression 1");
            stage("fitting");
            assert_eq!(bar.message(), "fitting");
        }
        assert!(current().is_none(), "detached when the guard drops");
    }
}
