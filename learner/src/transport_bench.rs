//! `learner bench --transport`: transitions per second from publisher processes into the
//! learner's replay buffer over Zenoh on loopback, through the learner's own ingest path
//! (decode, check, queue, insert). Each publisher sends paper-scale synthetic batches as fast
//! as `Block` congestion control lets it; the figure counts only what reached the buffer, and
//! `lost` is what was sent and never arrived. Each publisher is a welcomed session of the
//! receiver's roster (its incarnation and session on its command line, credit for all it
//! sends), so every batch passes the same admission as an actor's.

use crate::ingest::{self, Dims};
use crate::replay::ReplayBuffer;
use crate::roster::Roster;
use anyhow::Context as _;
use proto::config::Config;
use proto::envelope;
use proto::keys::Keys;
use proto::session::{ConnectArgs, Role};
use proto::wire::{F32s, Hello, TransitionBatch};
use serde::Serialize;
use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::qos::{CongestionControl, Priority};
use zenoh::Wait;

#[derive(Debug, Clone, Serialize)]
pub struct TransportReport {
    pub publishers: usize,
    pub transitions_per_batch: usize,
    pub batch_bytes: usize,
    pub sent: u64,
    pub inserted: u64,
    pub lost: u64,
    pub seconds: f64,
    pub transitions_per_sec: f64,
    pub megabytes_per_sec: f64,
}

impl std::fmt::Display for TransportReport {
    fn fmt(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        write!(
            f,
            "{} publishers, batches of {} transitions ({} KiB): {} sent, {} inserted, {} lost in {:.2} s\n{:.0} MB/s\ntransitions_per_sec {:.0}",
            self.publishers,
            self.transitions_per_batch,
            self.batch_bytes / 1024,
            self.sent,
            self.inserted,
            self.lost,
            self.seconds,
            self.megabytes_per_sec,
            self.transitions_per_sec
        )
    }
}

/// A synthetic batch shaped like an actor's: `envs` worlds × `steps` steps of the scenario.
pub fn synthetic_batch(config: &Config, actor: &str, envs: usize, steps: usize) -> TransitionBatch {
    let s = &config.scenario;
    let (agents, obs, act) = (s.bodyguards, s.obs_dim(), s.act_dim());
    let rows = envs * (steps + 1);
    let n = envs * steps;
    let wave = |len: usize, k: f32| F32s((0..len).map(|i| ((i as f32) * k).sin()).collect());
    TransitionBatch {
        actor: actor.into(),
        incarnation: 0,
        session: 0,
        seq: 0,
        sent: 0,
        agents: agents as u32,
        obs_dim: obs as u32,
        act_dim: act as u32,
        observations: wave(rows * agents * obs, 0.37),
        obs_row: (0..n).map(|t| ((t % envs) * (steps + 1) + t / envs) as u32).collect(),
        next_obs_row: (0..n).map(|t| ((t % envs) * (steps + 1) + t / envs + 1) as u32).collect(),
        actions: wave(n * agents * act, 0.11),
        rewards: wave(n * agents, 0.7),
        terminal: vec![false; n],
        env: (0..n).map(|t| (t % envs) as u32).collect(),
        episode: vec![0; n],
        policy_version: vec![0; n],
        labels: F32s::default(),
        episodes: vec![],
    }
}

/// Who a publisher is to the receiving learner: its learner's incarnation and its session.
#[derive(Debug, Clone, Copy)]
pub struct Binding {
    pub incarnation: u64,
    pub session: u64,
}

