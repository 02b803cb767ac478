//! Checkpoints: a learner's whole state in one safetensors file, readable from Python with
//! `safetensors.torch.load_file` and resumable here.
//!
//! ```text
//! tensors   {actor,critic}/{online,target,adam_m,adam_v}/<layer tensor>  f32 [agents, rows, cols]
//!           replay/{obs,act,rew,next_obs,done}   f32, the first `replay_len` rows (optional)
//!           replay/{serial,successor,successor_serial}  u64, the same rows' n-step links
//! metadata  format, config (the run's TOML), rounds, actor_adam_step, critic_adam_step,
//!           replay_inserted, replay_len, replay_cursor, episodes
//! ```
//!
//! The random state is the round counter: every round seeds its minibatch and noise streams
//! from `(run.seed, round)` (see `Maddpg`), so a resumed learner draws what the uninterrupted
//! one would have. Files are written beside the target and renamed over it, so a crash while
//! saving leaves the previous checkpoint whole.

use crate::maddpg::stack::Nets;
use crate::maddpg::{Maddpg, MaddpgConfig};
use crate::replay::ReplayBuffer;
use actor::tensor_file::floats;
use anyhow::{anyhow, bail, ensure, Context as _};
use proto::config::Config;
use safetensors::tensor::{Dtype, SafeTensors, View};
use std::borrow::Cow;
use std::collections::HashMap;
use std::path::Path;
use tch::{Device, Tensor};

const FORMAT: &str = "bodyguard-learner-checkpoint/1";

/// A restored learner with the config it was trained under.
pub struct Checkpoint {
    pub config: Config,
    pub learner: Maddpg,
    /// The replay buffer: its contents when the checkpoint holds them, else empty (its
    /// `inserted` counter is restored either way).
    pub replay: ReplayBuffer,
    pub replay_restored: bool,
    /// Episodes the run had finished.
    pub episodes: u64,
}

/// Writes `learner` (trained under `config`) and the replay counters to `path`, and the
/// replay contents too when `with_replay` (about 1.6 KB per transition at paper scale).
pub fn save(
    path: &Path,
    config: &Config,
    learner: &Maddpg,
    replay: &ReplayBuffer,
    with_replay: bool,
    episodes: u64,
) -> anyhow::Result<()> {
    ensure!(
        MaddpgConfig::from_config(config)? == *learner.config()
            && config.run.seed == learner.seed
            && (config.scenario.bodyguards, config.scenario.act_dim()) == (learner.agents, learner.act_dim),
        "checkpoint: the config given is not the one the learner was built from"
    );
    let mut tensors: Vec<(String, Blob)> = Vec::new();
    for (role, nets) in roles(learner) {
        for (part, flat) in [
            ("online", &nets.online),
            ("target", &nets.target),
            ("adam_m", &nets.adam.m),
            ("adam_v", &nets.adam.v),
        ] {
            for ((name, _, _), view) in nets.layout.tensors.iter().zip(nets.layout.views(flat)) {
                tensors.push((format!("{role}/{part}/{name}"), Blob::from_tensor(&view)?));
            }
        }
    }
    let (agents, obs_dim, act_dim) = replay.dims();
    if with_replay {
        let n = replay.len;
        for (name, data, row) in [
            ("obs", &replay.obs, vec![agents, obs_dim]),
            ("act", &replay.act, vec![agents, act_dim]),
            ("rew", &replay.rew, vec![agents]),
            ("next_obs", &replay.next_obs, vec![agents, obs_dim]),
            ("done", &replay.done, vec![]),
        ] {
            let shape: Vec<usize> = std::iter::once(n).chain(row).collect();
            let floats = &data[..shape.iter().product::<usize>()];
            tensors.push((
                format!("replay/{name}"),
                Blob { dtype: Dtype::F32, shape, bytes: Cow::Borrowed(bytemuck::cast_slice(floats)) },
            ));
        }
        for (name, data) in [
            ("serial", &replay.serial),
            ("successor", &replay.successor),
            ("successor_serial", &replay.successor_serial),
        ] {
            let bytes = Cow::Borrowed(bytemuck::cast_slice(&data[..n]));
            tensors.push((format!("replay/{name}"), Blob { dtype: Dtype::U64, shape: vec![n], bytes }));
        }
    }
    let mut metadata = HashMap::from([
        ("format".to_string(), FORMAT.to_string()),
        (
            "config".to_string(),
            toml::to_string(config).context("checkpoint: cannot write the config as TOML")?,
        ),
        ("rounds".to_string(), learner.rounds.to_string()),
        ("actor_adam_step".to_string(), learner.actors.adam.step.to_string()),
        ("critic_adam_step".to_string(), learner.critics.adam.step.to_string()),
        ("twin_critic_adam_step".to_string(), learner.twin.as_ref().map_or(0, |t| t.adam.step).to_string()),
        (
            "own_term_critic_adam_step".to_string(),
            learner.own_term.as_ref().map_or(0, |t| t.adam.step).to_string(),
        ),
        ("replay_inserted".to_string(), replay.inserted.to_string()),
        ("episodes".to_string(), episodes.to_string()),
    ]);
    if with_replay {
        metadata.insert("replay_len".into(), replay.len.to_string());
        metadata.insert("replay_cursor".into(), replay.cursor.to_string());
    }
    let partial = path.with_extension("partial");
    safetensors::serialize_to_file(tensors, Some(metadata), &partial)
        .map_err(|e| anyhow!("checkpoint: cannot write {}: {e}", partial.display()))?;
    std::fs::rename(&partial, path)
        .with_context(|| format!("checkpoint: cannot move it to {}", path.display()))
}

