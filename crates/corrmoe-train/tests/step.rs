//! The training step's parts: one bucket layout whatever a rank's step used, and Adam.

use burn::module::{Module, Param};
use burn::nn::{Linear, LinearConfig};
use burn::optim::{AdamConfig, GradientsParams};
use burn::prelude::*;
use corrmoe_config::{Experiment, TINY_MODEL};
use corrmoe_data::{Loader, LoaderConfig, LoaderState, Source, SyntheticParams, synthetic};
use corrmoe_model::network::is_running_stat;
use corrmoe_model::{CorrMoe, PmixNoise};
use corrmoe_train::adam::Adam;
use corrmoe_train::device::to_host;
use corrmoe_train::grads::Buckets;
use corrmoe_train::inspect::param_values;
use corrmoe_train::step::batch_tensors;

fn tiny(experts: usize) -> Experiment {
    corrmoe_config::Loader::default()
        .set(&TINY_MODEL)
        .set(&[
            "data.n=64".to_string(),
            format!("model.experts={experts}"),
            "model.top_k=1".into(),
            "model.dispatch=\"sparse\"".into(),
        ])
        .load_str("<string>", "")
        .unwrap()
}

fn numel<M: Module>(model: &M) -> usize {
    param_values(model).iter().map(|(_, _, v)| v.len()).sum()
}

#[test]
fn experts_without_tokens_are_reduced_as_zeros_in_the_same_layout() {
    let exp = tiny(16);
    let (cpu, dev) = (Device::flex(), Device::flex().autodiff());
    cpu.seed(3);
    let model = CorrMoe::new(&exp.model, &dev);
    let buckets = Buckets::new(&model, 5000);
    let sizes = buckets.sizes();
    assert!(sizes.len() > 1, "{sizes:?}");
    // Every trainable parameter; the batch-norm running statistics travel apart.
    assert_eq!(sizes.iter().sum::<usize>(), model.parameter_count());
    assert!(numel(&model) > model.parameter_count());

    // One pair, 16 experts, top-1: some experts get no token, so have no gradient.
    let params = SyntheticParams {
        pairs: 1,
        n: 64,
        outlier_ratio: [0.5, 0.5],
        focal_ratio: corrmoe_data::synthetic::FOCAL_RATIO,
        noise_px: 1.0,
        seed: 1,
    };
    let source = Source::memory(synthetic::generate(&params).unwrap(), 8).unwrap();
    let config = LoaderConfig {
        batch_size: 1,
        max_points: 64,
        prefetch: 1,
        ..LoaderConfig::default()
    };
    let mut loader = Loader::new(source, config, LoaderState::default()).unwrap();
    let batch = loader.next().unwrap().unwrap();
    let (xs, ys, _) = batch_tensors(&batch, &dev);
    let out = model.forward(xs, Some(ys), &PmixNoise::off());
    let loss = out
        .logits
        .iter()
        .map(|l| l.clone().mean())
        .reduce(|a, b| a + b)
        .unwrap();
    let mut grads = GradientsParams::from_grads(loss.backward(), &model);
    let with_grad = grads.len();
    let trainable = param_values(&model)
        .iter()
        .filter(|(path, _, _)| !is_running_stat(path.rsplit('.').next().unwrap_or("")))
        .count();
    assert!(
        with_grad < trainable,
        "all {trainable} parameters have a gradient"
    );

    let flat = buckets.flatten(&mut grads, &cpu);
    let got: Vec<usize> = flat.iter().map(|b| b.dims()[0]).collect();
    assert_eq!(got, sizes);
    let values: Vec<f32> = flat.into_iter().flat_map(|b| to_host(b).unwrap()).collect();
    assert!(values.iter().any(|&v| v != 0.0));
    // Nothing at all: zeros of the same layout.
    let zeros = buckets.flatten(&mut GradientsParams::new(), &cpu);
    assert_eq!(zeros.iter().map(|b| b.dims()[0]).collect::<Vec<_>>(), sizes);
    assert!(
        zeros
            .into_iter()
            .all(|b| to_host(b).unwrap().iter().all(|&v| v == 0.0))
    );
}

/// A layer with its parameters initialised now (burn would do it lazily, at first use).
fn linear(dev: &Device) -> Linear {
    let layer = LinearConfig::new(5, 3).init(dev);
    weights(&layer);
    layer
}

fn gradient(model: &Linear, dev: &Device, step: usize) -> GradientsParams {
    let x = Tensor::<2>::from_floats(
        [
            [1.0, -2.0, 0.5, 3.0, step as f32],
            [0.1, 0.2, -0.3, 0.4, 1.0],
        ],
        dev,
    );
    let loss = model.forward(x).powi_scalar(2).sum();
    GradientsParams::from_grads(loss.backward(), model)
}

fn weights(model: &Linear) -> Vec<f32> {
    let w = |p: &Param<Tensor<2>>| to_host(p.val()).unwrap();
    let mut v = w(&model.weight);
    v.extend(to_host(model.bias.as_ref().unwrap().val()).unwrap());
    v
}

