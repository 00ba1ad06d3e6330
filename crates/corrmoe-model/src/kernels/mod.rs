//! The kernels several layers share: exact GELU ([`gelu`]), the linear map ([`affine`]) and its
//! matrix product on the GPU backends ([`product`]).
//!
//! Each is a burn backend extension. GELU and the linear map have flex kernels of their own,
//! forward and backward, where burn-flex's operation was the slow part of the CPU step. On the
//! cubecl backends GELU is one fusion operation forward and one backward with a kernel of its own;
//! the linear map is one fusion operation forward and one per gradient, which launch the product
//! and burn-cubecl's kernels themselves; the product launches a cubek routine burn-cubecl does not
//! choose. What the cubecl kernels share is in `cube`. Kernels that serve one layer live beside it
//! instead (flow attention's in [`crate::flow_attention::cpu`] and its `cube`, the norms' in
//! `layers::norm_ops`).

pub mod affine;
#[cfg(feature = "cube")]
pub(crate) mod cube;
pub mod gelu;
pub mod product;
