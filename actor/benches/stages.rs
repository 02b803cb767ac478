//! `cargo bench -p bodyguard-actor`: the world's stages one at a time, in isolation, on states
//! taken from real paper-scale episodes (ns per call).

use actor::world::proximity::Proximity;
use actor::world::{Vec2, World};
use proto::config::Config;
use std::hint::black_box;
use std::sync::Arc;
use std::time::Instant;

fn time<R>(name: &str, calls: u64, mut f: impl FnMut() -> R) {
    for _ in 0..calls / 10 {
        black_box(f());
    }
    let start = Instant::now();
    for _ in 0..calls {
        black_box(f());
    }
    println!("{name:<28} {:>8.1} ns/call", start.elapsed().as_nanos() as f64 / calls as f64);
}

fn main() {
    let config = Config::parse("").unwrap();
    let scenario = Arc::new(config.scenario.clone());
    // Real states from many episodes, replayed in turn so that branch predictors see what a
    // rollout shows them rather than one memorised state.
    let mut envs = actor::vec_env::VecEnv::new(Arc::clone(&scenario), 64, 5, true);
    let mut circle = actor::policy::scripted::Circle::default();
    let mut actions = vec![0.0; 64 * scenario.bodyguards * scenario.act_dim()];
    let mut states: Vec<World> = Vec::new();
    for _ in 0..40 {
        actor::policy::Policy::act(&mut circle, &envs, &mut actions);
        envs.step(&actions);
        states.extend(envs.worlds().iter().cloned());
    }
    let snapshots: Vec<Vec<Vec2>> = states.iter().map(|w| w.agents().map(|a| a.1).collect()).collect();
    let active = vec![true; snapshots[0].len()];
    let mut near = Proximity::default();
    let mut k = 0;
    let mut next = |n: usize| {
        k = (k + 1) % n;
        k
    };
    time("close pairs (14 agents)", 2_000_000, || {
        near.compute(&snapshots[next(snapshots.len())], &active, 0.3);
        near.pairs().len()
    });
    let padded: Vec<([f32; 16], [f32; 16])> = snapshots
        .iter()
        .map(|p| {
            let (mut x, mut y) = ([1e15f32; 16], [1e15f32; 16]);
            for (i, v) in p.iter().enumerate() {
                x[i] = v.x;
                y[i] = v.y;
            }
            (x, y)
        })
        .collect();
    time("  square rows of 16, masks", 2_000_000, || {
        let (x, y) = &padded[next(padded.len())];
        let mut total = 0u32;
        for a in 0..14 {
            let (xa, ya) = (x[a], y[a]);
            let mut mask = 0u32;
            for b in 0..16 {
                let (dx, dy) = (x[b] - xa, y[b] - ya);
                mask |= ((dx * dx + dy * dy < 0.09) as u32) << b;
            }
            total += (mask & (!0u32 << a << 1)).count_ones();
        }
        total
    });
    let mut obs = vec![0.0; scenario.bodyguards * scenario.obs_dim()];
    let mut observed = states.clone();
    time("observe (3 bodyguards)", 2_000_000, || {
        let i = next(observed.len());
        observed[i].observe(&mut obs)
    });
    // The default's observation, whose advice the distilled chooser gives: the network's
    // share of a step.
    let mall = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/mall.toml");
    let advised = Arc::new(Config::load(&mall).expect("configs/mall.toml").scenario);
    let mut advised_obs = vec![0.0; advised.bodyguards * advised.obs_dim()];
    let mut advised_envs = actor::vec_env::VecEnv::new(Arc::clone(&advised), 64, 5, true);
    let mut chosen: Vec<World> = Vec::new();
    for _ in 0..40 {
        actor::policy::Policy::act(&mut circle, &advised_envs, &mut actions);
        advised_envs.step(&actions);
        chosen.extend(advised_envs.worlds().iter().cloned());
    }
    time("observe, chooser's advice", 200_000, || {
        let i = next(chosen.len());
        chosen[i].observe(&mut advised_obs)
    });
    let mut unchosen = (*advised).clone();
    unchosen.observation.advice_chooser.clear();
    let unchosen = Arc::new(unchosen);
    let mut shield_advised: Vec<World> =
        (0..2560).map(|i| World::new(Arc::clone(&unchosen), true, i)).collect();
    time("observe, shield's advice", 2_000_000, || {
        let i = next(shield_advised.len());
        shield_advised[i].observe(&mut advised_obs)
    });
    time("threat", 2_000_000, || states[next(states.len())].assess_threat(None));
    let mut stepping = states.clone();
    let mut rewards = vec![0.0; scenario.bodyguards];
    let still = vec![0.0; scenario.bodyguards * scenario.act_dim()];
    time("whole step", 2_000_000, || {
        let i = next(stepping.len());
        let r = stepping[i].step(black_box(&still), &mut rewards);
        if r.ended() {
            stepping[i].reset(i as u64);
        }
        r
    });
}
