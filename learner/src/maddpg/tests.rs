//! The learner's tests. Helpers shared by every topic are here (random batches, the networks
//! unstacked, the naive MLP and Adam), with the tests of the config, seeding and export; the
//! rest by topic: `rounds` (the stacked round against a naive one), `teammates` (what a critic
//! reads of them), `cloning` and `reward`.

use super::*;
use crate::replay::{Ahead, Batch};
use actor::policy::PolicySpec;
use rand::Rng as _;

mod cloning;
mod reward;
mod rounds;
mod teammates;

fn paper_scenario() -> Scenario {
    Scenario::default()
}

/// A random minibatch: actions are soft one-hots, some steps terminal.
fn random_batch(b: usize, scenario: &Scenario, seed: u64) -> Batch {
    let (a, o, u) = (scenario.bodyguards as i64, scenario.obs_dim() as i64, scenario.act_dim() as i64);
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
    let mut uniform =
        |n: i64, lo: f32, hi: f32| -> Vec<f32> { (0..n).map(|_| rng.random_range(lo..hi)).collect() };
    let b = b as i64;
    let obs = Tensor::from_slice(&uniform(b * a * o, -1.0, 1.0)).view([b, a, o]);
    let next_obs = Tensor::from_slice(&uniform(b * a * o, -1.0, 1.0)).view([b, a, o]);
    let logits = Tensor::from_slice(&uniform(b * a * u, -2.0, 2.0)).view([b, a, u]);
    let act = Tensor::cat(
        &[logits.narrow(2, 0, 5).softmax(2, Kind::Float), logits.narrow(2, 5, u - 5).softmax(2, Kind::Float)],
        2,
    );
    let rew = Tensor::from_slice(&uniform(b * a, -2.0, 0.0)).view([b, a]);
    let done = Tensor::from_slice(&uniform(b, 0.0, 1.0)).gt(0.8).to_kind(Kind::Float);
    Batch { obs, act, rew, next_obs, done, ahead: None }
}

fn uniforms(n: usize, seed: u64) -> Vec<f32> {
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
    (0..n).map(|_| rng.random_range(0.001..0.999)).collect()
}

/// One agent's networks, unstacked: `[weight [out, in], bias [out]]` per layer.
struct Agent {
    actor: Vec<Tensor>,
    critic: Vec<Tensor>,
    target_actor: Vec<Tensor>,
    target_critic: Vec<Tensor>,
    adam: Vec<(Tensor, Tensor)>,
    step: i32,
    /// With `own_term_critic = "local"`.
    own_term: Option<NaiveCritic>,
}

/// A critic and its target, unstacked, with its Adam state.
struct NaiveCritic {
    critic: Vec<Tensor>,
    target: Vec<Tensor>,
    adam: Vec<(Tensor, Tensor)>,
}

/// Zeroed Adam moments for `params`.
fn adam_state<'a>(params: impl IntoIterator<Item = &'a Tensor>) -> Vec<(Tensor, Tensor)> {
    params.into_iter().map(|p| (p.zeros_like(), p.zeros_like())).collect()
}

/// Agent `i`'s networks out of the stacked learner, the critic's first layer re-joined.
fn unstack(learner: &Maddpg, i: i64) -> Agent {
    // A critic's first layer is one weight per input (observation, action), joined back
    // into one matrix over their concatenation, as the naive rounds read it.
    let take = |nets: &Nets, views: &[Tensor], joined: bool| -> Vec<Tensor> {
        let inputs = nets.layout.tensors.iter().filter(|t| t.0.starts_with("0.weight")).count();
        let mut out: Vec<Tensor> = views.iter().map(|v| v.get(i).copy()).collect();
        if joined {
            let w0 = Tensor::cat(&out[..inputs], 1);
            out.splice(0..inputs, [w0]);
        }
        out.into_iter().enumerate().map(|(k, t)| if k % 2 == 1 { t.view(-1) } else { t }).collect()
    };
    let (actors, critics) = (&learner.actors, &learner.critics);
    let actor = take(actors, &actors.views, false);
    let critic = take(critics, &critics.views, true);
    let adam = adam_state(actor.iter().chain(&critic));
    let own_term = learner.own_term.as_ref().map(|nets| {
        let critic = take(nets, &nets.views, true);
        NaiveCritic { target: take(nets, &nets.target_views, true), adam: adam_state(&critic), critic }
    });
    Agent {
        target_actor: take(actors, &actors.target_views, false),
        target_critic: take(critics, &critics.target_views, true),
        actor,
        critic,
        adam,
        step: 0,
        own_term,
    }
}

