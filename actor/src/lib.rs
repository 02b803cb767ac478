//! The actor side of Bodyguard: the crowded-mall world, many worlds side by side, the scripted
//! and learned bodyguard policies, and the rollout, evaluation, tracing and rendering built on
//! them. This crate never links libtorch: an actor machine needs only this crate's binary.

pub mod behaviour;
pub mod bench;
pub mod cli;
pub mod eval;
pub mod experience;
pub mod policy;
pub mod progress;
pub mod remote;
pub mod render;
pub mod rng;
pub mod rollout;
pub mod subnormals;
pub mod tensor_file;
pub mod trace;
pub mod vec_env;
pub mod world;
