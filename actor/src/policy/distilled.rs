//! `distilled:NET[@THRESHOLD]`: a network that imitates the planner's decisions, acting on each
//! bodyguard's own observation (docs/results/notes.md, hypothesis 23).
//!
//! `learner/analysis/planner_distil.py` fits it, from `learner planner-dump`'s states, as a
//! classifier over "keep shield's movement" and the planner's candidates. Each bodyguard keeps
//! shield's movement unless the network puts more than the threshold on leaving it, and then
//! takes the candidate it rates highest. The network is read from the script's safetensors file
//! (`mean`, `std`, then the layers of either form `chooser_net` plays: flat, or reading the
//! crowd as a set, hypothesis 46, with or without attention between bystanders, 49) and
//! applied in plain Rust, a world's team at a time (`dense`), so actors run it without
//! libtorch.
//!
//! `distilled:NET@T+NET2@T2` is one chooser of two networks: the second (`fallback`, e.g.
//! `planner_regress.py`'s regression of the candidates' gains) decides where the first keeps
//! shield's movement (hypothesis 44).

use super::chooser_net::{ChooserNet, CrowdLayout, CrowdScratch};
use super::planner::{shield_movements, write_team, CANDIDATES};
use super::shield::movement_of;
use super::Policy;
use crate::tensor_file::floats;
use crate::vec_env::VecEnv;
use anyhow::Context as _;
use proto::config::Scenario;
use safetensors::SafeTensors;
use std::path::Path;
use std::sync::{Arc, Mutex};

/// The threshold that validation chose for every network fitted so far (hypothesis 23).
pub const DEFAULT_THRESHOLD: f32 = 0.8;

/// What a batch of choices passes through, kept between calls so that a world choosing its
/// advice every step allocates nothing once they have grown.
#[derive(Debug, Clone, Default)]
pub struct Scratch {
    input: Vec<f32>,
    output: Vec<f32>,
    shields: Vec<[f32; 2]>,
    chosen: Vec<Option<usize>>,
    crowd: CrowdScratch,
    /// The fallback network's, where there is one.
    fallback: Option<Box<Scratch>>,
}

/// The fitted classifier: standardisation, then its network (`chooser_net`); logit 0 is "keep shield's
/// movement", logit `1 + k` is `CANDIDATES[k]`.
pub struct Distilled {
    /// What the network reads: the observation's first `paper_len` values (the paper's part),
    /// then shield's advice where the scenario observes one (`advised`), whatever features of
    /// ours lie between (it is fitted without them).
    paper_len: usize,
    advised: bool,
    mean: Vec<f32>,
    std: Vec<f32>,
    net: ChooserNet,
    pub threshold: f32,
    /// The network that decides where this one keeps shield's movement, if any.
    pub fallback: Option<Box<Distilled>>,
    /// Bodyguard-steps of episodes still playing, and those where it left shield's movement.
    pub decisions: u64,
    pub departures: u64,
    scratch: Scratch,
}

/// The network's shape, not its tens of thousands of weights (a `World` that holds one is `Debug`).
impl std::fmt::Debug for Distilled {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Distilled")
            .field("layers", &self.net.widths())
            .field("threshold", &self.threshold)
            .field("fallback", &self.fallback)
            .finish()
    }
}

impl Distilled {
    pub fn load(path: &Path, scenario: &Scenario, threshold: f32) -> anyhow::Result<Distilled> {
        let (paper_len, advised) = input_layout(scenario);
        let obs_dim = paper_len + if advised { 2 } else { 0 };
        let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
        let file = SafeTensors::deserialize(&bytes)
            .with_context(|| format!("{} is not safetensors", path.display()))?;
        let other_size = || {
            format!(
                "{}: not fitted on this scenario's observations (the scenario's have {obs_dim} values)",
                path.display()
            )
        };
        let mean = floats(&file, "mean", &[obs_dim]).with_context(other_size)?.into_owned();
        let std = floats(&file, "std", &[obs_dim]).with_context(other_size)?.into_owned();
        let crowd = CrowdLayout {
            at: crate::world::observe::crowd_at(scenario.bodyguards),
            count: scenario.observation.nearest_bystanders,
        };
        let net = ChooserNet::read(&file, path, obs_dim, crowd, 1 + CANDIDATES.len())?;
        Ok(Distilled {
            paper_len,
            advised,
            mean,
            std,
            net,
            threshold,
            fallback: None,
            decisions: 0,
            departures: 0,
            scratch: Scratch::default(),
        })
    }

