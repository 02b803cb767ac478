//! The learner side of Bodyguard: the replay buffer, MADDPG/DDPG in tch, checkpoints, the
//! replay-ratio schedule, and the training loops built on them (in-process, and distributed
//! over Zenoh with credit-based flow control, liveliness, metrics and local actor supervision).

pub mod alloc;
pub mod bench;
pub mod checkpoint;
pub mod closed_loop;
pub mod critic_check;
pub mod critic_choose;
pub mod critic_slope;
pub mod demonstrations;
pub mod distributed;
pub mod episode_search;
pub mod experiment;
pub mod in_process;
pub mod ingest;
pub mod maddpg;
pub mod network;
pub mod planner_distil;
pub mod planner_dump;
pub mod priority;
pub mod replay;
pub mod report;
pub mod roster;
pub mod run_log;
pub mod schedule;
pub mod settings;
pub mod slope_follow;
pub mod supervisor;
pub mod trainer;
pub mod transport_bench;
pub mod validation;
pub mod watch;