fn mlp(params: &[Tensor], x: &Tensor) -> Tensor {
    let mut h = x.shallow_clone();
    for (l, wb) in params.chunks(2).enumerate() {
        h = h.matmul(&wb[0].transpose(0, 1)) + &wb[1];
        if l + 1 < params.len() / 2 {
            h = h.relu();
        }
    }
    h
}

fn gumbel_softmax(logits: &Tensor, g: &Tensor, t: f64) -> Tensor {
    let z = (logits + g) / t;
    Tensor::cat(
        &[z.narrow(1, 0, 5).softmax(1, Kind::Float), z.narrow(1, 5, z.size()[1] - 5).softmax(1, Kind::Float)],
        1,
    )
}

/// Per tensor: TF `clip_by_norm`, then PyTorch's Adam.
fn adam_step(
    params: &mut [Tensor],
    grads: &[Tensor],
    state: &mut [(Tensor, Tensor)],
    step: i32,
    hp: &MaddpgConfig,
) {
    tch::no_grad(|| {
        for ((p, g), (m, v)) in params.iter_mut().zip(grads).zip(state.iter_mut()) {
            let norm = f64::try_from(g.norm()).unwrap();
            let g = g * (hp.grad_clip / norm.max(hp.grad_clip));
            *m = &*m * hp.adam_betas[0] + &g * (1.0 - hp.adam_betas[0]);
            *v = &*v * hp.adam_betas[1] + g.square() * (1.0 - hp.adam_betas[1]);
            let m_hat = &*m / (1.0 - hp.adam_betas[0].powi(step));
            let v_hat = &*v / (1.0 - hp.adam_betas[1].powi(step));
            *p -= m_hat / (v_hat.sqrt() + hp.adam_eps) * hp.lr;
        }
    });
}

/// The reference round, agent by agent.
/// The advice at observation column `at` of `obs` (`[B, obs_dim]`) as an action, written out
/// as a residual actor adds it: `(1 − |x| − |y|, x⁺, x⁻, y⁺, y⁻)`, then no utterance.
fn naive_advice(obs: &Tensor, at: i64, u: i64) -> Tensor {
    let (x, y) = (obs.select(1, at), obs.select(1, at + 1));
    let zero = x.zeros_like();
    let mut columns = vec![1.0 - x.abs() - y.abs(), x.relu(), (-&x).relu(), y.relu(), (-&y).relu()];
    columns.extend((5..u).map(|_| zero.shallow_clone()));
    Tensor::stack(&columns, 1)
}

/// Every network of two agents side by side, by name: what a round must leave equal.
fn networks<'a>(got: &'a Agent, want: &'a Agent) -> Vec<(&'static str, &'a [Tensor], &'a [Tensor])> {
    let mut pairs: Vec<(&str, &[Tensor], &[Tensor])> = vec![
        ("actor", &got.actor, &want.actor),
        ("critic", &got.critic, &want.critic),
        ("target actor", &got.target_actor, &want.target_actor),
        ("target critic", &got.target_critic, &want.target_critic),
    ];
    assert_eq!(got.own_term.is_some(), want.own_term.is_some(), "one of the two has an own-term critic");
    if let Some((got, want)) = got.own_term.as_ref().zip(want.own_term.as_ref()) {
        pairs.push(("own-term critic", &got.critic, &want.critic));
        pairs.push(("own-term target critic", &got.target, &want.target));
    }
    pairs
}

