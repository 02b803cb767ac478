//! Every agent's MLP of one role (the actors, or the critics) stacked along a leading agent
//! axis, with its backward pass written out, its Adam optimiser and its target copy.
//!
//! Why by hand rather than through autograd: the networks are three small layers, and the same
//! stacked round through tch's autograd took 29 ms on one thread against 17 ms of matmuls, the
//! rest going to recording, allocating and strided copies (measured). Written out, a layer's
//! backward pass is three matmuls and a ReLU mask, and only the gradients the round needs are
//! computed (the actor step wants the critic's gradient for one agent's action, not for its
//! weights). `tests.rs` checks the result against autograd.
//!
//! Activations are feature-major, `[stack, width, samples]`, and `z = W·x + b` with `W` in
//! `nn.Linear`'s `out × in` layout: the per-feature work (softmax over 5 movement and 4
//! utterance logits) then runs along contiguous rows of samples, about 8× faster in libtorch
//! than a softmax over a last dimension of 5.

use super::MaddpgConfig;
use rand::Rng as _;
use rand_xoshiro::Xoshiro256PlusPlus;
use tch::{Device, Kind, Tensor};

/// The parameter tensors of a stack of per-agent MLPs and where they sit in its flat tensor.
/// Layer 0 has one weight per input (the critic's obs and action weights are one `nn.Linear`
/// over their concatenation, split), then a bias; later layers a weight and a bias. Weights
/// are `[agents, out, in]`, biases `[agents, out, 1]`.
#[derive(Debug, Clone)]
pub(crate) struct Layout {
    pub(crate) agents: usize,
    /// Per parameter tensor: checkpoint name, shape, fan-in of its layer.
    pub(crate) tensors: Vec<(String, [i64; 3], usize)>,
    /// The tensors that are one variable of the reference, clipped by their joint norm: layer
    /// 0's weights together (one `fully_connected` over the concatenated input), then each other.
    pub(crate) clip_groups: Vec<std::ops::Range<usize>>,
}

impl Layout {
    pub(crate) fn mlp(agents: usize, inputs: &[(&str, usize)], hidden: &[usize], outputs: usize) -> Layout {
        let (a, h0) = (agents as i64, hidden[0] as i64);
        let fan_in: usize = inputs.iter().map(|(_, n)| n).sum();
        let mut tensors: Vec<_> =
            inputs.iter().map(|(name, n)| (format!("0.weight.{name}"), [a, h0, *n as i64], fan_in)).collect();
        tensors.push(("0.bias".into(), [a, h0, 1], fan_in));
        let widths: Vec<usize> = hidden.iter().copied().chain([outputs]).collect();
        for (l, w) in widths.windows(2).enumerate() {
            tensors.push((format!("{}.weight", l + 1), [a, w[1] as i64, w[0] as i64], w[0]));
            tensors.push((format!("{}.bias", l + 1), [a, w[1] as i64, 1], w[0]));
        }
        let clip_groups =
            std::iter::once(0..inputs.len()).chain((inputs.len()..tensors.len()).map(|t| t..t + 1)).collect();
        Layout { agents, tensors, clip_groups }
    }

    /// The parameter tensors as views of a flat tensor of this layout.
    pub(crate) fn views(&self, flat: &Tensor) -> Vec<Tensor> {
        let mut offset = 0;
        self.tensors
            .iter()
            .map(|(_, shape, _)| {
                let n: i64 = shape.iter().product();
                offset += n;
                flat.narrow(0, offset - n, n).view(*shape)
            })
            .collect()
    }

    /// PyTorch's `nn.Linear` initialisation, `U(±1/√fan_in)` for weights and biases, drawn
    /// agent by agent so that agent i's network does not depend on how many agents there are.
    fn init(&self, rng: &mut Xoshiro256PlusPlus) -> Vec<f32> {
        let per_agent: Vec<usize> = self.tensors.iter().map(|(_, s, _)| (s[1] * s[2]) as usize).collect();
        let mut tensors: Vec<Vec<f32>> = per_agent.iter().map(|n| vec![0.0; n * self.agents]).collect();
        for a in 0..self.agents {
            for (t, (_, _, fan_in)) in self.tensors.iter().enumerate() {
                let bound = 1.0 / (*fan_in as f32).sqrt();
                let n = per_agent[t];
                tensors[t][a * n..(a + 1) * n].iter_mut().for_each(|v| *v = rng.random_range(-bound..bound));
            }
        }
        tensors.concat()
    }
}

