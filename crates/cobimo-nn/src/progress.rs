//! A progress bar for the long stages (learner steps, CVAE iterations, ensemble epochs),
//! drawn only when stderr is a terminal; elsewhere the stages' periodic log lines say the
//! same. `COBIMO_NO_PROGRESS=1` turns it off.

use std::time::Instant;

/// A progress bar on a terminal (redrawn at most every half second); nothing otherwise,
/// where the periodic log lines say the same.
pub struct Progress {
    total: u64,
    first: u64,
    started: Instant,
    drawn: Option<Instant>,
    on: bool,
}

impl Progress {
    pub fn new(total: u64, first: u64) -> Progress {
        let on = std::io::IsTerminal::is_terminal(&std::io::stderr())
            && std::env::var_os("COBIMO_NO_PROGRESS").is_none();
        Progress {
            total,
            first,
            started: Instant::now(),
            drawn: None,
            on,
        }
    }

    pub fn draw(&mut self, step: u64) {
        if !self.on || self.drawn.is_some_and(|t| t.elapsed().as_millis() < 500) {
            return;
        }
        self.drawn = Some(Instant::now());
        let frac = step as f64 / self.total.max(1) as f64;
        let rate = (step - self.first) as f64 / self.started.elapsed().as_secs_f64().max(1e-9);
        let eta = (self.total - step) as f64 / rate.max(1e-9);
        let filled = (frac * 30.0) as usize;
        eprint!(
            "\r\x1b[K  [{}{}] {step}/{} {rate:.1} steps/s, {:.0} s left",
            "=".repeat(filled),
            " ".repeat(30 - filled.min(30)),
            self.total,
            eta
        );
    }

    /// Clears the bar's line so that a log line can be printed; the next draw redraws it.
    pub fn clear(&mut self) {
        if self.on && self.drawn.is_some() {
            eprint!("\r\x1b[K");
            self.drawn = None;
        }
    }

    pub fn finish(&self) {
        if self.on && self.drawn.is_some() {
            eprint!("\r\x1b[K");
        }
    }
}