fn max_difference(a: &[Tensor], b: &[Tensor]) -> f64 {
    a.iter().zip(b).map(|(x, y)| f64::try_from((x - y).abs().max()).unwrap()).fold(0.0, f64::max)
}

/// The blocking credit and the smoothed threat redo the team's threat from each bodyguard's
/// observed crowd, so a crowd observed in parts around each bodyguard is refused for them;
/// all of it, in any order, is not.
#[test]
fn threat_read_off_the_observation_needs_the_whole_crowd() {
    let mut scenario = paper_scenario();
    scenario.observation.nearest_to = NearestTo::Bodyguard;
    scenario.observation.nearest_bystanders = 3;
    for hp in [
        MaddpgConfig { train_blocking_weight: 1.0, ..MaddpgConfig::default() },
        MaddpgConfig { train_smoothing: 0.05, ..MaddpgConfig::default() },
    ] {
        let err = hp.validate_for(&scenario).expect_err("a crowd seen in parts").to_string();
        assert!(err.contains("nearest_to") && !err.contains('\n'), "{err}");
        assert!(hp.validate_for(&paper_scenario()).is_ok());
        let whole = Scenario {
            observation: proto::config::Observation {
                nearest_bystanders: scenario.bystanders,
                ..scenario.observation.clone()
            },
            ..scenario.clone()
        };
        assert!(hp.validate_for(&whole).is_ok());
    }
    assert!(MaddpgConfig::default().validate_for(&scenario).is_ok());
}

#[test]
fn reading_corrections_needs_the_residual_and_no_q_filter() {
    let mut scenario = paper_scenario();
    scenario.observation.shield_advice = true;
    let hp = MaddpgConfig { critic_action: CriticAction::Correction, ..MaddpgConfig::default() };
    let err = Maddpg::new(&hp, &scenario, 1, Device::Cpu).err().expect("no residual");
    assert!(err.to_string().contains("residual"), "{err}");
    let hp = MaddpgConfig { residual: true, ..hp };
    assert!(Maddpg::new(&hp, &scenario, 1, Device::Cpu).is_ok());
    let filtered = MaddpgConfig { cloning_q_filter: true, cloning_weight: 1.0, ..hp };
    let err = filtered.validate().expect_err("with the Q-filter");
    assert!(err.to_string().contains("Q-filter"), "{err}");
}

/// A replay buffer holding `random_batch(n, …)`'s transitions.
fn random_replay(n: usize, scenario: &Scenario, seed: u64) -> ReplayBuffer {
    let mut replay =
        ReplayBuffer::new(n, scenario.bodyguards, scenario.obs_dim(), scenario.act_dim()).unwrap();
    let batch = random_batch(n, scenario, seed);
    for t in 0..n as i64 {
        let row = |x: &Tensor| Vec::<f32>::try_from(x.get(t).flatten(0, -1)).unwrap();
        replay
            .insert(&row(&batch.obs), &row(&batch.act), &row(&batch.rew), &row(&batch.next_obs), false)
            .unwrap();
    }
    replay
}

#[test]
fn a_residual_learner_needs_the_advice_and_refuses_cloning_symmetries() {
    let mut scenario = paper_scenario();
    let residual = MaddpgConfig { residual: true, ..MaddpgConfig::default() };
    let err = Maddpg::new(&residual, &scenario, 1, Device::Cpu).err().expect("no advice to add to");
    assert!(err.to_string().contains("shield_advice"), "{err}");
    scenario.observation.shield_advice = true;
    assert!(Maddpg::new(&residual, &scenario, 1, Device::Cpu).is_ok());
    let turned = MaddpgConfig { cloning_symmetries: true, ..residual.clone() };
    let err = Maddpg::new(&turned, &scenario, 1, Device::Cpu).err().expect("symmetries with advice");
    assert!(err.to_string().contains("cloning_symmetries"), "{err}");
    scenario.observation.shield_advice = false;
    let framed = MaddpgConfig { cloning_symmetries: true, goal_frame: true, ..MaddpgConfig::default() };
    let err = Maddpg::new(&framed, &scenario, 1, Device::Cpu).err().expect("symmetries in the frame");
    assert!(err.to_string().contains("goal_frame"), "{err}");
}

