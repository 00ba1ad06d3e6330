//! Checkpoints: one self-verifying file per save, written atomically.
//!
//! Layout: `CORRMOE1` magic, the header length (u64 LE), a JSON header (the trainer's state and
//! the section sizes), the sections (model record, optimizer record), and a SHA-256 of everything
//! before it. A save writes a temporary file in the same directory, fsyncs it, renames it over
//! the target and fsyncs the directory, so a crash at any moment leaves the previous checkpoint
//! intact; a load verifies the checksum and refuses a truncated or corrupted file by name.

use std::fs;
use std::path::{Path, PathBuf};

use serde::{Serialize, de::DeserializeOwned};
use sha2::{Digest, Sha256};

const MAGIC: &[u8; 8] = b"CORRMOE1";
const PREFIX: &str = "ckpt-";
const SUFFIX: &str = ".corrmoe";
/// The best checkpoint by the validation metric, kept apart from the rotation.
pub const BEST: &str = "best.corrmoe";

#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("{path}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: not a corrmoe checkpoint (bad magic)")]
    NotACheckpoint { path: PathBuf },
    #[error("{path}: truncated checkpoint ({len} bytes)")]
    Truncated { path: PathBuf, len: usize },
    #[error("{path}: corrupted checkpoint (checksum mismatch)")]
    Corrupted { path: PathBuf },
    #[error("{path}: bad checkpoint header: {detail}")]
    Header { path: PathBuf, detail: String },
    #[error(
        "{path}: no checkpoint found (neither a checkpoint file nor a run directory with \
         checkpoints/)"
    )]
    NotFound { path: PathBuf },
}

type Result<T> = std::result::Result<T, CheckpointError>;

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> CheckpointError + '_ {
    move |source| CheckpointError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// A decoded checkpoint: the header state and the named binary sections.
pub struct Checkpoint<S> {
    pub state: S,
    pub sections: Vec<(String, Vec<u8>)>,
}

impl<S> Checkpoint<S> {
    pub fn section(&self, name: &str) -> Option<&[u8]> {
        self.sections
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, b)| b.as_slice())
    }
}

#[derive(serde::Serialize, serde::Deserialize)]
struct Header<S> {
    state: S,
    sections: Vec<(String, u64)>,
}

fn encode<S: Serialize>(state: &S, sections: &[(&str, &[u8])]) -> Vec<u8> {
    let header = Header {
        state,
        sections: sections
            .iter()
            .map(|(n, b)| (n.to_string(), b.len() as u64))
            .collect(),
    };
    let header = serde_json::to_vec(&header).expect("checkpoint state serialises");
    let mut out =
        Vec::with_capacity(header.len() + sections.iter().map(|s| s.1.len()).sum::<usize>() + 48);
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&(header.len() as u64).to_le_bytes());
    out.extend_from_slice(&header);
    for (_, bytes) in sections {
        out.extend_from_slice(bytes);
    }
    let digest = Sha256::digest(&out);
    out.extend_from_slice(&digest);
    out
}

/// Save a checkpoint file.
pub fn save<S: Serialize>(path: &Path, state: &S, sections: &[(&str, &[u8])]) -> Result<()> {
    corrmoe_data::write_atomic(path, &encode(state, sections)).map_err(io(path))
}