/// The config a checkpoint was trained under, read from its header alone (a checkpoint with
/// its replay buffer can be gigabytes).
pub fn peek_config(path: &Path) -> anyhow::Result<Config> {
    use std::io::Read as _;
    let context = || format!("cannot read checkpoint {}", path.display());
    let mut file = std::fs::File::open(path).with_context(context)?;
    let mut size = [0u8; 8];
    file.read_exact(&mut size).with_context(context)?;
    let size = u64::from_le_bytes(size);
    ensure!(size < 1 << 28, "checkpoint {}: not a safetensors file", path.display());
    let mut header = vec![0u8; size as usize];
    file.read_exact(&mut header).with_context(context)?;
    let header: serde_json::Value =
        serde_json::from_slice(&header).map_err(|e| anyhow!("checkpoint {}: header: {e}", path.display()))?;
    let text = header["__metadata__"]["config"]
        .as_str()
        .ok_or_else(|| anyhow!("checkpoint {}: no config in its metadata", path.display()))?;
    Config::parse(text).map_err(|e| anyhow!("checkpoint {}: its config: {}", path.display(), e.0))
}

/// Reads a checkpoint written by `save` into a fresh learner on `device`.
pub fn load(path: &Path, device: Device) -> anyhow::Result<Checkpoint> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read checkpoint {}", path.display()))?;
    read(&bytes, device).with_context(|| format!("checkpoint {}", path.display()))
}

