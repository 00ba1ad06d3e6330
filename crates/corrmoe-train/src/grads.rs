//! Gradient plumbing between backward and the optimizer: every parameter's gradient flattened into
//! buckets of one fixed layout for the all-reduce, and the update applied back to the model.
//!
//! The layout depends on the model alone, never on which parameters a step used: under sparse
//! expert dispatch an expert that received no token on a rank has no gradient there, yet every
//! rank must reduce the same bytes in the same order (as PyTorch's DDP does, a missing gradient
//! counts as zero). Batch-norm running statistics are state, not parameters: they get no
//! gradient, and [`Buckets::running_stats`] / [`Buckets::set_running_stats`] let the step average
//! them over the ranks, so that the replicas stay identical (DDP broadcasts them instead).

use std::collections::HashMap;

use burn::backend::{
    Backend, Dispatch, Flex, TensorMetadata, backend_extension, tensor::FloatTensor,
};
use burn::module::{Module, ModuleMapper, ModuleVisitor, Param, ParamId};
use burn::optim::GradientsParams;
use burn::prelude::*;
use burn::tensor::Slice;
use corrmoe_model::network::{PathVisitor, is_running_stat, visit_with_path};

/// One parameter's place in a bucket.
#[derive(Clone, Debug)]
struct Slot {
    id: ParamId,
    dims: Vec<usize>,
    offset: usize,
    len: usize,
}

/// The bucket layout of a model: every float parameter in module order, packed into 1-D buckets
/// of at most `bucket_elems` elements (a larger parameter gets a bucket of its own).
#[derive(Clone, Debug)]
pub struct Buckets {
    buckets: Vec<Vec<Slot>>,
    /// The batch-norm running statistics, in module order.
    stats: Vec<Slot>,
}

impl Buckets {
    pub fn new<M: Module>(model: &M, bucket_elems: usize) -> Self {
        /// Every float tensor's id and shape, and whether it is a running statistic.
        struct Collect(Vec<(ParamId, Vec<usize>, bool)>);
        impl PathVisitor for Collect {
            fn visit_float<const D: usize>(&mut self, path: &[String], param: &Param<Tensor<D>>) {
                let stat = is_running_stat(path.last().map_or("", String::as_str));
                self.0.push((param.id, param.shape().to_vec(), stat));
            }
        }
        let mut params = Collect(Vec::new());
        visit_with_path(model, &mut params);
        let mut buckets: Vec<Vec<Slot>> = vec![Vec::new()];
        let mut stats = Vec::new();
        let mut fill = 0usize;
        for (id, dims, stat) in params.0 {
            let len = dims.iter().product();
            if stat {
                let offset = stats.last().map_or(0, |s: &Slot| s.offset + s.len);
                stats.push(Slot {
                    id,
                    dims,
                    offset,
                    len,
                });
                continue;
            }
            if fill > 0 && fill + len > bucket_elems {
                buckets.push(Vec::new());
                fill = 0;
            }
            buckets.last_mut().unwrap().push(Slot {
                id,
                dims,
                offset: fill,
                len,
            });
            fill += len;
        }
        buckets.retain(|b| !b.is_empty());
        Self { buckets, stats }
    }

    /// Element count of each bucket.
    pub fn sizes(&self) -> Vec<usize> {
        self.buckets
            .iter()
            .map(|b| b.last().map_or(0, |s| s.offset + s.len))
            .collect()
    }

    /// The gradients as buckets on `device`; a parameter without a gradient contributes zeros.
    pub fn flatten(&self, grads: &mut GradientsParams, device: &Device) -> Vec<Tensor<1>> {
        self.buckets
            .iter()
            .map(|bucket| {
                let parts = bucket
                    .iter()
                    .map(|s| {
                        take(grads, s.id, s.dims.len())
                            .unwrap_or_else(|| Tensor::zeros([s.len], device))
                    })
                    .collect();
                Tensor::cat(parts, 0)
            })
            .collect()
    }

    /// `model` with every parameter moved by `-delta` (one bucket of deltas per bucket).
    pub fn apply<M: Module>(&self, model: M, deltas: Vec<Tensor<1>>) -> M {
        let mut by_id = HashMap::new();
        for (bucket, delta) in self.buckets.iter().zip(deltas) {
            for s in bucket {
                by_id.insert(s.id, (delta.clone(), s.offset));
            }
        }
        map_by_id(model, by_id, Replace::Subtract)
    }

