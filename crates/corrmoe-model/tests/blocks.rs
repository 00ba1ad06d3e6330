//! Block-level checks against independent, naive evaluations of the spec's formulas.

mod common;

use burn::prelude::*;
use common::*;
use corrmoe_config::Gate;
use corrmoe_model::affine::{in_groups, linear};
use corrmoe_model::flow_attention::{FlowAttention, attend, attend_in_groups};
use corrmoe_model::gelu::gelu;
use corrmoe_model::knn::{gather_neighbours, knn_indices};
use corrmoe_model::mdab::Mdab;
use corrmoe_model::moe::{Moe, dense_dispatch};
use corrmoe_model::network::top_indices;
use corrmoe_model::pmix::{PmixDraw, PmixSampler, mix};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Equal lengths and `|got - want| < tol * max(|want|, 1)` elementwise.
fn assert_close(what: &str, got: &[f32], want: &[f32], tol: f32) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    for (g, w) in got.iter().zip(want) {
        assert!((g - w).abs() < tol * w.abs().max(1.0), "{what}: {g} vs {w}");
    }
}

fn random(seed: u64, len: usize) -> Vec<f32> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..len).map(|_| rng.random_range(-1.0..1.0)).collect()
}

#[test]
fn knn_equals_brute_force() {
    let device = Device::flex();
    // point 7 of sample 0 repeats point 3: the tie goes to the lower index
    let (b, n, c, k) = (2, 40, 5, 9);
    let mut x = random(1, b * n * c);
    x.copy_within(3 * c..4 * c, 7 * c);
    let idx: Vec<i64> = knn_indices(tensor3(&x, [b, n, c], &device), k)
        .into_data()
        .convert::<i64>()
        .try_into_vec()
        .unwrap();
    for s in 0..b {
        for i in 0..n {
            let p = &x[(s * n + i) * c..(s * n + i + 1) * c];
            let mut d: Vec<(f32, usize)> = (0..n)
                .map(|j| {
                    let q = &x[(s * n + j) * c..(s * n + j + 1) * c];
                    (p.iter().zip(q).map(|(a, b)| (a - b) * (a - b)).sum(), j)
                })
                .collect();
            d.sort_by(|a, b| a.0.total_cmp(&b.0));
            let want: Vec<i64> = d[..k].iter().map(|&(_, j)| j as i64).collect();
            assert_eq!(
                &idx[(s * n + i) * k..(s * n + i + 1) * k],
                &want[..],
                "point {i} of sample {s}"
            );
            let nearest = if s == 0 && i == 7 { 3 } else { i as i64 };
            assert_eq!(
                want[0], nearest,
                "self (or its lower-index copy) is the nearest"
            );
        }
    }
}

/// `gather_neighbours` on `device` against indexing on the host: the rows it picks, and its
/// gradient, where each row receives the sum of the probe over the slots that picked it.
fn gather_neighbours_indexes_and_scatter_adds(device: Device) {
    let (b, n, c, k) = (2, 7, 3, 5);
    let xs = random(4, b * n * c);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let idx: Vec<i64> = (0..b * n * k)
        .map(|_| rng.random_range(0..n as i64))
        .collect();
    let probe = random(6, b * n * k * c);
    let ad = device.autodiff();
    let x = tensor3(&xs, [b, n, c], &ad).require_grad();
    let picks = Tensor::<3, Int>::from_data(TensorData::new(idx.clone(), [b, n, k]), &ad);
    let out = gather_neighbours(x.clone(), picks);
    let weights = Tensor::<4>::from_data(TensorData::new(probe.clone(), [b, n, k, c]), &ad);
    let g = (out.clone() * weights).sum().backward();
    let (mut rows, mut grad) = (vec![0.0; b * n * k * c], vec![0.0; b * n * c]);
    for (slot, &j) in idx.iter().enumerate() {
        let from = (slot / (n * k) * n + j as usize) * c;
        for ch in 0..c {
            rows[slot * c + ch] = xs[from + ch];
            grad[from + ch] += probe[slot * c + ch];
        }
    }
    assert_eq!(values(out), rows, "the picked rows");
    assert_close("d/dx", &values(x.grad(&g).unwrap()), &grad, 1e-5);
}

#[test]
fn gather_neighbours_on_the_cpu() {
    gather_neighbours_indexes_and_scatter_adds(Device::flex());
}

/// The cubecl backends' formulation (a `gather` with the indices broadcast over the channels).
#[cfg(feature = "wgpu")]
#[test]
fn gather_neighbours_over_lavapipe() {
    gather_neighbours_indexes_and_scatter_adds(Device::wgpu(burn::tensor::DeviceKind::Cpu));
}

#[test]
fn factored_edge_embedding_equals_the_linear_layer_on_explicit_edges() {
    // values and gradients (for the input and the weight) under a random linear functional
    let device = Device::flex().autodiff();
    let (b, n, c, k) = (2, 30, 8, 6);
    let mdab = Mdab::new(c, k, &device);
    let x = tensor3(&random(2, b * n * c), [b, n, c], &device).require_grad();
    let idx = knn_indices(x.clone().detach(), k);
    let probe = Tensor::<4>::from_data(
        TensorData::new(random(3, b * n * k * c), [b, n, k, c]),
        &device,
    );
    let centre: Tensor<4> = x.clone().reshape([b, n, 1, c]).expand([b, n, k, c]);
    let edges = Tensor::cat(
        vec![
            centre.clone(),
            centre - gather_neighbours(x.clone(), idx.clone()),
        ],
        3,
    );
    let explicit = mdab.embed.forward(edges);
    let factored = mdab.embed_edges(x.clone(), idx);
    let grads = |out: Tensor<4>| {
        let g = (out * probe.clone()).sum().backward();
        let weight = mdab.embed.weight.val().grad(&g).unwrap();
        (values(x.grad(&g).unwrap()), values(weight))
    };
    let close = |what: &str, got: &[f32], want: &[f32]| assert_close(what, got, want, 1e-4);
    assert_eq!(factored.dims(), [b, n, k, c]);
    close(
        "values",
        &values(factored.clone()),
        &values(explicit.clone()),
    );
    let ((gx, gw), (wx, ww)) = (grads(factored), grads(explicit));
    close("d/dx", &gx, &wx);
    close("d/dW", &gw, &ww);
}

fn host_linear(x: &[f64], w: &[f32], bias: &[f32], cin: usize, cout: usize) -> Vec<f64> {
    (0..cout)
        .map(|o| bias[o] as f64 + (0..cin).map(|i| x[i] * w[i * cout + o] as f64).sum::<f64>())
        .collect()
}

