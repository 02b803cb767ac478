//! Who feeds the learner: every actor seen alive, the session it was welcomed with, what it
//! has been granted and what has arrived from it. Credit is granted in whole batches, a couple
//! ahead per actor, and never beyond what the schedule allows in all.
//!
//! The roster is also the gate every batch passes on Zenoh's receive thread (`admit`): only
//! the current session of a welcomed actor gets in, each batch numbered above the last one
//! admitted, starting after the transitions already admitted, and within the credit granted.
//! A replayed, duplicated, stale or uninvited batch is refused with its reason.

use proto::wire::{Hello, TransitionBatch, CREDIT_BATCHES_AHEAD};
use std::collections::BTreeMap;

#[derive(Debug, Clone, Default)]
struct Member {
    alive: bool,
    introduced: bool,
    /// The session of its latest welcome (0: none yet), and the process it went to.
    session: u64,
    instance: u64,
    /// Transitions per batch.
    batch: u64,
    granted: u64,
    /// Transitions taken by the trainer (drives credit).
    received: u64,
    /// The newest batch admitted this session, and the `sent` it carried.
    last_seq: Option<u64>,
    admitted_sent: u64,
}

impl Member {
    fn outstanding(&self) -> u64 {
        self.granted.saturating_sub(self.received)
    }
}