/// How a round lays the minibatch out for the stack: `[S·A, features, B/S]`, entry `s·A + i`
/// holding agent i's features for the s-th slice of the samples.
///
/// Why slices: libtorch's CPU `bmm` gives each matrix of a stack to one thread, so 3 agents on
/// 2 threads leave one thread idle a third of the time (measured: the second thread gives
/// 1.46×); 3 agents × 2 slices keep both busy (1.97×). Weights are repeated per slice and their
/// gradients summed over slices, so the mathematics is that of one slice.
pub(crate) struct Stacking {
    agents: i64,
    slices: i64,
    /// Samples per slice.
    width: i64,
}

impl Stacking {
    /// The fewest slices that give every libtorch thread as many matrices (one on CUDA, where
    /// stacking needs no help, or when the batch does not divide).
    pub(crate) fn new(agents: i64, batch: i64, device: Device) -> Stacking {
        let threads = if device == Device::Cpu { tch::get_num_threads().max(1) as i64 } else { 1 };
        let slices = (1..=threads).find(|s| (agents * s) % threads == 0 && batch % s == 0).unwrap_or(1);
        Stacking { agents, slices, width: batch / slices }
    }

    /// One slice: the stack is the agents.
    pub(crate) fn unsliced(agents: i64, batch: i64) -> Stacking {
        Stacking { agents, slices: 1, width: batch }
    }

    /// `slices` slices, which must divide the batch.
    pub(crate) fn sliced(agents: i64, batch: i64, slices: i64) -> Stacking {
        assert!(slices > 0 && batch % slices == 0, "{slices} slices do not divide a batch of {batch}");
        Stacking { agents, slices, width: batch / slices }
    }

    pub(crate) fn agents(&self) -> i64 {
        self.agents
    }

    /// Sample-major `[B, A, f]` → each agent's own input, `[S·A, f, B/S]` (a copy).
    pub(crate) fn per_agent(&self, t: &Tensor) -> Tensor {
        let f = t.size()[2];
        t.reshape([self.slices, self.width, self.agents, f])
            .permute([0, 2, 3, 1])
            .reshape([-1, f, self.width])
    }

    /// Each agent's own `[S·A, f, B/S]` → sample-major `[B, A, f]`: `per_agent`'s inverse.
    pub(crate) fn sample_major(&self, t: &Tensor) -> Tensor {
        let f = t.size()[1];
        t.reshape([self.slices, self.agents, f, self.width]).permute([0, 3, 1, 2]).reshape([
            -1,
            self.agents,
            f,
        ])
    }

    /// Sample-major `[B, A, f]` → every agent's features stacked, `[S, A·f, B/S]`, the input that
    /// every global critic shares (a view).
    pub(crate) fn shared(&self, t: &Tensor) -> Tensor {
        t.reshape([self.slices, self.width, -1]).transpose(1, 2)
    }

    /// Each agent's `[S·A, f, B/S]` → every agent's features stacked, `[S, A·f, B/S]` (a view).
    pub(crate) fn join(&self, t: &Tensor) -> Tensor {
        t.view([self.slices, -1, self.width])
    }

    /// Each agent's `[S·A, f, B/S]` → every agent's features from agent i's on, cyclically,
    /// `[S·A, A·f, B/S]`: entry `s·A + i` holds agents `i, i+1, …, i−1` (a copy).
    pub(crate) fn rotate(&self, t: &Tensor) -> Tensor {
        let (a, f) = (self.agents, t.size()[1]);
        let order: Vec<i64> = (0..a).flat_map(|i| (0..a).map(move |k| (i + k) % a)).collect();
        let order = Tensor::from_slice(&order).to_device(t.device());
        t.view([self.slices, a, f, self.width]).index_select(1, &order).view([-1, a * f, self.width])
    }

    /// Agent-major `[A, f, B]` → `[S·A, f, B/S]`.
    pub(crate) fn columns(&self, t: &Tensor) -> Tensor {
        let f = t.size()[1];
        t.reshape([self.agents, f, self.slices, self.width])
            .permute([2, 0, 1, 3])
            .reshape([-1, f, self.width])
    }

    /// Per-agent mean of `[S·A, f, B/S]` over features and samples: `[A]`.
    pub(crate) fn agent_mean(&self, t: &Tensor) -> Tensor {
        t.reshape([self.slices, self.agents, -1]).mean_dim(&[0i64, 2][..], false, Kind::Float)
    }

    /// A per-agent tensor `[A, r, c]` (a parameter, a mask) for every slice, `[S·A, r, c]`.
    pub(crate) fn repeat(&self, p: &Tensor) -> Tensor {
        if self.slices == 1 {
            p.shallow_clone()
        } else {
            Tensor::cat(&vec![p; self.slices as usize], 0)
        }
    }

