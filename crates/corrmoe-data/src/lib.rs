//! Two-view correspondence data for CorrMoE: the OANet/CLNet HDF5 dumps, a synthetic generator
//! in the same form, and a sharded, resumable, prefetching batch loader yielding plain `f32`
//! arrays (this crate knows nothing of the model or its tensor library).

mod atomic_file;
pub mod dump;
mod error;
pub mod loader;
mod pair;
mod prefetch;
pub mod reconstruction;
mod rng;
pub mod shard;
mod source;
pub mod synthetic;

pub use atomic_file::{AtomicFile, write_atomic};
pub use dump::{Dump, DumpExtras, SideInfo, write_dump, write_dump_with};
pub use error::{DataError, Result};
pub use loader::{Batch, EvalItem, EvalPairs, Loader, LoaderConfig, LoaderState, VIRTUAL_POINTS};
pub use pair::Pair;
pub use source::{MEMORY_LABEL, Source};
pub use synthetic::{Generated, SyntheticParams};