/// Why a well-formed batch was not admitted: a stable label and the detail.
pub type Refusal = (&'static str, String);

#[derive(Debug, Default)]
pub struct Roster {
    members: BTreeMap<String, Member>,
    /// Where the next round of grants starts, so no actor is always served last.
    turn: usize,
    pub joins: u64,
    pub leaves: u64,
}

impl Roster {
    /// An actor says hello (first time, rejoining a new learner, again after a lost welcome,
    /// or a new process under an id whose old process is gone): it gets `session`, which ends
    /// any earlier session of that id, and its accounts start from what it says it has sent.
    /// Returns its first credit (nothing yet: `grant` hands it out), or `None` while another
    /// process works under that id (its liveliness token alive).
    pub fn introduce(&mut self, hello: &Hello, session: u64) -> Option<u64> {
        let member = self.members.entry(hello.actor.clone()).or_default();
        if member.alive && member.introduced && member.instance != hello.instance {
            return None;
        }
        *member = Member {
            alive: true,
            introduced: true,
            session,
            instance: hello.instance,
            batch: hello.batch.max(1) as u64,
            granted: hello.sent,
            received: hello.sent,
            last_seq: None,
            admitted_sent: hello.sent,
        };
        Some(member.granted)
    }

    /// Whether `session` is `actor`'s current, welcomed session.
    pub fn welcomed(&self, actor: &str, session: u64) -> bool {
        self.members.get(actor).is_some_and(|m| m.introduced && m.session == session && session != 0)
    }

    /// Lets a batch in, or says why not. Called on the receive thread for every batch that
    /// decoded, fits the run and came from its learner's incarnation.
    pub fn admit(&mut self, batch: &TransitionBatch) -> Result<(), Refusal> {
        let Some(member) = self.members.get_mut(&batch.actor).filter(|m| m.introduced && m.session != 0)
        else {
            return Err(("stale_session", format!("{:?} has no session with this learner", batch.actor)));
        };
        if batch.session != member.session {
            return Err((
                "stale_session",
                format!(
                    "batch of session {:016x}, {:?} is on {:016x}",
                    batch.session, batch.actor, member.session
                ),
            ));
        }
        let first_sent = batch.sent - batch.len() as u64;
        if member.last_seq.is_some_and(|last| batch.seq <= last) || first_sent < member.admitted_sent {
            return Err((
                "replayed",
                format!(
                    "batch {} (transitions {first_sent}..{}) of {:?} after batch {:?} (up to {})",
                    batch.seq, batch.sent, batch.actor, member.last_seq, member.admitted_sent
                ),
            ));
        }
        if batch.sent > member.granted {
            return Err((
                "over_credit",
                format!("{:?} claims {} sent, granted {}", batch.actor, batch.sent, member.granted),
            ));
        }
        member.last_seq = Some(batch.seq);
        member.admitted_sent = batch.sent;
        Ok(())
    }

    /// A fixed credit outside the schedule, for the transport benchmark's publishers.
    pub fn open_credit(&mut self, actor: &str, granted: u64) {
        if let Some(member) = self.members.get_mut(actor) {
            member.granted = member.granted.max(granted);
        }
    }

    /// Its liveliness token appeared.
    pub fn seen_alive(&mut self, id: &str) {
        let member = self.members.entry(id.to_string()).or_default();
        if !member.alive {
            member.alive = true;
            self.joins += 1;
        }
    }

    /// Its liveliness token disappeared: its session ends and its outstanding credit goes
    /// back to the pool. Returns whether it had been welcomed: only an actor that joined
    /// leaves (and counts in `leaves`), not one refused or never introduced.
    pub fn gone(&mut self, id: &str) -> bool {
        let Some(member) = self.members.get_mut(id) else { return false };
        let joined = member.introduced;
        if member.alive && joined {
            self.leaves += 1;
        }
        member.alive = false;
        member.introduced = false;
        member.granted = member.received;
        joined
    }

    /// The trainer took `transitions` of session `session` from `id`.
    pub fn received(&mut self, id: &str, session: u64, transitions: u64) {
        if let Some(member) = self.members.get_mut(id).filter(|m| m.session == session) {
            member.received += transitions;
        }
    }

    /// Hands out credit while the schedule allows (`allowance` transitions inserted in all,
    /// `inserted` so far); returns each actor whose grant grew, with its session and new total.
    pub fn grant(&mut self, allowance: u64, inserted: u64) -> Vec<(String, u64, u64)> {
        let outstanding: u64 = self.members.values().filter(|m| m.introduced).map(Member::outstanding).sum();
        let mut budget = allowance.saturating_sub(inserted + outstanding);
        let ids: Vec<String> =
            self.members.iter().filter(|(_, m)| m.alive && m.introduced).map(|(id, _)| id.clone()).collect();
        let mut grown = Vec::new();
        if ids.is_empty() {
            return grown;
        }
        self.turn = (self.turn + 1) % ids.len();
        for k in 0..ids.len() {
            let id = &ids[(self.turn + k) % ids.len()];
            let member = self.members.get_mut(id).expect("listed above");
            let before = member.granted;
            while member.outstanding() < CREDIT_BATCHES_AHEAD * member.batch && budget >= member.batch {
                member.granted += member.batch;
                budget -= member.batch;
            }
            if member.granted != before {
                grown.push((id.clone(), member.session, member.granted));
            }
        }
        grown
    }

    /// Every working actor's session and credit so far: re-sent now and then, so that a grant
    /// that overtook its actor's welcome (and was dropped as not yet its own) is not lost.
    pub fn standing(&self) -> Vec<(String, u64, u64)> {
        let working = self.members.iter().filter(|(_, m)| m.alive && m.introduced);
        working.map(|(id, m)| (id.clone(), m.session, m.granted)).collect()
    }

    pub fn alive(&self) -> usize {
        self.members.values().filter(|m| m.alive).count()
    }

    /// Every actor ever welcomed, with its latest session.
    pub fn sessions(&self) -> Vec<(String, u64)> {
        self.members.iter().filter(|(_, m)| m.session != 0).map(|(id, m)| (id.clone(), m.session)).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hello(actor: &str, sent: u64) -> Hello {
        Hello { learner: 1, instance: 100, actor: actor.into(), sent, envs: 8, batch: 64 }
    }

    #[test]
    fn credit_never_exceeds_the_allowance_and_is_shared() {
        let mut r = Roster::default();
        r.introduce(&hello("a", 0), 10);
        r.introduce(&hello("b", 0), 11);
        // Room for 3 batches: one actor gets two, the other one.
        let grants = r.grant(3 * 64, 0);
        let total: u64 = grants.iter().map(|g| g.2).sum();
        assert_eq!(total, 3 * 64);
        // Nothing more until transitions arrive and the allowance grows.
        assert!(r.grant(3 * 64, 0).is_empty());
        r.received("a", 10, 64);
        assert!(r.grant(3 * 64, 64).is_empty(), "arrivals alone do not raise the allowance");
        assert_eq!(r.grant(4 * 64, 64).len(), 1);
    }

    #[test]
    fn a_departed_actor_returns_its_credit_and_a_rejoining_one_restarts_its_accounts() {
        let mut r = Roster::default();
        r.seen_alive("a");
        r.introduce(&hello("a", 0), 10);
        r.grant(10 * 64, 0);
        r.gone("a");
        assert_eq!((r.joins, r.leaves, r.alive()), (1, 1, 0));
        r.introduce(&hello("b", 0), 11);
        let grants = r.grant(2 * 64, 0);
        assert_eq!(grants, vec![("b".to_string(), 11, 128)], "a's unused credit was released");
        r.seen_alive("a");
        assert_eq!(r.introduce(&hello("a", 640), 12), Some(640));
    }

    fn batch(actor: &str, session: u64, seq: u64, sent: u64) -> TransitionBatch {
        TransitionBatch {
            actor: actor.into(),
            session,
            seq,
            sent,
            obs_row: vec![0; 64],
            episodes: vec![Default::default()],
            ..Default::default()
        }
    }

    #[test]
    fn only_the_current_session_gets_in_in_order_and_within_its_credit() {
        let mut r = Roster::default();
        assert_eq!(r.admit(&batch("a", 7, 0, 64)).unwrap_err().0, "stale_session", "never welcomed");
        r.introduce(&hello("a", 0), 7);
        r.grant(10 * 64, 0);
        assert_eq!(r.admit(&batch("a", 8, 0, 64)).unwrap_err().0, "stale_session", "a guessed session");
        let first = batch("a", 7, 0, 64);
        r.admit(&first).unwrap();
        // The same batch again, any number of times, and an older one: replays.
        for _ in 0..100 {
            assert_eq!(r.admit(&first).unwrap_err().0, "replayed");
        }
        assert_eq!(r.admit(&batch("a", 7, 1, 64)).unwrap_err().0, "replayed", "overlapping transitions");
        r.admit(&batch("a", 7, 1, 128)).unwrap();
        // Gaps (a batch lost in a reconnection) are fine; running past the credit is not.
        assert_eq!(r.admit(&batch("a", 7, 3, 192)).unwrap_err().0, "over_credit");
        r.received("a", 7, 128);
        r.grant(10 * 64, 128);
        // A new process under the same id waits while the old one's token lives, then ends
        // the old session.
        let newcomer = Hello { instance: 101, ..hello("a", 0) };
        assert_eq!(r.introduce(&newcomer, 9), None);
        r.admit(&batch("a", 7, 2, 192)).unwrap();
        r.gone("a");
        r.seen_alive("a");
        assert_eq!(r.introduce(&newcomer, 9), Some(0));
        r.grant(10 * 64, 128);
        assert_eq!(r.admit(&batch("a", 7, 3, 256)).unwrap_err().0, "stale_session");
        r.admit(&batch("a", 9, 0, 64)).unwrap();
        // One that left must say hello again.
        r.gone("a");
        assert_eq!(r.admit(&batch("a", 9, 1, 128)).unwrap_err().0, "stale_session");
        assert!(!r.welcomed("a", 9));
    }
}
