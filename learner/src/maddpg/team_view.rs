//! What a global or local critic reads of the team: which agents' observations and actions go
//! into its first layer, in which order (`TeamView`), and what `teammate_observations` does to
//! the teammates' blocks (`TeammateBlocks`). Every read of the team's observations by an MLP
//! critic goes through `TeamView::observations`, so each option here changes every such pass
//! alike. (The deep-sets critic, `crowd.rs`, builds its own inputs and reads the teammates'
//! velocities itself; `teammate_observations` is validated for the MLP critic only.)

use proto::config::Scenario;
use tch::{Device, Tensor};

use super::stack::{Input, Stacking};
use super::TeammateObservations;

/// What a critic reads of the team.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum TeamView {
    /// A local critic: its own agent only.
    Own,
    /// Every agent, in agent order.
    Joint,
    /// Every agent from the one it values on, cyclically (`Stacking::rotate`).
    Rotated,
    /// Its own agent's observation, then every teammate's velocity in the rotated order
    /// (`teammate_velocities`). Observations only.
    OwnAndTeammateVelocities,
    /// `Rotated`, every teammate's block taken from the sample before (`decoy_teammates`).
    RotatedDecoys,
}

impl TeamView {
    /// A critic's layer-0 input for one team quantity (observations or actions), given in the
    /// stack layout `[S·A, f, B/S]` and, where the caller has it, sample-major `[B, A, f]`
    /// (which the joint view reads without a copy).
    pub(super) fn input(self, st: &Stacking, sample_major: Option<&Tensor>, stacked: &Tensor) -> Input {
        match self {
            TeamView::Own => Input::Own(stacked.shallow_clone()),
            TeamView::Rotated => Input::Own(st.rotate(stacked)),
            TeamView::Joint => Input::Shared(sample_major.map_or_else(|| st.join(stacked), |t| st.shared(t))),
            TeamView::OwnAndTeammateVelocities => {
                let (a, f) = (st.agents(), stacked.size()[1]);
                let velocity = actor::world::observe::OWN_VELOCITY as i64;
                let columns: Vec<i64> =
                    (1..a).flat_map(|k| [k * f + velocity, k * f + velocity + 1]).collect();
                let columns = Tensor::from_slice(&columns).to_device(stacked.device());
                let teammates = st.rotate(stacked).index_select(1, &columns);
                Input::Own(Tensor::cat(&[stacked.shallow_clone(), teammates], 1))
            }
            TeamView::RotatedDecoys => {
                let f = stacked.size()[1];
                let rotated = st.rotate(stacked);
                let decoys = rotated.narrow(1, f, (st.agents() - 1) * f).roll([1], [2]);
                Input::Own(Tensor::cat(&[rotated.narrow(1, 0, f), decoys], 1))
            }
        }
    }

    /// `input` for the team's observations, with `blocks` done to the teammates' (rotated views
    /// only).
    pub(super) fn observations(
        self,
        st: &Stacking,
        blocks: &TeammateBlocks,
        sample_major: Option<&Tensor>,
        stacked: &Tensor,
    ) -> Input {
        match (blocks, self) {
            (TeammateBlocks::Whole, _) => self.input(st, sample_major, stacked),
            (TeammateBlocks::Masked(mask), TeamView::Rotated) => {
                Input::Own(st.rotate(stacked) * st.repeat(mask))
            }
            (TeammateBlocks::OwnCopies, TeamView::Rotated) => Input::Own(stacked.repeat([1, st.agents(), 1])),
            (TeammateBlocks::Blended { take, keep }, TeamView::Rotated) => Input::Own(
                st.rotate(stacked) * st.repeat(take) + stacked.repeat([1, st.agents(), 1]) * st.repeat(keep),
            ),
            _ => unreachable!("teammate_observations is validated for rotated views only"),
        }
    }
}

/// What `teammate_observations` does to a global critic's rotated team observation.
pub(super) enum TeammateBlocks {
    /// Nothing ("whole").
    Whole,
    /// Multiplies it by a mask `[A, A·obs_dim, 1]`: for critic i, 1 on every column it reads
    /// (block k is agent (i + k) mod A's), 0 on the ones hidden.
    Masked(Tensor),
    /// Puts the critic's own agent's observation in every block.
    OwnCopies,
    /// Own copies where `keep` (a mask like `Masked`'s) is 1, the teammate's own where `take`
    /// is, and 0 where neither is; no column is both, so each is exactly one or the other.
    Blended { take: Tensor, keep: Tensor },
}

