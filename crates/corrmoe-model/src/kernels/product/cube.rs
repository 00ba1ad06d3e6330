//! The product on cubecl's tensors: cubek's simple cyclic mma routine with multi rows, or its
//! default routine where that one declines.

use burn_cubecl::CubeBackend;
use burn_cubecl::kernel::matmul::init_matmul_output;
use burn_cubecl::tensor::CubeTensor;
use burn_std::{MatmulTransformAnalysis, MatmulTransformPolicy};
use cubek::matmul::definition::{MatmulElems, MatmulGlobalElems, MatmulSetupError};
use cubek::matmul::multi_level::Strategy as Routine;
use cubek::matmul::multi_level::components::tile::TileMatmulKind::Mma;
use cubek::matmul::multi_level::routines::batch::simple::SimpleArgs;
use cubek::matmul::routine::BlueprintStrategy::Inferred;
use cubek::matmul::strategy::Strategy;
use cubek::std::InputBinding;

use super::ProductOps;

impl ProductOps for CubeBackend {
    fn product(lhs: CubeTensor, rhs: CubeTensor) -> CubeTensor {
        let out = init_matmul_output(&lhs, &rhs, lhs.dtype);
        // `[.., b, m, k] @ [.., 1, k, n]` as one `[b m, k] @ [k, n]` product where the rows
        // allow it (a view), as burn-cubecl's own matmul does.
        let (mut lhs, mut launched) = (lhs, out.clone());
        let analysis = MatmulTransformAnalysis::from_metadata(&lhs.meta, &rhs.meta, &out.meta);
        let fold = MatmulTransformPolicy::default().action(&analysis);
        fold.apply(&mut lhs.meta);
        fold.apply(&mut launched.meta);
        let mma = Routine::SimpleCyclicMma(Inferred(SimpleArgs {
            multi_rows: true,
            tile_matmul: Mma,
        }))
        .into();
        if launch(&mma, &lhs, &rhs, &launched).is_err() {
            launch(&Strategy::Auto, &lhs, &rhs, &launched)
                .unwrap_or_else(|e| panic!("product: cubek's default routine declined: {e}"));
        }
        out
    }
}

/// `out = lhs rhs` with `routine`, or why it declines (before launching anything).
pub fn launch(
    routine: &Strategy,
    lhs: &CubeTensor,
    rhs: &CubeTensor,
    out: &CubeTensor,
) -> Result<(), MatmulSetupError> {
    let storage = burn::backend::cubecl::dtype_to_storage_type;
    let mut dtypes = MatmulElems::from_globals(&MatmulGlobalElems {
        lhs: storage(lhs.dtype),
        rhs: storage(rhs.dtype),
        out: storage(out.dtype),
    });
    cubek::matmul::launch::launch_ref(
        routine,
        &out.client,
        InputBinding::new(lhs.clone().binding(), storage(lhs.dtype)),
        InputBinding::new(rhs.clone().binding(), storage(rhs.dtype)),
        out.clone().binding(),
        &mut dtypes,
    )
}
