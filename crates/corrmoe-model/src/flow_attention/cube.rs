//! Flow attention's core on cubecl's tensors: kernels of its own and cubek's products, launched
//! from inside one fusion operation forward and one backward.
//!
//! The tensors are seen as `[B, N, H, dh]` (sample, token, head, channel) and read through their
//! strides, so that a product's `[B, H, N, dh]` output enters as a view. Per token and head 32
//! threads sum the head's `dh` channels (`sink_in`, `src_out`, the conserved flows); the sums over
//! a sample's tokens are one thread per group of tokens and channel, then one per channel over the
//! groups (as [`crate::rows`] splits them); `kv = kᵀ diag(comp) v` and `q kv` are products of
//! head-major copies the kernels write. The backward recomputes the forward, as the CPU kernel
//! does, and follows the same chain rule ([`super::cpu`]'s `Flow::backward`).

use burn::backend::TensorMetadata;
use burn::backend::ops::FloatTensorOps;
use burn::tensor::Shape;
use burn_cubecl::CubeBackend;
use burn_cubecl::cubecl;
use burn_cubecl::cubecl::prelude::*;
use burn_cubecl::kernel::into_contiguous;
use burn_cubecl::tensor::CubeTensor;

use super::{FlowBackward, FlowOps};
use crate::kernels::cube::{LANES, ROWS, empty_like, launch, launch_rows};
use crate::kernels::product::ProductOps;

type B = CubeBackend;

/// What [`head_dots`] applies to its sums.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
enum Then {
    Identity,
    Recip,
    Sigmoid,
}

/// The offset of `[a, b, c]` in `t`.
#[cube]
fn at3<F: Float>(t: &Tensor<F>, a: usize, b: usize, c: usize) -> usize {
    a * t.stride(0) + b * t.stride(1) + c * t.stride(2)
}

/// The offset of `[a, b, c, d]` in `t`.
#[cube]
fn at4<F: Float>(t: &Tensor<F>, a: usize, b: usize, c: usize, d: usize) -> usize {
    a * t.stride(0) + b * t.stride(1) + c * t.stride(2) + d * t.stride(3)
}

/// `σ(x)` of `x: [B, N, H, dh]` into `out: [B, H, N, dh]` (head-major).
#[cube(launch)]
fn sigmoid_heads<F: Float>(x: &Tensor<F>, out: &mut Tensor<F>, #[define(F)] _dtype: ElemType) {
    if ABSOLUTE_POS >= out.len() {
        terminate!();
    }
    let (n, h, dh) = (x.shape(1), x.shape(2), x.shape(3));
    let c = ABSOLUTE_POS % dh;
    let i = (ABSOLUTE_POS / dh) % n;
    let head = (ABSOLUTE_POS / (dh * n)) % h;
    let b = ABSOLUTE_POS / (dh * n * h);
    let v = x[at4::<F>(x, b, i, head, c)];
    out[ABSOLUTE_POS] = F::new(1.0) / (F::new(1.0) + F::exp(F::new(0.0) - v));
}

/// Each group's `Σ w (x + shift)` over its tokens, `out: [B, G, H, dh]`, of `x: [B, N, H, dh]`
/// and `w: [B, N, H]` (1 unless `weighted`); group `g` holds tokens `g m .. (g + 1) m`.
#[cube(launch)]
fn group_sums<F: Float>(
    x: &Tensor<F>,
    w: &Tensor<F>,
    out: &mut Tensor<F>,
    m: u32,
    shift: f32,
    #[comptime] weighted: bool,
    #[define(F)] _dtype: ElemType,
) {
    if ABSOLUTE_POS >= out.len() {
        terminate!();
    }
    let (n, h, dh) = (x.shape(1), x.shape(2), x.shape(3));
    let groups = out.shape(1);
    let c = ABSOLUTE_POS % dh;
    let head = (ABSOLUTE_POS / dh) % h;
    let g = (ABSOLUTE_POS / (dh * h)) % groups;
    let b = ABSOLUTE_POS / (dh * h * groups);
    let first = g * m as usize;
    let mut end = first + m as usize;
    if end > n {
        end = n;
    }
    let s = F::cast_from(shift);
    let mut total = F::new(0.0);
    for i in first..end {
        let v = x[at4::<F>(x, b, i, head, c)] + s;
        if weighted {
            total += w[at3::<F>(w, b, i, head)] * v;
        } else {
            total += v;
        }
    }
    out[ABSOLUTE_POS] = total;
}

