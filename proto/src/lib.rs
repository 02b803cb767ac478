//! What actors and the learner share: the config file, the wire types, the versioned envelope
//! (the only code that knows bincode), the Zenoh key expressions, and session helpers.

pub mod config;
pub mod envelope;
pub mod keys;
pub mod metrics;
pub mod session;
pub mod wire;
