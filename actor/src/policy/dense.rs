//! The distilled chooser's arithmetic: a dense layer applied to a batch of rows.
//!
//! A world runs the chooser for every bodyguard at every step, so this is most of a step's time
//! (docs/results/notes.md, hypothesis 40). Every output is summed in one fixed order, eight
//! running sums over the input and then the eight added up, whichever kernel runs it: the
//! batched and the AVX2 kernels only do several outputs at once, so a team's decisions, and
//! every figure measured with them, do not depend on the machine or on how many rows share a
//! call. `Columns` adds its few inputs' products in input order, in plain arithmetic that the
//! compiler may vectorise across outputs but never reorders or fuses, so it keeps that too.

/// Lanes of running sums per output: a single sum is a chain of dependent additions that the
/// compiler may not reorder into vector lanes.
const LANES: usize = 8;
/// Outputs computed side by side for one or two rows: enough independent sums to hide the
/// additions' latency.
const BLOCK: usize = 4;
/// Outputs side by side for three rows: 3 × 4 sums, three rows and a weight would take all 16
/// AVX2 registers and spill; 3 × 2 measured 9.6 µs per team against 11.4 µs for 3 × 4.
const BLOCK_THREE_ROWS: usize = 2;

/// One dense layer, `outputs × inputs` row-major.
pub(crate) struct Dense {
    weight: Vec<f32>,
    bias: Vec<f32>,
}

impl Dense {
    /// A layer from its row-major `weight` and its `bias` (one per output); subnormal values
    /// are flushed to zero (see `flush`).
    pub fn new(weight: Vec<f32>, bias: Vec<f32>) -> Dense {
        debug_assert!(!bias.is_empty() && weight.len().is_multiple_of(bias.len()));
        Dense { weight: weight.into_iter().map(flush).collect(), bias: bias.into_iter().map(flush).collect() }
    }

    pub fn outputs(&self) -> usize {
        self.bias.len()
    }

    pub fn inputs(&self) -> usize {
        self.weight.len() / self.bias.len()
    }

    /// This layer as the columns of its first `first` inputs, and a layer of the others that
    /// keeps the bias.
    pub fn split_first_inputs(self, first: usize) -> (Columns, Dense) {
        let (outputs, inputs) = (self.outputs(), self.inputs());
        assert!(first < inputs, "{first} inputs split off a layer of {inputs}");
        let mut by_input = vec![0.0; first * outputs];
        let mut rest = Vec::with_capacity((inputs - first) * outputs);
        for (o, row) in self.weight.chunks_exact(inputs).enumerate() {
            for (i, &w) in row[..first].iter().enumerate() {
                by_input[i * outputs + o] = w;
            }
            rest.extend_from_slice(&row[first..]);
        }
        (Columns { by_input, outputs }, Dense { weight: rest, bias: self.bias })
    }

    /// The layer's outputs for each of the rows of `input` (`rows × inputs`), into `out`
    /// (`rows × outputs`, resized), through a ReLU if `relu`.
    pub fn apply(&self, input: &[f32], relu: bool, out: &mut Vec<f32>) {
        let inputs = self.weight.len() / self.bias.len();
        out.clear();
        out.resize(input.len() / inputs * self.bias.len(), 0.0);
        // Small weights times small activations make subnormal products, which cost a third of
        // the network's time unflushed; they are worth nothing to a logit.
        crate::subnormals::flushed(|| {
            #[cfg(target_arch = "x86_64")]
            if std::arch::is_x86_feature_detected!("avx2") {
                // SAFETY: the CPU has just been found to have AVX2, the one feature it enables.
                return unsafe { apply_avx2(self, input, relu, out) };
            }
            apply_portable(self, input, relu, out)
        })
    }
}

/// The first few inputs' columns of a dense layer, split off so that the rest of the layer can
/// be computed once for many rows that share it (the set chooser's φ: each bystander's four
/// values beside its row's context, `chooser_net`). Stored input-major, so that one input value
/// scales a whole run of outputs, the vector direction when the inputs are this few.
pub(crate) struct Columns {
    by_input: Vec<f32>,
    outputs: usize,
}

impl Columns {
    pub fn inputs(&self) -> usize {
        self.by_input.len() / self.outputs
    }

