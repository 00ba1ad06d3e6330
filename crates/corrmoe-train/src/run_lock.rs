//! One owner per run directory. Two trainings writing the same `checkpoints/`, `tb/` and
//! `metrics.jsonl` would corrupt each other's run, so the process that owns a run (the launcher,
//! or rank 0 when torchrun or `srun` starts the ranks) holds an exclusive `flock` on
//! `<run.dir>/run.lock`. The kernel releases it when that process ends, however it ends: a
//! SIGKILLed run leaves no stale lock. The file names the holder for the error a second start
//! gets.

use std::fs::{File, OpenOptions, TryLockError};
use std::io::{Read, Seek, Write};
use std::path::Path;

use crate::error::{Result, TrainError};

/// The lock file's name inside a run directory.
pub const LOCK_FILE: &str = "run.lock";

/// Set by a launcher that holds the lock for the workers it starts (they must not take it).
pub const OWNER_VAR: &str = "CORRMOE_LOCK_HOLDER";

/// The held lock; dropping it (or the process ending) releases it.
#[derive(Debug)]
pub struct RunLock {
    _file: File,
}

impl RunLock {
    /// Takes `dir`'s lock (creating the directory), or fails naming the process that holds it.
    pub fn acquire(dir: &Path) -> Result<RunLock> {
        std::fs::create_dir_all(dir).map_err(TrainError::io("creating run directory", dir))?;
        let path = dir.join(LOCK_FILE);
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .map_err(TrainError::io("opening", &path))?;
        match file.try_lock() {
            Ok(()) => {
                let me = format!(
                    "pid {} on host {}\n",
                    std::process::id(),
                    gethostname::gethostname().to_string_lossy()
                );
                file.set_len(0)
                    .and_then(|()| file.write_all(me.as_bytes()))
                    .map_err(TrainError::io("writing", &path))?;
                Ok(RunLock { _file: file })
            }
            Err(TryLockError::WouldBlock) => {
                let mut holder = String::new();
                let _ = file
                    .rewind()
                    .and_then(|()| file.read_to_string(&mut holder));
                let holder = match holder.trim() {
                    "" => "another process".to_string(),
                    h => h.to_string(),
                };
                Err(TrainError::Locked {
                    dir: dir.to_path_buf(),
                    holder,
                })
            }
            Err(TryLockError::Error(e)) => Err(TrainError::io("locking", &path)(e)),
        }
    }
}
