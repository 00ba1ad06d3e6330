//! `bench --products`: cubek's matrix-product routines, each timed on the network's largest
//! products at the bench's B and N on its GPU.
//!
//! burn-cubecl runs every product with cubek's default routine unless built with `autotune`,
//! which compiles and times a dozen candidates for every distinct product (docs/performance.md,
//! Autotuning). This times the candidates once, on the shapes that take most of a training
//! step's product time, so that a choice can be made without tuning at start-up.

use burn::backend::Cube;
use burn::prelude::*;
use burn::tensor::Distribution;
use burn_cubecl::CubeBackend;
use burn_cubecl::cubecl::client::Client;
use burn_cubecl::tensor::CubeTensor;
use corrmoe_config::ModelConfig;
use corrmoe_model::{kernels::product, rows};
use cubek::matmul::multi_level::Strategy as Routine;
use cubek::matmul::multi_level::components::tile::TileMatmulKind::{Cmma, Mma};
use cubek::matmul::multi_level::routines::batch::{
    double_buffering::DoubleBufferingArgs, ordered_double_buffering::OrderedSelectionArgs,
    simple::SimpleArgs,
};
use cubek::matmul::routine::BlueprintStrategy::Inferred;
use cubek::matmul::strategy::Strategy;

/// The network's largest products at `b` samples of `n` correspondences: what they are, the
/// left operand `[batch, m, k]`, the right `[batch or 1, k, n]`, as burn-cubecl launches them.
fn products(
    b: usize,
    n: usize,
    model: &ModelConfig,
    device: &Device,
) -> Vec<(&'static str, [usize; 3], [usize; 3])> {
    let (tokens, d, c) = (b * n, model.width, model.channels);
    let hidden = model.expert_mult * d;
    let edges = tokens * model.k[0];
    // every linear layer's rows in groups (`corrmoe_model::rows`): its weight gradient is a
    // batched product, the forward one product over all rows (burn-cubecl folds a broadcast
    // right operand)
    let (gt, ge) = (rows::groups(tokens, device), rows::groups(edges, device));
    vec![
        ("Bi-Fusion projection", [1, tokens, d], [1, d, d]),
        (
            "Bi-Fusion projection's weight gradient",
            [gt, d, tokens / gt],
            [gt, tokens / gt, d],
        ),
        ("expert, first layer", [1, tokens, d], [1, d, hidden]),
        ("expert, second layer", [1, tokens, hidden], [1, hidden, d]),
        ("edge layer", [1, edges, c], [1, c, c]),
        (
            "edge layer's weight gradient",
            [ge, c, edges / ge],
            [ge, edges / ge, c],
        ),
    ]
}

/// burn-cubecl's autotune candidates on tensor cores (its `tune/base.rs`), and cubek's default.
fn routines() -> Vec<(&'static str, Strategy)> {
    let simple = |multi_rows, tile_matmul| {
        Inferred(SimpleArgs {
            multi_rows,
            tile_matmul,
        })
    };
    let ordered = |row_count, tile_matmul| {
        Inferred(OrderedSelectionArgs {
            partition_k: Some(2),
            row_count: Some(row_count),
            rows_per_plane: Some(2),
            tile_matmul,
        })
    };
    let double = |specialized, tile_matmul| {
        Inferred(DoubleBufferingArgs {
            specialized,
            tile_matmul,
        })
    };
    vec![
        ("default (cubek's Auto)", Strategy::Auto),
        (
            "simple cyclic cmma",
            Routine::SimpleCyclicCmma(simple(false, Cmma)).into(),
        ),
        (
            "simple cyclic mma",
            Routine::SimpleCyclicMma(simple(false, Mma)).into(),
        ),
        (
            "simple cyclic cmma, multi rows",
            Routine::SimpleCyclicCmma(simple(true, Cmma)).into(),
        ),
        (
            "simple cyclic mma, multi rows",
            Routine::SimpleCyclicMma(simple(true, Mma)).into(),
        ),
        (
            "ordered double cmma, 4 rows",
            Routine::OrderedDoubleCmma(ordered(4, Cmma)).into(),
        ),
        (
            "ordered double mma, 4 rows",
            Routine::OrderedDoubleMma(ordered(4, Mma)).into(),
        ),
        (
            "ordered double cmma, 8 rows",
            Routine::OrderedDoubleCmma(ordered(8, Cmma)).into(),
        ),
        (
            "ordered double mma, 8 rows",
            Routine::OrderedDoubleMma(ordered(8, Mma)).into(),
        ),
        (
            "double cyclic cmma",
            Routine::DoubleCyclicCmma(double(false, Cmma)).into(),
        ),
        (
            "double cyclic mma",
            Routine::DoubleCyclicMma(double(false, Mma)).into(),
        ),
        (
            "double cyclic cmma, specialized",
            Routine::DoubleCyclicCmma(double(true, Cmma)).into(),
        ),
    ]
}

