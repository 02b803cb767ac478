//! The learner's core, shared by in-process and distributed training: transitions in, update
//! rounds when the schedule says they are due, policies out, and the run's log. Where the
//! transitions come from (a local rollout, or actors over Zenoh) is the caller's business.

use crate::maddpg::{Maddpg, MaddpgConfig, RoundStats};
use crate::replay::ReplayBuffer;
use crate::run_log::{Counters, RunLog};
use crate::schedule::Schedule;
use crate::settings::LearnerSettings;
use crate::validation::{Score, Validation};
use anyhow::Context as _;
use proto::config::Config;
use proto::wire::{PolicyWeights, TransitionBatch};
use std::path::{Path, PathBuf};

/// Where a run keeps its files.
pub struct RunDir(pub PathBuf);

impl RunDir {
    pub fn metrics(&self) -> PathBuf {
        self.0.join("metrics.jsonl")
    }
    pub fn policy(&self) -> PathBuf {
        self.0.join("policy.bin")
    }
    pub fn checkpoint(&self) -> PathBuf {
        self.0.join("checkpoint")
    }
    pub fn config(&self) -> PathBuf {
        self.0.join("config.toml")
    }
    /// The best policy validation has scored (`validation.rs`), and its score.
    pub fn validated_policy(&self) -> PathBuf {
        self.0.join("validated-policy.bin")
    }
    pub fn validated_score(&self) -> PathBuf {
        self.0.join("validated.json")
    }
}

pub struct Trainer {
    pub config: Config,
    pub settings: LearnerSettings,
    pub maddpg: Maddpg,
    pub replay: ReplayBuffer,
    /// What the cloning term imitates (`demonstrations.rs`): played demonstrations and
    /// labelled states.
    pub demonstrations: Option<ReplayBuffer>,
    pub schedule: Schedule,
    pub run_dir: RunDir,
    log: RunLog,
    /// Where the schedule counts from: `(inserted, rounds)` when this incarnation's buffer
    /// started empty after a resume without saved replay (it re-collects its warm-up).
    origin: (u64, u64),
    last_round: Option<RoundStats>,
    /// With `[learner] validation_episodes`: what chooses the delivered policy.
    validation: Option<Validation>,
}

impl Trainer {
    /// A fresh run in `run_dir`, which must not hold another run.
    pub fn new(config: Config, settings: LearnerSettings, run_dir: &Path) -> anyhow::Result<Trainer> {
        let held = ["checkpoint", "metrics.jsonl", "validated-policy.bin", "validated.json"];
        if held.iter().any(|f| run_dir.join(f).exists()) {
            anyhow::bail!(
                "{} already holds a run; continue it with --resume {0} or choose another --run-dir",
                run_dir.display()
            );
        }
        let device = settings.open_device()?;
        std::fs::create_dir_all(run_dir).with_context(|| format!("cannot create {}", run_dir.display()))?;
        let run_dir = RunDir(run_dir.to_path_buf());
        std::fs::write(run_dir.config(), toml::to_string(&config)?)
            .with_context(|| format!("cannot write {}", run_dir.config().display()))?;
        let maddpg = Maddpg::from_config(&config, device)?;
        let s = &config.scenario;
        let replay =
            ReplayBuffer::new(maddpg.config().replay_capacity, s.bodyguards, s.obs_dim(), s.act_dim())?;
        let log = RunLog::open(&run_dir.metrics(), settings.log_every_episodes, 0, false)?;
        Trainer::assemble(config, settings, maddpg, replay, run_dir, log, (0, 0))
    }

