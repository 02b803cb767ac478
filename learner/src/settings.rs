//! The `[learner]` table: how the learner process runs (not what it learns; that is
//! `[maddpg]`, in `maddpg`).

use proto::config::Config;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LearnerSettings {
    /// Broadcast the policy to actors every K rounds. (default: 10)
    pub weights_every_rounds: u64,
    /// Checkpoint every M rounds, and always at the end and on Ctrl-C. (default: 500)
    pub checkpoint_every_rounds: u64,
    /// Also save the replay buffer in checkpoints (large: 1.6 KB per transition). (default: false)
    pub checkpoint_replay: bool,
    /// How many rounds' worth of transitions actors may run ahead of training. (default: 4)
    pub slack_rounds: u64,
    /// libtorch threads; 0 = one per core. (default: 0)
    pub threads: usize,
    /// `cpu`, `cuda` or `cuda:N`. (default: cpu)
    pub device: String,
    /// Seconds between metrics reports on Zenoh. (default: 1.0)
    pub metrics_every_secs: f64,
    /// Episodes per row of `metrics.jsonl` (the means of those episodes). (default: 100)
    pub log_every_episodes: u64,
    /// The run's first this many episodes are played by the team `demonstration_policy`, in
    /// the learner's own worlds before any actor's (`demonstrations.rs`): they go into the
    /// replay buffer like any other experience (as DDPGfD) and are what `[maddpg]
    /// cloning_weight` imitates. (default: 0)
    pub demonstration_episodes: u64,
    /// The scripted team that demonstrates. (default: "shield")
    pub demonstration_policy: String,
    /// Transitions the cloning buffer keeps (demonstrations, then labels, the oldest
    /// overwritten first); 0: as many as the replay buffer. Smaller keeps the cloning on the
    /// states the current team visits; on `configs/mall.toml` 100,000 and 50,000 measured
    /// worse or the same (docs/results/notes.md, after hypothesis 6). (default: 0)
    pub demonstration_capacity: usize,
    /// Episodes each validation plays (`validation.rs`): the run delivers the policy with the
    /// best return on them among those scored, not the last one. 0: no validation, the last
    /// policy is delivered. (default: 0)
    pub validation_episodes: u64,
    /// Rounds between validations; the last policy is always scored too. (default: 250)
    pub validate_every_rounds: u64,
}

impl Default for LearnerSettings {
    fn default() -> Self {
        LearnerSettings {
            weights_every_rounds: 10,
            checkpoint_every_rounds: 500,
            checkpoint_replay: false,
            slack_rounds: 4,
            threads: 0,
            device: "cpu".into(),
            metrics_every_secs: 1.0,
            log_every_episodes: 100,
            demonstration_episodes: 0,
            demonstration_policy: "shield".into(),
            demonstration_capacity: 0,
            validation_episodes: 0,
            validate_every_rounds: 250,
        }
    }
}

impl LearnerSettings {
    pub fn from_config(config: &Config) -> anyhow::Result<LearnerSettings> {
        let settings: LearnerSettings =
            toml::Value::Table(config.learner.clone()).try_into().map_err(|e: toml::de::Error| {
                anyhow::anyhow!("[learner]: {}", e.message().trim().replace('\n', " "))
            })?;
        anyhow::ensure!(
            settings.weights_every_rounds > 0,
            "[learner] weights_every_rounds must be at least 1"
        );
        anyhow::ensure!(
            settings.checkpoint_every_rounds > 0,
            "[learner] checkpoint_every_rounds must be at least 1"
        );
        anyhow::ensure!(
            settings.validate_every_rounds > 0,
            "[learner] validate_every_rounds must be at least 1"
        );
        anyhow::ensure!(settings.log_every_episodes > 0, "[learner] log_every_episodes must be at least 1");
        anyhow::ensure!(
            proto::config::is_period_secs(settings.metrics_every_secs),
            "[learner] metrics_every_secs must be a positive number of seconds"
        );
        anyhow::ensure!(
            settings.demonstration_episodes < config.run.episodes,
            "[learner] demonstration_episodes ({}) leaves none of the run's {} episodes to train on",
            settings.demonstration_episodes,
            config.run.episodes
        );
        settings.device()?;
        Ok(settings)
    }

    /// The libtorch device named by `device`.
    pub fn device(&self) -> anyhow::Result<tch::Device> {
        match self.device.as_str() {
            "cpu" => Ok(tch::Device::Cpu),
            "cuda" => Ok(tch::Device::Cuda(0)),
            other => match other.strip_prefix("cuda:").and_then(|n| n.parse().ok()) {
                Some(n) => Ok(tch::Device::Cuda(n)),
                None => anyhow::bail!("[learner] device {other:?}: expected cpu, cuda or cuda:N"),
            },
        }
    }

    /// The device to train on: `device()`, checked to exist here, so that asking for a GPU on a
    /// machine (or a libtorch build) without one is a one-line error, not a libtorch panic.
    pub fn open_device(&self) -> anyhow::Result<tch::Device> {
        let device = self.device()?;
        if let tch::Device::Cuda(n) = device {
            let count = if tch::Cuda::is_available() { tch::Cuda::device_count() } else { 0 };
            anyhow::ensure!(
                (n as i64) < count,
                "device {:?}: this machine's libtorch sees {count} CUDA device(s)",
                self.device
            );
        }
        Ok(device)
    }

    /// Threads for libtorch: as configured, or one per core.
    pub fn thread_count(&self) -> usize {
        match self.threads {
            0 => std::thread::available_parallelism().map_or(1, |n| n.get()),
            n => n,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_unknown_keys_and_devices() {
        let c = Config::parse("").unwrap();
        assert_eq!(LearnerSettings::from_config(&c).unwrap(), LearnerSettings::default());
        let c = Config::parse("[learner]\nweights_every = 3\n").unwrap();
        assert!(LearnerSettings::from_config(&c).unwrap_err().to_string().contains("weights_every"));
        let c = Config::parse("[learner]\ndevice = \"cuda:1\"\n").unwrap();
        let settings = LearnerSettings::from_config(&c).unwrap();
        assert_eq!(settings.device().unwrap(), tch::Device::Cuda(1));
        if !tch::Cuda::is_available() {
            let err = settings.open_device().unwrap_err().to_string();
            assert!(err.contains("sees 0 CUDA device(s)"), "{err}");
        }
        let c = Config::parse("[learner]\ndevice = \"tpu\"\n").unwrap();
        assert!(LearnerSettings::from_config(&c).is_err());
    }

    /// A period that is no `Duration` (not positive, or past its range) is a one-line error,
    /// not a panic where the metrics loop starts.
    #[test]
    fn the_metrics_period_is_a_duration() {
        for bad in ["0.0", "-1.0", "nan", "inf", "1e20"] {
            let c = Config::parse(&format!("[learner]\nmetrics_every_secs = {bad}\n")).unwrap();
            let err = LearnerSettings::from_config(&c).unwrap_err().to_string();
            assert!(err.contains("metrics_every_secs") && !err.contains('\n'), "{bad}: {err}");
        }
        let c = Config::parse("[learner]\nmetrics_every_secs = 0.2\n").unwrap();
        assert_eq!(LearnerSettings::from_config(&c).unwrap().metrics_every_secs, 0.2);
    }
}