/// A random f32 tensor of `shape` on `device`, as cubecl's tensor.
fn cube_tensor(shape: [usize; 3], device: &Device) -> CubeTensor {
    let t = Tensor::<3>::random(shape, Distribution::Normal(0.0, 1.0), device);
    let fusion = t
        .try_into_primitive::<Cube>()
        .expect("bench --products runs on a GPU backend");
    let client = fusion.client.clone();
    client.resolve_tensor_float::<CubeBackend>(fusion)
}

/// Prints one row per routine and product: milliseconds per product (the mean of `reps`
/// launches after two untimed ones, which compile it) and TFLOP/s, or why the routine declined.
pub fn run(
    device: &Device,
    b: usize,
    n: usize,
    model: &ModelConfig,
    reps: usize,
) -> anyhow::Result<()> {
    let routines = routines();
    println!("| product | lhs | rhs | routine | ms | TFLOP/s |");
    println!("|---|---|---|---|---|---|");
    for (what, lhs_shape, rhs_shape) in products(b, n, model, device) {
        let [batch, m, k] = lhs_shape;
        let n = rhs_shape[2];
        let (lhs, rhs) = (
            cube_tensor(lhs_shape, device),
            cube_tensor(rhs_shape, device),
        );
        let out = cube_tensor([batch, m, n], device);
        let client = out.client.clone();
        let flops = 2.0 * (batch * m * k * n) as f64;
        for (name, routine) in &routines {
            let launch = || product::launch(routine, &lhs, &rhs, &out);
            let row = |result: String| {
                println!("| {what} | {lhs_shape:?} | {rhs_shape:?} | {name} | {result} |");
            };
            // A routine may decline a shape or a device, or panic on one (burn-cubecl's
            // autotuner catches the same).
            let first = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                launch().and_then(|()| launch())
            }));
            match first {
                Ok(Ok(())) => {}
                Ok(Err(e)) => {
                    let why = e.to_string();
                    row(format!(
                        "declined: {} | ",
                        why.lines().next().unwrap_or_default()
                    ));
                    continue;
                }
                Err(_) => {
                    row("panicked | ".into());
                    continue;
                }
            }
            sync(&client)?;
            let start = std::time::Instant::now();
            for _ in 0..reps {
                launch().map_err(|e| anyhow::anyhow!("{name} on {what}: {e:?}"))?;
            }
            sync(&client)?;
            let ms = start.elapsed().as_secs_f64() * 1e3 / reps as f64;
            row(format!("{ms:.3} | {:.2}", flops / ms / 1e9));
        }
    }
    Ok(())
}

/// Waits for everything queued on `client`.
fn sync(client: &Client) -> anyhow::Result<()> {
    burn_cubecl::cubecl::future::block_on(client.sync())
        .map_err(|e| anyhow::anyhow!("device sync: {e:?}"))
}