    /// Continues the run in `run_dir` from its checkpoint. `adjust` may change the run's
    /// settings that do not alter what is learned (episodes, device, threads).
    pub fn resume(run_dir: &Path, adjust: impl FnOnce(&mut Config)) -> anyhow::Result<Trainer> {
        let dir = RunDir(run_dir.to_path_buf());
        anyhow::ensure!(dir.checkpoint().is_file(), "{} holds no checkpoint to resume", run_dir.display());
        let settings = LearnerSettings::from_config(&crate::checkpoint::peek_config(&dir.checkpoint())?)?;
        let restored = crate::checkpoint::load(&dir.checkpoint(), settings.open_device()?)?;
        let mut config = restored.config;
        let fingerprint = config.fingerprint();
        adjust(&mut config);
        anyhow::ensure!(
            config.fingerprint() == fingerprint,
            "resuming cannot change the scenario or network shape"
        );
        let settings = LearnerSettings::from_config(&config)?;
        // Without its replay buffer a resumed learner re-collects its warm-up before training.
        let origin = if restored.replay_restored {
            (0, 0)
        } else {
            (restored.replay.inserted(), restored.learner.rounds())
        };
        let log = RunLog::open(&dir.metrics(), settings.log_every_episodes, restored.episodes, true)?;
        tracing::info!(
            rounds = restored.learner.rounds(),
            episodes = restored.episodes,
            replay = restored.replay.len(),
            "resumed {}",
            run_dir.display()
        );
        Trainer::assemble(config, settings, restored.learner, restored.replay, dir, log, origin)
    }

    fn assemble(
        config: Config,
        settings: LearnerSettings,
        maddpg: Maddpg,
        replay: ReplayBuffer,
        run_dir: RunDir,
        log: RunLog,
        origin: (u64, u64),
    ) -> anyhow::Result<Trainer> {
        let validation = Validation::open(
            &config,
            settings.validation_episodes,
            settings.validate_every_rounds,
            &run_dir,
        )?;
        let hp: &MaddpgConfig = maddpg.config();
        let schedule = Schedule {
            warmup: hp.warmup_transitions as u64,
            steps_per_round: hp.env_steps_per_round as u64,
            slack_rounds: settings.slack_rounds,
            batch: hp.batch_size as u64,
        };
        let demonstrations = None;
        Ok(Trainer {
            config,
            settings,
            maddpg,
            replay,
            demonstrations,
            schedule,
            run_dir,
            log,
            origin,
            last_round: None,
            validation,
        })
    }

    /// Stores a batch's transitions (and, if it carries labels, its states as labelled among
    /// the demonstrations) and logs its finished episodes.
    pub fn ingest(&mut self, batch: &TransitionBatch) -> anyhow::Result<()> {
        self.replay.insert_batch(batch)?;
        if !batch.labels.is_empty() {
            let demonstrations = match self.demonstrations.take() {
                Some(d) => d,
                None => self.new_demonstrations()?,
            };
            self.demonstrations
                .insert(demonstrations)
                .insert_batch(&crate::demonstrations::labelled(batch))?;
        }
        let counters = self.counters();
        self.log.record(&batch.episodes, counters)
    }

    /// An empty buffer for the cloning term (`[learner] demonstration_capacity`).
    pub(crate) fn new_demonstrations(&self) -> anyhow::Result<ReplayBuffer> {
        let (agents, obs_dim, act_dim) = self.replay.dims();
        let capacity = match self.settings.demonstration_capacity {
            0 => self.replay.capacity(),
            n => n,
        };
        ReplayBuffer::new(capacity, agents, obs_dim, act_dim)
    }

    /// Plays the configured demonstrations (`demonstrations::play`); call once, before training.
    pub fn play_demonstrations(&mut self) -> anyhow::Result<()> {
        crate::demonstrations::play(self)
    }

    /// Runs the rounds that are due, at most `limit`; returns how many ran. Before the first
    /// round, the actors pretrain on the demonstrations if configured.
    pub fn train_due(&mut self, limit: u64) -> anyhow::Result<u64> {
        let mut ran = 0;
        while ran < limit && self.rounds() < self.rounds_due() {
            if self.rounds() == 0 && self.maddpg.config().cloning_pretrain_rounds > 0 {
                if let Some(demos) = &self.demonstrations {
                    self.maddpg.pretrain_actors(demos)?;
                }
            }
            // The policy training starts from is a candidate too: with pretraining on a
            // teacher's demonstrations, the teacher's team, which training must then beat.
            if self.rounds() == 0 && self.validation.as_ref().is_some_and(|v| !v.scored(0)) {
                self.validate()?;
            }
            self.last_round = Some(self.maddpg.round_with(&self.replay, self.demonstrations.as_ref())?);
            ran += 1;
            if self.validation.as_ref().is_some_and(|v| v.due(self.rounds())) {
                self.validate()?;
            }
        }
        Ok(ran)
    }