/// The sums over the groups of `parts: [B, G, ..]`, `out: [B, ..]`.
#[cube(launch)]
fn group_totals<F: Float>(parts: &Tensor<F>, out: &mut Tensor<F>, #[define(F)] _dtype: ElemType) {
    if ABSOLUTE_POS >= out.len() {
        terminate!();
    }
    let groups = parts.shape(1);
    let width = parts.len() / (parts.shape(0) * groups);
    let base = (ABSOLUTE_POS / width) * groups * width + ABSOLUTE_POS % width;
    let mut total = F::new(0.0);
    for g in 0..groups {
        total += parts[base + g * width];
    }
    out[ABSOLUTE_POS] = total;
}

/// Per token and head `r = Σ (x + shift)(y + shift)` over the head's channels, then `then`:
/// `out: [B, N, H]`, of `x: [B, N, H, dh]` and `y` the token's (`[B, N, H, dh]`) or, with
/// `per_sample`, its sample's (`[B, H, dh]`). A row's [`LANES`] threads take every `LANES`-th
/// channel (neighbouring threads read neighbouring addresses) and its first thread adds up their
/// sums.
#[cube(launch)]
fn head_dots<F: Float>(
    x: &Tensor<F>,
    y: &Tensor<F>,
    out: &mut Tensor<F>,
    shift: f32,
    #[comptime] per_sample: bool,
    #[comptime] then: Then,
    #[define(F)] _dtype: ElemType,
) {
    let (n, h, dh) = (x.shape(1), x.shape(2), x.shape(3));
    let lane = UNIT_POS_X as usize;
    let slot = UNIT_POS_Y as usize * LANES;
    let row = CUBE_POS * ROWS + UNIT_POS_Y as usize;
    let mut sums = Shared::<[F]>::new_slice(LANES * ROWS);
    let s = F::cast_from(shift);
    let mut r = F::new(0.0);
    if row < out.len() {
        let head = row % h;
        let i = (row / h) % n;
        let b = row / (h * n);
        for k in 0..dh.div_ceil(LANES) {
            let c = k * LANES + lane;
            if c < dh {
                let other = if per_sample {
                    y[at3::<F>(y, b, head, c)]
                } else {
                    y[at4::<F>(y, b, i, head, c)]
                };
                r += (x[at4::<F>(x, b, i, head, c)] + s) * (other + s);
            }
        }
    }
    sums[slot + lane] = r;
    sync_cube();
    if lane == 0 && row < out.len() {
        let mut total = F::new(0.0);
        for l in 0..LANES {
            total += sums[slot + l];
        }
        if comptime!(then == Then::Recip) {
            total = F::new(1.0) / total;
        } else if comptime!(then == Then::Sigmoid) {
            total = F::new(1.0) / (F::new(1.0) + F::exp(F::new(0.0) - total));
        }
        out[row] = total;
    }
}

/// `x w` per token and head, of `x: [B, N, H, dh]` and `w: [B, N, H]`, into `out`: `[B, H, N,
/// dh]` with `head_major`, else `[B, N, H, dh]`.
#[cube(launch)]
fn scale_tokens<F: Float>(
    x: &Tensor<F>,
    w: &Tensor<F>,
    out: &mut Tensor<F>,
    #[comptime] head_major: bool,
    #[define(F)] _dtype: ElemType,
) {
    if ABSOLUTE_POS >= out.len() {
        terminate!();
    }
    let (n, h, dh) = (x.shape(1), x.shape(2), x.shape(3));
    let c = ABSOLUTE_POS % dh;
    let i = if head_major {
        (ABSOLUTE_POS / dh) % n
    } else {
        (ABSOLUTE_POS / (dh * h)) % n
    };
    let head = if head_major {
        (ABSOLUTE_POS / (dh * n)) % h
    } else {
        (ABSOLUTE_POS / dh) % h
    };
    let b = ABSOLUTE_POS / (dh * n * h);
    out[ABSOLUTE_POS] = x[at4::<F>(x, b, i, head, c)] * w[at3::<F>(w, b, i, head)];
}

