//! `metrics.jsonl` in the run directory: one row per `log_every_episodes` finished episodes,
//! with their means and the learner's counters at that point. `curves` draws it.

use anyhow::Context as _;
use proto::wire::EpisodeSummary;
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::Path;
use std::time::Instant;

/// One row of `metrics.jsonl`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct LogRow {
    /// Episodes finished so far (the row covers the last `window` of them).
    pub episodes: u64,
    pub window: u64,
    pub env_steps: u64,
    pub rounds: u64,
    /// Seconds of training; a resumed run carries on from the last row of the one before.
    pub elapsed_s: f64,
    pub return_mean: f64,
    pub residual_threat: f64,
    pub total_threat: f64,
    pub ring_violations: f64,
    pub contacts: f64,
    pub goal_reached: f64,
    pub critic_loss: Option<f64>,
    pub actor_loss: Option<f64>,
    pub replay_ratio: f64,
    pub rounds_per_sec: f64,
    pub env_steps_per_sec: f64,
}

/// The learner's counters a row records besides episode means.
#[derive(Debug, Clone, Copy, Default)]
pub struct Counters {
    pub env_steps: u64,
    pub rounds: u64,
    pub critic_loss: Option<f64>,
    pub actor_loss: Option<f64>,
    pub replay_ratio: f64,
}

pub struct RunLog {
    out: std::io::BufWriter<std::fs::File>,
    every: u64,
    episodes: u64,
    window: Vec<EpisodeSummary>,
    start: Instant,
    /// Training time logged before this process: on resume, the last row's `elapsed_s`.
    elapsed_before: f64,
    /// `(time, env steps, rounds)` at the last row, for the rates.
    last: (Instant, u64, u64),
}

impl RunLog {
    /// Opens `path`; `resume` appends to an existing log that already counted `episodes`, and
    /// `elapsed_s` carries on from its last row.
    pub fn open(path: &Path, every: u64, episodes: u64, resume: bool) -> anyhow::Result<RunLog> {
        let elapsed_before = if resume && path.exists() {
            let text =
                std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
            text.lines()
                .rev()
                .find_map(|l| serde_json::from_str::<LogRow>(l).ok())
                .map_or(0.0, |row| row.elapsed_s)
        } else {
            0.0
        };
        let file = std::fs::OpenOptions::new()
            .create(true)
            .write(true)
            .append(resume)
            .truncate(!resume)
            .open(path)
            .with_context(|| format!("cannot open {}", path.display()))?;
        let now = Instant::now();
        Ok(RunLog {
            out: std::io::BufWriter::new(file),
            every,
            episodes,
            window: Vec::new(),
            start: now,
            elapsed_before,
            last: (now, 0, 0),
        })
    }

    pub fn episodes(&self) -> u64 {
        self.episodes
    }

    /// Notes finished episodes; writes a row whenever a window fills.
    pub fn record(&mut self, finished: &[EpisodeSummary], counters: Counters) -> anyhow::Result<()> {
        for episode in finished {
            self.episodes += 1;
            self.window.push(*episode);
            if self.window.len() as u64 >= self.every {
                self.write_row(counters)?;
            }
        }
        Ok(())
    }

    fn write_row(&mut self, c: Counters) -> anyhow::Result<()> {
        let n = self.window.len() as f64;
        let mean = |f: fn(&EpisodeSummary) -> f64| self.window.iter().map(f).sum::<f64>() / n;
        let (then, steps_then, rounds_then) = self.last;
        let secs = then.elapsed().as_secs_f64().max(1e-9);
        let row = LogRow {
            episodes: self.episodes,
            window: self.window.len() as u64,
            env_steps: c.env_steps,
            rounds: c.rounds,
            elapsed_s: self.elapsed_before + self.start.elapsed().as_secs_f64(),
            return_mean: mean(|e| e.return_mean),
            residual_threat: mean(|e| e.residual_threat),
            total_threat: mean(|e| e.total_threat),
            ring_violations: mean(|e| e.ring_violations as f64),
            contacts: mean(|e| e.contacts as f64),
            goal_reached: mean(|e| e.goal_reached as u8 as f64),
            critic_loss: c.critic_loss,
            actor_loss: c.actor_loss,
            replay_ratio: c.replay_ratio,
            rounds_per_sec: c.rounds.saturating_sub(rounds_then) as f64 / secs,
            env_steps_per_sec: c.env_steps.saturating_sub(steps_then) as f64 / secs,
        };
        serde_json::to_writer(&mut self.out, &row)?;
        writeln!(self.out)?;
        self.out.flush()?;
        self.window.clear();
        self.last = (Instant::now(), c.env_steps, c.rounds);
        Ok(())
    }
}

/// Reads every row of a `metrics.jsonl`.
pub fn read(path: &Path) -> anyhow::Result<Vec<LogRow>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| serde_json::from_str(l).with_context(|| format!("{} line {}", path.display(), i + 1)))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_row_per_window_with_its_means() {
        let dir = std::env::temp_dir().join(format!("bodyguard-runlog-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("metrics.jsonl");
        let mut log = RunLog::open(&path, 2, 0, false).unwrap();
        let ep = |r: f64| EpisodeSummary { return_mean: r, steps: 25, ..Default::default() };
        log.record(&[ep(-1.0), ep(-3.0), ep(-5.0)], Counters { rounds: 4, ..Default::default() }).unwrap();
        drop(log);
        let rows = read(&path).unwrap();
        assert_eq!(rows.len(), 1);
        assert_eq!((rows[0].episodes, rows[0].return_mean, rows[0].rounds), (2, -2.0, 4));
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn a_resumed_log_keeps_its_rows_and_carries_time_on() {
        let dir = std::env::temp_dir().join(format!("bodyguard-runlog-resume-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("metrics.jsonl");
        let row = |episodes, elapsed_s| LogRow { episodes, window: 2, elapsed_s, ..Default::default() };
        let before: String =
            [row(2, 10.0), row(4, 20.0)].iter().map(|r| serde_json::to_string(r).unwrap() + "\n").collect();
        std::fs::write(&path, &before).unwrap();
        let mut log = RunLog::open(&path, 2, 4, true).unwrap();
        let ep = EpisodeSummary { steps: 25, ..Default::default() };
        log.record(&[ep, ep], Counters::default()).unwrap();
        drop(log);
        assert!(std::fs::read_to_string(&path).unwrap().starts_with(&before));
        let rows = read(&path).unwrap();
        assert_eq!(rows.iter().map(|r| r.episodes).collect::<Vec<_>>(), [2, 4, 6]);
        assert!((20.0..25.0).contains(&rows[2].elapsed_s), "carried on from 20 s: {}", rows[2].elapsed_s);
        std::fs::remove_dir_all(&dir).ok();
    }
}