    /// The chooser a `distilled:NET@T[+NET2@T2]` names: the network at `net`, and the one at
    /// `fallback`, if any, deciding where it keeps shield's movement.
    pub fn load_with_fallback(
        net: &Path,
        threshold: f32,
        fallback: Option<&(std::path::PathBuf, f32)>,
        scenario: &Scenario,
    ) -> anyhow::Result<Distilled> {
        let mut chooser = Distilled::load(net, scenario, threshold)?;
        if let Some((net, threshold)) = fallback {
            chooser.fallback = Some(Box::new(Distilled::load(net, scenario, *threshold)?));
        }
        Ok(chooser)
    }

    /// The share of decisions so far that left shield's movement.
    pub fn departure_share(&self) -> f64 {
        self.departures as f64 / self.decisions.max(1) as f64
    }

    /// The candidate each bodyguard takes instead of shield's movement, if any: one for each
    /// of the `obs_dim`-long rows of `observations`, from the row and `shields`' movement for
    /// it (the advice it was fitted on, whatever advice the observation holds).
    pub fn choices<'s>(
        &self,
        observations: &[f32],
        obs_dim: usize,
        shields: &[[f32; 2]],
        scratch: &'s mut Scratch,
    ) -> &'s [Option<usize>] {
        let Scratch { input: x, output, chosen, crowd, fallback, .. } = scratch;
        x.clear();
        for (obs, shield) in observations.chunks_exact(obs_dim).zip(shields) {
            let advice: &[f32] = if self.advised { shield } else { &[] };
            let read = obs[..self.paper_len].iter().chain(advice);
            x.extend(read.zip(&self.mean).zip(&self.std).map(|((o, m), s)| (o - m) / s));
        }
        self.net.forward(x, output, crowd);
        chosen.clear();
        chosen.extend(x.chunks_exact(1 + CANDIDATES.len()).map(|logits| {
            let top = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            let total: f32 = logits.iter().map(|z| (z - top).exp()).sum();
            let leave = 1.0 - (logits[0] - top).exp() / total;
            let best = (1..logits.len()).max_by(|&a, &b| logits[a].total_cmp(&logits[b]))?;
            (leave > self.threshold).then_some(best - 1)
        }));
        if let Some(second) = &self.fallback {
            let inner = fallback.get_or_insert_with(Default::default);
            let theirs = second.choices(observations, obs_dim, shields, inner);
            for (mine, theirs) in chosen.iter_mut().zip(theirs) {
                *mine = mine.or(*theirs);
            }
        }
        chosen
    }
}

impl Policy for Distilled {
    fn act(&mut self, envs: &VecEnv, actions: &mut [f32]) {
        let (guards, obs_dim) = (envs.guards(), envs.obs_dim());
        let per_env = guards * envs.act_dim();
        let mut scratch = std::mem::take(&mut self.scratch);
        for (e, (world, out)) in envs.worlds().iter().zip(actions.chunks_exact_mut(per_env)).enumerate() {
            // A world that observes shield's advice has planned this state already.
            let mut team = match world.shield_plan() {
                Some(plan) => plan.forces.iter().map(|&f| movement_of(f, world.scenario())).collect(),
                None => shield_movements(world),
            };
            if envs.is_active(e) {
                let rows = &envs.observations()[e * guards * obs_dim..(e + 1) * guards * obs_dim];
                // `team` is shield's, which is not the observed advice where the scenario takes
                // that from a chooser.
                let chosen = self.choices(rows, obs_dim, &team, &mut scratch);
                for (movement, choice) in team.iter_mut().zip(chosen) {
                    if let Some(k) = *choice {
                        *movement = CANDIDATES[k];
                        self.departures += 1;
                    }
                }
                self.decisions += guards as u64;
            }
            write_team(&team, envs.act_dim(), out);
        }
        self.scratch = scratch;
    }
}

