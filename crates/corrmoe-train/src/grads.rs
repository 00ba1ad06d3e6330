//! Gradient plumbing between backward and the optimizer: bucketing for the all-reduce and the
//! finiteness check, kept out of the training loop.

use burn::module::{Module, ModuleVisitor, Param, ParamId};
use burn::optim::GradientsParams;
use burn::prelude::*;

/// Every float parameter's id and element count, in module order (identical on every rank).
fn parameters<M: Module>(model: &M) -> Vec<(ParamId, Vec<usize>)> {
    struct Collect(Vec<(ParamId, Vec<usize>)>);
    impl ModuleVisitor for Collect {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            self.0.push((param.id, param.shape().to_vec()));
        }
    }
    let mut c = Collect(Vec::new());
    model.visit(&mut c);
    c.0
}

fn take<const D: usize>(grads: &mut GradientsParams, id: ParamId) -> Option<Tensor<1>> {
    grads.remove::<D>(id).map(|g| g.flatten(0, D - 1))
}

fn put<const D: usize>(grads: &mut GradientsParams, id: ParamId, flat: Tensor<1>, dims: &[usize]) {
    let shape: [usize; D] = dims.try_into().expect("rank matches");
    grads.register(id, flat.reshape(shape));
}

/// The gradients of a model flattened into 1-D buckets of at most `bucket_elems` elements (a
/// parameter larger than that gets a bucket of its own), and the way back.
pub struct Buckets {
    layout: Vec<Vec<(ParamId, Vec<usize>)>>,
}

impl Buckets {
    pub fn flatten<M: Module>(
        model: &M,
        grads: &mut GradientsParams,
        bucket_elems: usize,
    ) -> (Self, Vec<Tensor<1>>) {
        let mut layout: Vec<Vec<(ParamId, Vec<usize>)>> = vec![Vec::new()];
        let mut tensors: Vec<Vec<Tensor<1>>> = vec![Vec::new()];
        let mut fill = 0usize;
        for (id, dims) in parameters(model) {
            let flat = match dims.len() {
                1 => take::<1>(grads, id),
                2 => take::<2>(grads, id),
                3 => take::<3>(grads, id),
                4 => take::<4>(grads, id),
                r => panic!("parameters of rank {r} are not used in this model"),
            };
            let Some(flat) = flat else { continue };
            let n = flat.shape().num_elements();
            if fill > 0 && fill + n > bucket_elems {
                layout.push(Vec::new());
                tensors.push(Vec::new());
                fill = 0;
            }
            fill += n;
            layout.last_mut().unwrap().push((id, dims));
            tensors.last_mut().unwrap().push(flat);
        }
        let buckets = tensors
            .into_iter()
            .filter(|t| !t.is_empty())
            .map(|t| Tensor::cat(t, 0))
            .collect();
        layout.retain(|l| !l.is_empty());
        (Self { layout }, buckets)
    }

    pub fn restore(&self, buckets: Vec<Tensor<1>>, grads: &mut GradientsParams) {
        for (entries, bucket) in self.layout.iter().zip(buckets) {
            let mut offset = 0;
            for (id, dims) in entries {
                let n: usize = dims.iter().product();
                let flat = bucket.clone().slice([offset..offset + n]);
                offset += n;
                match dims.len() {
                    1 => put::<1>(grads, *id, flat, dims),
                    2 => put::<2>(grads, *id, flat, dims),
                    3 => put::<3>(grads, *id, flat, dims),
                    _ => put::<4>(grads, *id, flat, dims),
                }
            }
        }
    }
}

/// Sum of squares of the buckets, on the device (`[1]`), for one readback with the loss.
pub fn squared_norm(buckets: &[Tensor<1>]) -> Option<Tensor<1>> {
    buckets
        .iter()
        .map(|b| b.clone().powi_scalar(2).sum())
        .reduce(|a, b| a + b)
}
