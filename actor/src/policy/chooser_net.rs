//! The distilled chooser's network, in either of the forms `learner/analysis/planner_distil.py`
//! fits: flat (`l0`, `l1`, … with ReLU between, over the whole standardised row), or reading the
//! crowd as a set (`--sets`, `dumps.SetChooser`, docs/results/notes.md hypothesis 46): one
//! network `phi0`, `phi1` sees each observed bystander beside the row's context, its outputs are
//! summed and maxed over the bystanders, and `rho0`, `rho1` read the context with both. A set
//! network fitted with `--attention` (`dumps.AttentionChooser`, hypothesis 49) also has `att_q`
//! and `att_k`: between φ's layers each bystander attends over its row's bystanders, and `phi1`
//! reads its own units beside each head's attended mean (one head, or `--heads` of them,
//! hypothesis 50). With `--attention-layers N` (hypothesis 53) φ has N such layers: `phi2`
//! reads φ1's units beside what `att2_q` and `att2_k` attend to of them, and so on.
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
    /// φ1, φ2, …: at least one.
    phi: Vec<PhiLayer>,
    rho: [Dense; 2],
}

/// One of φ's layers after the first.
struct PhiLayer {
    /// Present where the fit had `--attention`; the layer then reads each bystander's units
    /// beside what it attended to.
    attention: Option<Attention>,
    dense: Dense,
}

/// The bystanders of a row attending over one another between φ's layers
/// (`dumps.AttentionChooser`, docs/results/notes.md hypotheses 49, 50 and 53): each head's
/// scaled dot-product scores, softmaxed over the row's bystanders, weigh their units from the
/// layer before. Head h reads the h-th block of `query`'s and `key`'s outputs.
struct Attention {
    query: Dense,
    key: Dense,
    heads: usize,
}

