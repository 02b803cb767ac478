//! MADDPG learns: a small mall trained in-process (fixed seed, about 25 s in release) scores
//! clearly better than the random policy on both terms of the reward.

use actor::eval::{play_episodes, MetricSummary};
use actor::policy::PolicySpec;
use actor::world::EpisodeStats;
use learner::settings::LearnerSettings;
use learner::trainer::Trainer;
use std::path::Path;
use std::sync::atomic::AtomicBool;

fn small_config() -> proto::config::Config {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/small.toml");
    proto::config::Config::load(&path).unwrap()
}

/// Both policies play the same episodes (same seeds), so compare them episode by episode: the
/// trained one is clearly better when the whole 95% interval of the paired difference is below
/// zero and the mean is at least `margin` of the random policy's.
fn clearly_below(
    trained: &[EpisodeStats],
    random: &[EpisodeStats],
    metric: fn(&EpisodeStats) -> f64,
    name: &str,
    margin: f64,
) {
    let diffs: Vec<f64> = trained.iter().zip(random).map(|(t, r)| metric(t) - metric(r)).collect();
    let diff = MetricSummary::of(&diffs);
    let base = random.iter().map(metric).sum::<f64>() / random.len() as f64;
    eprintln!(
        "{name}: trained − random = {:.4} ± {:.4} per episode (random's mean {base:.4})",
        diff.mean, diff.ci95
    );
    assert!(
        diff.mean + diff.ci95 < 0.0 && -diff.mean > margin * base,
        "{name}: trained − random = {:.4} ± {:.4} per episode (random's mean {base:.4}) is not clearly below zero",
        diff.mean,
        diff.ci95
    );
}

#[test]
fn trained_bodyguard_beats_the_random_policy() {
    let config = small_config();
    let settings = LearnerSettings { threads: 2, ..LearnerSettings::from_config(&config).unwrap() };
    tch::set_num_threads(2);
    let dir = std::env::temp_dir().join(format!("bodyguard-learning-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let mut trainer = Trainer::new(config.clone(), settings, &dir).unwrap();
    learner::in_process::train(&mut trainer, learner::in_process::Report::Quiet, &AtomicBool::new(false))
        .unwrap();
    let policy = trainer.write_policy(false).unwrap();

    let episodes = 2000;
    let trained = play_episodes(&config, &PolicySpec::Weights(policy), episodes, 99, false).unwrap();
    let random = play_episodes(&config, &PolicySpec::Random, episodes, 99, false).unwrap();
    clearly_below(&trained, &random, |e| e.ring_violations as f64, "ring violations", 0.75);
    clearly_below(&trained, &random, |e| e.residual_threat, "residual threat", 0.05);
    std::fs::remove_dir_all(&dir).ok();
}

/// The in-process path is the debugging mode: the same config and seed train the same policy,
/// bit for bit.
#[test]
fn in_process_training_is_deterministic_for_a_seed() {
    let mut config = small_config();
    config.run.episodes = 1200;
    let train = |tag: &str| {
        let dir = std::env::temp_dir().join(format!("bodyguard-determinism-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let settings = LearnerSettings { threads: 2, ..LearnerSettings::from_config(&config).unwrap() };
        let mut trainer = Trainer::new(config.clone(), settings, &dir).unwrap();
        learner::in_process::train(&mut trainer, learner::in_process::Report::Quiet, &AtomicBool::new(false))
            .unwrap();
        assert!(trainer.rounds() > 100, "long enough to train: {} rounds", trainer.rounds());
        let bytes = std::fs::read(trainer.write_policy(false).unwrap()).unwrap();
        std::fs::remove_dir_all(&dir).ok();
        bytes
    };
    tch::set_num_threads(2);
    assert_eq!(train("a"), train("b"));
}
