//! Construction initialises every parameter from the seed (burn would otherwise do it lazily, at
//! first use). Alone in its binary: the device RNG is global to the process.

mod common;

use burn::module::{Module, ModuleVisitor, Param};
use burn::prelude::*;
use common::*;
use corrmoe_model::CorrMoe;

struct Values(Vec<f32>);

impl ModuleVisitor for Values {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.0.extend(values(param.val()));
    }
}

fn parameters(model: &CorrMoe) -> Vec<f32> {
    let mut v = Values(Vec::new());
    model.visit(&mut v);
    v.0
}

#[test]
fn a_seed_decides_the_parameters_whatever_is_drawn_after_construction() {
    let device = Device::flex();
    device.seed(5);
    let first = parameters(&CorrMoe::new(&tiny_config(), &device));
    device.seed(5);
    let model = CorrMoe::new(&tiny_config(), &device);
    device.seed(99); // a lazily initialised parameter would draw from this seed
    let _ = Tensor::<1>::random([1000], burn::tensor::Distribution::Default, &device);
    assert_eq!(parameters(&model), first);
}
