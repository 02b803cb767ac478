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
        Progress { bar, label: label.into(), unit, total, start: now, last_line: now }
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
        let rate = done as f64 / secs.max(1e-9);
        let eta = (self.total.saturating_sub(done)) as f64 / rate.max(1e-9);
        format!(
            "{}: {done}/{} {} ({:.0}%), {rate:.1} {}/s, ETA {eta:.0} s {message}",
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
