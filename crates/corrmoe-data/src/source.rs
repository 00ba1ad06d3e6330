//! Where the loader's pairs come from: a dump file or an in-memory set (e.g. synthetic).

use std::path::{Path, PathBuf};
use std::sync::Arc;

use crate::dump::Dump;
use crate::error::{DataError, Result};
use crate::pair::Pair;

/// Label used in errors about in-memory sets, which have no file.
pub const MEMORY_LABEL: &str = "<memory>";

/// A random-access set of pairs. Cheap to clone; can be moved to the prefetch thread.
#[derive(Debug, Clone)]
pub struct Source(Inner);

#[derive(Debug, Clone)]
enum Inner {
    Dump(Dump),
    Memory(Arc<[Pair]>),
}

impl Source {
    /// Opens a dump file (see [`Dump::open`]).
    pub fn dump(path: impl AsRef<Path>, min_points: usize) -> Result<Self> {
        Dump::open(path, min_points).map(Self::from)
    }

    /// An in-memory set; every pair is validated now, as a dump's pairs are when read.
    pub fn memory(pairs: Vec<Pair>, min_points: usize) -> Result<Self> {
        let label = Path::new(MEMORY_LABEL);
        for (i, p) in pairs.iter().enumerate() {
            p.check(label, i, min_points)?;
        }
        Ok(Self(Inner::Memory(pairs.into())))
    }

    /// Number of pairs.
    pub fn len(&self) -> usize {
        match &self.0 {
            Inner::Dump(d) => d.len(),
            Inner::Memory(p) => p.len(),
        }
    }

    /// True when the set holds no pairs.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The file behind this source, or `<memory>`.
    pub fn label(&self) -> PathBuf {
        match &self.0 {
            Inner::Dump(d) => d.path().to_path_buf(),
            Inner::Memory(_) => PathBuf::from(MEMORY_LABEL),
        }
    }

    /// `N` of a pair without reading its data.
    pub fn pair_len(&self, pair: usize) -> Result<usize> {
        match &self.0 {
            Inner::Dump(d) => d.pair_len(pair),
            Inner::Memory(p) => p
                .get(pair)
                .map(Pair::len)
                .ok_or_else(|| self.out_of_range(pair)),
        }
    }

    /// One pair, validated.
    pub fn read_pair(&self, pair: usize) -> Result<Pair> {
        match &self.0 {
            Inner::Dump(d) => d.read_pair(pair),
            Inner::Memory(p) => p.get(pair).cloned().ok_or_else(|| self.out_of_range(pair)),
        }
    }

    fn out_of_range(&self, pair: usize) -> DataError {
        DataError::OutOfRange {
            file: self.label(),
            pair,
            len: self.len(),
        }
    }
}

impl From<Dump> for Source {
    fn from(dump: Dump) -> Self {
        Self(Inner::Dump(dump))
    }
}