#[test]
fn same_seed_same_learner_and_rounds() {
    let scenario = paper_scenario();
    let hp = MaddpgConfig { batch_size: 32, ..MaddpgConfig::default() };
    let replay = random_replay(100, &scenario, 5);
    let run = |seed| {
        let mut learner = Maddpg::new(&hp, &scenario, seed, Device::Cpu).unwrap();
        (0..2).for_each(|_| drop(learner.round(&replay).unwrap()));
        learner.critics.online.copy()
    };
    assert!(run(3).equal(&run(3)));
    assert!(!run(3).equal(&run(4)));
}

#[test]
fn unknown_and_bad_maddpg_keys_are_one_line_errors() {
    let parse = |text: &str| MaddpgConfig::from_config(&Config::parse(text).unwrap());
    let hp = parse("[maddpg]\ncritic = \"local\"\nlr = 0.001\n").unwrap();
    assert_eq!((hp.critic, hp.lr, hp.batch_size), (CriticKind::Local, 0.001, 1024));
    let hp = parse("[maddpg]\nown_term_critic = \"local\"\ncritic = \"local\"\n").unwrap();
    assert_eq!((hp.own_term_critic, hp.critic), (OwnTermCritic::Local, CriticKind::Local));
    let hp = parse("[maddpg]\nteammate_actions = \"current\"\n").unwrap();
    assert_eq!((hp.teammate_actions, hp.critic), (TeammateActions::Current, CriticKind::Global));
    assert_eq!(parse("").unwrap(), MaddpgConfig::default());
    // What the actors share comes from `[policy]`, so the learner trains the policy they run.
    let shared = parse("[policy]\nhidden = [32]\ngoal_frame = true\n").unwrap();
    assert_eq!((shared.actor_hidden, shared.goal_frame), (vec![32], true));
    for (text, needle) in [
        ("[maddpg]\nlearning_rate = 0.1\n", "learning_rate"),
        ("[maddpg]\ncritic = \"central\"\n", "central"),
        ("[maddpg]\nteammate_actions = \"sampled\"\n", "sampled"),
        (
            "[maddpg]\nteammate_actions = \"differentiated\"\ncritic_architecture = \"deep-sets\"\n",
            "differentiated",
        ),
        ("[maddpg]\nteammate_actions = \"unread\"\ncritic_architecture = \"deep-sets\"\n", "unread"),
        ("[maddpg]\nteammate_velocities = true\n", "teammate_velocities is for a local"),
        ("[maddpg]\ncritic = \"local\"\ndecoy_teammates = true\n", "decoy_teammates is for a global"),
        ("[maddpg]\nteammate_actions = \"unread\"\ndecoy_teammates = true\n", "decoy_teammates"),
        (
            "[maddpg]\ncritic = \"local\"\nteammate_velocities = true\ncritic_architecture = \"deep-sets\"\n",
            "teammate_velocities is for a local MLP critic",
        ),
        (
            "[maddpg]\ncritic = \"local\"\nteammate_observations = \"own-derivable\"\n",
            "teammate_observations is for",
        ),
        (
            "[maddpg]\nteammate_observations = \"own-copies\"\nteammate_actions = \"differentiated\"\n",
            "teammate_observations is for",
        ),
        ("[maddpg]\nteammate_observations = \"own-derivable\"\ndecoy_teammates = true\n", "no decoys"),
        (
            "[maddpg]\ncritic = \"local\"\nteammate_observations = \"copies-with-team-offsets\"\n",
            "teammate_observations is for",
        ),
        ("[maddpg]\nteammate_observations = \"all\"\n", "all"),
        ("[maddpg]\ntrain_threat_weight_initial = 6.0\n", "train_threat_schedule_rounds"),
        ("[maddpg]\ntrain_threat_schedule_rounds = 100\n", "train_threat_weight_initial"),
        (
            "[maddpg]\ntrain_threat_weight_initial = -1.0\ntrain_threat_schedule_rounds = 100\n",
            "train_threat_weight_initial",
        ),
        ("[maddpg]\nown_term_critic = \"global\"\n", "global"),
        ("[maddpg]\nown_term_critic = \"local\"\nreward_heads = true\n", "own_term_critic"),
        ("[maddpg]\nown_term_critic = \"local\"\ntwin_critics = true\n", "own_term_critic"),
        ("[maddpg]\ngamma = 1.5\n", "gamma"),
        ("[maddpg]\nbatch_size = 0\n", "batch_size"),
        ("[maddpg]\nwarmup_transitions = 2000\nreplay_capacity = 1000\n", "warmup_transitions"),
        ("[maddpg]\nactor_hidden = [32]\n", "actor_hidden"),
        ("[maddpg]\ncritic_hidden = []\n", "critic_hidden"),
    ] {
        let err = parse(text).unwrap_err().to_string();
        assert!(err.contains(needle) && !err.contains('\n'), "{text:?} gave {err:?}");
    }
}

