//! The distilled chooser's network, in either of the forms `learner/analysis/planner_distil.py`
//! fits: flat (`l0`, `l1`, … with ReLU between, over the whole standardised row), or reading the
//! crowd as a set (`--sets`, `dumps.SetChooser`, docs/results/notes.md hypothesis 46): one
//! network `phi0`, `phi1` sees each observed bystander beside the row's context, its outputs are
//! summed and maxed over the bystanders, and `rho0`, `rho1` read the context with both.
//!
//! The context is everything in the row but the bystanders (own state, the VIP, teammates,
//! utterances, and shield's advice); a bystander is its position minus own and its velocity.

use super::dense::{Columns, Dense};
use crate::tensor_file::floats;
use anyhow::Context as _;
use safetensors::SafeTensors;
use std::path::Path;

/// Values per observed bystander (actor/src/world/observe.rs).
const BYSTANDER_LEN: usize = 4;

pub(crate) enum ChooserNet {
    Flat(Vec<Dense>),
    Crowd(Box<Crowd>),
}

/// Where a row's bystanders are: `count` of them from `at`.
#[derive(Debug, Clone, Copy)]
pub(crate) struct CrowdLayout {
    pub at: usize,
    pub count: usize,
}

pub(crate) struct Crowd {
    layout: CrowdLayout,
    /// φ's first layer, split by what it reads: its context part is the same for every
    /// bystander of a row, so it is computed once a row, and only the bystander's four values'
    /// columns once a bystander. Computed once a bystander, the context was a quarter of φ's
    /// arithmetic; split, the pair plays 14% more env steps/s (`actor bench`).
    phi0_bystander: Columns,
    phi0_context: Dense,
    phi1: Dense,
    rho: [Dense; 2],
}

/// A set network's intermediate rows, kept between calls.
#[derive(Debug, Clone, Default)]
pub(crate) struct CrowdScratch {
    context: Vec<f32>,
    bystanders: Vec<f32>,
    each: Vec<f32>,
    hidden: Vec<f32>,
}

impl ChooserNet {
    /// The network in `file` (read from `path`, named in errors) for rows of `inputs` values
    /// whose bystanders lie as `crowd` says, with `outputs` logits.
    pub fn read(
        file: &SafeTensors,
        path: &Path,
        inputs: usize,
        crowd: CrowdLayout,
        outputs: usize,
    ) -> anyhow::Result<ChooserNet> {
        let layer = |name: &str, inputs: usize| -> anyhow::Result<Dense> {
            let context = || format!("{}: layer {name}", path.display());
            let key = format!("{name}.weight");
            let width = file
                .tensor(&key)
                .map_err(|_| anyhow::anyhow!("lacks tensor {key:?}"))
                .with_context(context)?;
            let width = width.shape().first().copied().unwrap_or(0);
            let bias = floats(file, &format!("{name}.bias"), &[width]).with_context(context)?;
            let weight = floats(file, &key, &[width, inputs]).with_context(context)?;
            Ok(Dense::new(weight.into_owned(), bias.into_owned()))
        };
        let net = if file.tensor("phi0.weight").is_ok() {
            let no_crowd =
                || format!("{}: a set network, for a scenario that observes no bystanders", path.display());
            anyhow::ensure!(crowd.count > 0, no_crowd());
            let context = inputs.checked_sub(BYSTANDER_LEN * crowd.count).with_context(no_crowd)?;
            let phi0 = layer("phi0", BYSTANDER_LEN + context)?;
            let phi1 = layer("phi1", phi0.outputs())?;
            let rho0 = layer("rho0", context + 2 * phi1.outputs())?;
            let rho1 = layer("rho1", rho0.outputs())?;
            let (phi0_bystander, phi0_context) = phi0.split_first_inputs(BYSTANDER_LEN);
            ChooserNet::Crowd(Box::new(Crowd {
                layout: crowd,
                phi0_bystander,
                phi0_context,
                phi1,
                rho: [rho0, rho1],
            }))
        } else {
            // Layers l0, l1, … for as long as the file has them; a layer that is there but
            // wrong is an error, not the end of the network.
            let mut layers: Vec<Dense> = Vec::new();
            while file.tensor(&format!("l{}.weight", layers.len())).is_ok() {
                let width_in = layers.last().map_or(inputs, Dense::outputs);
                layers.push(layer(&format!("l{}", layers.len()), width_in)?);
            }
            ChooserNet::Flat(layers)
        };
        let produced = net.outputs();
        anyhow::ensure!(produced == outputs, "{}: {produced} outputs, expected {outputs}", path.display());
        Ok(net)
    }

