//! Flow attention's core (spec 2.7) as one CPU kernel, forward and backward.
//!
//! In burn's operations the core is some thirty passes over `[B, H, N, dh]`, single-threaded on
//! burn-flex, with broadcasts, reductions over the token axis of strided views and a sigmoid
//! of three transcendental passes (`exp(-log(1 + exp(-x)))`): 24 ms per layer at B = 2,
//! N = 1000, D = 256 where the arithmetic is a few million operations. Here each (sample, head)
//! is one job on rayon's threads over the head's columns gathered into contiguous rows; the
//! backward recomputes the forward's per-token quantities rather than keeping them.
//! [`crate::flow_attention::attend_in_ops`] holds the same formulas in burn's operations, and the
//! tests compare the two.

use burn::backend::Flex;
use burn::backend::flex::FlexTensor;
use burn::tensor::{Shape, TensorData};
use rayon::prelude::*;

use super::{FlowBackward, FlowOps};
use crate::kernels::affine::{View, column_sums, product};

impl FlowOps for Flex {
    fn flow_attend(
        q: FlexTensor,
        k: FlexTensor,
        v: FlexTensor,
        heads: usize,
        eps: f32,
    ) -> FlexTensor {
        let layout = Layout::of(&q, heads);
        let inputs = [q, k, v].map(|t| t.to_contiguous());
        let [q, k, v] = inputs.each_ref().map(|t| slice(t, &layout));
        let ys = layout.per_head(|s, h| {
            let [q, k, v] = [q, k, v].map(|t| layout.gather(t, s, h));
            Flow::new(&q, &k, &v, layout.n, layout.dh, eps).output()
        });
        layout.scatter(ys.iter().map(Vec::as_slice))
    }
}

impl FlowBackward for Flex {
    fn flow_attend_backward(
        q: FlexTensor,
        k: FlexTensor,
        v: FlexTensor,
        grad: FlexTensor,
        heads: usize,
        eps: f32,
    ) -> (FlexTensor, FlexTensor, FlexTensor) {
        let layout = Layout::of(&q, heads);
        let inputs = [q, k, v, grad].map(|t| t.to_contiguous());
        let [q, k, v, g] = inputs.each_ref().map(|t| slice(t, &layout));
        let per_head = layout.per_head(|s, h| {
            let [q, k, v, g] = [q, k, v, g].map(|t| layout.gather(t, s, h));
            Flow::new(&q, &k, &v, layout.n, layout.dh, eps).backward(&v, &g)
        });
        let gradient = |i: usize| layout.scatter(per_head.iter().map(|grads| grads[i].as_slice()));
        (gradient(0), gradient(1), gradient(2))
    }
}

/// `[B, N, D]` tensors split into `H` heads of `dh` columns.
struct Layout {
    shape: Shape,
    b: usize,
    n: usize,
    d: usize,
    heads: usize,
    dh: usize,
}

impl Layout {
    fn of(t: &FlexTensor, heads: usize) -> Self {
        let shape = t.layout().shape().clone();
        let [b, n, d] = shape[..] else {
            panic!("flow attention: [B, N, D] inputs, not {shape:?}");
        };
        assert!(
            heads > 0 && d % heads == 0,
            "flow attention: {d} columns in {heads} heads"
        );
        Self {
            b,
            n,
            d,
            heads,
            dh: d / heads,
            shape,
        }
    }

    /// `f(sample, head)` for every head of every sample, on rayon's threads, in order.
    fn per_head<T: Send>(&self, f: impl Fn(usize, usize) -> T + Sync) -> Vec<T> {
        (0..self.b * self.heads)
            .into_par_iter()
            .map(|j| f(j / self.heads, j % self.heads))
            .collect()
    }

    /// Head `h` of sample `s` as `n` contiguous rows of `dh`.
    fn gather(&self, t: &[f32], s: usize, h: usize) -> Vec<f32> {
        let sample = &t[s * self.n * self.d..(s + 1) * self.n * self.d];
        sample
            .chunks_exact(self.d)
            .flat_map(|row| &row[h * self.dh..(h + 1) * self.dh])
            .copied()
            .collect()
    }