#[test]
fn adam_on_buckets_takes_burn_s_adam_steps_and_resumes_exactly() {
    let (cpu, dev) = (Device::flex(), Device::flex().autodiff());
    let eps = 1e-8;
    let mut theirs = linear(&dev);
    let mut burn_adam = AdamConfig::new().with_epsilon(eps as f32).init();
    let mut ours = theirs.clone();
    let buckets = Buckets::new(&ours, 7); // weight (15) and bias (3) in buckets of their own
    let mut adam = Adam::new(eps);
    for step in 0..4 {
        let grads = gradient(&theirs, &dev, step);
        theirs = burn_adam.step(1e-2, theirs, grads);
        let flat = buckets.flatten(&mut gradient(&ours, &dev, step), &cpu);
        ours = buckets.apply(ours, adam.step(1e-2, &flat));
    }
    for (a, b) in weights(&theirs).iter().zip(weights(&ours)) {
        assert!((a - b).abs() < 1e-6, "{a} vs {b}");
    }

    // The saved state continues exactly, also in buckets of another size.
    let saved = adam.to_bytes().unwrap();
    let other = Buckets::new(&ours, 1 << 20);
    let mut resumed = Adam::new(eps);
    resumed.load(&saved, &other.sizes(), &cpu).unwrap();
    let a = buckets.apply(
        ours.clone(),
        adam.step(1e-2, &buckets.flatten(&mut gradient(&ours, &dev, 9), &cpu)),
    );
    let b = other.apply(
        ours.clone(),
        resumed.step(1e-2, &other.flatten(&mut gradient(&ours, &dev, 9), &cpu)),
    );
    assert_eq!(weights(&a), weights(&b));
    let err = Adam::new(eps)
        .load(&saved[..saved.len() - 4], &other.sizes(), &cpu)
        .unwrap_err();
    assert!(err.to_string().contains("values"), "{err}");
}

/// `start` after three of our Adam steps (lr 1e-2, eps 1e-8) in buckets of `bucket_elems`, its
/// gradients taken on `plain`'s autodiff device.
fn adam_steps<M: Module + Clone>(
    start: &M,
    plain: Device,
    bucket_elems: usize,
    gradient: impl Fn(&M, &Device, usize) -> GradientsParams,
) -> M {
    let dev = plain.clone().autodiff();
    let mut model = start.clone().fork(&dev);
    let buckets = Buckets::new(&model, bucket_elems);
    let mut adam = Adam::new(1e-8);
    for step in 0..3 {
        let flat = buckets.flatten(&mut gradient(&model, &dev, step), &plain);
        model = buckets.apply(model, adam.step(1e-2, &flat));
    }
    model
}

/// Five linear layers in a row: ten parameters.
#[derive(Module, Debug)]
struct Layers {
    layers: Vec<Linear>,
}

/// The update of ten parameters, sharing a bucket and each in a bucket of its own, takes burn's
/// Adam steps, on the CPU and over lavapipe.
#[test]
fn adam_on_many_parameters_takes_burn_s_adam_steps() {
    let start = Layers {
        layers: (0..5)
            .map(|_| LinearConfig::new(4, 4).init(&Device::flex().autodiff()))
            .collect(),
    };
    let gradient = |model: &Layers, dev: &Device, step: usize| {
        let x = Tensor::<2>::from_floats([[1.0, -2.0, 0.5, step as f32]], dev);
        let y = model.layers.iter().fold(x, |x, layer| layer.forward(x));
        GradientsParams::from_grads(y.powi_scalar(2).sum().backward(), model)
    };
    let dev = Device::flex().autodiff();
    let mut theirs = start.clone();
    let mut burn_adam = AdamConfig::new().with_epsilon(1e-8).init();
    for step in 0..3 {
        let grads = gradient(&theirs, &dev, step);
        theirs = burn_adam.step(1e-2, theirs, grads);
    }
    let want = param_values(&theirs);
    let ours =
        |plain, bucket_elems| param_values(&adam_steps(&start, plain, bucket_elems, gradient));
    #[cfg_attr(not(feature = "wgpu"), allow(unused_mut))]
    let mut devices = vec![Device::flex()];
    #[cfg(feature = "wgpu")]
    devices.push(Device::wgpu(burn::tensor::DeviceKind::Cpu));
    for device in devices {
        for bucket_elems in [7, 1 << 20] {
            let got = ours(device.clone(), bucket_elems);
            assert_eq!(got.len(), 10);
            for ((name, _, a), (_, _, b)) in got.iter().zip(&want) {
                for (a, b) in a.iter().zip(b) {
                    assert!(
                        (a - b).abs() < 1e-5,
                        "{name} on {device:?}, buckets of {bucket_elems}: {a} vs {b}"
                    );
                }
            }
        }
    }
}

/// The update on the cubecl backends (each parameter's part of its bucket subtracted in one fusion
/// operation) against the CPU's, over lavapipe: parameters in buckets of their own and sharing one.
#[cfg(feature = "wgpu")]
#[test]
fn adam_on_buckets_over_lavapipe_takes_the_cpu_steps() {
    let start = linear(&Device::flex().autodiff());
    let steps = |plain, bucket_elems| weights(&adam_steps(&start, plain, bucket_elems, gradient));
    let gpu = Device::wgpu(burn::tensor::DeviceKind::Cpu);
    for bucket_elems in [7, 1 << 20] {
        let (want, got) = (
            steps(Device::flex(), bucket_elems),
            steps(gpu.clone(), bucket_elems),
        );
        assert_eq!(got.len(), want.len());
        for (a, b) in got.iter().zip(&want) {
            assert!(
                (a - b).abs() < 1e-5,
                "buckets of {bucket_elems}: {a} vs {b}"
            );
        }
    }
}