#[test]
fn flow_attention_equals_naive_quadratic_evaluation() {
    let device = Device::flex();
    let (b, n, d, h, eps) = (2, 7, 8, 2, 1e-6);
    let attn = FlowAttention::new(d, h, eps, &device);
    let x = random(5, b * n * d);
    let got = values(attn.forward(tensor3(&x, [b, n, d], &device)));

    let w = |l: &burn::nn::Linear| {
        (
            values(l.weight.val()),
            values(l.bias.as_ref().unwrap().val()),
        )
    };
    let (wq, wk, wv, wo) = (w(&attn.q), w(&attn.k), w(&attn.v), w(&attn.o));
    let sig = |v: f64| 1.0 / (1.0 + (-v).exp());
    let dh = d / h;
    for s in 0..b {
        let tok = |i: usize| {
            x[(s * n + i) * d..(s * n + i + 1) * d]
                .iter()
                .map(|&v| v as f64)
                .collect::<Vec<_>>()
        };
        let proj = |p: &(Vec<f32>, Vec<f32>)| {
            (0..n)
                .map(|i| host_linear(&tok(i), &p.0, &p.1, d, d))
                .collect::<Vec<_>>()
        };
        let (q, k, v) = (proj(&wq), proj(&wk), proj(&wv));
        let mut y = vec![vec![0.0f64; d]; n];
        for hd in 0..h {
            let r = hd * dh..(hd + 1) * dh;
            let qh: Vec<Vec<f64>> = q
                .iter()
                .map(|t| t[r.clone()].iter().map(|&v| sig(v)).collect())
                .collect();
            let kh: Vec<Vec<f64>> = k
                .iter()
                .map(|t| t[r.clone()].iter().map(|&v| sig(v)).collect())
                .collect();
            let vh: Vec<Vec<f64>> = v.iter().map(|t| t[r.clone()].to_vec()).collect();
            let sum = |m: &Vec<Vec<f64>>, wgt: &dyn Fn(usize) -> f64| {
                (0..dh)
                    .map(|c| (0..n).map(|j| m[j][c] * wgt(j)).sum::<f64>())
                    .collect::<Vec<f64>>()
            };
            let dot = |a: &[f64], s: &[f64]| {
                a.iter()
                    .zip(s)
                    .map(|(a, s)| (a + eps) * (s + eps))
                    .sum::<f64>()
            };
            let ks = sum(&kh, &|_| 1.0);
            let qs = sum(&qh, &|_| 1.0);
            let inc: Vec<f64> = (0..n).map(|i| 1.0 / dot(&qh[i], &ks)).collect();
            let out: Vec<f64> = (0..n).map(|j| 1.0 / dot(&kh[j], &qs)).collect();
            let ko = sum(&kh, &|j| out[j]);
            let qi = sum(&qh, &|i| inc[i]);
            let cons_sink: Vec<f64> = (0..n).map(|i| dot(&qh[i], &ko)).collect();
            let cons_src: Vec<f64> = (0..n).map(|j| dot(&kh[j], &qi).clamp(-1.0, 1.0)).collect();
            let zmax = cons_src.iter().cloned().fold(f64::MIN, f64::max);
            let zsum: f64 = cons_src.iter().map(|z| (z - zmax).exp()).sum();
            let comp: Vec<f64> = cons_src
                .iter()
                .map(|z| (z - zmax).exp() / zsum * n as f64)
                .collect();
            for i in 0..n {
                for c in 0..dh {
                    // the N x N form: sum_j ((q_i I_i) . k_j) c_j v_j
                    let acc: f64 = (0..n)
                        .map(|j| {
                            let s: f64 = (0..dh).map(|e| qh[i][e] * inc[i] * kh[j][e]).sum();
                            s * comp[j] * vh[j][c]
                        })
                        .sum();
                    y[i][hd * dh + c] = sig(cons_sink[i]) * acc;
                }
            }
        }
        for i in 0..n {
            let want = host_linear(&y[i], &wo.0, &wo.1, d, d);
            for c in 0..d {
                let g = got[(s * n + i) * d + c] as f64;
                assert!(
                    (g - want[c]).abs() < 1e-4 * (1.0 + want[c].abs()),
                    "token {i} ch {c}: {g} vs {}",
                    want[c]
                );
            }
        }
    }
}

fn moe_with(top_k: usize, gate: Gate) -> Moe {
    let cfg = corrmoe_config::ModelConfig {
        width: 8,
        experts: 4,
        top_k,
        gate,
        router_div: 2,
        ..Default::default()
    };
    Moe::new(&cfg, &Device::flex())
}

#[test]
fn the_balance_term_is_one_when_balanced_and_e_when_one_expert_takes_all() {
    // 4 experts; logits of 12 tokens in [1, 12, 4]: far apart, so the softmax is nearly one-hot
    let device = Device::flex().autodiff();
    let logits = |expert_of: &dyn Fn(usize) -> usize| {
        let z: Vec<f32> = (0..12)
            .flat_map(|t| (0..4).map(move |e| (t, e)))
            .map(|(t, e)| if e == expert_of(t) { 20.0 } else { 0.0 })
            .collect();
        Tensor::<3>::from_data(TensorData::new(z, [1, 12, 4]), &device).require_grad()
    };
    let balance =
        |z: Tensor<3>, top_k| values(moe_with(top_k, Gate::Switch).weights(z, None).1.balance);
    let spread = logits(&|t| t % 4);
    assert_close("balanced", &balance(spread.clone(), 1), &[1.0], 1e-4);
    assert_close("top-2, balanced", &balance(spread, 2), &[1.0], 1e-4);
    let collapsed = logits(&|_| 2);
    assert_close("one expert", &balance(collapsed.clone(), 1), &[4.0], 1e-4);
    // the router gets a gradient from it with either gate: towards the unused experts
    for gate in [Gate::Paper, Gate::Switch] {
        let (_, routing) = moe_with(1, gate).weights(collapsed.clone(), None);
        let grads = routing.balance.backward();
        let dz = values(collapsed.grad(&grads).unwrap());
        assert!(dz.iter().any(|g| g.abs() > 0.0), "{gate:?}: no gradient");
    }
}