/// `export_target_actor` delivers the target actors, not the online ones the actors explore
/// with; without it the run delivers the online actors.
#[test]
fn the_delivered_policy_is_the_target_actor_when_asked() {
    let scenario = paper_scenario();
    let hp = MaddpgConfig { batch_size: 32, export_target_actor: true, ..MaddpgConfig::default() };
    let replay = random_replay(100, &scenario, 5);
    let mut learner = Maddpg::new(&hp, &scenario, 3, Device::Cpu).unwrap();
    learner.round(&replay).unwrap();
    let first_weights = |w: &PolicyWeights| w.agents[0].layers[0].weight.to_vec();
    let target: Vec<f32> = Vec::try_from(learner.actors.target_views[0].get(0).flatten(0, -1)).unwrap();
    let delivered = learner.export_trained(1);
    assert_eq!(first_weights(&delivered), target);
    assert_ne!(
        first_weights(&delivered),
        first_weights(&learner.export(1)),
        "a round moved the online actor"
    );
    learner.hp.export_target_actor = false;
    assert_eq!(first_weights(&learner.export_trained(1)), first_weights(&learner.export(1)));
}

/// The learner's tch actor and the actors' pure-Rust inference agree on exported weights, in
/// the world's frame and in the goal frame.
#[test]
fn exported_weights_run_the_same_in_the_actor_crate() {
    exported_weights_run_the_same(false);
    exported_weights_run_the_same(true);
}

fn exported_weights_run_the_same(goal_frame: bool) {
    use actor::policy::mlp::{Exploration, MlpPolicy};
    let scenario = paper_scenario();
    let hp = MaddpgConfig { goal_frame, ..MaddpgConfig::default() };
    let mut learner = Maddpg::new(&hp, &scenario, 21, Device::Cpu).unwrap();
    // Move the weights off their initialisation so that every layer is exercised.
    let _ = learner.actors.online.normal_(0.0, 0.3);
    let weights = learner.export(7);
    assert_eq!(weights.version, 7);
    let shape = proto::config::PolicyShape { goal_frame, ..Default::default() };
    let mut policy = MlpPolicy::new(&weights, &scenario, &shape, Exploration::Greedy).unwrap();
    let envs = 33;
    let obs: Vec<f32> = uniforms(envs * 3 * 60, 8).iter().map(|u| 4.0 * u - 2.0).collect();
    let rust = policy.forward(&obs).to_vec();
    let tch_logits = learner.actor_logits(&Tensor::from_slice(&obs).view([envs as i64, 3, 60]));
    let tch_logits = Vec::<f32>::try_from(tch_logits.contiguous().flatten(0, -1)).unwrap();
    assert_eq!(rust.len(), tch_logits.len());
    for (k, (r, t)) in rust.iter().zip(&tch_logits).enumerate() {
        assert!((r - t).abs() <= 1e-5 * r.abs().max(1.0), "logit {k}: actor crate {r}, learner {t}");
    }
}