    /// A tensor `[B, N, D]` from per-head rows (in `per_head`'s order).
    fn scatter<'a>(&self, per_head: impl Iterator<Item = &'a [f32]>) -> FlexTensor {
        let mut out = vec![0f32; self.b * self.n * self.d];
        for (j, rows) in per_head.enumerate() {
            let (s, h) = (j / self.heads, j % self.heads);
            let sample = &mut out[s * self.n * self.d..(s + 1) * self.n * self.d];
            for (row, head_row) in sample
                .chunks_exact_mut(self.d)
                .zip(rows.chunks_exact(self.dh))
            {
                row[h * self.dh..(h + 1) * self.dh].copy_from_slice(head_row);
            }
        }
        FlexTensor::from_data(TensorData::new(out, self.shape.clone()))
    }
}

fn slice<'a>(t: &'a FlexTensor, layout: &Layout) -> &'a [f32] {
    let s = t
        .as_slice::<f32>()
        .expect("flow attention: contiguous f32 tensors");
    assert_eq!(
        t.layout().shape(),
        &layout.shape,
        "flow attention: q, k, v of one shape"
    );
    s
}

/// One head's forward quantities, in the spec's names: `q, k` the sigmoid kernels (`n` rows of
/// `dh`), `sink_in`, `src_out`, the conserved flows, `alloc`, `comp` and `kv`.
struct Flow {
    n: usize,
    dh: usize,
    eps: f32,
    q: Vec<f32>,
    k: Vec<f32>,
    q_sum: Vec<f32>,
    k_sum: Vec<f32>,
    sink_in: Vec<f32>,
    src_out: Vec<f32>,
    /// `Σ_j k_j src_out_j` and `Σ_i q_i sink_in_i`.
    k_flow: Vec<f32>,
    q_flow: Vec<f32>,
    /// `cons_src` before the clamp.
    cons_src: Vec<f32>,
    alloc: Vec<f32>,
    comp: Vec<f32>,
    kv: Vec<f32>,
}

impl Flow {
    fn new(q_in: &[f32], k_in: &[f32], v: &[f32], n: usize, dh: usize, eps: f32) -> Self {
        let q: Vec<f32> = q_in.iter().map(|&x| sigmoid(x)).collect();
        let k: Vec<f32> = k_in.iter().map(|&x| sigmoid(x)).collect();
        let (q_sum, k_sum) = (column_sums(&q, dh), column_sums(&k, dh));
        let sink_in: Vec<f32> = q
            .chunks_exact(dh)
            .map(|a| 1.0 / dot(a, &k_sum, eps))
            .collect();
        let src_out: Vec<f32> = k
            .chunks_exact(dh)
            .map(|a| 1.0 / dot(a, &q_sum, eps))
            .collect();
        let k_flow = weighted_sums(&k, &src_out, dh);
        let q_flow = weighted_sums(&q, &sink_in, dh);
        let alloc = q
            .chunks_exact(dh)
            .map(|a| sigmoid(dot(a, &k_flow, eps)))
            .collect();
        let cons_src: Vec<f32> = k.chunks_exact(dh).map(|a| dot(a, &q_flow, eps)).collect();
        let clamped = cons_src.iter().map(|r| r.clamp(-1.0, 1.0));
        let max = clamped.clone().fold(f32::NEG_INFINITY, f32::max);
        let exps: Vec<f32> = clamped.map(|r| (r - max).exp()).collect();
        let total: f32 = exps.iter().sum();
        let comp: Vec<f32> = exps.iter().map(|e| e / total * n as f32).collect();
        // kv = kᵀ diag(comp) v
        let mut kv = vec![0f32; dh * dh];
        let cv = scaled_rows(v, &comp, dh);
        product(
            View::dense(&k, n, dh).transposed(),
            View::dense(&cv, n, dh),
            &mut kv,
            false,
        );
        Self {
            n,
            dh,
            eps,
            q,
            k,
            q_sum,
            k_sum,
            sink_in,
            src_out,
            k_flow,
            q_flow,
            cons_src,
            alloc,
            comp,
            kv,
        }
    }

    /// `y_i = sink_in_i alloc_i (q_i kv)`.
    fn output(&self) -> Vec<f32> {
        let mut y = self.q_kv();
        scale_rows(&mut y, &self.output_weights(), self.dh);
        y
    }

    /// `w_i = sink_in_i alloc_i`, the output's per-token weight.
    fn output_weights(&self) -> Vec<f32> {
        self.sink_in
            .iter()
            .zip(&self.alloc)
            .map(|(s, a)| s * a)
            .collect()
    }

