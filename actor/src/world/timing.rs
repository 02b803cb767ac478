//! Opt-in time accounting per stage of the step, for `actor bench --stages`. Off, it costs one
//! branch per stage.

use std::time::Instant;

/// The stages of a step, in order, plus writing the observation after it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stage {
    ClosePairs,
    Steering,
    Contacts,
    Integrate,
    ThreatAndReward,
    Observe,
}

impl Stage {
    pub const ALL: [Stage; 6] = [
        Stage::ClosePairs,
        Stage::Steering,
        Stage::Contacts,
        Stage::Integrate,
        Stage::ThreatAndReward,
        Stage::Observe,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Stage::ClosePairs => "close pairs",
            Stage::Steering => "errands and steering",
            Stage::Contacts => "actions and contacts",
            Stage::Integrate => "integrate and confine",
            Stage::ThreatAndReward => "threat and reward",
            Stage::Observe => "observe",
        }
    }
}

/// Nanoseconds spent in each stage, summed over steps.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StageTimes {
    pub nanos: [u64; Stage::ALL.len()],
}

impl StageTimes {
    pub fn add(&mut self, other: &StageTimes) {
        for (a, b) in self.nanos.iter_mut().zip(other.nanos) {
            *a += b;
        }
    }
}

/// A stopwatch that only runs when timing is on.
pub struct Lap(Option<Instant>);

impl Lap {
    pub fn start(timing: &Option<Box<StageTimes>>) -> Lap {
        Lap(timing.as_ref().map(|_| Instant::now()))
    }

    /// Charges the time since the last mark to `stage`.
    pub fn mark(&mut self, timing: &mut Option<Box<StageTimes>>, stage: Stage) {
        if let (Some(last), Some(times)) = (self.0, timing.as_deref_mut()) {
            let now = Instant::now();
            times.nanos[stage as usize] += (now - last).as_nanos() as u64;
            self.0 = Some(now);
        }
    }
}