    /// The whole layer's outputs into `out`, which holds the split-off layer's outputs for each
    /// row of `x` (`rows × inputs`) and gets the columns' products added, in input order, then
    /// the ReLU if `relu`.
    pub fn add_to(&self, x: &[f32], out: &mut [f32], relu: bool) {
        debug_assert_eq!(x.len() / self.inputs() * self.outputs, out.len());
        crate::subnormals::flushed(|| {
            for (x, y) in x.chunks_exact(self.inputs()).zip(out.chunks_exact_mut(self.outputs)) {
                for (&v, column) in x.iter().zip(self.by_input.chunks_exact(self.outputs)) {
                    for (y, &w) in y.iter_mut().zip(column) {
                        *y += w * v;
                    }
                }
                for y in y.iter_mut() {
                    *y = finish(*y, relu);
                }
            }
        })
    }
}

/// One row and one output at a time: the order every kernel keeps, and the kernel where there
/// is no faster one.
fn apply_portable(layer: &Dense, input: &[f32], relu: bool, out: &mut [f32]) {
    let inputs = layer.weight.len() / layer.bias.len();
    for (x, y) in input.chunks_exact(inputs).zip(out.chunks_exact_mut(layer.bias.len())) {
        for ((w, b), y) in layer.weight.chunks_exact(inputs).zip(&layer.bias).zip(y) {
            *y = finish(b + dot(w, x), relu);
        }
    }
}

/// A sum's output: flushed, and through a ReLU if `relu`.
#[inline(always)]
fn finish(z: f32, relu: bool) -> f32 {
    let z = flush(z);
    if relu {
        z.max(0.0)
    } else {
        z
    }
}

/// `apply` in AVX2 registers: rows in threes (a world's team), so that each weight read serves
/// three rows, and a few outputs at a time. Plain multiplies and adds in `dot`'s order, never
/// fused multiply-adds, which round differently.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn apply_avx2(layer: &Dense, input: &[f32], relu: bool, out: &mut [f32]) {
    let (outputs, inputs) = (layer.bias.len(), layer.weight.len() / layer.bias.len());
    let mut done = 0;
    while done < input.len() / inputs {
        let r = (input.len() / inputs - done).min(3);
        let x = &input[done * inputs..(done + r) * inputs];
        let y = &mut out[done * outputs..(done + r) * outputs];
        // SAFETY: the caller has AVX2; `x` is `r` whole rows of the layer's inputs and `y` as
        // many of its outputs.
        match r {
            3 => unsafe { rows_avx2::<3, BLOCK_THREE_ROWS>(layer, x, y, relu) },
            2 => unsafe { rows_avx2::<2, BLOCK>(layer, x, y, relu) },
            _ => unsafe { rows_avx2::<1, BLOCK>(layer, x, y, relu) },
        }
        done += r;
    }
}

/// The layer's outputs `y` (`R × outputs`) for the `R` rows `x` (`R × inputs`), `OUTS` outputs
/// at a time.
///
/// # Safety
/// The CPU has AVX2, and `x` and `y` hold exactly `R` rows.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[allow(clippy::needless_range_loop, reason = "a tile of registers indexed by row and output reads plainest")]
unsafe fn rows_avx2<const R: usize, const OUTS: usize>(layer: &Dense, x: &[f32], y: &mut [f32], relu: bool) {
    use std::arch::x86_64::{
        __m256, _mm256_add_ps, _mm256_loadu_ps, _mm256_mul_ps, _mm256_setzero_ps, _mm256_storeu_ps,
    };
    let (outputs, n) = (layer.bias.len(), layer.weight.len() / layer.bias.len());
    assert!(x.len() == R * n && y.len() == R * outputs);
    let whole = n / LANES * LANES;
    let blocked = outputs / OUTS * OUTS;
    for o in (0..blocked).step_by(OUTS) {
        let w = &layer.weight[o * n..(o + OUTS) * n];
        let mut sums = [[_mm256_setzero_ps(); OUTS]; R];
        let mut xc = [_mm256_setzero_ps(); R];
        for c in (0..whole).step_by(LANES) {
            for r in 0..R {
                // SAFETY: c + LANES <= whole <= n, inside row r of x.
                xc[r] = unsafe { _mm256_loadu_ps(x.as_ptr().add(r * n + c)) };
            }
            for k in 0..OUTS {
                // SAFETY: c + LANES <= n, inside row k of w.
                let wc: __m256 = unsafe { _mm256_loadu_ps(w.as_ptr().add(k * n + c)) };
                for r in 0..R {
                    sums[r][k] = _mm256_add_ps(sums[r][k], _mm256_mul_ps(wc, xc[r]));
                }
            }
        }
        for r in 0..R {
            let row = &x[r * n..(r + 1) * n];
            for k in 0..OUTS {
                let mut lanes = [0f32; LANES];
                // SAFETY: `lanes` holds the eight floats stored.
                unsafe { _mm256_storeu_ps(lanes.as_mut_ptr(), sums[r][k]) };
                let tail: f32 =
                    w[k * n + whole..(k + 1) * n].iter().zip(&row[whole..]).map(|(a, b)| a * b).sum();
                y[r * outputs + o + k] = finish(layer.bias[o + k] + (lanes.iter().sum::<f32>() + tail), relu);
            }
        }
    }
    for o in blocked..outputs {
        let w = &layer.weight[o * n..(o + 1) * n];
        for r in 0..R {
            y[r * outputs + o] = finish(layer.bias[o] + dot(w, &x[r * n..(r + 1) * n]), relu);
        }
    }
}