/// The gradient of the source competition's input `cons_src: [B, N, H]`, `comp (d_comp - mean)`
/// where its clamp to `[-1, 1]` passes (burn's: the bounds included) and 0 elsewhere; `mean` is
/// `total / N`, `total: [B, H, 1]` the sum of `comp d_comp` over the tokens.
#[cube(launch)]
fn source_gradient<F: Float>(
    cons_src: &Tensor<F>,
    comp: &Tensor<F>,
    d_comp: &Tensor<F>,
    total: &Tensor<F>,
    out: &mut Tensor<F>,
    #[define(F)] _dtype: ElemType,
) {
    if ABSOLUTE_POS >= out.len() {
        terminate!();
    }
    let (n, h) = (out.shape(1), out.shape(2));
    let head = ABSOLUTE_POS % h;
    let i = (ABSOLUTE_POS / h) % n;
    let b = ABSOLUTE_POS / (h * n);
    let r = cons_src[at3::<F>(cons_src, b, i, head)];
    let mean = total[at3::<F>(total, b, head, 0)] / F::cast_from(n as u32);
    let g = comp[at3::<F>(comp, b, i, head)] * (d_comp[at3::<F>(d_comp, b, i, head)] - mean);
    let clamped = F::max(F::min(r, F::new(1.0)), F::new(-1.0));
    out[ABSOLUTE_POS] = select(clamped == r, g, F::new(0.0));
}

/// The gradient of a sigmoid kernel's input, `[B, N, H, dh]`, from the gradients its output `s`
/// got: `(α p + a₁ (v₁ + eps) + a₂ v₂ + a₃ (v₃ + eps) + v₄) s (1 - s)`, `α` (1 unless `scaled`)
/// and `a` per token and head (`[B, N, H]`), `v` per sample (`[B, H, dh]`), `p` per element.
#[cube(launch)]
#[allow(clippy::too_many_arguments)]
fn input_gradient<F: Float>(
    s: &Tensor<F>,
    p: &Tensor<F>,
    alpha: &Tensor<F>,
    a1: &Tensor<F>,
    v1: &Tensor<F>,
    a2: &Tensor<F>,
    v2: &Tensor<F>,
    a3: &Tensor<F>,
    v3: &Tensor<F>,
    v4: &Tensor<F>,
    out: &mut Tensor<F>,
    eps: f32,
    #[comptime] scaled: bool,
    #[define(F)] _dtype: ElemType,
) {
    if ABSOLUTE_POS >= out.len() {
        terminate!();
    }
    let (n, h, dh) = (s.shape(1), s.shape(2), s.shape(3));
    let c = ABSOLUTE_POS % dh;
    let head = (ABSOLUTE_POS / dh) % h;
    let i = (ABSOLUTE_POS / (dh * h)) % n;
    let b = ABSOLUTE_POS / (dh * h * n);
    let e = F::cast_from(eps);
    let mut g = p[at4::<F>(p, b, i, head, c)];
    if scaled {
        g *= alpha[at3::<F>(alpha, b, i, head)];
    }
    g += a1[at3::<F>(a1, b, i, head)] * (v1[at3::<F>(v1, b, head, c)] + e);
    g += a2[at3::<F>(a2, b, i, head)] * v2[at3::<F>(v2, b, head, c)];
    g += a3[at3::<F>(a3, b, i, head)] * (v3[at3::<F>(v3, b, head, c)] + e);
    g += v4[at3::<F>(v4, b, head, c)];
    let y = s[at4::<F>(s, b, i, head, c)];
    out[ABSOLUTE_POS] = g * y * (F::new(1.0) - y);
}