fn read(bytes: &[u8], device: Device) -> anyhow::Result<Checkpoint> {
    let file = SafeTensors::deserialize(bytes).map_err(|e| anyhow!("not a safetensors file: {e}"))?;
    let (_, header) = SafeTensors::read_metadata(bytes).map_err(|e| anyhow!("unreadable header: {e}"))?;
    let metadata = header.metadata().clone().unwrap_or_default();
    let field = |key: &str| metadata.get(key).ok_or_else(|| anyhow!("metadata lacks {key:?}"));
    let number = |key: &str| -> anyhow::Result<u64> {
        field(key)?.parse().map_err(|_| anyhow!("metadata {key:?} is not a count"))
    };
    ensure!(field("format").ok().map(String::as_str) == Some(FORMAT), "not a {FORMAT} file");
    let config = Config::parse(field("config")?).map_err(|e| anyhow!("its config: {}", e.0))?;
    let mut learner = Maddpg::from_config(&config, device)?;
    tch::no_grad(|| -> anyhow::Result<()> {
        for (role, nets) in roles(&learner) {
            for (part, flat) in [
                ("online", &nets.online),
                ("target", &nets.target),
                ("adam_m", &nets.adam.m),
                ("adam_v", &nets.adam.v),
            ] {
                for ((name, shape, _), mut view) in nets.layout.tensors.iter().zip(nets.layout.views(flat)) {
                    let key = format!("{role}/{part}/{name}");
                    let want: Vec<usize> = shape.iter().map(|&d| d as usize).collect();
                    let values = floats(&file, &key, &want)?;
                    view.copy_(&Tensor::from_slice(&values).view(*shape).to_device(device));
                }
            }
        }
        Ok(())
    })?;
    learner.rounds = number("rounds")?;
    learner.actors.adam.step = number("actor_adam_step")? as i64;
    learner.critics.adam.step = number("critic_adam_step")? as i64;
    if let Some(twin) = &mut learner.twin {
        twin.adam.step = number("twin_critic_adam_step")? as i64;
    }
    if let Some(own_term) = &mut learner.own_term {
        own_term.adam.step = number("own_term_critic_adam_step")? as i64;
    }

    let hp = learner.config();
    let (a, o, u) = (config.scenario.bodyguards, config.scenario.obs_dim(), config.scenario.act_dim());
    let mut replay = ReplayBuffer::new(hp.replay_capacity, a, o, u)?;
    replay.inserted = number("replay_inserted")?;
    let replay_restored = metadata.contains_key("replay_len");
    if replay_restored {
        let (n, cursor) = (number("replay_len")? as usize, number("replay_cursor")? as usize);
        ensure!(
            n <= replay.capacity() && cursor < replay.capacity(),
            "replay of {n} rows exceeds the capacity {}",
            replay.capacity()
        );
        for (name, data, row) in [
            ("obs", &mut replay.obs, vec![a, o]),
            ("act", &mut replay.act, vec![a, u]),
            ("rew", &mut replay.rew, vec![a]),
            ("next_obs", &mut replay.next_obs, vec![a, o]),
            ("done", &mut replay.done, vec![]),
        ] {
            let shape: Vec<usize> = std::iter::once(n).chain(row).collect();
            let values = floats(&file, &format!("replay/{name}"), &shape)?;
            data[..values.len()].copy_from_slice(&values);
        }
        // Links for n-step targets; a checkpoint from before them restores none (its
        // transitions sample as one-step ones until overwritten).
        if file.names().contains(&"replay/serial") {
            for (name, data) in [
                ("serial", &mut replay.serial),
                ("successor", &mut replay.successor),
                ("successor_serial", &mut replay.successor_serial),
            ] {
                data[..n].copy_from_slice(&counts(&file, &format!("replay/{name}"), n)?);
            }
            // A link must name a restored row (or none): sampling follows it unchecked.
            let stray = replay.successor[..n].iter().find(|&&slot| slot != u64::MAX && slot >= n as u64);
            ensure!(stray.is_none(), "replay link to row {} of {n}", stray.copied().unwrap_or_default());
        }
        (replay.len, replay.cursor) = (n, cursor);
    }
    let episodes = number("episodes")?;
    Ok(Checkpoint { config, learner, replay, replay_restored, episodes })
}

/// The learner's networks by checkpoint name.
fn roles(learner: &Maddpg) -> Vec<(&'static str, &Nets)> {
    let mut roles = vec![("actor", &learner.actors), ("critic", &learner.critics)];
    roles.extend(learner.twin.as_ref().map(|t| ("twin_critic", t)));
    roles.extend(learner.own_term.as_ref().map(|t| ("own_term_critic", t)));
    roles
}

/// Tensor `key` as `n` u64 values.
fn counts(file: &SafeTensors<'_>, key: &str, n: usize) -> anyhow::Result<Vec<u64>> {
    let view = file.tensor(key).map_err(|_| anyhow!("lacks tensor {key:?}"))?;
    if view.dtype() != Dtype::U64 || view.shape() != [n] {
        bail!("tensor {key:?} is {:?} {:?}, expected U64 [{n}]", view.dtype(), view.shape());
    }
    Ok(view.data().chunks_exact(8).map(|b| u64::from_le_bytes(b.try_into().expect("8 bytes"))).collect())
}