#[test]
fn top_k_routing_picks_the_largest_logits_and_honours_k() {
    let device = Device::flex();
    let z = [0.1f32, 2.0, -1.0, 0.5, /**/ 3.0, 1.0, 2.5, -2.0];
    let softmax = |v: &[f32]| {
        let m = v.iter().cloned().fold(f32::MIN, f32::max);
        let e: Vec<f32> = v.iter().map(|x| (x - m).exp()).collect();
        let s: f32 = e.iter().sum();
        e.into_iter().map(|x| x / s).collect::<Vec<_>>()
    };
    // paper gate, k = 1: the arg-max expert gets exactly weight 1
    let (w, r) = moe_with(1, Gate::Paper).weights(tensor3(&z, [1, 2, 4], &device), None);
    assert_eq!(values(w), vec![0., 1., 0., 0., 1., 0., 0., 0.]);
    assert_eq!(
        r.selected
            .into_data()
            .convert::<i64>()
            .try_into_vec::<i64>()
            .unwrap(),
        vec![1, 0]
    );
    // paper gate, k = 2: softmax over the two selected logits, zero elsewhere
    let (w, _) = moe_with(2, Gate::Paper).weights(tensor3(&z, [1, 2, 4], &device), None);
    let w = values(w);
    let a = softmax(&[2.0, 0.5]);
    let b = softmax(&[3.0, 2.5]);
    let want = [0.0, a[0], 0.0, a[1], b[0], 0.0, b[1], 0.0];
    for (g, e) in w.iter().zip(want) {
        assert!((g - e).abs() < 1e-6, "{w:?}");
    }
    // switch gate: the selected entries of the full softmax, not renormalised
    let (w, _) = moe_with(1, Gate::Switch).weights(tensor3(&z, [1, 2, 4], &device), None);
    let w = values(w);
    let full = softmax(&z[..4]);
    assert!((w[1] - full[1]).abs() < 1e-6 && w[0] == 0.0 && w[2] == 0.0 && w[3] == 0.0);
}

#[test]
fn sparse_dispatch_equals_every_expert_run_densely() {
    // values, and gradients for the input, the router and every expert, under a random functional
    let device = Device::flex().autodiff();
    let (b, n, d) = (2, 40, 8);
    // scale 1: at initialisation most tokens pick the same expert, so some experts get none
    let cases = [
        (1, Gate::Paper, 20.0),
        (2, Gate::Paper, 20.0),
        (1, Gate::Switch, 20.0),
        (1, Gate::Paper, 1.0),
        (2, Gate::Switch, 1.0),
    ];
    for (top_k, gate, scale) in cases {
        let cfg = corrmoe_config::ModelConfig {
            width: d,
            experts: 4,
            top_k,
            gate,
            router_div: 2,
            ..Default::default()
        };
        let mut moe = Moe::new(&cfg, &device);
        assert!(!moe.dense, "the default dispatch is sparse on the CPU");
        // large inputs, so that the router's logits differ between tokens more than its biases
        let big: Vec<f32> = random(4, b * n * d).iter().map(|v| v * scale).collect();
        let x = tensor3(&big, [b, n, d], &device).require_grad();
        let probe = tensor3(&random(5, b * n * d), [b, n, d], &device);
        let (sparse, routing) = moe.forward(x.clone(), None);
        moe.dense = true;
        let (dense, _) = moe.forward(x.clone(), None);
        let used: std::collections::BTreeSet<i64> = routing
            .selected
            .into_data()
            .convert::<i64>()
            .try_into_vec::<i64>()
            .unwrap()
            .into_iter()
            .collect();
        assert!(
            scale == 1.0 || used.len() > 1,
            "top-{top_k}: the tokens use several experts"
        );
        let grads = |y: Tensor<3>| {
            let g = (y * probe.clone()).sum().backward();
            let mut all = values(x.grad(&g).unwrap());
            // no gradient (an expert no token chose) counts as a zero gradient
            let mut add = |l: &burn::nn::Linear| {
                let w = l.weight.val();
                let zero = || vec![0.0; w.shape().num_elements()];
                all.extend(w.grad(&g).map(values).unwrap_or_else(zero));
            };
            add(&moe.router1);
            add(&moe.router2);
            for ex in &moe.experts {
                add(&ex.fc1);
                add(&ex.fc2);
            }
            all
        };
        let case = format!("top-{top_k} {gate:?}");
        let close = |what: &str, got: &[f32], want: &[f32]| {
            assert_close(&format!("{case} {what}"), got, want, 1e-5)
        };
        close("values", &values(sparse.clone()), &values(dense.clone()));
        close("gradients", &grads(sparse), &grads(dense));
    }
}

#[test]
fn pmix_is_identity_without_a_draw_or_in_evaluation_and_mixes_statistics_in_training() {
    let (b, n, c) = (3, 50, 4);
    let x = random(9, b * n * c);
    let plain = Device::flex();
    let draw = PmixDraw {
        lambda: vec![0.2, 0.9, 0.5],
        perm: vec![2, 0, 1],
    };
    assert_eq!(values(mix(tensor3(&x, [b, n, c], &plain), None, 1e-6)), x);
    // a site the sampler leaves off runs the same operations with each sample as its own partner
    let sampled = PmixSampler { p: 0.0, alpha: 0.2 }.sample(b, &mut ChaCha8Rng::seed_from_u64(3));
    for site in &sampled.sites {
        assert_eq!(site.as_ref(), Some(&PmixDraw::identity(b)));
    }
    let off = values(mix(
        tensor3(&x, [b, n, c], &Device::flex().autodiff()),
        sampled.sites[0].as_ref(),
        1e-6,
    ));
    assert_close("an off site in training", &off, &x, 1e-5);
    assert_eq!(
        values(mix(tensor3(&x, [b, n, c], &plain), Some(&draw), 1e-6)),
        x,
        "identity outside training"
    );

    pmix_mixes_statistics_in_training(&Device::flex());
}

/// The cubecl backends' path (the statistics summed in groups of points).
#[cfg(feature = "wgpu")]
#[test]
fn pmix_over_lavapipe_mixes_statistics_in_training() {
    pmix_mixes_statistics_in_training(&Device::wgpu(burn::tensor::DeviceKind::Cpu));
}

/// Each sample's mean and standard deviation after [`mix`] on `device` in training: the draw's
/// mixture of its own and its partner's.
fn pmix_mixes_statistics_in_training(device: &Device) {
    let (b, n, c) = (3, 50, 4);
    let x = random(9, b * n * c);
    let draw = PmixDraw {
        lambda: vec![0.2, 0.9, 0.5],
        perm: vec![2, 0, 1],
    };
    let train = device.clone().autodiff();
    let y = values(mix(tensor3(&x, [b, n, c], &train), Some(&draw), 1e-6));
    let stats = |v: &[f32], s: usize, ch: usize| {
        let col: Vec<f64> = (0..n).map(|i| v[(s * n + i) * c + ch] as f64).collect();
        let mu = col.iter().sum::<f64>() / n as f64;
        let var = col.iter().map(|v| (v - mu).powi(2)).sum::<f64>() / (n - 1) as f64;
        (mu, (var + 1e-6).sqrt())
    };
    for s in 0..b {
        for ch in 0..c {
            let (mu, sd) = stats(&x, s, ch);
            let (mup, sdp) = stats(&x, draw.perm[s], ch);
            let l = draw.lambda[s] as f64;
            let (ymu, ysd) = stats(&y, s, ch);
            assert!((ymu - (l * mu + (1.0 - l) * mup)).abs() < 1e-4);
            assert!(
                (ysd - (l * sd + (1.0 - l) * sdp)).abs() < 1e-3,
                "sample {s} channel {ch}"
            );
        }
    }
}