/// The sizes of the attention's inputs `[B, N, D]` in `H` heads of `dh` channels, and the groups
/// of `m` tokens its sums over the tokens take.
#[derive(Clone, Copy)]
struct Heads {
    b: usize,
    n: usize,
    h: usize,
    dh: usize,
    m: usize,
    groups: usize,
}

impl Heads {
    fn of(q: &CubeTensor, heads: usize) -> Self {
        let shape = q.shape();
        let [b, n, d] = shape[..] else {
            panic!("flow attention: [B, N, D] inputs, not {shape:?}");
        };
        assert!(
            heads > 0 && d.is_multiple_of(heads),
            "flow attention: {d} columns in {heads} heads"
        );
        // about as many groups as tokens in each, as `rows::split` aims for; the last group is
        // short where ⌊√n⌋ does not divide n
        let m = n.isqrt().max(1);
        Self {
            b,
            n,
            h: heads,
            dh: d / heads,
            m,
            groups: n.div_ceil(m),
        }
    }

    /// `t: [B, N, D]` as `[B, N, H, dh]`.
    fn split(&self, t: CubeTensor) -> CubeTensor {
        B::float_reshape(t, Shape::new([self.b, self.n, self.h, self.dh]))
    }

    /// `t: [B, H, N, X]` (a product's output) seen as `[B, N, H, X]`.
    fn token_view(t: CubeTensor) -> CubeTensor {
        B::float_permute(t, &[0, 2, 1, 3])
    }

    /// `σ(x)` of `x: [B, N, H, dh]`, `[B, H, N, dh]`.
    fn sigmoid(&self, x: &CubeTensor) -> CubeTensor {
        let out = empty_like(x, &[self.b, self.h, self.n, self.dh]);
        launch(
            x,
            out.shape().num_elements(),
            |client, count, dim, dtype| {
                sigmoid_heads::launch(
                    client,
                    count,
                    dim,
                    x.clone().into_tensor_arg(),
                    out.clone().into_tensor_arg(),
                    dtype,
                )
            },
        );
        out
    }

    /// `Σ w (x + shift)` over each sample's tokens, `[B, H, dh]`, of `x: [B, N, H, dh]` and `w:
    /// [B, N, H]` (1 where `None`).
    fn token_sums(&self, x: &CubeTensor, w: Option<&CubeTensor>, shift: f32) -> CubeTensor {
        let (h, dh) = (x.shape()[2], x.shape()[3]);
        let parts = empty_like(x, &[self.b, self.groups, h, dh]);
        launch(
            x,
            parts.shape().num_elements(),
            |client, count, dim, dtype| {
                group_sums::launch(
                    client,
                    count,
                    dim,
                    x.clone().into_tensor_arg(),
                    w.unwrap_or(x).clone().into_tensor_arg(),
                    parts.clone().into_tensor_arg(),
                    self.m as u32,
                    shift,
                    w.is_some(),
                    dtype,
                )
            },
        );
        let out = empty_like(x, &[self.b, h, dh]);
        launch(
            x,
            out.shape().num_elements(),
            |client, count, dim, dtype| {
                group_totals::launch(
                    client,
                    count,
                    dim,
                    parts.into_tensor_arg(),
                    out.clone().into_tensor_arg(),
                    dtype,
                )
            },
        );
        out
    }

    /// `Σ w` over each sample's tokens, `[B, H, 1]`, of `w: [B, N, H]`.
    fn token_totals(&self, w: CubeTensor) -> CubeTensor {
        let w = B::float_reshape(w, Shape::new([self.b, self.n, self.h, 1]));
        self.token_sums(&w, None, 0.0)
    }

