//! Who feeds the learner: every actor seen alive, what it has been granted and what has
//! arrived from it. Credit is granted in whole batches, a couple ahead per actor, and never
//! beyond what the schedule allows in all.

use proto::wire::Hello;
use std::collections::BTreeMap;

/// Batches of credit each actor may have outstanding: one in flight while it rolls out the next.
const BATCHES_AHEAD: u64 = 2;

#[derive(Debug, Clone, Default)]
struct Member {
    alive: bool,
    introduced: bool,
    /// Transitions per batch.
    batch: u64,
    granted: u64,
    received: u64,
}

impl Member {
    fn outstanding(&self) -> u64 {
        self.granted.saturating_sub(self.received)
    }
}

#[derive(Debug, Default)]
pub struct Roster {
    members: BTreeMap<String, Member>,
    /// Where the next round of grants starts, so no actor is always served last.
    turn: usize,
    pub joins: u64,
    pub leaves: u64,
}

impl Roster {
    /// An actor says hello (first time, or rejoining a new learner): its accounts start from
    /// what it says it has sent. Returns its first credit (nothing yet: `grant` hands it out).
    pub fn introduce(&mut self, hello: &Hello) -> u64 {
        let member = self.members.entry(hello.actor.clone()).or_default();
        member.introduced = true;
        member.alive = true;
        member.batch = hello.batch.max(1) as u64;
        member.granted = hello.sent;
        member.received = hello.sent;
        member.granted
    }

    /// Its liveliness token appeared.
    pub fn seen_alive(&mut self, id: &str) {
        let member = self.members.entry(id.to_string()).or_default();
        if !member.alive {
            member.alive = true;
            self.joins += 1;
        }
    }

    /// Its liveliness token disappeared: its outstanding credit goes back to the pool.
    pub fn gone(&mut self, id: &str) {
        if let Some(member) = self.members.get_mut(id) {
            if member.alive {
                self.leaves += 1;
            }
            member.alive = false;
            member.introduced = false;
            member.granted = member.received;
        }
    }

    pub fn received(&mut self, id: &str, transitions: u64) {
        if let Some(member) = self.members.get_mut(id) {
            member.received += transitions;
        }
    }

    /// Hands out credit while the schedule allows (`allowance` transitions inserted in all,
    /// `inserted` so far); returns each actor whose grant grew, with its new total.
    pub fn grant(&mut self, allowance: u64, inserted: u64) -> Vec<(String, u64)> {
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
            while member.outstanding() < BATCHES_AHEAD * member.batch && budget >= member.batch {
                member.granted += member.batch;
                budget -= member.batch;
            }
            if member.granted != before {
                grown.push((id.clone(), member.granted));
            }
        }
        grown
    }

    pub fn alive(&self) -> usize {
        self.members.values().filter(|m| m.alive).count()
    }

    /// Every actor ever seen.
    pub fn ids(&self) -> Vec<String> {
        self.members.keys().cloned().collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hello(actor: &str, sent: u64) -> Hello {
        Hello { actor: actor.into(), sent, envs: 8, batch: 64 }
    }

    #[test]
    fn credit_never_exceeds_the_allowance_and_is_shared() {
        let mut r = Roster::default();
        r.introduce(&hello("a", 0));
        r.introduce(&hello("b", 0));
        // Room for 3 batches: one actor gets two, the other one.
        let grants = r.grant(3 * 64, 0);
        let total: u64 = grants.iter().map(|g| g.1).sum();
        assert_eq!(total, 3 * 64);
        // Nothing more until transitions arrive and the allowance grows.
        assert!(r.grant(3 * 64, 0).is_empty());
        r.received("a", 64);
        assert!(r.grant(3 * 64, 64).is_empty(), "arrivals alone do not raise the allowance");
        assert_eq!(r.grant(4 * 64, 64).len(), 1);
    }

    #[test]
    fn a_departed_actor_returns_its_credit_and_a_rejoining_one_restarts_its_accounts() {
        let mut r = Roster::default();
        r.seen_alive("a");
        r.introduce(&hello("a", 0));
        r.grant(10 * 64, 0);
        r.gone("a");
        assert_eq!((r.joins, r.leaves, r.alive()), (1, 1, 0));
        r.introduce(&hello("b", 0));
        let grants = r.grant(2 * 64, 0);
        assert_eq!(grants, vec![("b".to_string(), 128)], "a's unused credit was released");
        r.seen_alive("a");
        assert_eq!(r.introduce(&hello("a", 640)), 640);
    }
}
