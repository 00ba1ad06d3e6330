//! The kernels several layers share: exact GELU ([`gelu`]), the linear map ([`affine`]) and its
//! matrix product on the GPU backends ([`product`]).
//!
//! Each is a burn backend extension. GELU and the linear map have flex kernels of their own,
//! forward and backward, where burn-flex's operation was the slow part of the CPU step, and keep
//! burn's operations on the cubecl backends, which their fusion handles; the product launches a
//! cubek routine burn-cubecl does not choose. Kernels that serve one layer live beside it instead
//! (flow attention's in [`crate::flow_attention::cpu`]).

pub mod affine;
pub mod gelu;
pub mod product;