/// `Σ aᵢbᵢ` in eight running sums, added up at the end: the order every kernel keeps.
#[inline(always)]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let (a8, b8) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let tail: f32 = a8.remainder().iter().zip(b8.remainder()).map(|(x, y)| x * y).sum();
    let mut sums = [0f32; LANES];
    for (x, y) in a8.zip(b8) {
        for lane in 0..LANES {
            sums[lane] += x[lane] * y[lane];
        }
    }
    sums.iter().sum::<f32>() + tail
}

/// `x`, or 0 where it is subnormal. Weight decay leaves thousands of a fitted network's weights
/// below `f32::MIN_POSITIVE`, and arithmetic on subnormals is some hundred times slower on x86;
/// they are worth nothing to a logit.
fn flush(x: f32) -> f32 {
    if x.is_subnormal() {
        0.0
    } else {
        x
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// Values of every size and sign, as a fitted network's weights are.
    fn random(n: usize, seed: u64) -> Vec<f32> {
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(seed);
        (0..n).map(|_| rng.random_range(-1.0f32..1.0) * 10f32.powi(rng.random_range(-3..2))).collect()
    }

    #[test]
    fn a_layer_split_by_its_inputs_computes_the_whole_layer() {
        let (outputs, inputs, first, rows) = (64, 26, 4, 5);
        let layer = Dense::new(random(outputs * inputs, 4), random(outputs, 5));
        let input = random(rows * inputs, 6);
        for relu in [false, true] {
            let mut whole = Vec::new();
            layer.apply(&input, relu, &mut whole);
            let (columns, rest) =
                Dense::new(layer.weight.clone(), layer.bias.clone()).split_first_inputs(first);
            let (firsts, others): (Vec<_>, Vec<_>) =
                input.chunks_exact(inputs).map(|row| row.split_at(first)).unzip();
            let mut split = Vec::new();
            rest.apply(&others.concat(), false, &mut split);
            columns.add_to(&firsts.concat(), &mut split, relu);
            for (a, b) in split.iter().zip(&whole) {
                // The sums run in another order, so the last bits may differ.
                assert!((a - b).abs() <= 1e-4 * (1.0 + b.abs()), "{a} against {b}");
            }
        }
    }

    #[test]
    fn every_kernel_gives_the_one_row_sums_bit_for_bit() {
        // The chooser's shapes, and ragged ones: outputs not a multiple of the block, inputs
        // not a multiple of the lanes.
        for (outputs, inputs, rows) in [(256, 62, 3), (256, 256, 1), (10, 256, 5), (7, 13, 2), (1, 3, 4)] {
            let layer = Dense::new(random(outputs * inputs, 1), random(outputs, 2));
            let input = random(rows * inputs, 3);
            for relu in [false, true] {
                let mut portable = vec![0.0; rows * outputs];
                apply_portable(&layer, &input, relu, &mut portable);
                let mut out = Vec::new();
                layer.apply(&input, relu, &mut out);
                let bits = |v: &[f32]| v.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&out), bits(&portable), "{outputs} × {inputs}, {rows} rows");
            }
        }
    }

    #[test]
    fn the_dot_product_of_any_length_is_exact_on_small_integers() {
        for n in [0, 1, 7, 8, 9, 71, 256] {
            let a: Vec<f32> = (0..n).map(|i| (i % 5) as f32 - 2.0).collect();
            let b: Vec<f32> = (0..n).map(|i| (i % 3) as f32).collect();
            assert_eq!(dot(&a, &b), a.iter().zip(&b).map(|(x, y)| x * y).sum::<f32>(), "length {n}");
        }
    }

    #[test]
    fn subnormal_values_are_flushed_and_normal_ones_kept() {
        assert_eq!(flush(1e-42), 0.0);
        assert_eq!(flush(-1e-42), 0.0);
        assert_eq!(flush(f32::MIN_POSITIVE), f32::MIN_POSITIVE);
        assert_eq!(flush(-0.5), -0.5);
    }
}