#[test]
fn batch_norm_over_axis_1_equals_channels_last_batch_norm_of_the_transpose() {
    use burn::module::Param;
    use corrmoe_model::layers::BatchNorm;
    let device = Device::flex().autodiff();
    let (b, c, l) = (3, 5, 7);
    let x = tensor3(&random(4, b * c * l), [b, c, l], &device);
    let [gamma, beta] = affine_params(5, c, &device);
    let with_params = || {
        let mut bn = BatchNorm::new(c, &device);
        (bn.gamma, bn.beta) = (
            Param::from_tensor(gamma.clone()),
            Param::from_tensor(beta.clone()),
        );
        bn
    };
    let (by_axis, last) = (with_params(), with_params());
    let params = |bn: &BatchNorm| [bn.gamma.val(), bn.beta.val()];
    // training: batch statistics with their gradients, and the running estimates they update
    assert_same_gradients(
        x.clone(),
        |x| (by_axis.forward_axis1(x), params(&by_axis)),
        |x| {
            (
                last.forward(x.swap_dims(1, 2)).swap_dims(1, 2),
                params(&last),
            )
        },
        1e-4,
    );
    let running = |bn: &BatchNorm| -> Vec<f32> {
        let v = bn.running_var.value_sync();
        let m = bn.running_mean.value_sync();
        values(Tensor::cat(vec![m, v], 0))
    };
    assert_close(
        "running estimates",
        &running(&by_axis),
        &running(&last),
        1e-5,
    );
    // evaluation: the running estimates
    let x = x.inner();
    let got = values(by_axis.valid().forward_axis1(x.clone()));
    let want = values(last.valid().forward(x.swap_dims(1, 2)).swap_dims(1, 2));
    assert_close("evaluation", &got, &want, 1e-5);
}

#[test]
fn batch_norm_of_the_instance_norm_in_one_map_equals_the_two_norms() {
    use burn::module::Param;
    use corrmoe_model::layers::BatchNorm;
    let device = Device::flex().autodiff();
    let (b, l, c, eps) = (3, 11, 5, 1e-3);
    let instance_norm = |x: Tensor<3>| {
        let (var, mean) = x.clone().var_mean_bias(1);
        (x - mean) / (var + eps).sqrt()
    };
    let with_affine = |seed| {
        let mut bn = BatchNorm::new(c, &device);
        bn.gamma = Param::from_tensor(
            Tensor::<1>::from_data(TensorData::new(random(seed, c), [c]), &device) + 1.0,
        );
        bn.beta = Param::from_tensor(Tensor::<1>::from_data(
            TensorData::new(random(seed + 1, c), [c]),
            &device,
        ));
        bn
    };
    let (fused, pair) = (with_affine(7), with_affine(7));
    // per-channel scales far apart, so that `eps` matters for some (sample, channel)
    let scale = Tensor::<1>::from_floats([1e-2, 0.1, 1.0, 3.0, 30.0], &device).reshape([1, 1, c]);
    let x = tensor3(&random(6, b * l * c), [b, l, c], &device) * scale;
    let x = x.detach().require_grad();
    let weights = tensor3(&random(8, b * l * c), [b, l, c], &device);
    let got = fused.forward_instance_normed(x.clone(), eps);
    let want = pair.forward(instance_norm(x.clone()));
    assert_close(
        "training",
        &values(got.clone()),
        &values(want.clone()),
        1e-4,
    );
    let grads_got = (got * weights.clone()).sum().backward();
    let grads_want = (want * weights).sum().backward();
    let grad = |t: &Tensor<1>, g| values(t.grad(g).unwrap());
    assert_close(
        "d/dx",
        &values(x.grad(&grads_got).unwrap()),
        &values(x.grad(&grads_want).unwrap()),
        1e-3,
    );
    for (name, got, want) in [
        ("d/dgamma", &fused.gamma, &pair.gamma),
        ("d/dbeta", &fused.beta, &pair.beta),
    ] {
        assert_close(
            name,
            &grad(&got.val(), &grads_got),
            &grad(&want.val(), &grads_want),
            1e-4,
        );
    }
    let running = |bn: &BatchNorm| {
        values(Tensor::cat(
            vec![bn.running_mean.value_sync(), bn.running_var.value_sync()],
            0,
        ))
    };
    assert_close("running estimates", &running(&fused), &running(&pair), 1e-5);
    let x = x.inner();
    assert_close(
        "evaluation",
        &values(fused.valid().forward_instance_normed(x.clone(), eps)),
        &values(pair.valid().forward(instance_norm(x))),
        1e-4,
    );
}

/// The values and gradients (`x`, `gamma`, `beta`) of `got` and `want`, two functions of the
/// same input and parameters, under a random linear functional of their outputs.
fn assert_same_gradients(
    x: Tensor<3>,
    got: impl Fn(Tensor<3>) -> (Tensor<3>, [Tensor<1>; 2]),
    want: impl Fn(Tensor<3>) -> (Tensor<3>, [Tensor<1>; 2]),
    tol: f32,
) {
    let x = x.detach().require_grad();
    let weights = tensor3(&random(9, x.shape().num_elements()), x.dims(), &x.device());
    let run = |f: &dyn Fn(Tensor<3>) -> (Tensor<3>, [Tensor<1>; 2])| {
        let (y, params) = f(x.clone());
        let grads = (y.clone() * weights.clone()).sum().backward();
        let mut all = vec![values(y), values(x.grad(&grads).unwrap())];
        all.extend(params.map(|p| values(p.grad(&grads).unwrap())));
        all
    };
    let (got, want) = (run(&got), run(&want));
    for (name, (g, w)) in ["values", "d/dx", "d/dgamma", "d/dbeta"]
        .into_iter()
        .zip(got.iter().zip(&want))
    {
        assert_close(name, g, w, tol);
    }
}

/// Random affine parameters `[c]` (gamma about 1) on `device`, requiring gradients.
fn affine_params(seed: u64, c: usize, device: &Device) -> [Tensor<1>; 2] {
    let t = |seed| Tensor::<1>::from_data(TensorData::new(random(seed, c), [c]), device);
    [
        (t(seed) + 1.0).detach().require_grad(),
        t(seed + 1).require_grad(),
    ]
}