    /// The validation scores of this process, in order; empty without validation.
    pub fn validation_history(&self) -> &[Score] {
        self.validation.as_ref().map_or(&[], Validation::history)
    }

    /// Scores the policy the run would deliver now on the validation episodes.
    fn validate(&mut self) -> anyhow::Result<Option<Score>> {
        let weights = self.maddpg.export_trained(self.rounds());
        match self.validation.as_mut() {
            Some(v) => Ok(Some(v.score(&self.config, &weights, &self.run_dir)?)),
            None => Ok(None),
        }
    }

    pub fn rounds(&self) -> u64 {
        self.maddpg.rounds()
    }

    /// Rounds the schedule wants done by now.
    pub fn rounds_due(&self) -> u64 {
        self.origin.1 + self.schedule.rounds_due(self.inserted() - self.origin.0)
    }

    /// Transitions that may have arrived by now: what actors are granted credit up to.
    pub fn insert_allowance(&self) -> u64 {
        self.origin.0 + self.schedule.insert_allowance(self.rounds() - self.origin.1)
    }

    /// Transitions inserted in this run, over every resume.
    pub fn inserted(&self) -> u64 {
        self.replay.inserted()
    }

    pub fn episodes(&self) -> u64 {
        self.log.episodes()
    }

    /// The run has seen the episodes it was configured for.
    pub fn done(&self) -> bool {
        self.episodes() >= self.config.run.episodes
    }

    /// Sampled per inserted transition, as the schedule counts it.
    pub fn replay_ratio(&self) -> f64 {
        self.schedule.measured_ratio(self.rounds() - self.origin.1, self.inserted() - self.origin.0)
    }

    /// Mean critic and actor loss over agents in the last round.
    pub fn losses(&self) -> (Option<f64>, Option<f64>) {
        let mean =
            |v: &[f32]| (!v.is_empty()).then(|| v.iter().map(|&x| x as f64).sum::<f64>() / v.len() as f64);
        match &self.last_round {
            Some(s) => (mean(&s.critic_loss), mean(&s.actor_loss)),
            None => (None, None),
        }
    }

    fn counters(&self) -> Counters {
        let (critic_loss, actor_loss) = self.losses();
        Counters {
            env_steps: self.inserted(),
            rounds: self.rounds(),
            critic_loss,
            actor_loss,
            replay_ratio: self.replay_ratio(),
        }
    }

    /// The current policies, versioned by the rounds they have had.
    pub fn export(&self) -> PolicyWeights {
        self.maddpg.export(self.rounds())
    }

    /// Saves everything needed to continue (and the replay buffer, if configured).
    pub fn checkpoint(&self) -> anyhow::Result<()> {
        let with_replay = self.settings.checkpoint_replay;
        crate::checkpoint::save(
            &self.run_dir.checkpoint(),
            &self.config,
            &self.maddpg,
            &self.replay,
            with_replay,
            self.episodes(),
        )?;
        tracing::debug!(rounds = self.rounds(), "checkpoint written");
        Ok(())
    }

    /// Writes `policy.bin`, the policy the run delivers, which `actor eval --policy` reads:
    /// `Maddpg::export_trained` as it is now, or with validation the best it has scored, the
    /// current one scored too unless the run is `stopping` (a stopped learner has seconds, and
    /// validation plays whole episodes).
    pub fn write_policy(&mut self, stopping: bool) -> anyhow::Result<PathBuf> {
        let path = self.run_dir.policy();
        if !stopping && self.validation.as_ref().is_some_and(|v| !v.scored(self.rounds())) {
            self.validate()?;
        }
        let policy = match self.validation.as_ref().and_then(Validation::best) {
            Some((score, weights)) => {
                tracing::info!(rounds = score.rounds, "delivering the policy validation chose");
                weights.clone()
            }
            None => self.maddpg.export_trained(self.rounds()),
        };
        let bytes = proto::envelope::encode(&policy, self.config.fingerprint());
        std::fs::write(&path, bytes).with_context(|| format!("cannot write {}", path.display()))?;
        Ok(path)
    }
}
