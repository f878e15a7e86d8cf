//! A progress bar for the long stages (learner steps, CVAE iterations, ensemble epochs),
//! drawn by `indicatif` only when stderr is a terminal; elsewhere the stages' periodic log
//! lines say the same. `COBIMO_NO_PROGRESS=1` turns it off.

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressState, ProgressStyle};

pub struct Progress {
    bar: ProgressBar,
}

impl Progress {
    /// A bar to `total` that starts at `first` (a resumed run's step); none is drawn where
    /// stderr is not a terminal.
    pub fn new(total: u64, first: u64) -> Progress {
        let on = std::io::IsTerminal::is_terminal(&std::io::stderr())
            && std::env::var_os("COBIMO_NO_PROGRESS").is_none();
        let target = if on {
            ProgressDrawTarget::stderr_with_hz(2)
        } else {
            ProgressDrawTarget::hidden()
        };
        let bar = ProgressBar::with_draw_target(Some(total), target);
        bar.set_style(
            ProgressStyle::with_template("  [{bar:30}] {pos}/{len} {rate}, {eta} left")
                .expect("a valid template")
                .with_key("rate", |s: &ProgressState, w: &mut dyn std::fmt::Write| {
                    let _ = write!(w, "{:.1}/s", s.per_sec());
                })
                .progress_chars("=> "),
        );
        bar.set_position(first);
        bar.reset_eta();
        Progress { bar }
    }

    /// A bar that is never drawn (a stage with no known end).
    pub fn hidden() -> Progress {
        Progress {
            bar: ProgressBar::hidden(),
        }
    }

    pub fn draw(&mut self, step: u64) {
        self.bar.set_position(step);
    }

    /// Runs `f` (a log line) with the bar taken off the screen, then redraws it.
    pub fn suspend<R>(&self, f: impl FnOnce() -> R) -> R {
        self.bar.suspend(f)
    }

    pub fn finish(&self) {
        self.bar.finish_and_clear();
    }
}