    /// `q kv`: `n` rows of `dh`.
    fn q_kv(&self) -> Vec<f32> {
        let (n, dh) = (self.n, self.dh);
        let mut u = vec![0f32; n * dh];
        product(
            View::dense(&self.q, n, dh),
            View::dense(&self.kv, dh, dh),
            &mut u,
            false,
        );
        u
    }

    /// The backward of `flow = Σ_i a_i w_i` with `w_i = 1 / ((a_i + eps)·(sum + eps))`, for
    /// the gradient `d_flow` and a gradient `d_w` that `w` has already: adds to `da` and returns
    /// the gradient of `sum`.
    fn flow_backward(
        &self,
        a: &[f32],
        w: &[f32],
        d_w: &[f32],
        d_flow: &[f32],
        sum: &[f32],
        da: &mut [f32],
    ) -> Vec<f32> {
        let dh = self.dh;
        let d_den: Vec<f32> = (0..self.n)
            .map(|i| {
                let ai = row(a, i, dh);
                axpy(&mut da[i * dh..(i + 1) * dh], w[i], d_flow);
                let d_wi = d_w[i] + ai.iter().zip(d_flow).map(|(x, y)| x * y).sum::<f32>();
                -d_wi * w[i] * w[i]
            })
            .collect();
        dot_backward(a, sum, &d_den, self.eps, da)
    }

    /// The gradients of the inputs (before the sigmoids) for the output's gradient `g`, by the
    /// chain rule through [`Flow::new`] and [`Flow::output`] in reverse.
    fn backward(&self, v: &[f32], g: &[f32]) -> [Vec<f32>; 3] {
        let (n, dh, eps) = (self.n, self.dh, self.eps);
        let (mut dq, mut dk, mut dv) = (vec![0f32; n * dh], vec![0f32; n * dh], vec![0f32; n * dh]);
        // y_i = w_i u_i, u_i = q_i kv, w_i = sink_in_i alloc_i
        let u = self.q_kv();
        let wg = scaled_rows(g, &self.output_weights(), dh);
        let mut d_sink_in = vec![0f32; n];
        let mut d_cons_sink = vec![0f32; n];
        for i in 0..n {
            let d_w: f32 = row(g, i, dh)
                .iter()
                .zip(row(&u, i, dh))
                .map(|(a, b)| a * b)
                .sum();
            d_sink_in[i] = d_w * self.alloc[i];
            let d_alloc = d_w * self.sink_in[i];
            d_cons_sink[i] = d_alloc * self.alloc[i] * (1.0 - self.alloc[i]);
        }
        // d q = (w g) kvᵀ, d kv = qᵀ (w g)
        let (q, kv, wg_m) = (
            View::dense(&self.q, n, dh),
            View::dense(&self.kv, dh, dh),
            View::dense(&wg, n, dh),
        );
        product(wg_m, kv.transposed(), &mut dq, true);
        let mut d_kv = vec![0f32; dh * dh];
        product(q.transposed(), wg_m, &mut d_kv, false);
        // kv = kᵀ diag(comp) v: with t = v d_kvᵀ, d k = diag(comp) t, d comp_j = k_j·t_j,
        // d v = diag(comp) k d_kv
        let d_kv_m = View::dense(&d_kv, dh, dh);
        let mut t = vec![0f32; n * dh];
        product(View::dense(v, n, dh), d_kv_m.transposed(), &mut t, false);
        let d_comp: Vec<f32> = (0..n)
            .map(|j| {
                row(&self.k, j, dh)
                    .iter()
                    .zip(row(&t, j, dh))
                    .map(|(a, b)| a * b)
                    .sum()
            })
            .collect();
        scale_rows(&mut t, &self.comp, dh);
        axpy(&mut dk, 1.0, &t);
        let ck = scaled_rows(&self.k, &self.comp, dh);
        product(View::dense(&ck, n, dh), d_kv_m, &mut dv, true);
        // comp = n softmax(clamp(cons_src)): d cons_src_j = comp_j (d comp_j - Σ_l comp_l d comp_l / n),
        // passed where the clamp is inactive (burn's masks: at ±1 included)
        let mean: f32 = self
            .comp
            .iter()
            .zip(&d_comp)
            .map(|(c, d)| c * d)
            .sum::<f32>()
            / n as f32;
        let d_cons_src: Vec<f32> = (0..n)
            .map(|j| {
                let r = self.cons_src[j];
                let pass = (-1.0..=1.0).contains(&r);
                if pass {
                    self.comp[j] * (d_comp[j] - mean)
                } else {
                    0.0
                }
            })
            .collect();
        // cons_src_j = (k_j + eps)·(q_flow + eps), cons_sink_i = (q_i + eps)·(k_flow + eps)
        let d_q_flow = dot_backward(&self.k, &self.q_flow, &d_cons_src, eps, &mut dk);
        let d_k_flow = dot_backward(&self.q, &self.k_flow, &d_cons_sink, eps, &mut dq);
        // q_flow = Σ_i q_i sink_in_i, sink_in_i = 1 / ((q_i + eps)·(k_sum + eps)); likewise
        // k_flow = Σ_j k_j src_out_j, src_out_j = 1 / ((k_j + eps)·(q_sum + eps))
        let d_k_sum = self.flow_backward(
            &self.q,
            &self.sink_in,
            &d_sink_in,
            &d_q_flow,
            &self.k_sum,
            &mut dq,
        );
        let zero = vec![0f32; n];
        let d_q_sum = self.flow_backward(
            &self.k,
            &self.src_out,
            &zero,
            &d_k_flow,
            &self.q_sum,
            &mut dk,
        );
        // the sums over tokens, then the sigmoids
        for (dqi, qi) in dq.chunks_exact_mut(dh).zip(self.q.chunks_exact(dh)) {
            for ((d, &qs), &y) in dqi.iter_mut().zip(&d_q_sum).zip(qi) {
                *d = (*d + qs) * y * (1.0 - y);
            }
        }
        for (dkj, kj) in dk.chunks_exact_mut(dh).zip(self.k.chunks_exact(dh)) {
            for ((d, &ks), &y) in dkj.iter_mut().zip(&d_k_sum).zip(kj) {
                *d = (*d + ks) * y * (1.0 - y);
            }
        }
        [dq, dk, dv]
    }
}