/// The length of the paper's part of `scenario`'s observation, and whether it observes shield's
/// advice: what a network fitted on the paper's observation and the advice reads of it.
fn input_layout(scenario: &Scenario) -> (usize, bool) {
    (scenario.paper_obs_dim(), scenario.observation.shield_advice)
}

/// The chooser a scenario's advice comes from (`[scenario.observation] advice_chooser`), read
/// once per process and shared by every world that plays the scenario; none for shield's own.
pub fn advice_chooser(scenario: &Scenario) -> anyhow::Result<Option<Arc<Distilled>>> {
    static LOADED: Mutex<Vec<(String, Arc<Distilled>)>> = Mutex::new(Vec::new());
    let named = scenario.observation.advice_chooser.as_str();
    if named.is_empty() {
        return Ok(None);
    }
    // Keyed by what it reads too: one process may play scenarios whose paper's part differs.
    let layout = input_layout(scenario);
    let mut loaded = LOADED.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
    if let Some((_, chooser)) = loaded.iter().find(|(n, c)| n == named && (c.paper_len, c.advised) == layout)
    {
        return Ok(Some(Arc::clone(chooser)));
    }
    let (net, threshold, fallback) = match super::PolicySpec::parse(&format!("distilled:{named}")) {
        Ok(super::PolicySpec::Distilled { net, threshold, fallback }) => (net, threshold, fallback),
        Ok(_) => unreachable!("distilled:… parses as a distilled policy"),
        Err(e) => anyhow::bail!("scenario.observation.advice_chooser: {e}"),
    };
    let chooser = Distilled::load_with_fallback(&net, threshold, fallback.as_ref(), scenario)
        .context("scenario.observation.advice_chooser")?;
    let chooser = Arc::new(chooser);
    loaded.push((named.to_string(), Arc::clone(&chooser)));
    Ok(Some(chooser))
}

