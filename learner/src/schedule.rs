//! The replay-ratio schedule and rate limiter, after Reverb's `SampleToInsertRatio`: training
//! rounds are due as transitions arrive (the reference: one round per 100 environment steps
//! once 1024·25 have been collected), and actors may insert only a few rounds' worth ahead of
//! training, so the ratio of sampled to inserted transitions holds whether one actor feeds the
//! learner or sixteen do.

/// The schedule of one run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Schedule {
    /// Transitions collected before the first round (Reverb's `min_size_to_sample`).
    pub warmup: u64,
    /// Transitions per round once training runs.
    pub steps_per_round: u64,
    /// How many rounds' worth of transitions actors may run ahead of training (Reverb's
    /// error buffer). Without it actors would wait on every round; with too much the ratio
    /// drifts while the learner catches up.
    pub slack_rounds: u64,
    /// Transitions each round samples.
    pub batch: u64,
}

impl Schedule {
    /// Rounds due once `inserted` transitions have arrived: round `k` (from 1) is due at
    /// `warmup + (k − 1)·steps_per_round`.
    pub fn rounds_due(&self, inserted: u64) -> u64 {
        if inserted < self.warmup || self.steps_per_round == 0 {
            0
        } else {
            (inserted - self.warmup) / self.steps_per_round + 1
        }
    }

    /// Transitions that may have been inserted after `rounds` rounds: actors get credit up to here.
    pub fn insert_allowance(&self, rounds: u64) -> u64 {
        self.warmup + (rounds + self.slack_rounds) * self.steps_per_round
    }

    /// Sampled transitions per inserted one, the quantity the schedule holds.
    pub fn target_ratio(&self) -> f64 {
        self.batch as f64 / self.steps_per_round as f64
    }

    /// The ratio achieved: transitions sampled per transition inserted since training could
    /// start (inserts during warm-up excluded, as Reverb excludes `min_size_to_sample`).
    pub fn measured_ratio(&self, rounds: u64, inserted: u64) -> f64 {
        let after_warmup = inserted.saturating_sub(self.warmup) + self.steps_per_round.min(inserted);
        if rounds == 0 || after_warmup == 0 {
            0.0
        } else {
            (rounds * self.batch) as f64 / after_warmup as f64
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn reference() -> Schedule {
        Schedule { warmup: 25_600, steps_per_round: 100, slack_rounds: 4, batch: 1024 }
    }

    #[test]
    fn rounds_follow_the_reference_schedule() {
        let s = reference();
        assert_eq!(s.rounds_due(25_599), 0);
        assert_eq!(s.rounds_due(25_600), 1, "the first round comes with the warm-up's last transition");
        assert_eq!(s.rounds_due(25_699), 1);
        assert_eq!(s.rounds_due(25_700), 2);
        assert_eq!(s.rounds_due(250_000), 2_245);
    }

    #[test]
    fn actors_may_run_only_a_few_rounds_ahead() {
        let s = reference();
        assert_eq!(s.insert_allowance(0), 26_000);
        // At the allowance, the rounds due exceed the rounds done by exactly the slack (+1 for
        // the round due at the warm-up's end).
        let done = 300;
        assert_eq!(s.rounds_due(s.insert_allowance(done)), done + s.slack_rounds + 1);
    }

    #[test]
    fn following_the_schedule_holds_the_target_ratio() {
        let s = reference();
        let inserted = 25_600 + 299 * 100;
        let rounds = s.rounds_due(inserted);
        let ratio = s.measured_ratio(rounds, inserted);
        assert!((ratio / s.target_ratio() - 1.0).abs() < 1e-9, "{ratio} vs {}", s.target_ratio());
    }
}
