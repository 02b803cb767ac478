//! `learner watch`: a live table of a run's metrics, from any machine that can reach the
//! learner (or the router). It only subscribes to the JSON on `metrics/**`, as any other Zenoh
//! client could.

use proto::keys::Keys;
use proto::metrics::{ActorMetrics, LearnerMetrics};
use proto::session::{ConnectArgs, Role};
use std::collections::BTreeMap;
use std::io::{IsTerminal, Write};
use std::time::{Duration, Instant};
use zenoh::Wait;

const REFRESH: Duration = Duration::from_secs(1);
/// An actor not heard from for this long is shown as silent.
const SILENT_AFTER: Duration = Duration::from_secs(5);

/// What the watcher has heard.
#[derive(Default)]
struct Board {
    learner: Option<(LearnerMetrics, Instant)>,
    actors: BTreeMap<String, (ActorMetrics, Instant)>,
    unreadable: u64,
}

/// Watches run `run` until the learner reports `done` (a finished run's table would only go
/// stale, its actors turning silent), or until interrupted.
pub fn watch(connect: &ConnectArgs, run: &str) -> anyhow::Result<()> {
    let session = connect.open(Role::Actor)?;
    let keys = Keys::new(run);
    let subscriber = session
        .declare_subscriber(keys.all_metrics())
        .wait()
        .map_err(|e| anyhow::anyhow!("cannot subscribe to {}: {e}", keys.all_metrics()))?;
    let live = std::io::stdout().is_terminal();
    let mut board = Board::default();
    let mut last_draw = Instant::now() - REFRESH;
    let mut said_stopped = false;
    eprintln!("watching {} (Ctrl-C to stop)", keys.all_metrics());
    loop {
        if let Ok(Some(sample)) = subscriber.recv_timeout(Duration::from_millis(200)) {
            let key = sample.key_expr().as_str().to_string();
            let bytes = sample.payload().to_bytes();
            if key == keys.learner_metrics() {
                match serde_json::from_slice::<LearnerMetrics>(&bytes) {
                    Ok(m) => board.learner = Some((m, Instant::now())),
                    Err(_) => board.unreadable += 1,
                }
            } else if let Some(id) = keys.actor_of(&key) {
                match serde_json::from_slice::<ActorMetrics>(&bytes) {
                    Ok(m) => {
                        board.actors.insert(id.to_string(), (m, Instant::now()));
                    }
                    Err(_) => board.unreadable += 1,
                }
            }
        }
        if last_draw.elapsed() >= REFRESH {
            last_draw = Instant::now();
            let table = render(&board);
            let mut out = std::io::stdout().lock();
            if live {
                // Redraw in place: cursor home, clear screen.
                write!(out, "\x1b[H\x1b[2J{table}")?;
            } else {
                writeln!(out, "{table}")?;
            }
            out.flush()?;
        }
        let state = board.learner.as_ref().map(|(m, _)| m.state.clone());
        if state.as_deref() == Some("done") {
            println!("{}", render(&board));
            eprintln!("the run {run} finished: the learner reported done; stopping the watch");
            return Ok(());
        }
        if state.as_deref() == Some("stopped") && !said_stopped {
            eprintln!("the learner of {run} was stopped before the end; watching for it to be resumed (Ctrl-C to quit)");
        }
        said_stopped = state.as_deref() == Some("stopped");
    }
}

fn render(board: &Board) -> String {
    let mut s = String::new();
    match &board.learner {
        None => s += "learner: not heard from yet\n",
        Some((m, at)) => {
            let lag = m.policy_lag.map_or("-".into(), |l| format!("{:.1}/{:.1}/{:.1}", l.min, l.mean, l.max));
            let loss = |v: Option<f64>| v.map_or("-".into(), |v| format!("{v:.4}"));
            s += &format!(
                "learner  run {}  {}  {:.0}s  (heard {:.0}s ago)\n",
                m.run,
                m.state,
                m.elapsed_s,
                at.elapsed().as_secs_f64()
            );
            s += &format!(
                "  episodes {}/{}  rounds {} ({:.1}/s)  weights v{}  transitions {} ({:.0}/s)\n",
                m.episodes,
                m.episodes_target,
                m.rounds,
                m.rounds_per_sec,
                m.weights_version,
                m.transitions_accepted,
                m.transitions_per_sec
            );
            s += &format!(
                "  buffer {}/{}  replay ratio {:.2} (target {:.2})  policy lag min/mean/max {}  critic loss {}  actor loss {}\n",
                m.buffer_len,
                m.buffer_capacity,
                m.replay_ratio,
                m.replay_ratio_target,
                lag,
                loss(m.critic_loss),
                loss(m.actor_loss)
            );
            s += &format!(
                "  actors alive {} (joins {}, leaves {}, restarts {})  rejected {:?}\n",
                m.actors_alive, m.actor_joins, m.actor_leaves, m.actor_restarts, m.rejected
            );
            if m.recent.count > 0 {
                s += &format!(
                    "  last {} episodes: return {:.3}  residual threat {:.3}  total threat {:.3}  ring violations {:.2}\n",
                    m.recent.count, m.recent.return_mean, m.recent.residual_threat, m.recent.total_threat, m.recent.ring_violations
                );
            }
        }
    }
    s += &format!(
        "{:<28} {:<20} {:>10} {:>9} {:>8} {:>10} {:>9}\n",
        "actor", "state", "steps/s", "episodes", "weights", "sent", "threat"
    );
    for (id, (m, at)) in &board.actors {
        let state = if at.elapsed() > SILENT_AFTER { "silent" } else { m.state.as_str() };
        let threat = m.residual_threat_mean.map_or("-".into(), |t| format!("{t:.3}"));
        s += &format!(
            "{id:<28} {state:<20} {:>10.0} {:>9} {:>8} {:>10} {:>9}\n",
            m.env_steps_per_sec, m.episodes, m.policy_version, m.transitions_sent, threat
        );
    }
    if board.unreadable > 0 {
        s += &format!("({} unreadable metrics messages ignored)\n", board.unreadable);
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_table_shows_the_learner_and_every_actor() {
        let mut board = Board::default();
        assert!(render(&board).contains("not heard from yet"));
        let learner =
            LearnerMetrics { run: "mall".into(), state: "training".into(), rounds: 12, ..Default::default() };
        board.learner = Some((learner, Instant::now()));
        let actor = ActorMetrics {
            actor: "a1".into(),
            state: "running".into(),
            env_steps_per_sec: 1234.0,
            ..Default::default()
        };
        board.actors.insert("a1".into(), (actor, Instant::now()));
        let table = render(&board);
        assert!(table.contains("rounds 12") && table.contains("a1") && table.contains("1234"), "{table}");
    }
}