    /// [`head_dots`] of `x: [B, N, H, dh]` with `y` (`[B, N, H, dh]`, or `[B, H, dh]` per
    /// sample), `[B, N, H]`.
    fn dots(&self, x: &CubeTensor, y: &CubeTensor, shift: f32, then: Then) -> CubeTensor {
        let out = empty_like(x, &[self.b, self.n, self.h]);
        let per_sample = y.shape().num_dims() == 3;
        launch_rows(
            x,
            out.shape().num_elements(),
            |client, count, dim, dtype| {
                head_dots::launch(
                    client,
                    count,
                    dim,
                    x.clone().into_tensor_arg(),
                    y.clone().into_tensor_arg(),
                    out.clone().into_tensor_arg(),
                    shift,
                    per_sample,
                    then,
                    dtype,
                )
            },
        );
        out
    }

    /// `x w` of `x: [B, N, H, dh]` and `w: [B, N, H]`: `[B, H, N, dh]` with `head_major`, else
    /// `[B, N, H, dh]`.
    fn scaled(&self, x: &CubeTensor, w: &CubeTensor, head_major: bool) -> CubeTensor {
        let (b, n, h, dh) = (self.b, self.n, self.h, self.dh);
        let out = empty_like(
            x,
            &if head_major {
                [b, h, n, dh]
            } else {
                [b, n, h, dh]
            },
        );
        launch(
            x,
            out.shape().num_elements(),
            |client, count, dim, dtype| {
                scale_tokens::launch(
                    client,
                    count,
                    dim,
                    x.clone().into_tensor_arg(),
                    w.clone().into_tensor_arg(),
                    out.clone().into_tensor_arg(),
                    head_major,
                    dtype,
                )
            },
        );
        out
    }

    /// `[B, N, H, X]` as `[B, N, D]`, contiguous.
    fn merge(&self, t: CubeTensor) -> CubeTensor {
        let d = self.h * self.dh;
        B::float_reshape(into_contiguous(t), Shape::new([self.b, self.n, d]))
    }
}

/// The forward's quantities, in the spec's names (those of [`super::cpu`]): `sq`, `sk` the
/// sigmoid kernels `[B, H, N, dh]`, per sample `[B, H, dh]` their sums and the flows, per token
/// and head `[B, N, H]` the rest, `kv: [B, H, dh, dh]`.
struct Forward {
    heads: Heads,
    eps: f32,
    sq: CubeTensor,
    sk: CubeTensor,
    q_sum: CubeTensor,
    k_sum: CubeTensor,
    sink_in: CubeTensor,
    src_out: CubeTensor,
    k_flow: CubeTensor,
    q_flow: CubeTensor,
    alloc: CubeTensor,
    /// before the clamp
    cons_src: CubeTensor,
    comp: CubeTensor,
    kv: CubeTensor,
}

impl Forward {
    fn new(q: CubeTensor, k: CubeTensor, v: CubeTensor, heads: usize, eps: f32) -> Self {
        let hs = Heads::of(&q, heads);
        let [q, k, v] = [q, k, v].map(|t| hs.split(t));
        let (sq, sk) = (hs.sigmoid(&q), hs.sigmoid(&k));
        let (tq, tk) = (Heads::token_view(sq.clone()), Heads::token_view(sk.clone()));
        let q_sum = hs.token_sums(&tq, None, 0.0);
        let k_sum = hs.token_sums(&tk, None, 0.0);
        let sink_in = hs.dots(&tq, &k_sum, eps, Then::Recip);
        let src_out = hs.dots(&tk, &q_sum, eps, Then::Recip);
        let k_flow = hs.token_sums(&tk, Some(&src_out), 0.0);
        let q_flow = hs.token_sums(&tq, Some(&sink_in), 0.0);
        let alloc = hs.dots(&tq, &k_flow, eps, Then::Sigmoid);
        let cons_src = hs.dots(&tk, &q_flow, eps, Then::Identity);
        // comp = N softmax(clamp(cons_src)) over the tokens; in [-1, 1] its exponential needs no
        // shift
        let e = B::float_exp(B::float_clamp(cons_src.clone(), (-1.0).into(), 1.0.into()));
        let total = B::float_reshape(hs.token_totals(e.clone()), Shape::new([hs.b, 1, hs.h]));
        let comp = B::float_mul_scalar(B::float_div(e, total), (hs.n as f64).into());
        // kv = kᵀ diag(comp) v
        let cv = hs.scaled(&v, &comp, true);
        let kv = B::product(B::float_swap_dims(sk.clone(), 2, 3), cv);
        Self {
            heads: hs,
            eps,
            sq,
            sk,
            q_sum,
            k_sum,
            sink_in,
            src_out,
            k_flow,
            q_flow,
            alloc,
            cons_src,
            comp,
            kv,
        }
    }

