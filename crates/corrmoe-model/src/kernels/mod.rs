//! The CPU kernels several layers share: exact GELU ([`gelu`]) and the linear map ([`affine`]).
//!
//! Each is a burn backend extension with a flex kernel of its own, forward and backward, where
//! burn-flex's operation was the slow part of the CPU step; the cubecl backends keep burn's
//! operations, which their fusion handles. Kernels that serve one layer live beside it instead
//! (flow attention's in [`crate::flow_attention::cpu`]).

pub mod affine;
pub mod gelu;