/// Row `i` of rows of `width`.
fn row(t: &[f32], i: usize, width: usize) -> &[f32] {
    &t[i * width..(i + 1) * width]
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// The backward of `r_i = (a_i + eps)·(s + eps)` over the rows `a_i` for the gradients `d_r`:
/// adds `d_r_i (s + eps)` to row `i` of `da` and returns the gradient of `s`.
fn dot_backward(a: &[f32], s: &[f32], d_r: &[f32], eps: f32, da: &mut [f32]) -> Vec<f32> {
    let width = s.len();
    let mut d_s = vec![0f32; width];
    for (i, &d) in d_r.iter().enumerate() {
        for (x, &sv) in da[i * width..(i + 1) * width].iter_mut().zip(s) {
            *x += d * (sv + eps);
        }
        for (y, &av) in d_s.iter_mut().zip(row(a, i, width)) {
            *y += d * (av + eps);
        }
    }
    d_s
}

/// `(a + eps)·(b + eps)`.
fn dot(a: &[f32], b: &[f32], eps: f32) -> f32 {
    a.iter().zip(b).map(|(x, y)| (x + eps) * (y + eps)).sum()
}

/// `Σ_i w_i row_i`.
fn weighted_sums(rows: &[f32], weights: &[f32], width: usize) -> Vec<f32> {
    let mut sum = vec![0f32; width];
    for (row, &w) in rows.chunks_exact(width).zip(weights) {
        axpy(&mut sum, w, row);
    }
    sum
}

/// Row `i` of `rows` times `weights[i]`.
fn scaled_rows(rows: &[f32], weights: &[f32], width: usize) -> Vec<f32> {
    let mut out = rows.to_vec();
    scale_rows(&mut out, weights, width);
    out
}

fn scale_rows(rows: &mut [f32], weights: &[f32], width: usize) {
    for (row, &w) in rows.chunks_exact_mut(width).zip(weights) {
        row.iter_mut().for_each(|x| *x *= w);
    }
}

/// `y += a x`.
fn axpy(y: &mut [f32], a: f32, x: &[f32]) {
    y.iter_mut().zip(x).for_each(|(y, &x)| *y += a * x);
}