    /// `w_i = sink_in_i alloc_i`, the output's weight per token and head.
    fn output_weights(&self) -> CubeTensor {
        B::float_mul(self.sink_in.clone(), self.alloc.clone())
    }

    /// `q kv`, `[B, N, H, dh]` (a view).
    fn q_kv(&self) -> CubeTensor {
        Heads::token_view(B::product(self.sq.clone(), self.kv.clone()))
    }

    /// `y_i = w_i (q_i kv)`, `[B, N, D]`.
    fn output(&self) -> CubeTensor {
        let hs = self.heads;
        let y = hs.scaled(&self.q_kv(), &self.output_weights(), false);
        B::float_reshape(y, Shape::new([hs.b, hs.n, hs.h * hs.dh]))
    }

    /// The gradients of `q`, `k` and `v` (before the sigmoids) for the output's gradient `grad`:
    /// the CPU kernel's chain rule, each step over all heads at once.
    fn backward(&self, v: CubeTensor, grad: CubeTensor) -> [CubeTensor; 3] {
        let (hs, eps) = (self.heads, self.eps);
        let (tq, tk) = (
            Heads::token_view(self.sq.clone()),
            Heads::token_view(self.sk.clone()),
        );
        let (g, v) = (hs.split(grad), hs.split(v));
        let mul = B::float_mul;
        // y_i = w_i u_i, u_i = q_i kv, w_i = sink_in_i alloc_i
        let d_w = hs.dots(&g, &self.q_kv(), 0.0, Then::Identity);
        let d_sink_in = mul(d_w.clone(), self.alloc.clone());
        let not_alloc = B::float_add_scalar(B::float_neg(self.alloc.clone()), 1.0.into());
        let d_cons_sink = mul(
            mul(d_w, self.sink_in.clone()),
            mul(self.alloc.clone(), not_alloc),
        );
        // d q = (w g) kvᵀ, d kv = qᵀ (w g)
        let wg = hs.scaled(&g, &self.output_weights(), true);
        let dq_part = B::product(wg.clone(), B::float_swap_dims(self.kv.clone(), 2, 3));
        let d_kv = B::product(B::float_swap_dims(self.sq.clone(), 2, 3), wg);
        // kv = kᵀ diag(comp) v: with t = v d_kvᵀ, d k = diag(comp) t, d comp_j = k_j·t_j,
        // d v = diag(comp) k d_kv
        let v_heads = B::float_permute(v, &[0, 2, 1, 3]);
        let t = Heads::token_view(B::product(v_heads, B::float_swap_dims(d_kv.clone(), 2, 3)));
        let d_comp = hs.dots(&tk, &t, 0.0, Then::Identity);
        let ck = hs.scaled(&tk, &self.comp, true);
        let dv = hs.merge(Heads::token_view(B::product(ck, d_kv)));
        // comp = N softmax(clamp(cons_src))
        let total = hs.token_totals(mul(self.comp.clone(), d_comp.clone()));
        let d_cons_src = empty_like(&d_comp, &[hs.b, hs.n, hs.h]);
        launch(
            &d_comp,
            d_cons_src.shape().num_elements(),
            |client, count, dim, dtype| {
                source_gradient::launch(
                    client,
                    count,
                    dim,
                    self.cons_src.clone().into_tensor_arg(),
                    self.comp.clone().into_tensor_arg(),
                    d_comp.clone().into_tensor_arg(),
                    total.into_tensor_arg(),
                    d_cons_src.clone().into_tensor_arg(),
                    dtype,
                )
            },
        );
        // cons_src_j = (k_j + eps)·(q_flow + eps), cons_sink_i = (q_i + eps)·(k_flow + eps)
        let d_q_flow = hs.token_sums(&tk, Some(&d_cons_src), eps);
        let d_k_flow = hs.token_sums(&tq, Some(&d_cons_sink), eps);
        // q_flow = Σ_i q_i sink_in_i, sink_in_i = 1 / ((q_i + eps)·(k_sum + eps)), and k_flow
        // likewise: the gradients of the denominators, -d w_i w_i²
        let minus_squared =
            |w: &CubeTensor, d: CubeTensor| B::float_neg(mul(d, mul(w.clone(), w.clone())));
        let d_den_q = minus_squared(
            &self.sink_in,
            B::float_add(d_sink_in, hs.dots(&tq, &d_q_flow, 0.0, Then::Identity)),
        );
        let d_den_k = minus_squared(&self.src_out, hs.dots(&tk, &d_k_flow, 0.0, Then::Identity));
        let d_k_sum = hs.token_sums(&tq, Some(&d_den_q), eps);
        let d_q_sum = hs.token_sums(&tk, Some(&d_den_k), eps);
        let dq = self.input_gradient(
            &tq,
            &Heads::token_view(dq_part),
            None,
            [&d_cons_sink, &self.k_flow],
            [&self.sink_in, &d_q_flow],
            [&d_den_q, &self.k_sum],
            &d_q_sum,
        );
        let dk = self.input_gradient(
            &tk,
            &t,
            Some(&self.comp),
            [&d_cons_src, &self.q_flow],
            [&self.src_out, &d_k_flow],
            [&d_den_k, &self.q_sum],
            &d_k_sum,
        );
        [dq, dk, dv]
    }