/// An f32 (or u64) array to write, owned (copied off a tensor) or borrowed (the replay's).
struct Blob<'a> {
    dtype: Dtype,
    shape: Vec<usize>,
    bytes: Cow<'a, [u8]>,
}

impl Blob<'_> {
    fn from_tensor(t: &Tensor) -> anyhow::Result<Blob<'static>> {
        let shape = t.size().iter().map(|&d| d as usize).collect();
        let values = Vec::<f32>::try_from(t.to_device(Device::Cpu).contiguous().flatten(0, -1))?;
        Ok(Blob { dtype: Dtype::F32, shape, bytes: Cow::Owned(bytemuck::cast_slice(&values).to_vec()) })
    }
}

impl View for Blob<'_> {
    fn dtype(&self) -> Dtype {
        self.dtype
    }
    fn shape(&self) -> &[usize] {
        &self.shape
    }
    fn data(&self) -> Cow<'_, [u8]> {
        Cow::Borrowed(&self.bytes)
    }
    fn data_len(&self) -> usize {
        self.bytes.len()
    }
}

// safetensors stores little-endian values; the arrays are written as they lie in memory.
#[cfg(target_endian = "big")]
compile_error!("checkpoints write f32 and u64 arrays as they lie in memory, which is little-endian only");

#[cfg(test)]
mod tests {
    use super::*;
    use proto::wire::TransitionBatch;
    use rand::{Rng as _, SeedableRng as _};

    fn config() -> Config {
        Config::parse(
            "[run]\nseed = 5\n[maddpg]\nbatch_size = 64\nreplay_capacity = 500\nwarmup_transitions = 100\n",
        )
        .unwrap()
    }

    fn filled_replay(config: &Config, n: usize) -> ReplayBuffer {
        let s = &config.scenario;
        let (a, o, u) = (s.bodyguards, s.obs_dim(), s.act_dim());
        let mut replay = ReplayBuffer::new(500, a, o, u).unwrap();
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(1);
        let mut random = |n: usize| -> Vec<f32> { (0..n).map(|_| rng.random_range(-1.0..1.0)).collect() };
        // One env's episodes of 50 steps, each step leading to the next, so that n-step
        // samples have links to follow.
        let mut batch = TransitionBatch {
            actor: "actor".into(),
            agents: a as u32,
            obs_dim: o as u32,
            act_dim: u as u32,
            sent: n as u64,
            observations: random(a * o).into(),
            ..TransitionBatch::default()
        };
        for t in 0..n {
            batch.observations.0.extend(random(a * o));
            batch.obs_row.push(t as u32);
            batch.next_obs_row.push(t as u32 + 1);
            batch.actions.0.extend(random(a * u));
            batch.rewards.0.extend(random(a));
            batch.terminal.push(t % 50 == 49);
            batch.env.push(0);
            batch.episode.push(t as u64 / 50);
            batch.policy_version.push(0);
        }
        replay.insert_batch(&batch).unwrap();
        replay
    }

    fn parameters(learner: &Maddpg) -> Vec<Tensor> {
        roles(learner)
            .iter()
            .flat_map(|(_, n)| [n.online.copy(), n.target.copy(), n.adam.m.copy(), n.adam.v.copy()])
            .collect()
    }

    fn assert_same(a: &Maddpg, b: &Maddpg) {
        for (x, y) in parameters(a).iter().zip(parameters(b)) {
            let diff = f64::try_from((x - &y).abs().max()).unwrap();
            assert!(diff <= 1e-6, "resumed learner differs by {diff}");
        }
        assert_eq!(a.rounds(), b.rounds());
    }

    /// A run stopped after 3 rounds and resumed makes the same next 3 updates as one that never stopped.
    #[test]
    fn resumed_run_makes_the_same_updates_as_an_uninterrupted_one() {
        resumes_exactly(config(), "reference");
    }