#[test]
fn batch_norm_in_training_has_the_gradients_of_its_definition() {
    use burn::module::Param;
    use corrmoe_model::layers::BatchNorm;
    let device = Device::flex().autodiff();
    let (g, m, c, eps) = (3, 4, 5, 1e-5);
    let [gamma, beta] = affine_params(2, c, &device);
    let mut bn = BatchNorm::new(c, &device);
    (bn.gamma, bn.beta) = (
        Param::from_tensor(gamma.clone()),
        Param::from_tensor(beta.clone()),
    );
    let x = tensor3(&random(3, g * m * c), [g, m, c], &device) * 3.0 + 1.0;
    let rows = (g * m) as f64;
    // the rows in three groups: both levels of each sum
    assert_same_gradients(
        x.clone(),
        |x| (bn.forward_in_groups(x), [bn.gamma.val(), bn.beta.val()]),
        |x| {
            let flat = x.reshape([1, g * m, c]);
            let (var, mean) = flat.clone().var_mean_bias(1);
            let y = (flat - mean) / (var + eps).sqrt() * gamma.clone().reshape([1, 1, c])
                + beta.clone().reshape([1, 1, c]);
            (y.reshape([g, m, c]), [gamma.clone(), beta.clone()])
        },
        1e-4,
    );
    // the running estimates: 0.9 of the initial ones (0 and 1) and 0.1 of the batch's (its
    // unbiased variance)
    let flat = x.inner().reshape([g * m, c]);
    let (var, mean) = flat.var_mean_bias(0);
    let want_mean: Vec<f32> = values(mean).iter().map(|v| v * 0.1).collect();
    let want_var: Vec<f32> = values(var)
        .iter()
        .map(|v| 0.9 + v * (rows / (rows - 1.0)) as f32 * 0.1)
        .collect();
    assert_close(
        "running mean",
        &values(bn.running_mean.value_sync()),
        &want_mean,
        1e-5,
    );
    assert_close(
        "running variance",
        &values(bn.running_var.value_sync()),
        &want_var,
        1e-5,
    );
}

#[test]
fn layer_norm_equals_burns_with_its_gradients() {
    use burn::module::Param;
    use burn::nn::LayerNormConfig;
    use corrmoe_model::layers::LayerNorm;
    let device = Device::flex().autodiff();
    let (b, n, c, eps) = (2, 7, 6, 1e-5);
    let [gamma, beta] = affine_params(4, c, &device);
    let mut ours = LayerNorm::new(c, eps, &device);
    (ours.gamma, ours.beta) = (
        Param::from_tensor(gamma.clone()),
        Param::from_tensor(beta.clone()),
    );
    let mut burns = LayerNormConfig::new(c).with_epsilon(eps).init(&device);
    (burns.gamma, burns.beta) = (Param::from_tensor(gamma), Some(Param::from_tensor(beta)));
    let x = tensor3(&random(5, b * n * c), [b, n, c], &device) * 2.0 - 0.5;
    let params = |gamma: &Param<Tensor<1>>, beta: &Param<Tensor<1>>| [gamma.val(), beta.val()];
    assert_same_gradients(
        x.clone(),
        |x| (ours.forward(x), params(&ours.gamma, &ours.beta)),
        |x| {
            (
                burns.forward(x),
                params(&burns.gamma, burns.beta.as_ref().unwrap()),
            )
        },
        1e-4,
    );
    assert_close(
        "without autodiff",
        &values(ours.valid().forward(x.clone().inner())),
        &values(burns.valid().forward(x.inner())),
        1e-5,
    );
}

#[test]
fn the_pruning_ranks_like_a_stable_descending_sort_on_the_host() {
    let device = Device::flex();
    let (b, n, keep) = (3, 64, 20);
    // coarse values, so that many scores tie; NaN ranks last
    let mut scores: Vec<f32> = random(11, b * n)
        .iter()
        .map(|v| (v * 8.0).round())
        .collect();
    scores[5] = f32::NAN;
    scores[n + 7] = f32::INFINITY;
    let got: Vec<i64> = top_indices(
        Tensor::<2>::from_data(TensorData::new(scores.clone(), [b, n]), &device),
        keep,
    )
    .into_data()
    .convert::<i64>()
    .try_into_vec()
    .unwrap();
    for s in 0..b {
        let row = &scores[s * n..(s + 1) * n];
        let key = |i: usize| {
            if row[i].is_nan() {
                f32::NEG_INFINITY
            } else {
                row[i]
            }
        };
        let mut order: Vec<usize> = (0..n).collect();
        order.sort_by(|&i, &j| key(j).total_cmp(&key(i))); // stable: ties keep index order
        let want: Vec<i64> = order[..keep].iter().map(|&i| i as i64).collect();
        assert_eq!(&got[s * keep..(s + 1) * keep], &want[..], "sample {s}");
    }
}

#[test]
fn auto_dispatch_is_sparse_on_the_cpu_and_the_explicit_choices_hold() {
    use corrmoe_config::Dispatch;
    for device in [Device::flex(), Device::flex().autodiff()] {
        assert!(!dense_dispatch(Dispatch::Auto, &device));
        assert!(!dense_dispatch(Dispatch::Sparse, &device));
        assert!(dense_dispatch(Dispatch::Dense, &device));
    }
}

#[test]
fn gelu_is_the_exact_form_with_its_derivative() {
    // against x Φ(x) and Φ(x) + x φ(x) in f64 (libm's erfc keeps the left tail), on the CPU
    // kernel with and without autodiff, through a transposed (strided) input
    let (rows, cols) = (200, 121);
    let xs: Vec<f32> = (0..rows * cols)
        .map(|i| -12.0 + 24.0 * i as f32 / (rows * cols - 1) as f32)
        .collect();
    let device = Device::flex().autodiff();
    let x = tensor2(&xs, [cols, rows], &device).require_grad();
    let y = gelu(x.clone().transpose());
    let dy = random(9, rows * cols);
    let grads = (y.clone() * tensor2(&dy, [rows, cols], &device))
        .sum()
        .backward();
    let y = values(y.transpose());
    let dx = values(x.grad(&grads).unwrap());
    let plain = values(gelu(tensor2(&xs, [cols, rows], &Device::flex())));
    let (mut worst_y, mut worst_dx) = (0f64, 0f64);
    for (i, &x) in xs.iter().enumerate() {
        let x = f64::from(x);
        let phi = 0.5 * libm::erfc(-x / std::f64::consts::SQRT_2);
        let density = (-0.5 * x * x).exp() / (2.0 * std::f64::consts::PI).sqrt();
        // a few ulps, and f32 rounds x² (relative 6e-8), which e^(-x²/2) makes x² 3e-8 relative
        let tol = 5e-7 * (1.0 + x * x);
        let y_err = (f64::from(y[i]) - x * phi).abs() / (x * phi).abs().max(1e-30);
        let dx_want = f64::from(dy[(i % rows) * cols + i / rows]) * (phi + x * density);
        let dx_err = (f64::from(dx[i]) - dx_want).abs();
        assert!(y_err < tol, "gelu({x}) = {} vs {}", y[i], x * phi);
        assert!(dx_err < 1e-6, "gelu'({x}): {} vs {dx_want}", dx[i]);
        assert_eq!(
            plain[i].to_bits(),
            y[i].to_bits(),
            "gelu({x}) without autodiff"
        );
        worst_y = worst_y.max(y_err);
        worst_dx = worst_dx.max(dx_err);
    }
    println!("gelu: worst relative error {worst_y:e}, derivative's absolute error {worst_dx:e}");
}