/// A shared deep-sets critic of `critic`'s view, at a learning rate that fits one minibatch in
/// a few dozen rounds.
fn crowd_critic_config(critic: CriticKind) -> MaddpgConfig {
    MaddpgConfig {
        critic,
        critic_architecture: CriticArchitecture::DeepSets,
        share_parameters: true,
        lr: 0.003,
        ..MaddpgConfig::default()
    }
}

/// The crowd critic trains: rounds on one minibatch bring its TD error down, for the global
/// and the local critic, and it is refused where it has no twin or Q-filter.
#[test]
fn the_crowd_critic_fits_its_targets() {
    let scenario = paper_scenario();
    for critic in [CriticKind::Global, CriticKind::Local] {
        let hp = crowd_critic_config(critic);
        let mut learner = Maddpg::new(&hp, &scenario, 8, Device::Cpu).unwrap();
        let batch = random_batch(64, &scenario, 9);
        let losses: Vec<f32> = (0..60).map(|_| learner.update(&batch, None).critic_loss[0]).collect();
        assert!(losses.iter().all(|l| l.is_finite()));
        assert!(losses[59] < 0.5 * losses[0], "{critic:?}: critic loss {} → {}", losses[0], losses[59]);
        let q = learner.q_values(&batch.obs, &batch.act);
        assert_eq!(q.size(), [64, scenario.bodyguards as i64, 1]);
    }
    let twin = MaddpgConfig {
        critic_architecture: CriticArchitecture::DeepSets,
        twin_critics: true,
        ..MaddpgConfig::default()
    };
    let err = Maddpg::new(&twin, &scenario, 1, Device::Cpu).err().expect("no twin crowd critics");
    assert!(err.to_string().contains("deep-sets"), "{err}");
}

/// With a local critic of the own term, the crowd critic values the team's term alone: its
/// first round is the one a crowd critic makes on a reward without the own term (no ring
/// weight, no speaking penalty), for the global and the local crowd critic. The local critic
/// learns the own term, `q_values` returns it as the second head, and its slope reaches the
/// actor.
#[test]
fn a_crowd_critic_beside_a_local_own_term_critic_values_the_teams_term() {
    let mut scenario = paper_scenario();
    scenario.reward.speak_penalty = 0.0;
    let b = 64;
    let batch = random_batch(b, &scenario, 21);
    let noise = uniforms(2 * scenario.bodyguards * scenario.act_dim() * b, 22);
    for critic in [CriticKind::Global, CriticKind::Local] {
        let crowd = crowd_critic_config(critic);
        let split = MaddpgConfig { own_term_critic: OwnTermCritic::Local, ..crowd.clone() };
        let team_term_only = MaddpgConfig { train_ring_weight: 0.0, ..crowd };
        let mut with_split = Maddpg::new(&split, &scenario, 8, Device::Cpu).unwrap();
        let mut without = Maddpg::new(&team_term_only, &scenario, 8, Device::Cpu).unwrap();
        let _ = tch::no_grad(|| with_split.update_with_noise(&batch, None, None, &noise));
        let _ = tch::no_grad(|| without.update_with_noise(&batch, None, None, &noise));
        let critic_diff = max_difference(&with_split.critics.views, &without.critics.views);
        assert!(critic_diff < 1e-6, "{critic:?}: the crowd critics differ by {critic_diff}");
        let actor_diff = max_difference(&with_split.actors.views, &without.actors.views);
        assert!(actor_diff > 1e-6, "{critic:?}: the own term's slope did not reach the actor");

        let own_loss = |learner: &Maddpg| {
            let q = learner.q_values(&batch.obs, &batch.act);
            assert_eq!(q.size(), [b as i64, scenario.bodyguards as i64, 2]);
            let own = learner.training_terms(&batch).1;
            f64::try_from((q.select(2, 1) - own).square().mean(Kind::Float)).unwrap()
        };
        let before = own_loss(&with_split);
        for _ in 0..60 {
            with_split.update(&batch, None);
        }
        let after = own_loss(&with_split);
        assert!(after < 0.5 * before, "{critic:?}: the own-term critic's error {before} → {after}");
    }
}