    /// The running statistics as one flat tensor on `device` (`None` if the model has none).
    pub fn running_stats<M: Module>(&self, model: &M, device: &Device) -> Option<Tensor<1>> {
        struct Read<'a>(&'a HashMap<ParamId, usize>, Vec<Option<Tensor<1>>>);
        impl ModuleVisitor for Read<'_> {
            fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
                if let Some(&i) = self.0.get(&param.id) {
                    self.1[i] = Some(param.val().inner().flatten(0, D - 1));
                }
            }
        }
        if self.stats.is_empty() {
            return None;
        }
        let index: HashMap<ParamId, usize> = self
            .stats
            .iter()
            .enumerate()
            .map(|(i, s)| (s.id, i))
            .collect();
        let mut read = Read(&index, vec![None; self.stats.len()]);
        model.visit(&mut read);
        let parts = read
            .1
            .into_iter()
            .map(|t| t.expect("every statistic visited"));
        Some(Tensor::cat(parts.map(|t| t.to_device(device)).collect(), 0))
    }

    /// `model` with its running statistics replaced by `flat` (as [`Self::running_stats`] lays
    /// them out).
    pub fn set_running_stats<M: Module>(&self, model: M, flat: Tensor<1>) -> M {
        let by_id = self
            .stats
            .iter()
            .map(|s| (s.id, (flat.clone(), s.offset)))
            .collect();
        map_by_id(model, by_id, Replace::Assign)
    }
}

/// What [`map_by_id`] does with a tensor and the flat values given for it.
#[derive(Clone, Copy)]
enum Replace {
    /// `value - given`.
    Subtract,
    /// `given`.
    Assign,
}

/// `model` with each tensor named in `by_id` replaced as `how` says by the values of a flat
/// tensor from an offset on (on the tensor's inner device), keeping its id and whether it requires
/// a gradient.
fn map_by_id<M: Module>(model: M, by_id: HashMap<ParamId, (Tensor<1>, usize)>, how: Replace) -> M {
    struct Mapper(HashMap<ParamId, (Tensor<1>, usize)>, Replace);
    impl ModuleMapper for Mapper {
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            let (id, tensor, mapper) = param.consume();
            let Some((flat, offset)) = self.0.remove(&id) else {
                return Param::from_mapped_value(id, tensor, mapper);
            };
            let require_grad = tensor.is_require_grad();
            let value = tensor.inner();
            let mut updated = Tensor::from_inner(match self.1 {
                Replace::Subtract => subtract_part(value, flat, offset),
                Replace::Assign => {
                    let shape = value.shape();
                    flat.slice([offset..offset + shape.num_elements()])
                        .reshape(shape)
                }
            });
            if require_grad {
                updated = updated.require_grad();
            }
            Param::from_mapped_value(id, updated, mapper)
        }
    }
    let mut mapper = Mapper(by_id, how);
    let model = model.map(&mut mapper);
    assert!(
        mapper.0.is_empty(),
        "the bucket layout names {} tensors the model does not have (built for another model?)",
        mapper.0.len()
    );
    model
}

/// `value` minus its part of `flat`, the values from `offset` on in `value`'s shape:
/// [`UpdateOps::subtract_part`].
fn subtract_part<const D: usize>(value: Tensor<D>, flat: Tensor<1>, offset: usize) -> Tensor<D> {
    Tensor::from_dispatch(<Dispatch as UpdateOps>::subtract_part(
        value.into_dispatch(),
        flat.into_dispatch(),
        offset,
    ))
}

/// The update of one parameter, as one operation under fusion: a slice, a reshape and a
/// subtraction recorded for each of the network's 518 parameters were about a tenth of a GPU
/// step's operations, which burn-fusion's server takes in one by one (docs/performance.md).
#[backend_extension(Flex, Cube: cfg(feature = "cube"), Fusion: cfg(feature = "cube"))]
pub trait UpdateOps: Backend {
    #[fusion(dtype = value, shape = value)]
    fn subtract_part(
        value: FloatTensor<Self>,
        flat: FloatTensor<Self>,
        offset: usize,
    ) -> FloatTensor<Self> {
        let shape = value.shape();
        let part = Self::float_slice(flat, &[Slice::from(offset..offset + shape.num_elements())]);
        Self::float_sub(value, Self::float_reshape(part, shape))
    }
}

impl UpdateOps for Flex {}

#[cfg(feature = "cube")]
impl UpdateOps for burn_cubecl::CubeBackend {}

fn take(grads: &mut GradientsParams, id: ParamId, rank: usize) -> Option<Tensor<1>> {
    fn flat<const D: usize>(grads: &mut GradientsParams, id: ParamId) -> Option<Tensor<1>> {
        grads.remove::<D>(id).map(|g| g.flatten(0, D - 1))
    }
    match rank {
        1 => flat::<1>(grads, id),
        2 => flat::<2>(grads, id),
        3 => flat::<3>(grads, id),
        4 => flat::<4>(grads, id),
        r => panic!("parameters of rank {r} are not used in this model"),
    }
}

/// Sum of squares of the buckets, on the device (`[1]`), for one readback with the loss.
pub fn squared_norm(buckets: &[Tensor<1>]) -> Option<Tensor<1>> {
    buckets
        .iter()
        .map(|b| b.clone().powi_scalar(2).sum())
        .reduce(|a, b| a + b)
}