/// The cubecl backends' GELU (kernels of its own, forward and backward) against the CPU kernel,
/// through a transposed (strided) input; absolute errors, since `1 + erf` leaves the left tail no
/// relative precision in f32.
#[cfg(feature = "wgpu")]
#[test]
fn gelu_over_lavapipe_matches_the_cpu_kernel() {
    let (rows, cols) = (200, 121);
    let xs: Vec<f32> = (0..rows * cols)
        .map(|i| -12.0 + 24.0 * i as f32 / (rows * cols - 1) as f32)
        .collect();
    let dy = random(9, rows * cols);
    let run = |device: Device| {
        let device = device.autodiff();
        let x = tensor2(&xs, [cols, rows], &device).require_grad();
        let y = gelu(x.clone().transpose());
        let grads = (y.clone() * tensor2(&dy, [rows, cols], &device))
            .sum()
            .backward();
        (values(y.transpose()), values(x.grad(&grads).unwrap()))
    };
    let (want_y, want_dx) = run(Device::flex());
    let (y, dx) = run(Device::wgpu(burn::tensor::DeviceKind::Cpu));
    assert_close("gelu", &y, &want_y, 1e-6);
    assert_close("gelu'", &dx, &want_dx, 1e-6);
}

#[test]
fn rows_in_groups_give_the_same_norms_linear_maps_and_gradients() {
    // The GPU backends' two-level form (`corrmoe_model::rows`) against the CPU's one group:
    // values, the gradients of input and parameters, and the running estimates.
    use burn::module::Param;
    use corrmoe_model::layers::BatchNorm;
    let device = Device::flex().autodiff();
    let (b, l, c, g) = (3, 40, 5, 8);
    let x = tensor3(&random(11, b * l * c), [b, l, c], &device).require_grad();
    let weights = tensor3(&random(12, b * l * c), [b, l, c], &device);
    let tensor1 = |v: Vec<f32>| Tensor::<1>::from_floats(v.as_slice(), &device);
    let norm = || {
        let mut bn = BatchNorm::new(c, &device);
        bn.gamma = Param::from_tensor(tensor1(random(13, c)) + 1.0);
        bn.beta = Param::from_tensor(tensor1(random(14, c)));
        bn
    };
    let running = |bn: &BatchNorm| {
        values(Tensor::cat(
            vec![bn.running_mean.value_sync(), bn.running_var.value_sync()],
            0,
        ))
    };
    // (name, one group, g groups): each output is [b, l, c]
    type Pair = (
        Tensor<3>,
        Tensor<3>,
        Vec<Tensor<1>>,
        Vec<Tensor<1>>,
        Vec<f32>,
        Vec<f32>,
    );
    // two norms with the same parameters, one run as the CPU runs it, one in `g` groups
    let norms = |one_group: &dyn Fn(&BatchNorm) -> Tensor<3>,
                 in_groups: &dyn Fn(&BatchNorm) -> Tensor<3>|
     -> Pair {
        let (one, many) = (norm(), norm());
        let (y1, yg) = (one_group(&one), in_groups(&many));
        let params = |bn: &BatchNorm| vec![bn.gamma.val(), bn.beta.val()];
        let (p1, pg) = (params(&one), params(&many));
        (y1, yg, p1, pg, running(&one), running(&many))
    };
    let batch_norm = || {
        norms(&|bn| bn.forward(x.clone()), &|bn| {
            bn.forward_in_groups(x.clone().reshape([g, b * l / g, c]))
                .reshape([b, l, c])
        })
    };
    let instance_norm = || {
        norms(&|bn| bn.forward_instance_normed(x.clone(), 1e-3), &|bn| {
            bn.instance_normed_in_groups(x.clone().reshape([b, g, l / g, c]), 1e-3)
                .reshape([b, l, c])
        })
    };
    let linear_map = || -> Pair {
        let w = tensor1(random(15, c * c)).require_grad(); // a leaf of rank 1, as the bias
        let bias = tensor1(random(16, c)).require_grad();
        let y1 = linear(x.clone(), w.clone().reshape([c, c]), Some(bias.clone()));
        let yg = in_groups(x.clone(), w.clone().reshape([c, c]), Some(bias.clone()), g);
        (
            y1,
            yg,
            vec![w.clone(), bias.clone()],
            vec![w, bias],
            vec![],
            vec![],
        )
    };
    for (name, run) in [
        ("batch norm", &batch_norm as &dyn Fn() -> Pair),
        ("instance and batch norm", &instance_norm),
        ("linear", &linear_map),
    ] {
        let (y1, yg, p1, pg, r1, rg) = run();
        assert_close(
            &format!("{name}: y"),
            &values(yg.clone()),
            &values(y1.clone()),
            1e-5,
        );
        let grads1 = (y1 * weights.clone()).sum().backward();
        let gradsg = (yg * weights.clone()).sum().backward();
        let dx = |grads| values(x.grad(grads).unwrap());
        assert_close(&format!("{name}: dx"), &dx(&gradsg), &dx(&grads1), 1e-4);
        for (i, (a, b)) in p1.iter().zip(&pg).enumerate() {
            let (da, db) = (
                values(a.grad(&grads1).unwrap()),
                values(b.grad(&gradsg).unwrap()),
            );
            assert_close(&format!("{name}: parameter {i}"), &db, &da, 1e-4);
        }
        assert_close(&format!("{name}: running estimates"), &rg, &r1, 1e-5);
    }
}