/// The publishing side, run in its own process: `batches` batches, then prints how many
/// transitions it sent.
pub fn publish(
    config: &Config,
    connect: &ConnectArgs,
    id: &str,
    batches: u64,
    binding: Binding,
) -> anyhow::Result<()> {
    let session = connect.open(Role::Actor)?;
    let keys = Keys::new(&config.run.name);
    let publisher = session
        .declare_publisher(keys.transitions(id))
        .congestion_control(CongestionControl::Block)
        .priority(Priority::Data)
        .wait()
        .map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
    // Not before the receiver's subscription has reached this process: a client drops what it
    // publishes while it knows of no subscriber (which, with many publishers starting at once
    // on a loaded machine, was every batch).
    let deadline = Instant::now() + Duration::from_secs(30);
    while !publisher.matching_status().wait().is_ok_and(|m| m.matching()) {
        anyhow::ensure!(
            Instant::now() < deadline,
            "no receiver subscribed to {} within 30 s",
            keys.transitions(id)
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    let fingerprint = config.fingerprint();
    let mut batch = synthetic_batch(config, id, config.actor.envs, config.actor.batch_steps);
    (batch.incarnation, batch.session) = (binding.incarnation, binding.session);
    let mut sent = 0u64;
    for seq in 0..batches {
        sent += batch.len() as u64;
        (batch.seq, batch.sent) = (seq, sent);
        publisher
            .put(envelope::encode(&batch, fingerprint))
            .wait()
            .map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
    }
    // Let the last batches leave before the session closes (a put only queues them).
    std::thread::sleep(Duration::from_secs(2));
    println!("sent {sent}");
    Ok(())
}

/// Runs the benchmark: a receiving learner here, `publishers` publisher processes (this binary's
/// hidden `bench-publisher` command), each sending `batches` batches.
pub fn run(config: &Config, publishers: usize, batches: u64) -> anyhow::Result<TransportReport> {
    let port = std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let listen = ConnectArgs { listen: vec![endpoint.clone()], ..Default::default() };
    let session = listen.open(Role::Learner)?;
    let keys = Keys::new(&config.run.name);
    let s = &config.scenario;
    let dims = Dims { agents: s.bodyguards, obs_dim: s.obs_dim(), act_dim: s.act_dim() };
    let per_batch = config.actor.envs * config.actor.batch_steps;
    let expected = publishers as u64 * batches * per_batch as u64;
    let incarnation = 0x7e57_0000_0000_0001;
    let roster = Arc::new(Mutex::new(Roster::default()));
    let ids: Vec<String> = (0..publishers).map(|i| format!("bench-{i}")).collect();
    for (i, id) in ids.iter().enumerate() {
        let hello =
            Hello { learner: 0, instance: 0, actor: id.clone(), sent: 0, envs: 1, batch: per_batch as u32 };
        let mut roster = roster.lock().expect("roster lock");
        roster.introduce(&hello, i as u64 + 1);
        roster.open_credit(id, batches * per_batch as u64);
    }
    let expect = ingest::Expect { keys: keys.clone(), fingerprint: config.fingerprint(), dims, incarnation };
    let ingest = ingest::subscribe(&session, expect, roster)?;
    let mut replay = ReplayBuffer::new((expected as usize).max(1), s.bodyguards, s.obs_dim(), s.act_dim())?;

    let me = std::env::current_exe().context("cannot locate this binary")?;
    let config_file = std::env::temp_dir().join(format!("bodyguard-transport-{}.toml", std::process::id()));
    std::fs::write(&config_file, toml::to_string(config)?)?;
    let mut children = Vec::new();
    for (i, id) in ids.iter().enumerate() {
        let child = Command::new(&me)
            .args(["bench-publisher", "--config"])
            .arg(&config_file)
            .args(["--id", id, "--batches", &batches.to_string(), "--connect", &endpoint])
            .args(["--incarnation", &incarnation.to_string(), "--session", &(i + 1).to_string()])
            .stdout(Stdio::piped())
            .spawn()
            .context("cannot start a publisher process")?;
        children.push(child);
    }

    let mut first: Option<Instant> = None;
    let mut last = Instant::now();
    let idle_limit = Duration::from_secs(10);
    while replay.inserted() < expected {
        match ingest.batches.recv_timeout(idle_limit) {
            Ok(batch) => {
                first.get_or_insert_with(Instant::now);
                replay.insert_batch(&batch)?;
                last = Instant::now();
            }
            Err(_) => break,
        }
    }
    let mut sent = 0u64;
    for child in children {
        let out = child.wait_with_output()?;
        let text = String::from_utf8_lossy(&out.stdout);
        let n = text.lines().find_map(|l| l.strip_prefix("sent ")).and_then(|n| n.trim().parse::<u64>().ok());
        sent += n.with_context(|| format!("a publisher did not report (exit {})", out.status))?;
    }
    std::fs::remove_file(&config_file).ok();
    let seconds = first.map_or(0.0, |f| (last - f).as_secs_f64()).max(1e-9);
    let inserted = replay.inserted();
    let batch_bytes =
        envelope::encode(&synthetic_batch(config, "bench-0", config.actor.envs, config.actor.batch_steps), 0)
            .len();
    let bytes = inserted as f64 / per_batch as f64 * batch_bytes as f64;
    Ok(TransportReport {
        publishers,
        transitions_per_batch: per_batch,
        batch_bytes,
        sent,
        inserted,
        lost: sent.saturating_sub(inserted),
        seconds,
        transitions_per_sec: inserted as f64 / seconds,
        megabytes_per_sec: bytes / seconds / 1e6,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn synthetic_batches_are_valid_paper_scale_batches() {
        let config = Config::parse("").unwrap();
        let mut b = synthetic_batch(&config, "x", 8, 8);
        b.sent = b.len() as u64;
        b.validate(3, 60, 9).unwrap();
        assert_eq!(b.len(), 64);
        assert_eq!(b.observations.len(), 72 * 180);
    }
}