    /// [`input_gradient`] of the sigmoid kernel `s`, `[B, N, D]`.
    #[allow(clippy::too_many_arguments)]
    fn input_gradient(
        &self,
        s: &CubeTensor,
        p: &CubeTensor,
        alpha: Option<&CubeTensor>,
        [a1, v1]: [&CubeTensor; 2],
        [a2, v2]: [&CubeTensor; 2],
        [a3, v3]: [&CubeTensor; 2],
        v4: &CubeTensor,
    ) -> CubeTensor {
        let hs = self.heads;
        let out = empty_like(s, &[hs.b, hs.n, hs.h * hs.dh]);
        launch(
            s,
            out.shape().num_elements(),
            |client, count, dim, dtype| {
                input_gradient::launch(
                    client,
                    count,
                    dim,
                    s.clone().into_tensor_arg(),
                    p.clone().into_tensor_arg(),
                    alpha.unwrap_or(a1).clone().into_tensor_arg(),
                    a1.clone().into_tensor_arg(),
                    v1.clone().into_tensor_arg(),
                    a2.clone().into_tensor_arg(),
                    v2.clone().into_tensor_arg(),
                    a3.clone().into_tensor_arg(),
                    v3.clone().into_tensor_arg(),
                    v4.clone().into_tensor_arg(),
                    out.clone().into_tensor_arg(),
                    self.eps,
                    alpha.is_some(),
                    dtype,
                )
            },
        );
        out
    }
}

impl FlowOps for CubeBackend {
    fn flow_attend(
        q: CubeTensor,
        k: CubeTensor,
        v: CubeTensor,
        heads: usize,
        eps: f32,
    ) -> CubeTensor {
        Forward::new(q, k, v, heads, eps).output()
    }
}

impl FlowBackward for CubeBackend {
    fn flow_attend_backward(
        q: CubeTensor,
        k: CubeTensor,
        v: CubeTensor,
        grad: CubeTensor,
        heads: usize,
        eps: f32,
    ) -> (CubeTensor, CubeTensor, CubeTensor) {
        let [dq, dk, dv] = Forward::new(q, k, v.clone(), heads, eps).backward(v, grad);
        (dq, dk, dv)
    }
}