#[test]
fn linear_is_the_product_with_its_gradients() {
    // against f64 sums, on the CPU kernels: a transposed (strided) input, a weight that is a
    // slice of a larger matrix, with and without bias; the second shape takes gemm's threads
    for (b, n, cin, cout) in [(2, 50, 37, 23), (1, 3000, 128, 96)] {
        let device = Device::flex().autodiff();
        let xs = random(1, b * cin * n);
        let ws = random(2, (cin + 5) * cout);
        let (bs, dy) = (random(3, cout), random(4, b * n * cout));
        let x = tensor3(&xs, [b, cin, n], &device).require_grad();
        let w_all = tensor2(&ws, [cin + 5, cout], &device).require_grad();
        let bias = Tensor::<1>::from_floats(bs.as_slice(), &device).require_grad();
        let xt = x.clone().swap_dims(1, 2); // [b, n, cin], strided
        let w = w_all.clone().slice([5..cin + 5, 0..cout]);
        let y = linear(xt.clone(), w.clone(), Some(bias.clone()));
        let grads = (y.clone() * tensor3(&dy, [b, n, cout], &device))
            .sum()
            .backward();
        let x_at = |s: usize, i: usize, c: usize| f64::from(xs[(s * cin + c) * n + i]);
        let w_at = |c: usize, o: usize| f64::from(ws[(c + 5) * cout + o]);
        let dy_at = |s: usize, i: usize, o: usize| f64::from(dy[(s * n + i) * cout + o]);
        let (mut y_want, mut dx_want) = (vec![], vec![0f32; b * cin * n]);
        let (mut dw_want, mut db_sum) = (vec![0f32; (cin + 5) * cout], vec![0f64; cout]);
        for s in 0..b {
            for i in 0..n {
                for o in 0..cout {
                    let sum: f64 = (0..cin).map(|c| x_at(s, i, c) * w_at(c, o)).sum();
                    y_want.push((sum + f64::from(bs[o])) as f32);
                    db_sum[o] += dy_at(s, i, o);
                }
                for c in 0..cin {
                    let sum: f64 = (0..cout).map(|o| dy_at(s, i, o) * w_at(c, o)).sum();
                    dx_want[(s * cin + c) * n + i] = sum as f32;
                }
            }
        }
        for c in 0..cin {
            for o in 0..cout {
                let sum: f64 = (0..b)
                    .flat_map(|s| (0..n).map(move |i| (s, i)))
                    .map(|(s, i)| x_at(s, i, c) * dy_at(s, i, o))
                    .sum();
                dw_want[(c + 5) * cout + o] = sum as f32;
            }
        }
        let what = format!("[{b}, {n}, {cin}] -> {cout}");
        assert_close(&format!("y {what}"), &values(y), &y_want, 1e-5);
        assert_close(
            &format!("dx {what}"),
            &values(x.grad(&grads).unwrap()),
            &dx_want,
            1e-5,
        );
        // dW sums b n products: f32's error grows with its square root (2e-5 at 3000)
        let dw = values(w_all.grad(&grads).unwrap());
        assert_close(&format!("dW {what}"), &dw, &dw_want, 2e-4);
        let db_want: Vec<f32> = db_sum.iter().map(|&v| v as f32).collect();
        let db = values(bias.grad(&grads).unwrap());
        assert_close(&format!("db {what}"), &db, &db_want, 2e-4);
        // without bias (and without autodiff): the same products
        let plain = tensor3(&xs, [b, cin, n], &Device::flex()).swap_dims(1, 2);
        let w_plain = tensor2(&ws, [cin + 5, cout], &Device::flex()).slice([5..cin + 5, 0..cout]);
        let unbiased: Vec<f32> = y_want
            .iter()
            .enumerate()
            .map(|(j, v)| v - bs[j % cout])
            .collect();
        assert_close(
            &format!("no bias {what}"),
            &values(linear(plain, w_plain, None)),
            &unbiased,
            1e-5,
        );
    }
}

/// Values and gradients of q, k and v of the attention `core` on `device` (autodiff), at
/// `[b, n, d]` with `heads` heads and inputs scaled by `scale`.
fn attention_and_gradients(
    device: &Device,
    (b, n, d, heads, scale): (usize, usize, usize, usize, f32),
    core: &dyn Fn(Tensor<3>, Tensor<3>, Tensor<3>, usize) -> Tensor<3>,
) -> [Vec<f32>; 4] {
    let device = device.clone().autodiff();
    let input = |seed| {
        let v: Vec<f32> = random(seed, b * n * d).iter().map(|x| x * scale).collect();
        tensor3(&v, [b, n, d], &device).require_grad()
    };
    let (q, k, v) = (input(11), input(12), input(13));
    let dy = tensor3(&random(14, b * n * d), [b, n, d], &device);
    let y = core(q.clone(), k.clone(), v.clone(), heads);
    let grads = (y.clone() * dy).sum().backward();
    let grad = |t: &Tensor<3>| values(t.grad(&grads).unwrap());
    [values(y), grad(&q), grad(&k), grad(&v)]
}

/// `got` within 2e-5 of the largest magnitude of `want`, for y and the three gradients.
fn assert_attention_close(case: &str, got: &[Vec<f32>; 4], want: &[Vec<f32>; 4]) {
    for (what, (got, want)) in ["y", "dq", "dk", "dv"].iter().zip(got.iter().zip(want)) {
        let peak = want.iter().fold(0f32, |m, x| m.max(x.abs()));
        let tol = 2e-5 * peak.max(1e-6);
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() <= tol, "{what} {case}: {g} vs {w}");
        }
    }
}

#[test]
fn flow_attention_kernel_matches_its_operations() {
    // the CPU kernel against the same formulas in burn's operations, the tokens' sums in one
    // group and in several; scales 1 and 3 put cons_src on both sides of the clamp at ±1
    let cpu = Device::flex();
    for (case, groups) in [((2, 37, 12, 3, 1.0), 1), ((1, 300, 64, 4, 3.0), 12)] {
        let kernel = attention_and_gradients(&cpu, case, &|q, k, v, h| attend(q, k, v, h, 1e-6));
        let ops = attention_and_gradients(&cpu, case, &|q, k, v, h| {
            attend_in_groups(q, k, v, h, 1e-6, groups)
        });
        assert_attention_close(&format!("{case:?} in {groups} groups"), &kernel, &ops);
    }
}

/// The cubecl backends' operation (its kernels, the tokens' sums in groups, the last one short)
/// against the CPU kernel, on contiguous inputs and on views of wider rows.
#[cfg(feature = "wgpu")]
#[test]
fn flow_attention_over_lavapipe_matches_the_cpu_kernel() {
    let gpu = Device::wgpu(burn::tensor::DeviceKind::Cpu);
    let core = |q, k, v, h| attend(q, k, v, h, 1e-6);
    let strided = |q, k, v, h| {
        let view = |t: Tensor<3>| {
            let [b, n, d] = t.dims();
            Tensor::cat(vec![t.clone(), t], 2).slice([0..b, 0..n, 0..d])
        };
        attend(view(q), view(k), view(v), h, 1e-6)
    };
    for case in [(2, 37, 12, 3, 1.0), (2, 300, 64, 4, 3.0)] {
        let want = attention_and_gradients(&Device::flex(), case, &core);
        for (inputs, on_gpu) in [
            ("contiguous", &core as &dyn Fn(_, _, _, _) -> _),
            ("strided", &strided),
        ] {
            assert_attention_close(
                &format!("{case:?}, {inputs}"),
                &attention_and_gradients(&gpu, case, on_gpu),
                &want,
            );
        }
    }
}