/// Turns each bodyguard's observation (the `obs_dim`-long rows of `rows`) with shield's advice
/// (at `advice_at`) into the one an advice chooser gives: the chooser's candidate where it
/// leaves shield's movement. One call for a world's team, so that the network runs on them
/// together.
pub fn choose_advice(
    chooser: &Distilled,
    rows: &mut [f32],
    obs_dim: usize,
    advice_at: usize,
    scratch: &mut Scratch,
) {
    let mut shields = std::mem::take(&mut scratch.shields);
    shields.clear();
    shields.extend(rows.chunks_exact(obs_dim).map(|row| [row[advice_at], row[advice_at + 1]]));
    let chosen = chooser.choices(rows, obs_dim, &shields, scratch);
    for (row, choice) in rows.chunks_exact_mut(obs_dim).zip(chosen) {
        if let Some(k) = *choice {
            row[advice_at..advice_at + 2].copy_from_slice(&CANDIDATES[k]);
        }
    }
    scratch.shields = shields;
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::policy::PolicySpec;
    use crate::tensor_file::write_columns;
    use proto::config::Config;
    use std::sync::Arc;

    /// A one-layer network with these output biases and no weights: the same logits everywhere.
    pub(crate) fn constant_network(name: &str, obs_dim: usize, biases: Vec<f32>) -> std::path::PathBuf {
        let path =
            std::env::temp_dir().join(format!("bodyguard-distil-{name}-{}.safetensors", std::process::id()));
        let outputs = biases.len();
        let columns = vec![
            ("mean", vec![0.0; obs_dim], vec![obs_dim]),
            ("std", vec![1.0; obs_dim], vec![obs_dim]),
            ("l0.weight", vec![0.0; outputs * obs_dim], vec![outputs, obs_dim]),
            ("l0.bias", biases, vec![outputs]),
        ];
        write_columns(&path, &columns, "test").unwrap();
        path
    }

    /// Output biases that put e⁵ / (e⁵ + 9) ≈ 0.94 on output `index` (0: keep shield's movement).
    fn sure_of(index: usize) -> Vec<f32> {
        let mut biases = vec![0.0; 1 + CANDIDATES.len()];
        biases[index] = 5.0;
        biases
    }

    #[test]
    fn a_network_that_keeps_shields_movement_plays_shield() {
        let config = Config::parse("").unwrap();
        let obs_dim = config.scenario.obs_dim();
        let path = constant_network("keep", obs_dim, sure_of(0));
        let mut policy = Distilled::load(&path, &config.scenario, 0.5).unwrap();
        let played = crate::eval::play_built(&config, &mut policy, 5, 7).unwrap();
        let shield =
            crate::eval::play_built(&config, PolicySpec::Shield.build(&config, 0).unwrap().as_mut(), 5, 7);
        for (a, b) in played.iter().zip(&shield.unwrap()) {
            assert_eq!((a.return_mean, a.residual_threat), (b.return_mean, b.residual_threat));
        }
        assert_eq!(policy.departures, 0);
        assert!(policy.decisions > 0);
        std::fs::remove_file(path).unwrap();
    }

    #[test]
    fn a_network_sure_of_a_candidate_takes_it_everywhere() {
        let config = Config::parse("").unwrap();
        let obs_dim = config.scenario.obs_dim();
        let path = constant_network("leave", obs_dim, sure_of(1 + 3));
        let mut policy = Distilled::load(&path, &config.scenario, 0.5).unwrap();
        let envs = VecEnv::new(Arc::new(config.scenario.clone()), 2, 3, true);
        let mut actions = vec![0.0; 2 * envs.guards() * envs.act_dim()];
        policy.act(&envs, &mut actions);
        let mut expected = vec![0.0; envs.guards() * envs.act_dim()];
        write_team(&vec![CANDIDATES[3]; envs.guards()], envs.act_dim(), &mut expected);
        assert_eq!(actions, [expected.clone(), expected].concat());
        assert_eq!((policy.decisions, policy.departures), (6, 6));
        assert_eq!(policy.departure_share(), 1.0);
        std::fs::remove_file(path).unwrap();
    }

    #[test]
    fn a_fallback_decides_only_where_the_first_network_keeps_shields_movement() {
        let config = Config::parse("").unwrap();
        let obs_dim = config.scenario.obs_dim();
        let (keep, three, one) = (
            constant_network("first-keeps", obs_dim, sure_of(0)),
            constant_network("second-three", obs_dim, sure_of(1 + 3)),
            constant_network("first-one", obs_dim, sure_of(1 + 1)),
        );
        let envs = VecEnv::new(Arc::new(config.scenario.clone()), 2, 3, true);
        let team_of = |first: &Path| {
            let spec = format!("distilled:{}@0.5+{}@0.5", first.display(), three.display());
            let mut policy = PolicySpec::parse(&spec).unwrap().build(&config, 0).unwrap();
            let mut actions = vec![0.0; 2 * envs.guards() * envs.act_dim()];
            policy.act(&envs, &mut actions);
            actions
        };
        let everywhere = |candidate: usize| {
            let mut team = vec![0.0; envs.guards() * envs.act_dim()];
            write_team(&vec![CANDIDATES[candidate]; envs.guards()], envs.act_dim(), &mut team);
            [team.clone(), team].concat()
        };
        assert_eq!(team_of(&keep), everywhere(3), "where the first keeps shield's, the second's candidate");
        assert_eq!(team_of(&one), everywhere(1), "where the first leaves, its own candidate");
        for p in [keep, three, one] {
            std::fs::remove_file(p).unwrap();
        }
    }

    /// A scenario that observes shield's advice and takes it from the chooser at `net`.
    fn advised_by(net: &Path, threshold: f32) -> Config {
        let text = format!(
            "[scenario.observation]\nshield_advice = true\nadvice_chooser = \"{}@{threshold}\"\n",
            net.display()
        );
        Config::parse(&text).unwrap()
    }

    #[test]
    fn an_advice_chooser_puts_its_candidate_in_the_advice_and_nothing_else() {
        let plain = Config::parse("[scenario.observation]\nshield_advice = true\n").unwrap();
        let obs_dim = plain.scenario.obs_dim();
        let sure = constant_network("advise-sure", obs_dim, sure_of(1 + 3));
        let keep = constant_network("advise-keep", obs_dim, sure_of(0));
        let observe = |config: &Config| {
            VecEnv::new(Arc::new(config.scenario.clone()), 2, 3, true).observations().to_vec()
        };
        let shields = observe(&plain);
        assert_eq!(observe(&advised_by(&keep, 0.5)), shields);
        let chosen = observe(&advised_by(&sure, 0.5));
        for (row, shield_row) in chosen.chunks_exact(obs_dim).zip(shields.chunks_exact(obs_dim)) {
            assert_eq!(row[obs_dim - 2..], CANDIDATES[3]);
            assert_eq!(row[..obs_dim - 2], shield_row[..obs_dim - 2]);
        }
        for p in [sure, keep] {
            std::fs::remove_file(p).unwrap();
        }
    }

    /// Leaves for CANDIDATES[1] = (1, 0) where the advice's first value (an observation of
    /// `obs_dim` ends with the advice) is below 0.5, so it would keep shield's movement if it
    /// read its own advice (x = 1) in place of shield's.
    fn flip_network(name: &str, obs_dim: usize) -> std::path::PathBuf {
        let path =
            std::env::temp_dir().join(format!("bodyguard-distil-{name}-{}.safetensors", std::process::id()));
        let outputs = 1 + CANDIDATES.len();
        let mut weight = vec![0.0; outputs * obs_dim];
        weight[2 * obs_dim + obs_dim - 2] = -20.0;
        let mut bias = vec![-10.0; outputs];
        (bias[0], bias[2]) = (0.0, 10.0);
        let columns = vec![
            ("mean", vec![0.0; obs_dim], vec![obs_dim]),
            ("std", vec![1.0; obs_dim], vec![obs_dim]),
            ("l0.weight", weight, vec![outputs, obs_dim]),
            ("l0.bias", bias, vec![outputs]),
        ];
        write_columns(&path, &columns, "test").unwrap();
        path
    }

    #[test]
    fn the_distilled_team_under_its_own_advice_plays_that_advice() {
        let plain = Config::parse("[scenario.observation]\nshield_advice = true\n").unwrap();
        let obs_dim = plain.scenario.obs_dim();
        let path = flip_network("flip", obs_dim);
        let config = advised_by(&path, 0.5);
        let mut envs = VecEnv::new(Arc::new(config.scenario.clone()), 4, 3, true);
        let mut team = Distilled::load(&path, &config.scenario, 0.5).unwrap();
        let per_guard = envs.act_dim();
        let mut actions = vec![0.0; envs.len() * envs.guards() * per_guard];
        for _ in 0..5 {
            team.act(&envs, &mut actions);
            for (obs, action) in
                envs.observations().chunks_exact(obs_dim).zip(actions.chunks_exact(per_guard))
            {
                let mut advice = vec![0.0; per_guard];
                write_team(&[[obs[obs_dim - 2], obs[obs_dim - 1]]], per_guard, &mut advice);
                assert_eq!(action, &advice[..]);
            }
            envs.step(&actions);
        }
        assert!(
            0 < team.departures && team.departures < team.decisions,
            "{} of {}",
            team.departures,
            team.decisions
        );
        std::fs::remove_file(path).unwrap();
    }

    #[test]
    fn a_chooser_reads_the_papers_observation_and_the_advice_whatever_lies_between() {
        let plain = Config::parse("[scenario.observation]\nshield_advice = true\n").unwrap();
        let obs_dim = plain.scenario.obs_dim();
        let path = flip_network("cols", obs_dim);
        let text = format!(
            "[scenario.observation]\nshield_advice = true\nthreat_features = true\nclosing_speeds = true\nadvice_chooser = \"{}@0.5\"\n",
            path.display()
        );
        let featured = Config::parse(&text).unwrap();
        let wide = featured.scenario.obs_dim();
        assert!(wide > obs_dim);
        let advised = |config: &Config| {
            VecEnv::new(Arc::new(config.scenario.clone()), 4, 3, true).observations().to_vec()
        };
        let (narrow, wide_rows) = (advised(&advised_by(&path, 0.5)), advised(&featured));
        let mut left = 0;
        for (n, w) in narrow.chunks_exact(obs_dim).zip(wide_rows.chunks_exact(wide)) {
            assert_eq!(n[obs_dim - 2..], w[wide - 2..], "the same advice with and without the features");
            assert_eq!(n[..obs_dim - 2], w[..obs_dim - 2]);
            left += (n[obs_dim - 2..] == CANDIDATES[1]) as usize;
        }
        assert!(left > 0, "the chooser never left shield's movement");
        std::fs::remove_file(path).unwrap();
    }

    #[test]
    fn a_chooser_that_is_not_one_is_a_clear_error() {
        let plain = Config::parse("[scenario.observation]\nshield_advice = true\n").unwrap();
        let wrong =
            constant_network("advise-wrong", plain.scenario.obs_dim() + 1, vec![0.0; 1 + CANDIDATES.len()]);
        let error = advice_chooser(&advised_by(&wrong, 0.8).scenario).unwrap_err();
        assert!(format!("{error:#}").contains("advice_chooser"), "{error:#}");
        std::fs::remove_file(wrong).unwrap();
    }

    #[test]
    fn the_spec_names_a_network_and_an_optional_threshold() {
        let config = Config::parse("").unwrap();
        let path = constant_network("spec", config.scenario.obs_dim(), vec![0.0; 1 + CANDIDATES.len()]);
        let shown = path.display().to_string();
        let spec = PolicySpec::parse(&format!("distilled:{shown}")).unwrap();
        assert_eq!(
            spec,
            PolicySpec::Distilled { net: path.clone(), threshold: DEFAULT_THRESHOLD, fallback: None }
        );
        assert_eq!(spec.name(), format!("distilled:{shown}@0.8"));
        let spec = PolicySpec::parse(&format!("distilled:{shown}@0.5")).unwrap();
        assert_eq!(spec, PolicySpec::Distilled { net: path.clone(), threshold: 0.5, fallback: None });
        assert!(spec.build(&config, 0).is_ok());
        let at_sign = constant_network("at@sign", config.scenario.obs_dim(), vec![0.0; 1 + CANDIDATES.len()]);
        let spec = PolicySpec::parse(&format!("distilled:{}", at_sign.display())).unwrap();
        assert_eq!(
            spec,
            PolicySpec::Distilled { net: at_sign.clone(), threshold: DEFAULT_THRESHOLD, fallback: None }
        );
        std::fs::remove_file(at_sign).unwrap();
        let pair = format!("distilled:{shown}@0.7+{shown}@0.98");
        let spec = PolicySpec::parse(&pair).unwrap();
        let fallback = Some((path.clone(), 0.98));
        assert_eq!(spec, PolicySpec::Distilled { net: path.clone(), threshold: 0.7, fallback });
        assert_eq!(spec.name(), pair);
        assert!(spec.build(&config, 0).is_ok());
        for (bad, says) in [
            (format!("distilled:{shown}+{shown}@2"), "in [0, 1)"),
            (format!("distilled:{shown}+/no/such/net.safetensors"), "no network file"),
            (format!("distilled:{shown}@1.5"), "in [0, 1)"),
            (format!("distilled:{shown}@high"), "not a number"),
            ("distilled:/no/such/net.safetensors".to_string(), "no network file"),
        ] {
            let error = PolicySpec::parse(&bad).unwrap_err();
            assert!(error.contains(says), "{bad}: {error}");
        }
        std::fs::remove_file(path).unwrap();
    }

    #[test]
    fn a_network_for_another_observation_is_refused() {
        let config = Config::parse("").unwrap();
        let obs_dim = config.scenario.obs_dim();
        let path = constant_network("other", obs_dim + 1, vec![0.0; 1 + CANDIDATES.len()]);
        let error = Distilled::load(&path, &config.scenario, 0.5).err().unwrap().to_string();
        assert!(error.contains("the scenario's have"), "{error}");
        let wrong_outputs = constant_network("outputs", obs_dim, vec![0.0; 3]);
        let error = Distilled::load(&wrong_outputs, &config.scenario, 0.5).err().unwrap().to_string();
        assert!(error.contains("outputs, expected"), "{error}");
        for p in [path, wrong_outputs] {
            std::fs::remove_file(p).unwrap();
        }
    }
}