    /// The same with every lever beyond the reference on (twin critics are a third network).
    #[test]
    fn resumed_run_with_every_lever_makes_the_same_updates() {
        let mut config = config();
        for key in ["reward_heads", "share_parameters", "twin_critics"] {
            config.maddpg.insert(key.into(), toml::Value::Boolean(true));
        }
        config.maddpg.insert("train_threat_weight".into(), toml::Value::Float(2.0));
        config.maddpg.insert("n_step".into(), toml::Value::Integer(3));
        resumes_exactly(config, "levers");
    }

    /// The same with the crowd critic, whose parameters are a stack of another layout.
    #[test]
    fn resumed_run_with_the_crowd_critic_makes_the_same_updates() {
        let mut config = config();
        config.maddpg.insert("critic_architecture".into(), toml::Value::String("deep-sets".into()));
        config.maddpg.insert("share_parameters".into(), toml::Value::Boolean(true));
        resumes_exactly(config, "crowd");
    }

    /// The same with the own term's local critics, a third network beside the actor and critic.
    #[test]
    fn resumed_run_with_a_local_own_term_critic_makes_the_same_updates() {
        let mut config = config();
        config.maddpg.insert("own_term_critic".into(), toml::Value::String("local".into()));
        config.maddpg.insert("share_parameters".into(), toml::Value::Boolean(true));
        resumes_exactly(config, "own-term");
    }

    fn resumes_exactly(config: Config, name: &str) {
        let dir = std::env::temp_dir().join(format!("bodyguard-checkpoint-{name}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        for with_replay in [true, false] {
            let replay = filled_replay(&config, 300);
            let mut straight = Maddpg::from_config(&config, Device::Cpu).unwrap();
            (0..3).for_each(|_| drop(straight.round(&replay).unwrap()));
            let path = dir.join(format!("learner-{with_replay}.safetensors"));
            save(&path, &config, &straight, &replay, with_replay, 0).unwrap();
            let restored = load(&path, Device::Cpu).unwrap();
            assert_eq!(restored.config.fingerprint(), config.fingerprint());
            assert_eq!((restored.replay_restored, restored.replay.inserted()), (with_replay, 300));
            let mut resumed = restored.learner;
            assert_same(&straight, &resumed);
            let resumed_replay = if with_replay { &restored.replay } else { &replay };
            for _ in 0..3 {
                straight.round(&replay).unwrap();
                resumed.round(resumed_replay).unwrap();
            }
            assert_same(&straight, &resumed);
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_file_that_is_not_a_checkpoint_is_one_clear_error() {
        let err = read(b"not a checkpoint", Device::Cpu).err().unwrap().to_string();
        assert!(err.contains("safetensors") && !err.contains('\n'), "{err}");
        let missing = load(Path::new("/nonexistent/learner.safetensors"), Device::Cpu).err().unwrap();
        assert!(format!("{missing:#}").contains("cannot read checkpoint"));
    }

    /// A restored link beyond the restored rows would send sampling astray: refused.
    #[test]
    fn a_replay_link_beyond_the_rows_is_refused() {
        let config = config();
        let learner = Maddpg::from_config(&config, Device::Cpu).unwrap();
        let mut replay = filled_replay(&config, 300);
        replay.successor[0] = 400;
        let path = std::env::temp_dir().join(format!("bodyguard-checkpoint-link-{}", std::process::id()));
        save(&path, &config, &learner, &replay, true, 0).unwrap();
        let err = format!("{:#}", load(&path, Device::Cpu).err().expect("a stray link"));
        std::fs::remove_file(&path).unwrap();
        assert!(err.contains("replay link to row 400 of 300") && !err.contains('\n'), "{err}");
    }

    #[test]
    fn saving_under_another_config_is_refused() {
        let config = config();
        let learner = Maddpg::from_config(&config, Device::Cpu).unwrap();
        let other = Config::parse(
            "[run]\nseed = 6\n[maddpg]\nbatch_size = 64\nreplay_capacity = 500\nwarmup_transitions = 100\n",
        )
        .unwrap();
        let replay = filled_replay(&config, 1);
        let path = std::env::temp_dir().join("bodyguard-never-written.safetensors");
        assert!(save(&path, &other, &learner, &replay, false, 0).is_err());
        assert!(!path.exists());
    }
}