/// A set network's intermediate rows, kept between calls.
#[derive(Debug, Clone, Default)]
pub(crate) struct CrowdScratch {
    context: Vec<f32>,
    bystanders: Vec<f32>,
    each: Vec<f32>,
    hidden: Vec<f32>,
    queries: Vec<f32>,
    keys: Vec<f32>,
    weights: Vec<f32>,
    mixed: Vec<f32>,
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
            // φ1 always; φ2, … for as long as the file has them.
            let mut phi: Vec<PhiLayer> = Vec::new();
            while phi.is_empty() || file.tensor(&format!("phi{}.weight", phi.len() + 1)).is_ok() {
                let number = phi.len() + 1;
                let units = phi.last().map_or(phi0.outputs(), |last| last.dense.outputs());
                let (name, prefix) = (format!("phi{number}"), attention_prefix(number));
                let attention = if file.tensor(&format!("{prefix}_q.weight")).is_ok() {
                    let query = layer(&format!("{prefix}_q"), units)?;
                    let key = layer(&format!("{prefix}_k"), units)?;
                    anyhow::ensure!(
                        query.outputs() == key.outputs(),
                        "{}: {prefix}_q gives {} values and {prefix}_k {}; scores need the same",
                        path.display(),
                        query.outputs(),
                        key.outputs()
                    );
                    // The file says its head count only through what the layer reads: its own
                    // units and one attended block per head.
                    let reads =
                        file.tensor(&format!("{name}.weight")).ok().and_then(|t| t.shape().get(1).copied());
                    let heads = reads.map_or(0, |n| (n / units).saturating_sub(1));
                    anyhow::ensure!(
                        heads > 0 && query.outputs() % heads == 0,
                        "{}: layer {name} reads {} values, which is not the last layer's {units} units and \
                         whole heads of {prefix}_q's {}",
                        path.display(),
                        reads.unwrap_or(0),
                        query.outputs()
                    );
                    Some(Attention { query, key, heads })
                } else {
                    None
                };
                let dense = layer(&name, units * (1 + attention.as_ref().map_or(0, |a| a.heads)))?;
                phi.push(PhiLayer { attention, dense });
            }
            let units = phi.last().map_or(0, |last| last.dense.outputs());
            let rho0 = layer("rho0", context + 2 * units)?;
            let rho1 = layer("rho1", rho0.outputs())?;
            let (phi0_bystander, phi0_context) = phi0.split_first_inputs(BYSTANDER_LEN);
            ChooserNet::Crowd(Box::new(Crowd {
                layout: crowd,
                phi0_bystander,
                phi0_context,
                phi,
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
            ChooserNet::Crowd(crowd) => std::iter::once(&crowd.phi0_context)
                .chain(crowd.phi.iter().map(|layer| &layer.dense))
                .chain(&crowd.rho)
                .map(Dense::outputs)
                .collect(),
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
        let CrowdScratch { context, bystanders, each, hidden, queries, keys, weights, mixed } = scratch;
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
        for layer in &self.phi {
            match &layer.attention {
                Some(attention) => {
                    attention.mix(each, count, [queries, keys, weights], mixed);
                    layer.dense.apply(mixed, true, hidden);
                }
                None => layer.dense.apply(each, true, hidden),
            }
            std::mem::swap(each, hidden);
        }
        let width = self.phi.last().map_or(0, |last| last.dense.outputs());
        output.clear();
        let context_len = self.phi0_context.inputs();
        for (context, crowd) in context.chunks_exact(context_len).zip(each.chunks_exact(width * count)) {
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

/// The name of φ layer `number`'s attention queries and keys: `att` for φ1 (the name the
/// committed classifier was written with), `att2` for φ2, and so on (`dumps.attention_prefix`).
fn attention_prefix(number: usize) -> String {
    if number == 1 {
        "att".to_string()
    } else {
        format!("att{number}")
    }
}

impl Attention {
    /// Each bystander's units in `each` (`count` bystanders a row) followed, for each head, by
    /// the mean of its row's bystanders' units weighted by the softmax of its scores, into `mixed`.
    fn mix(
        &self,
        each: &[f32],
        count: usize,
        [queries, keys, weights]: [&mut Vec<f32>; 3],
        mixed: &mut Vec<f32>,
    ) {
        let (width, all_keys) = (self.query.inputs(), self.query.outputs());
        let key_len = all_keys / self.heads;
        self.query.apply(each, false, queries);
        self.key.apply(each, false, keys);
        let scale = (key_len as f32).sqrt();
        mixed.clear();
        crate::subnormals::flushed(|| {
            let rows = each.chunks_exact(width * count).zip(queries.chunks_exact(all_keys * count));
            for ((row, row_queries), row_keys) in rows.zip(keys.chunks_exact(all_keys * count)) {
                for (own, own_queries) in row.chunks_exact(width).zip(row_queries.chunks_exact(all_keys)) {
                    mixed.extend_from_slice(own);
                    for (head, query) in own_queries.chunks_exact(key_len).enumerate() {
                        let head_keys =
                            row_keys.chunks_exact(all_keys).map(|keys| &keys[head * key_len..][..key_len]);
                        weights.clear();
                        weights.extend(
                            head_keys
                                .map(|key| query.iter().zip(key).map(|(q, k)| q * k).sum::<f32>() / scale),
                        );
                        // The softmax's exp is the platform's, as the leave probability's is
                        // (`distilled`); the sums keep one order.
                        super::softmax_in_place(weights);
                        let start = mixed.len();
                        mixed.resize(start + width, 0.0);
                        for (&w, other) in weights.iter().zip(row.chunks_exact(width)) {
                            for (m, &v) in mixed[start..].iter_mut().zip(other) {
                                *m += w * v;
                            }
                        }
                    }
                }
            }
        })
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
    const KEY: usize = 2;

    fn random(n: usize, rng: &mut impl Rng) -> Vec<f32> {
        (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect()
    }

    /// A set network with random weights on a small layout: its tensors, by name.
    fn crowd_tensors(seed: u64) -> Vec<(&'static str, Vec<f32>, Vec<usize>)> {
        tensors(seed, &[("phi1", PHI, PHI)])
    }

    /// The same with its bystanders attending over one another, by `heads` heads, before each
    /// of φ's `layers` layers after the first.
    fn attention_tensors(
        seed: u64,
        heads: usize,
        layers: usize,
    ) -> Vec<(&'static str, Vec<f32>, Vec<usize>)> {
        let mut middle = Vec::new();
        for number in 1..=layers {
            let prefix = attention_prefix(number);
            middle.push((format!("{prefix}_q"), heads * KEY, PHI));
            middle.push((format!("{prefix}_k"), heads * KEY, PHI));
            middle.push((format!("phi{number}"), PHI, (1 + heads) * PHI));
        }
        let middle: Vec<(&str, usize, usize)> =
            middle.iter().map(|(name, outputs, inputs)| (name.as_str(), *outputs, *inputs)).collect();
        tensors(seed, &middle)
    }

    /// φ0, then the `middle` layers (name, outputs, inputs), then ρ, with random weights.
    fn tensors(seed: u64, middle: &[(&str, usize, usize)]) -> Vec<(&'static str, Vec<f32>, Vec<usize>)> {
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(seed);
        let mut columns = Vec::new();
        let first = [("phi0", PHI, BYSTANDER_LEN + CONTEXT)];
        let last = [("rho0", HIDDEN, CONTEXT + 2 * PHI), ("rho1", OUTPUTS, HIDDEN)];
        for &(name, outputs, inputs) in first.iter().chain(middle).chain(&last) {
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

    /// `dumps.SetChooser.forward`, or `AttentionChooser`'s (with as many heads as `att_q` has
    /// blocks of `KEY`, and as many layers as there are `phiN`) where the tensors have
    /// `att_q`, written out one row, bystander and unit at a time.
    fn by_hand(columns: &[(&str, Vec<f32>, Vec<usize>)], row: &[f32]) -> Vec<f32> {
        let has = |key: &str| columns.iter().any(|(k, ..)| *k == key);
        let tensor = |key: &str| &columns.iter().find(|(k, ..)| *k == key).unwrap().1;
        let heads =
            columns.iter().find(|(k, ..)| *k == "att_q.weight").map_or(0, |(_, _, shape)| shape[0] / KEY);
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
        let mut units: Vec<Vec<f32>> = row[AT..end]
            .chunks_exact(BYSTANDER_LEN)
            .map(|bystander| {
                let input: Vec<f32> = bystander.iter().chain(&context).copied().collect();
                layer("phi0", &input, true)
            })
            .collect();
        let mut number = 1;
        while has(&format!("phi{number}.weight")) {
            let prefix = attention_prefix(number);
            let heads = if has(&format!("{prefix}_q.weight")) { heads } else { 0 };
            let mut next = Vec::new();
            for own in &units {
                let mut input = own.clone();
                let query = if heads > 0 { layer(&format!("{prefix}_q"), own, false) } else { Vec::new() };
                for head in 0..heads {
                    let scores: Vec<f32> = units
                        .iter()
                        .map(|other| {
                            let key = layer(&format!("{prefix}_k"), other, false);
                            (head * KEY..(head + 1) * KEY).map(|i| query[i] * key[i]).sum::<f32>()
                                / (KEY as f32).sqrt()
                        })
                        .collect();
                    let total: f32 = scores.iter().map(|s| s.exp()).sum();
                    input.extend(
                        (0..PHI)
                            .map(|u| (0..COUNT).map(|j| scores[j].exp() / total * units[j][u]).sum::<f32>()),
                    );
                }
                next.push(layer(&format!("phi{number}"), &input, true));
            }
            units = next;
            number += 1;
        }
        let (mut sum, mut max) = (vec![0.0; PHI], vec![f32::NEG_INFINITY; PHI]);
        for each in &units {
            for u in 0..PHI {
                sum[u] += each[u];
                max[u] = max[u].max(each[u]);
            }
        }
        let pooled: Vec<f32> = context.iter().chain(&sum).chain(&max).copied().collect();
        layer("rho1", &layer("rho0", &pooled, true), false)
    }

    fn assert_computes_what_its_fit_does(columns: &[(&str, Vec<f32>, Vec<usize>)], name: &str) {
        let net = read(columns, name).unwrap();
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(2);
        let rows = random(3 * INPUTS, &mut rng);
        let got = logits(&net, &rows);
        for (row, got) in rows.chunks_exact(INPUTS).zip(got.chunks_exact(OUTPUTS)) {
            for (a, b) in got.iter().zip(by_hand(columns, row)) {
                assert!((a - b).abs() < 1e-5, "{a} against {b}");
            }
        }
    }

    #[test]
    fn a_set_network_computes_what_its_fit_does() {
        assert_computes_what_its_fit_does(&crowd_tensors(1), "same");
    }

    #[test]
    fn a_set_network_with_attention_computes_what_its_fit_does() {
        assert_computes_what_its_fit_does(&attention_tensors(1, 1, 1), "same-attending");
        assert_computes_what_its_fit_does(&attention_tensors(1, 2, 1), "same-attending-twice");
        assert_computes_what_its_fit_does(&attention_tensors(1, 1, 2), "same-attending-two-layers");
        assert_computes_what_its_fit_does(&attention_tensors(1, 2, 3), "same-heads-three-layers");
    }

    #[test]
    fn attention_changes_what_the_network_computes() {
        // The same φ0 and ρ with and without attention: the attended units must reach the logits.
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(6);
        let row = random(INPUTS, &mut rng);
        let plain = logits(&read(&crowd_tensors(7), "plain").unwrap(), &row);
        let attending = logits(&read(&attention_tensors(7, 1, 1), "attending").unwrap(), &row);
        assert_ne!(plain, attending);
    }

    #[test]
    fn a_set_network_does_not_care_which_slot_a_bystander_is_in() {
        let attending = [
            (attention_tensors(3, 1, 1), "order-attending"),
            (attention_tensors(3, 2, 1), "order-heads"),
            (attention_tensors(3, 1, 2), "order-layers"),
        ];
        for (tensors, name) in [(crowd_tensors(3), "order")].into_iter().chain(attending) {
            assert_slot_does_not_matter(&read(&tensors, name).unwrap());
        }
    }

    fn assert_slot_does_not_matter(net: &ChooserNet) {
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(4);
        let row = random(INPUTS, &mut rng);
        let mut swapped = row.clone();
        let (first, last) = (AT, AT + BYSTANDER_LEN * (COUNT - 1));
        for i in 0..BYSTANDER_LEN {
            swapped.swap(first + i, last + i);
        }
        assert_ne!(row, swapped);
        for (a, b) in logits(net, &row).iter().zip(logits(net, &swapped)) {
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
        let mut wide_keys = attention_tensors(5, 1, 1);
        for (_, values, shape) in wide_keys.iter_mut().filter(|(k, ..)| k.starts_with("att_k")) {
            let per_output = values.len() / KEY;
            values.extend(vec![0.5; per_output]);
            shape[0] = KEY + 1;
        }
        let error = format!("{:#}", read(&wide_keys, "keys").err().unwrap());
        assert!(error.contains("att_k"), "{error}");
        // Two heads by φ1, but queries and keys that do not split into two.
        let mut odd_keys = attention_tensors(5, 2, 1);
        for (_, values, shape) in odd_keys.iter_mut().filter(|(k, ..)| k.starts_with("att_")) {
            let per_output = values.len() / shape[0];
            values.truncate(per_output * (2 * KEY - 1));
            shape[0] = 2 * KEY - 1;
        }
        let error = format!("{:#}", read(&odd_keys, "odd").err().unwrap());
        assert!(error.contains("phi1") && error.contains("whole heads"), "{error}");
        // A second layer whose attention is there but whose keys are missing.
        let without_keys: Vec<_> =
            attention_tensors(5, 1, 2).into_iter().filter(|(k, ..)| !k.starts_with("att2_k")).collect();
        let error = format!("{:#}", read(&without_keys, "no-keys").err().unwrap());
        assert!(error.contains("att2_k"), "{error}");
    }
}