    /// A gradient `[S·A, r, c]` summed over slices, `[A, r, c]`.
    fn reduce(&self, g: Tensor) -> Tensor {
        if self.slices == 1 {
            return g;
        }
        let (r, c) = (g.size()[1], g.size()[2]);
        g.view([self.slices, self.agents, r, c]).sum_dim_intlist(&[0i64][..], false, Kind::Float)
    }
}

/// An input of layer 0.
pub(crate) enum Input {
    /// Each stack entry's own input, `[S·A, in, B/S]`.
    Own(Tensor),
    /// One input for all agents of a slice, `[S, in, B/S]` (a global critic's joint observation
    /// or action): the agents' weights then act on it as one `[A·out, in]` matrix, no copies.
    Shared(Tensor),
}

/// One forward pass through a stack of MLPs, holding what its backward pass needs.
pub(crate) struct Pass {
    inputs: Vec<Input>,
    /// The hidden layers' ReLU outputs, `[S·A, width, B/S]`.
    hidden: Vec<Tensor>,
    /// The last layer's output (no activation), `[S·A, out, B/S]`.
    pub(crate) out: Tensor,
}

/// `h_0 = relu(Σ_k W_0k·x_k + b_0)`, `h_l = relu(W_l·h_{l−1} + b_l)`, no ReLU on the last
/// layer. `params` are the agents' own `[A, r, c]` tensors, layer 0's weights first, one per input.
pub(crate) fn forward(params: &[Tensor], inputs: Vec<Input>, st: &Stacking) -> Pass {
    let k = inputs.len();
    let (bias, h0) = (&params[k], params[k].size()[1]);
    // Shared inputs first, all agents' rows of a slice at once: `[S, A·h0, B/S]`, which is
    // `[S·A, h0, B/S]` in memory. Then each entry's own inputs.
    let mut z = bias.reshape([1, -1, 1]);
    let mut shared = false;
    for (x, w) in inputs.iter().zip(&params[..k]) {
        if let Input::Shared(x) = x {
            let merged = w.reshape([1, -1, w.size()[2]]).expand([st.slices, -1, -1], false);
            z = z.baddbmm(&merged, x, 1, 1);
            shared = true;
        }
    }
    let mut z = if shared { z.view([-1, h0, st.width]) } else { st.repeat(bias) };
    for (x, w) in inputs.iter().zip(&params[..k]) {
        if let Input::Own(x) = x {
            z = z.baddbmm(&st.repeat(w), x, 1, 1);
        }
    }
    let mut hidden = Vec::new();
    for layer in params[k + 1..].chunks(2) {
        let _ = z.relu_();
        let next = st.repeat(&layer[1]).baddbmm(&st.repeat(&layer[0]), &z, 1, 1);
        hidden.push(std::mem::replace(&mut z, next));
    }
    Pass { inputs, hidden, out: z }
}

/// Backpropagates `d_out = ∂loss/∂out` through `pass`. Returns the gradient of every parameter
/// (`params` order, `[A, r, c]`; none unless `param_grads`) and, if asked, of input `input`,
/// per stack entry `[S·A, in, B/S]`: for a `Shared` input each entry's own share, which the
/// caller sums over the agents of a slice if it wants the whole.
pub(crate) fn backward(
    params: &[Tensor],
    pass: &Pass,
    d_out: Tensor,
    st: &Stacking,
    param_grads: bool,
    input: Option<usize>,
) -> (Vec<Tensor>, Option<Tensor>) {
    let k = pass.inputs.len();
    let bias_grad = |dz: &Tensor| st.reduce(dz.sum_dim_intlist(&[2i64][..], true, Kind::Float));
    let mut later = Vec::new();
    let mut dz = d_out;
    for (l, h) in pass.hidden.iter().enumerate().rev() {
        // z_{l+1} = W·h_l + b: ∂W = ∂z·h_lᵀ, ∂b = Σ_samples ∂z, ∂h_l = Wᵀ·∂z, masked by the ReLU.
        let w = st.repeat(&params[k + 1 + 2 * l]);
        if param_grads {
            later.push([st.reduce(dz.bmm(&h.transpose(1, 2))), bias_grad(&dz)]);
        }
        dz = h.threshold_backward(&w.transpose(1, 2).bmm(&dz), 0.0);
    }
    let mut grads = Vec::new();
    if param_grads {
        for (x, w) in pass.inputs.iter().zip(params) {
            grads.push(match x {
                Input::Own(x) => st.reduce(dz.bmm(&x.transpose(1, 2))),
                Input::Shared(x) => {
                    let dz = dz.view([st.slices, -1, st.width]);
                    dz.bmm(&x.transpose(1, 2))
                        .sum_dim_intlist(&[0i64][..], false, Kind::Float)
                        .view(w.size().as_slice())
                }
            });
        }
        grads.push(bias_grad(&dz));
        grads.extend(later.into_iter().rev().flatten());
    }
    let d_input = input.map(|j| st.repeat(&params[j]).transpose(1, 2).bmm(&dz));
    (grads, d_input)
}

