//! The key expressions of a run: everything lives under `bodyguard/<run>/`.
//!
//! | key | from → to | payload |
//! | --- | --- | --- |
//! | `tx/<actor>` | actor → learner | `TransitionBatch` (envelope) |
//! | `weights` | learner → actors | `WeightsUpdate` (envelope) |
//! | `weights/latest` | queryable on the learner | `WeightsRequest` in, the newest `WeightsUpdate` out |
//! | `hello` | queryable on the learner | `Hello` in, `Welcome` or a refusal out |
//! | `credit/<actor>` | learner → actor | `Credit` (envelope) |
//! | `metrics/learner`, `metrics/actor/<actor>`, `metrics/eval` | → anyone | JSON |
//! | `alive/learner/<id>`, `alive/actor/<actor>` | liveliness tokens | |
//!
//! The learner's token carries a public id drawn at random for each learner process (16 hex
//! digits), so actors can tell two learners of one run apart, address their hello to one, and
//! stay with the one that welcomed them while its token lives.

/// Builds the keys of one run.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Keys {
    prefix: String,
}

/// Whether `id` can name an actor (one key chunk, no wildcards).
pub fn valid_id(id: &str) -> bool {
    !id.is_empty() && !id.contains(['/', '*', '$', '#', '?']) && !id.chars().any(char::is_whitespace)
}

impl Keys {
    pub fn new(run: &str) -> Keys {
        Keys { prefix: format!("bodyguard/{run}") }
    }

    pub fn transitions(&self, actor: &str) -> String {
        format!("{}/tx/{actor}", self.prefix)
    }
    pub fn all_transitions(&self) -> String {
        format!("{}/tx/*", self.prefix)
    }
    pub fn weights(&self) -> String {
        format!("{}/weights", self.prefix)
    }
    pub fn latest_weights(&self) -> String {
        format!("{}/weights/latest", self.prefix)
    }
    pub fn hello(&self) -> String {
        format!("{}/hello", self.prefix)
    }
    pub fn credit(&self, actor: &str) -> String {
        format!("{}/credit/{actor}", self.prefix)
    }
    pub fn learner_metrics(&self) -> String {
        format!("{}/metrics/learner", self.prefix)
    }
    pub fn actor_metrics(&self, actor: &str) -> String {
        format!("{}/metrics/actor/{actor}", self.prefix)
    }
    pub fn eval_metrics(&self) -> String {
        format!("{}/metrics/eval", self.prefix)
    }
    pub fn all_metrics(&self) -> String {
        format!("{}/metrics/**", self.prefix)
    }
    pub fn learner_alive(&self, id: u64) -> String {
        format!("{}/alive/learner/{id:016x}", self.prefix)
    }
    /// The token of a learner of protocol version 1 (before learner ids), so that an actor can
    /// say why it cannot join one.
    pub fn v1_learner_alive(&self) -> String {
        format!("{}/alive/learner", self.prefix)
    }
    pub fn all_learners_alive(&self) -> String {
        format!("{}/alive/learner/*", self.prefix)
    }

    /// The learner id in an `alive/learner/<id>` key.
    pub fn learner_of(&self, key: &str) -> Option<u64> {
        let hex = key.strip_prefix(self.prefix.as_str())?.strip_prefix("/alive/learner/")?;
        (hex.len() == 16).then(|| u64::from_str_radix(hex, 16).ok()).flatten()
    }
    pub fn actor_alive(&self, actor: &str) -> String {
        format!("{}/alive/actor/{actor}", self.prefix)
    }
    pub fn all_actors_alive(&self) -> String {
        format!("{}/alive/actor/*", self.prefix)
    }

    /// The actor id in a `tx/<actor>`, `alive/actor/<actor>` or `metrics/actor/<actor>` key.
    pub fn actor_of<'k>(&self, key: &'k str) -> Option<&'k str> {
        let rest = key.strip_prefix(self.prefix.as_str())?.strip_prefix('/')?;
        let id = rest
            .strip_prefix("tx/")
            .or_else(|| rest.strip_prefix("alive/actor/"))
            .or_else(|| rest.strip_prefix("metrics/actor/"))?;
        valid_id(id).then_some(id)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_nest_under_the_run_and_name_their_actor() {
        let k = Keys::new("mall");
        assert_eq!(k.transitions("a1"), "bodyguard/mall/tx/a1");
        assert_eq!(k.actor_of("bodyguard/mall/tx/a1"), Some("a1"));
        assert_eq!(k.actor_of("bodyguard/mall/alive/actor/a2"), Some("a2"));
        assert_eq!(k.actor_of("bodyguard/other/tx/a1"), None);
        assert_eq!(k.actor_of("bodyguard/mall/weights"), None);
        let token = k.learner_alive(0x00ab_cdef_0123_4567);
        assert_eq!(token, "bodyguard/mall/alive/learner/00abcdef01234567");
        assert_eq!(k.learner_of(&token), Some(0x00ab_cdef_0123_4567));
        assert_eq!(k.learner_of("bodyguard/mall/alive/learner/xyz"), None);
        assert_eq!(k.learner_of("bodyguard/other/alive/learner/00abcdef01234567"), None);
    }

    #[test]
    fn ids_are_single_chunks() {
        assert!(valid_id("host-3.actor-1"));
        assert!(!valid_id("a/b") && !valid_id("*") && !valid_id("") && !valid_id("a b"));
    }
}
