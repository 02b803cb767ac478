//! Progress for long runs: a live bar on a terminal, a periodic line (rate and ETA) in logs.

use indicatif::{ProgressBar, ProgressStyle};
use std::io::IsTerminal;
use std::time::{Duration, Instant};

const LINE_EVERY: Duration = Duration::from_secs(5);

pub struct Progress {
    bar: Option<ProgressBar>,
    label: String,
    unit: &'static str,
    total: u64,
    /// Units already done when this run started (a resumed run): the rate counts only this run's.
    baseline: u64,
    start: Instant,
    last_line: Instant,
}

impl Progress {
    /// Progress over `total` units (episodes, steps…) named `unit`.
    pub fn new(label: &str, total: u64, unit: &'static str) -> Progress {
        let bar = std::io::stderr().is_terminal().then(|| {
            let bar = ProgressBar::new(total);
            let template =
                format!("{label} [{{bar:30}}] {{pos}}/{{len}} {unit} {{per_sec}} ETA {{eta}} {{msg}}");
            bar.set_style(
                ProgressStyle::with_template(&template).expect("valid template").progress_chars("=> "),
            );
            bar
        });
        let now = Instant::now();
        Progress { bar, label: label.into(), unit, total, baseline: 0, start: now, last_line: now }
    }

    /// The same bar for a run resumed with `done` units already behind it.
    pub fn resumed_at(mut self, done: u64) -> Progress {
        self.baseline = done;
        if let Some(bar) = &self.bar {
            bar.set_position(done);
            bar.reset_eta();
        }
        self
    }

    /// Reports `done` units so far; `message` (loss, threat…) is computed only when shown.
    pub fn set(&mut self, done: u64, message: impl FnOnce() -> String) {
        match &self.bar {
            Some(bar) => {
                bar.set_position(done);
                if bar.elapsed().as_millis() % 4 == 0 {
                    bar.set_message(message());
                }
            }
            None if self.last_line.elapsed() >= LINE_EVERY => {
                self.last_line = Instant::now();
                eprintln!("{}", self.line(done, &message()));
            }
            None => {}
        }
    }

    fn line(&self, done: u64, message: &str) -> String {
        let secs = self.start.elapsed().as_secs_f64();
        let rate = done.saturating_sub(self.baseline) as f64 / secs.max(1e-9);
        let left = self.total.saturating_sub(done);
        // Before the first unit there is no rate to extrapolate from.
        let eta = match (left, rate > 0.0) {
            (0, _) => "0 s".to_string(),
            (_, true) => format!("{:.0} s", left as f64 / rate),
            (_, false) => "unknown".to_string(),
        };
        format!(
            "{}: {done}/{} {} ({:.0}%), {rate:.1} {}/s, ETA {eta} {message}",
            self.label,
            self.total,
            self.unit,
            100.0 * done as f64 / self.total.max(1) as f64,
            self.unit
        )
    }

    pub fn finish(&mut self, done: u64, message: &str) {
        match &self.bar {
            Some(bar) => bar.finish_with_message(message.to_string()),
            None => eprintln!("{}", self.line(done, message)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn eta_is_unknown_before_the_first_unit_and_counts_only_this_runs_rate() {
        let fresh = Progress::new("train", 100, "episodes");
        assert!(fresh.line(0, "").contains("ETA unknown"), "{}", fresh.line(0, ""));
        let mut resumed = Progress::new("train", 100, "episodes").resumed_at(90);
        resumed.start -= Duration::from_secs(10);
        // 5 episodes in this run's 10 s: 0.5/s, so 5 left take 10 s (not 95 in 10 s, 9.5/s).
        let line = resumed.line(95, "");
        assert!(line.contains("0.5 episodes/s") && line.contains("ETA 10 s"), "{line}");
        assert!(resumed.line(100, "").contains("ETA 0 s"));
    }
}