/// One role's networks for every agent: online parameters, their target copy and their Adam
/// state, all flat tensors of one layout.
pub(crate) struct Nets {
    pub(crate) layout: Layout,
    pub(crate) online: Tensor,
    pub(crate) views: Vec<Tensor>,
    pub(crate) target: Tensor,
    pub(crate) target_views: Vec<Tensor>,
    pub(crate) adam: Adam,
    /// One network for every agent (`share_parameters`): the agents' copies start equal and
    /// take the same step, the mean of their gradients, so they stay equal bit for bit.
    shared: bool,
}

impl Nets {
    pub(crate) fn new(
        layout: Layout,
        rng: &mut Xoshiro256PlusPlus,
        hp: &MaddpgConfig,
        device: Device,
    ) -> Nets {
        let online = Tensor::from_slice(&layout.init(rng)).to_device(device);
        let views = layout.views(&online);
        let shared = hp.share_parameters;
        if shared {
            tch::no_grad(|| {
                for view in &views {
                    let first = view.narrow(0, 0, 1).copy();
                    view.shallow_clone().copy_(&first.expand_as(view));
                }
            });
        }
        // The targets start as copies of the online networks (the reference's initial τ = 1 update).
        let target = online.copy();
        let target_views = layout.views(&target);
        let adam = Adam::new(&online, hp);
        Nets { layout, online, views, target, target_views, adam, shared }
    }

    /// One optimiser step: each agent's gradient of each reference variable clipped to norm
    /// `max_norm` (TF's `clip_by_norm`, `g · c / max(‖g‖, c)`, which the reference applies per
    /// variable), then Adam.
    pub(crate) fn apply(&mut self, grads: &[Tensor], max_norm: f64) {
        let mut per_agent: Vec<Tensor> = grads.iter().map(|g| g.flatten(1, -1)).collect();
        if self.shared {
            // The gradient of the shared network under the mean of the agents' losses.
            for g in &mut per_agent {
                *g = g.mean_dim(&[0i64][..], true, Kind::Float).expand_as(g);
            }
        }
        let mut clipped = Vec::with_capacity(grads.len());
        for group in &self.layout.clip_groups {
            let squares = per_agent[group.clone()]
                .iter()
                .map(|g| g.square().sum_dim_intlist(&[1i64][..], true, Kind::Float));
            let norm = squares.reduce(|a, b| a + b).expect("non-empty group").sqrt();
            let scale = max_norm / norm.clamp_min(max_norm);
            clipped.extend(per_agent[group.clone()].iter().map(|g| (g * &scale).view(-1)));
        }
        self.adam.step(&mut self.online, &Tensor::cat(&clipped, 0));
    }

    /// `θ' ← θ' + τ(θ − θ')`, the reference's `polyak = 1 − τ` update.
    pub(crate) fn polyak(&mut self, tau: f64) {
        let _ = self.target.lerp_(&self.online, tau);
    }
}

/// Adam over one flat parameter tensor with PyTorch's bias correction, by hand so that its
/// state is ours to checkpoint: `m ← β1·m + (1−β1)g`, `v ← β2·v + (1−β2)g²`,
/// `θ ← θ − lr/(1−β1ᵗ) · m / (√v/√(1−β2ᵗ) + ε)`. (TF's Adam, which the reference used, puts ε
/// inside the bias correction instead: the same up to ε's scale.)
pub(crate) struct Adam {
    pub(crate) m: Tensor,
    pub(crate) v: Tensor,
    pub(crate) step: i64,
    pub(crate) lr: f64,
    betas: [f64; 2],
    eps: f64,
}

impl Adam {
    fn new(params: &Tensor, hp: &MaddpgConfig) -> Adam {
        Adam {
            m: params.zeros_like(),
            v: params.zeros_like(),
            step: 0,
            lr: hp.lr,
            betas: hp.adam_betas,
            eps: hp.adam_eps,
        }
    }

    fn step(&mut self, params: &mut Tensor, grad: &Tensor) {
        self.step += 1;
        let [b1, b2] = self.betas;
        let _ = self.m.lerp_(grad, 1.0 - b1);
        let _ = self.v.lerp_(&grad.square(), 1.0 - b2);
        let correction1 = 1.0 - b1.powf(self.step as f64);
        let correction2 = 1.0 - b2.powf(self.step as f64);
        let denom = self.v.sqrt() / correction2.sqrt() + self.eps;
        *params += (&self.m / denom) * (-self.lr / correction1);
    }
}