/// `Stacking::sample_major` undoes `per_agent`, sliced or not (the deviation's centre goes
/// through both).
#[test]
fn sample_major_is_the_inverse_of_per_agent() {
    let team = Tensor::arange(6 * 3 * 4, (Kind::Float, Device::Cpu)).view([6, 3, 4]);
    for slices in [1, 2, 3] {
        let st = Stacking::sliced(3, 6, slices);
        let back = st.sample_major(&st.per_agent(&team));
        assert_eq!(
            Vec::<f32>::try_from(back.flatten(0, -1)).unwrap(),
            Vec::<f32>::try_from(team.flatten(0, -1)).unwrap()
        );
    }
}

/// Prioritised replay's importance weights scale each sample's critic loss: all 1 is the
/// uniform update to the bit, all 0 leaves the critic where it was (Adam steps by m/√v = 0).
#[test]
fn importance_weights_scale_each_samples_critic_loss() {
    let scenario = paper_scenario();
    let hp = MaddpgConfig::default();
    let b = 32;
    let batch = random_batch(b, &scenario, 3);
    let noise = uniforms(2 * scenario.bodyguards * scenario.act_dim() * b, 4);
    let critic_after = |weights: Option<Tensor>| {
        let mut learner = Maddpg::new(&hp, &scenario, 5, Device::Cpu).unwrap();
        let _ = tch::no_grad(|| learner.update_with_noise(&batch, None, weights.as_ref(), &noise));
        unstack(&learner, 0).critic
    };
    let before = unstack(&Maddpg::new(&hp, &scenario, 5, Device::Cpu).unwrap(), 0).critic;
    let ones = Tensor::ones([b as i64], (Kind::Float, Device::Cpu));
    assert_eq!(max_difference(&critic_after(Some(ones.shallow_clone())), &critic_after(None)), 0.0);
    assert_eq!(max_difference(&critic_after(Some(ones.zeros_like())), &before), 0.0);
    assert!(max_difference(&critic_after(None), &before) > 0.0);
}

/// With `prioritised_replay_alpha`, rounds come to draw the one transition whose reward the
/// critic cannot yet explain far more often than the uniform 1 in 256.
#[test]
fn prioritised_rounds_draw_the_transition_the_critic_is_most_wrong_about() {
    let scenario = paper_scenario();
    let hp = MaddpgConfig { batch_size: 64, prioritised_replay_alpha: 1.0, ..MaddpgConfig::default() };
    let mut learner = Maddpg::new(&hp, &scenario, 2, Device::Cpu).unwrap();
    let (a, o, u) = (scenario.bodyguards, scenario.obs_dim(), scenario.act_dim());
    let mut replay = ReplayBuffer::new(256, a, o, u).unwrap();
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(9);
    let mut act = vec![0.0; a * u];
    for i in 0..a {
        act[i * u] = 1.0;
        act[i * u + MOVE_CHOICES] = 1.0;
    }
    let outlier = 100;
    for slot in 0..256 {
        let obs: Vec<f32> = (0..a * o).map(|_| rng.random_range(-0.1..0.1)).collect();
        let reward = if slot == outlier { -50.0 } else { 0.0 };
        replay.insert(&obs, &act, &vec![reward; a], &obs, false).unwrap();
    }
    for _ in 0..20 {
        learner.round(&replay).unwrap();
    }
    let priorities = learner.priorities.as_ref().expect("made by the first round");
    let draw = priorities.draw(10_000, replay.len(), &mut rng).unwrap();
    let share = draw.rows.iter().filter(|&&r| r == outlier).count() as f64 / 10_000.0;
    assert!(share > 0.05, "the outlier is drawn {share} of the time");
    let outlier_weight = draw.weights[draw.rows.iter().position(|&r| r == outlier).unwrap()];
    assert!(outlier_weight < 1.0, "the most drawn sample must weigh least, got {outlier_weight}");
}