impl TeammateBlocks {
    pub(super) fn new(which: TeammateObservations, scenario: &Scenario, device: Device) -> TeammateBlocks {
        let (a, f) = (scenario.bodyguards, scenario.obs_dim());
        let velocity = actor::world::observe::OWN_VELOCITY;
        // In each teammate's place: the columns taken from its own observation, and the ones
        // zeroed.
        let (taken, zeroed): (Vec<usize>, Vec<usize>) = match which {
            TeammateObservations::Whole => return TeammateBlocks::Whole,
            TeammateObservations::OwnCopies => return TeammateBlocks::OwnCopies,
            TeammateObservations::OwnDerivable => return TeammateBlocks::own_derivable(scenario, device),
            TeammateObservations::CopiesWithBystanderOffsets => (bystander_offsets(scenario), vec![]),
            TeammateObservations::CopiesWithTeamOffsets => (team_offsets(a), vec![]),
            TeammateObservations::CopiesWithOffsets => {
                (bystander_offsets(scenario).into_iter().chain(team_offsets(a)).collect(), vec![])
            }
            TeammateObservations::CopiesWithoutVelocities => (vec![], vec![velocity, velocity + 1]),
        };
        let (mut take, mut keep) = (vec![0.0f32; a * a * f], vec![1.0f32; a * a * f]);
        for (i, k) in (0..a).flat_map(|i| (1..a).map(move |k| (i, k))) {
            let block = (i * a + k) * f;
            for &c in &taken {
                take[block + c] = 1.0;
            }
            for &c in taken.iter().chain(&zeroed) {
                keep[block + c] = 0.0;
            }
        }
        let mask = |m: &[f32]| Tensor::from_slice(m).view([a as i64, (a * f) as i64, 1]).to_device(device);
        TeammateBlocks::Blended { take: mask(&take), keep: mask(&keep) }
    }

    /// "own-derivable"'s mask: every teammate's velocity, and the agent's utterance as each
    /// teammate heard it, hidden.
    fn own_derivable(scenario: &Scenario, device: Device) -> TeammateBlocks {
        let (a, f, dim_c) = (scenario.bodyguards, scenario.obs_dim(), scenario.bodyguard.dim_c);
        // A teammate's observation holds the others' utterances in index order, after the
        // paper's other features.
        let utterances_at = scenario.paper_obs_dim() - dim_c * (a - 1);
        let mut mask = vec![1.0f32; a * a * f];
        for i in 0..a {
            for k in 1..a {
                let block = (i * a + k) * f;
                let velocity = block + actor::world::observe::OWN_VELOCITY;
                mask[velocity..velocity + 2].fill(0.0);
                let j = (i + k) % a;
                let among_others = if i < j { i } else { i - 1 };
                let utterance = block + utterances_at + dim_c * among_others;
                mask[utterance..utterance + dim_c].fill(0.0);
            }
        }
        TeammateBlocks::Masked(
            Tensor::from_slice(&mask).view([a as i64, (a * f) as i64, 1]).to_device(device),
        )
    }
}

/// The columns of an observation that hold the bystanders' positions relative to the observer.
fn bystander_offsets(scenario: &Scenario) -> Vec<usize> {
    let crowd_at = actor::world::observe::crowd_at(scenario.bodyguards);
    (0..scenario.observation.nearest_bystanders)
        .flat_map(|b| [crowd_at + 4 * b, crowd_at + 4 * b + 1])
        .collect()
}

/// The columns of an observation that hold the observer's position from the VIP and its
/// teammates' positions relative to it (these follow the four own pairs, velocity to goal, up
/// to the crowd).
fn team_offsets(bodyguards: usize) -> Vec<usize> {
    let own = actor::world::observe::OWN_MINUS_VIP;
    [own, own + 1].into_iter().chain(8..actor::world::observe::crowd_at(bodyguards)).collect()
}

/// From a global critic's action weights `[A, h, A·u]`, the columns by which critic i reads
/// agent i's own action: `[A, h, u]`.
pub(super) fn own_action_columns(w: &Tensor, a: i64, u: i64) -> Tensor {
    let h = w.size()[1];
    w.view([a, h, a, u]).diagonal(0, 0, 2).permute([2, 0, 1]).contiguous()
}