    pub fn outputs(&self) -> usize {
        match self {
            ChooserNet::Flat(layers) => layers.last().map_or(0, Dense::outputs),
            ChooserNet::Crowd(crowd) => crowd.rho[1].outputs(),
        }
    }

    /// Each layer's width, for `Debug`.
    pub fn widths(&self) -> Vec<usize> {
        match self {
            ChooserNet::Flat(layers) => layers.iter().map(Dense::outputs).collect(),
            ChooserNet::Crowd(crowd) => {
                [&crowd.phi0_context, &crowd.phi1].into_iter().chain(&crowd.rho).map(Dense::outputs).collect()
            }
        }
    }

    /// The logits of the standardised rows in `x` (`inputs` values each), left in `x`;
    /// `output` and `scratch` are working space.
    pub fn forward(&self, x: &mut Vec<f32>, output: &mut Vec<f32>, scratch: &mut CrowdScratch) {
        match self {
            ChooserNet::Flat(layers) => {
                for (i, layer) in layers.iter().enumerate() {
                    layer.apply(x, i + 1 < layers.len(), output);
                    std::mem::swap(x, output);
                }
            }
            ChooserNet::Crowd(crowd) => crowd.forward(x, output, scratch),
        }
    }
}

impl Crowd {
    fn forward(&self, x: &mut Vec<f32>, output: &mut Vec<f32>, scratch: &mut CrowdScratch) {
        let CrowdLayout { at, count } = self.layout;
        let end = at + BYSTANDER_LEN * count;
        let row_len = self.phi0_context.inputs() + BYSTANDER_LEN * count;
        let width = self.phi1.outputs();
        let CrowdScratch { context, bystanders, each, hidden } = scratch;
        context.clear();
        bystanders.clear();
        for row in x.chunks_exact(row_len) {
            context.extend_from_slice(&row[..at]);
            context.extend_from_slice(&row[end..]);
            bystanders.extend_from_slice(&row[at..end]);
        }
        // φ0 of the context, once a row, copied to each of the row's bystanders, which then
        // add their own part.
        self.phi0_context.apply(context, false, hidden);
        each.clear();
        for one in hidden.chunks_exact(self.phi0_context.outputs()) {
            for _ in 0..count {
                each.extend_from_slice(one);
            }
        }
        self.phi0_bystander.add_to(bystanders, each, true);
        self.phi1.apply(each, true, hidden);
        output.clear();
        let context_len = self.phi0_context.inputs();
        for (context, crowd) in context.chunks_exact(context_len).zip(hidden.chunks_exact(width * count)) {
            output.extend_from_slice(context);
            let start = output.len();
            output.resize(start + 2 * width, 0.0);
            let (sum, max) = output[start..].split_at_mut(width);
            max.fill(f32::NEG_INFINITY);
            // In the bystanders' order: one fixed order on every machine.
            for one in crowd.chunks_exact(width) {
                for ((s, m), &v) in sum.iter_mut().zip(max.iter_mut()).zip(one) {
                    *s += v;
                    *m = m.max(v);
                }
            }
        }
        self.rho[0].apply(output, true, hidden);
        self.rho[1].apply(hidden, false, x);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tensor_file::write_columns;
    use rand::{Rng, SeedableRng};

    const AT: usize = 3;
    const COUNT: usize = 4;
    const CONTEXT: usize = 5;
    const INPUTS: usize = CONTEXT + BYSTANDER_LEN * COUNT;
    const PHI: usize = 6;
    const HIDDEN: usize = 7;
    const OUTPUTS: usize = 3;

    fn random(n: usize, rng: &mut impl Rng) -> Vec<f32> {
        (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect()
    }

    /// A set network with random weights on a small layout: its tensors, by name.
    fn crowd_tensors(seed: u64) -> Vec<(&'static str, Vec<f32>, Vec<usize>)> {
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(seed);
        let mut columns = Vec::new();
        for (name, outputs, inputs) in [
            ("phi0", PHI, BYSTANDER_LEN + CONTEXT),
            ("phi1", PHI, PHI),
            ("rho0", HIDDEN, CONTEXT + 2 * PHI),
            ("rho1", OUTPUTS, HIDDEN),
        ] {
            let weight: &'static str = format!("{name}.weight").leak();
            let bias: &'static str = format!("{name}.bias").leak();
            columns.push((weight, random(outputs * inputs, &mut rng), vec![outputs, inputs]));
            columns.push((bias, random(outputs, &mut rng), vec![outputs]));
        }
        columns
    }

    fn read(columns: &[(&str, Vec<f32>, Vec<usize>)], name: &str) -> anyhow::Result<ChooserNet> {
        let path =
            std::env::temp_dir().join(format!("bodyguard-crowd-{name}-{}.safetensors", std::process::id()));
        write_columns(&path, columns, "test").unwrap();
        let bytes = std::fs::read(&path).unwrap();
        std::fs::remove_file(&path).unwrap();
        let file = SafeTensors::deserialize(&bytes).unwrap();
        ChooserNet::read(&file, &path, INPUTS, CrowdLayout { at: AT, count: COUNT }, OUTPUTS)
    }

    fn logits(net: &ChooserNet, rows: &[f32]) -> Vec<f32> {
        let (mut x, mut output) = (rows.to_vec(), Vec::new());
        net.forward(&mut x, &mut output, &mut CrowdScratch::default());
        x
    }

    /// `dumps.SetChooser.forward`, written out one row, bystander and unit at a time.
    fn by_hand(columns: &[(&str, Vec<f32>, Vec<usize>)], row: &[f32]) -> Vec<f32> {
        let tensor = |key: &str| &columns.iter().find(|(k, ..)| *k == key).unwrap().1;
        let layer = |name: &str, x: &[f32], relu: bool| -> Vec<f32> {
            let (w, b) = (tensor(&format!("{name}.weight")), tensor(&format!("{name}.bias")));
            (0..b.len())
                .map(|o| {
                    let z = b[o] + (0..x.len()).map(|i| w[o * x.len() + i] * x[i]).sum::<f32>();
                    if relu {
                        z.max(0.0)
                    } else {
                        z
                    }
                })
                .collect()
        };
        let end = AT + BYSTANDER_LEN * COUNT;
        let context: Vec<f32> = row[..AT].iter().chain(&row[end..]).copied().collect();
        let (mut sum, mut max) = (vec![0.0; PHI], vec![f32::NEG_INFINITY; PHI]);
        for bystander in row[AT..end].chunks_exact(BYSTANDER_LEN) {
            let input: Vec<f32> = bystander.iter().chain(&context).copied().collect();
            let each = layer("phi1", &layer("phi0", &input, true), true);
            for u in 0..PHI {
                sum[u] += each[u];
                max[u] = max[u].max(each[u]);
            }
        }
        let pooled: Vec<f32> = context.iter().chain(&sum).chain(&max).copied().collect();
        layer("rho1", &layer("rho0", &pooled, true), false)
    }

    #[test]
    fn a_set_network_computes_what_its_fit_does() {
        let columns = crowd_tensors(1);
        let net = read(&columns, "same").unwrap();
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(2);
        let rows = random(3 * INPUTS, &mut rng);
        let got = logits(&net, &rows);
        for (row, got) in rows.chunks_exact(INPUTS).zip(got.chunks_exact(OUTPUTS)) {
            for (a, b) in got.iter().zip(by_hand(&columns, row)) {
                assert!((a - b).abs() < 1e-5, "{a} against {b}");
            }
        }
    }

    #[test]
    fn a_set_network_does_not_care_which_slot_a_bystander_is_in() {
        let net = read(&crowd_tensors(3), "order").unwrap();
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(4);
        let row = random(INPUTS, &mut rng);
        let mut swapped = row.clone();
        let (first, last) = (AT, AT + BYSTANDER_LEN * (COUNT - 1));
        for i in 0..BYSTANDER_LEN {
            swapped.swap(first + i, last + i);
        }
        assert_ne!(row, swapped);
        for (a, b) in logits(&net, &row).iter().zip(logits(&net, &swapped)) {
            // The sum's order differs, so the last bit may.
            assert!((a - b).abs() < 1e-5, "{a} against {b}");
        }
    }

    #[test]
    fn a_set_network_of_the_wrong_shape_is_a_clear_error() {
        let mut columns = crowd_tensors(5);
        let rho0 = columns.iter_mut().find(|(k, ..)| *k == "rho0.weight").unwrap();
        rho0.1.truncate(HIDDEN * (CONTEXT + PHI));
        rho0.2 = vec![HIDDEN, CONTEXT + PHI];
        let error = format!("{:#}", read(&columns, "wrong").err().unwrap());
        assert!(error.contains("layer rho0"), "{error}");
        let without_rho1: Vec<_> =
            crowd_tensors(5).into_iter().filter(|(k, ..)| !k.starts_with("rho1")).collect();
        let error = format!("{:#}", read(&without_rho1, "short").err().unwrap());
        assert!(error.contains("rho1"), "{error}");
    }
}