/// Load and verify a checkpoint file.
pub fn load<S: DeserializeOwned>(path: &Path) -> Result<Checkpoint<S>> {
    let bytes = fs::read(path).map_err(io(path))?;
    let p = || path.to_path_buf();
    if bytes.len() < MAGIC.len() + 8 + 32 {
        return Err(if bytes.starts_with(&MAGIC[..bytes.len().min(8)]) {
            CheckpointError::Truncated {
                path: p(),
                len: bytes.len(),
            }
        } else {
            CheckpointError::NotACheckpoint { path: p() }
        });
    }
    if &bytes[..8] != MAGIC {
        return Err(CheckpointError::NotACheckpoint { path: p() });
    }
    let header_len = u64::from_le_bytes(bytes[8..16].try_into().expect("8 bytes")) as usize;
    let body_end = bytes.len() - 32;
    if 16 + header_len > body_end {
        return Err(CheckpointError::Truncated {
            path: p(),
            len: bytes.len(),
        });
    }
    if Sha256::digest(&bytes[..body_end]).as_slice() != &bytes[body_end..] {
        return Err(CheckpointError::Corrupted { path: p() });
    }
    let header: Header<S> = serde_json::from_slice(&bytes[16..16 + header_len]).map_err(|e| {
        CheckpointError::Header {
            path: p(),
            detail: e.to_string(),
        }
    })?;
    let mut offset = 16 + header_len;
    let mut sections = Vec::new();
    for (name, len) in header.sections {
        let end = offset + len as usize;
        if end > body_end {
            return Err(CheckpointError::Truncated {
                path: p(),
                len: bytes.len(),
            });
        }
        sections.push((name, bytes[offset..end].to_vec()));
        offset = end;
    }
    Ok(Checkpoint {
        state: header.state,
        sections,
    })
}

/// The checkpoint directory of a run and its rotation policy.
pub struct Checkpoints {
    dir: PathBuf,
    keep_last: usize,
}

impl Checkpoints {
    pub fn new(run_dir: &Path, keep_last: usize) -> Self {
        Self {
            dir: run_dir.join("checkpoints"),
            keep_last: keep_last.max(1),
        }
    }

    pub fn path_for(&self, iteration: u64) -> PathBuf {
        self.dir.join(format!("{PREFIX}{iteration:09}{SUFFIX}"))
    }

    pub fn best_path(&self) -> PathBuf {
        self.dir.join(BEST)
    }

    /// Rotating checkpoints, oldest first.
    pub fn list(&self) -> Vec<(u64, PathBuf)> {
        let mut found: Vec<(u64, PathBuf)> = fs::read_dir(&self.dir)
            .into_iter()
            .flatten()
            .flatten()
            .filter_map(|e| {
                let name = e.file_name().to_string_lossy().into_owned();
                let it = name
                    .strip_prefix(PREFIX)?
                    .strip_suffix(SUFFIX)?
                    .parse()
                    .ok()?;
                Some((it, e.path()))
            })
            .collect();
        found.sort();
        found
    }

    pub fn latest(&self) -> Option<PathBuf> {
        self.list().pop().map(|(_, p)| p)
    }

    /// Save the checkpoint of `iteration`, then drop all but the newest `keep_last`.
    pub fn save<S: Serialize>(
        &self,
        iteration: u64,
        state: &S,
        sections: &[(&str, &[u8])],
    ) -> Result<PathBuf> {
        let path = self.path_for(iteration);
        save(&path, state, sections)?;
        let all = self.list();
        for (_, old) in all.iter().take(all.len().saturating_sub(self.keep_last)) {
            let _ = fs::remove_file(old);
        }
        Ok(path)
    }

    pub fn save_best<S: Serialize>(
        &self,
        state: &S,
        sections: &[(&str, &[u8])],
    ) -> Result<PathBuf> {
        let path = self.best_path();
        save(&path, state, sections)?;
        Ok(path)
    }
}

/// Resolve a user's path to a checkpoint file: the file itself, or a run directory (its latest
/// rotating checkpoint, or `best` if asked).
pub fn resolve(path: &Path, best: bool) -> Result<PathBuf> {
    if path.is_file() {
        return Ok(path.to_path_buf());
    }
    let ck = Checkpoints::new(path, 1);
    let found = if best {
        Some(ck.best_path()).filter(|p| p.is_file())
    } else {
        ck.latest()
    };
    found.ok_or_else(|| CheckpointError::NotFound {
        path: path.to_path_buf(),
    })
}