/// The cubecl backends' linear map against the CPU kernel: values and the gradients of a strided
/// input, the weight and the bias, through the map's own operations (`linear`: `kernels::product`
/// and the gradients' sums in groups, cubek's default routine over lavapipe, where the tensor-core
/// one declines) and through burn's (`in_groups`).
#[cfg(feature = "wgpu")]
#[test]
fn linear_over_lavapipe_matches_the_cpu_kernel() {
    let gpu = Device::wgpu(burn::tensor::DeviceKind::Cpu).autodiff();
    for (b, n, cin, cout, g) in [(2, 50, 37, 23, 4), (2, 300, 64, 128, 8), (1, 7, 5, 3, 1)] {
        let (xs, ws) = (random(21, b * cin * n), random(22, cin * cout));
        let (bs, dy) = (random(23, cout), random(24, b * n * cout));
        let run = |device: &Device, groups: Option<usize>| {
            let x = tensor3(&xs, [b, cin, n], device).require_grad();
            let w = tensor2(&ws, [cin, cout], device).require_grad();
            let bias = Tensor::<1>::from_floats(bs.as_slice(), device).require_grad();
            let xt = x.clone().swap_dims(1, 2); // [b, n, cin], strided
            let y = match groups {
                Some(g) => in_groups(xt, w.clone(), Some(bias.clone()), g),
                None => linear(xt, w.clone(), Some(bias.clone())),
            };
            let grads = (y.clone() * tensor3(&dy, [b, n, cout], device))
                .sum()
                .backward();
            [
                values(y),
                values(x.grad(&grads).unwrap()),
                values(w.grad(&grads).unwrap()),
                values(bias.grad(&grads).unwrap()),
            ]
        };
        let want = run(&Device::flex().autodiff(), None);
        for (path, groups) in [("linear", None), ("in_groups", Some(g))] {
            let got = run(&gpu, groups);
            for (what, (got, want)) in ["y", "dx", "dW", "db"].iter().zip(got.iter().zip(&want)) {
                assert_close(
                    &format!("{path}: {what} [{b}, {n}, {cin}] -> {cout}"),
                    got,
                    want,
                    1e-4,
                );
            }
        }
    }
}

/// The cubecl backends' norms over rows (kernels of their own, the activation after them inside)
/// against the CPU's burn operations: outputs, the gradients of the input, `γ` and `β`, and the
/// running estimates, for a batch norm with the channels last and the batch norm of the instance
/// norm, each followed by every activation, on inputs whose mean is 50 times their spread (a
/// variance taken as `E x² - (E x)²` in f32 fails here).
#[cfg(feature = "wgpu")]
#[test]
fn norms_over_lavapipe_match_the_cpu() {
    use burn::module::Param;
    use corrmoe_model::layers::{Activation, BatchNorm};
    let gpu = Device::wgpu(burn::tensor::DeviceKind::Cpu).autodiff();
    for (b, l, c) in [(2, 300, 16), (3, 7, 5), (1, 97, 33)] {
        let xs: Vec<f32> = random(31, b * l * c).iter().map(|v| 50.0 + v).collect();
        let (dy, gs, bs) = (random(32, b * l * c), random(33, c), random(34, c));
        let run = |device: &Device, instance: bool, then: Activation| {
            let tensor1 = |v: &[f32]| Tensor::<1>::from_floats(v, device);
            let mut bn = BatchNorm::new(c, device);
            bn.gamma = Param::from_tensor(tensor1(&gs) + 1.0);
            bn.beta = Param::from_tensor(tensor1(&bs));
            let x = tensor3(&xs, [b, c, l], device).swap_dims(1, 2); // strided
            let x = x.require_grad();
            let y = match instance {
                true => bn.forward_instance_normed_then(x.clone(), 1e-3, then),
                false => bn.forward_then(x.clone(), then),
            };
            let grads = (y.clone() * tensor3(&dy, [b, l, c], device))
                .sum()
                .backward();
            [
                values(y),
                values(x.grad(&grads).unwrap()),
                values(bn.gamma.val().grad(&grads).unwrap()),
                values(bn.beta.val().grad(&grads).unwrap()),
                values(bn.running_mean.value_sync()),
                values(bn.running_var.value_sync()),
            ]
        };
        let what = ["y", "dx", "dgamma", "dbeta", "running mean", "running var"];
        for instance in [false, true] {
            for then in [
                Activation::Identity,
                Activation::Relu,
                Activation::Gelu,
                Activation::Sigmoid,
            ] {
                let want = run(&Device::flex().autodiff(), instance, then);
                let got = run(&gpu, instance, then);
                // the CPU's one-level sums of values near 50 are the larger error, up to 5e-4 on
                // the parameters' gradients (sums over all rows)
                for (i, (got, want)) in got.iter().zip(&want).enumerate() {
                    let tol = if i == 2 || i == 3 { 1e-3 } else { 2e-4 };
                    let case = format!("instance {instance}, {then:?}, [{b}, {l}, {c}]");
                    assert_close(&format!("{case}: {}", what[i]), got, want, tol);
                }
            }
        }
    }
}

/// The layer norm over lavapipe (its own kernels under fusion: a row's threads sum its channels
/// together) against the flex backend's burn operations: the output and the gradients of the
/// input and the parameters, for widths below, at and above the row's 32 threads and row counts
/// that leave a cube part-filled and split into groups (300 = 15 x 20), on inputs whose mean is
/// 50 times their spread.
#[cfg(feature = "wgpu")]
#[test]
fn layer_norm_over_lavapipe_matches_the_cpu() {
    use burn::module::Param;
    use corrmoe_model::layers::LayerNorm;
    let gpu = Device::wgpu(burn::tensor::DeviceKind::Cpu).autodiff();
    for (b, n, c) in [(2, 150, 128), (3, 7, 5), (1, 97, 33), (1, 300, 70)] {
        let xs: Vec<f32> = random(41, b * n * c).iter().map(|v| 50.0 + v).collect();
        let (dy, gs, bs) = (random(42, b * n * c), random(43, c), random(44, c));
        let run = |device: &Device| {
            let tensor1 = |v: &[f32]| Tensor::<1>::from_floats(v, device);
            let mut ln = LayerNorm::new(c, 1e-5, device);
            ln.gamma = Param::from_tensor(tensor1(&gs) + 1.0);
            ln.beta = Param::from_tensor(tensor1(&bs));
            let x = tensor3(&xs, [b, c, n], device).swap_dims(1, 2); // strided
            let x = x.require_grad();
            let y = ln.forward(x.clone());
            let grads = (y.clone() * tensor3(&dy, [b, n, c], device))
                .sum()
                .backward();
            [
                values(y),
                values(x.grad(&grads).unwrap()),
                values(ln.gamma.val().grad(&grads).unwrap()),
                values(ln.beta.val().grad(&grads).unwrap()),
            ]
        };
        let want = run(&Device::flex().autodiff());
        let got = run(&gpu);
        for (i, (got, want)) in got.iter().zip(&want).enumerate() {
            let what = ["y", "dx", "dgamma", "dbeta"][i];
            assert_close(&format!("[{b}, {n}, {c}]: {what}"), got, want, 2e-4);
        }
    }
}
