//! The one error type of the crate. Every variant names what failed: the variable or flag, the
//! store address, the rank and its peer, so a log line from one worker of many is enough.

use std::fmt;
use std::io;
use std::time::Duration;

/// What went wrong while discovering ranks, meeting at the rendezvous or running a collective.
#[derive(Debug, thiserror::Error)]
pub enum DistError {
    /// A rank environment variable is malformed or contradicts another.
    #[error("{var}={value:?}: {reason}")]
    Env {
        var: String,
        value: String,
        reason: String,
    },
    /// A launch flag is out of range or contradicts another.
    #[error("--{flag} {value}: {reason}")]
    Flag {
        flag: &'static str,
        value: String,
        reason: String,
    },
    /// Rank 0 could not host the store.
    #[error("rendezvous at {addr}: rank 0 could not listen")]
    Bind {
        addr: String,
        #[source]
        source: io::Error,
    },
    /// The store (hosted by rank 0) did not accept a connection before the deadline.
    #[error("rendezvous at {addr}: rank {rank} could not reach the store within {timeout}: {last}")]
    Connect {
        addr: String,
        rank: usize,
        timeout: Secs,
        last: String,
    },
    /// Some ranks never showed up at a rendezvous or barrier.
    #[error("{what} at {addr}: ranks {missing:?} did not arrive within {timeout}")]
    Missing {
        what: String,
        addr: String,
        missing: Vec<usize>,
        timeout: Secs,
    },
    /// A key was never set in the store.
    #[error("rendezvous at {addr}: rank {rank} waited {timeout} for key {key:?}, which nobody set")]
    KeyTimeout {
        addr: String,
        rank: usize,
        key: String,
        timeout: Secs,
    },
    /// The store connection failed or the store answered nonsense.
    #[error("rendezvous at {addr}: rank {rank}: {what}")]
    Store {
        addr: String,
        rank: usize,
        what: String,
    },
    /// A peer sent nothing within the collective timeout (hung or overloaded).
    #[error("rank {rank}: {op}: rank {peer} sent nothing within {timeout}")]
    PeerTimeout {
        rank: usize,
        peer: usize,
        op: &'static str,
        timeout: Secs,
    },
    /// A peer closed its connection (it exited or crashed).
    #[error("rank {rank}: {op}: rank {peer} closed the connection (did it exit?)")]
    PeerClosed {
        rank: usize,
        peer: usize,
        op: &'static str,
    },
    /// Any other socket error with a peer.
    #[error("rank {rank}: {op}: connection with rank {peer}")]
    PeerIo {
        rank: usize,
        peer: usize,
        op: &'static str,
        #[source]
        source: io::Error,
    },
    /// Ranks called different collectives, or the same one with different sizes.
    #[error("rank {rank}: {op}: rank {peer} is out of step: {detail}")]
    OutOfStep {
        rank: usize,
        peer: usize,
        op: &'static str,
        detail: String,
    },
    /// An earlier failure left the transport unusable; the worker has to restart.
    #[error("rank {rank}: the collective failed earlier and cannot be used: {first}")]
    Broken { rank: usize, first: String },
    /// A tensor could not be read or built (dtype, device, layout).
    #[error("rank {rank}: {what}")]
    Tensor { rank: usize, what: String },
    /// A CUDA or NCCL call failed.
    #[error("rank {rank}: {call} failed: {detail}")]
    Device {
        rank: usize,
        call: &'static str,
        detail: String,
    },
}

impl DistError {
    /// Whether the failure can pass with a restart (a peer that died, hung or was slow to
    /// start), as opposed to one every restart would repeat (a configuration or a layout
    /// mismatch).
    pub fn is_transient(&self) -> bool {
        !matches!(
            self,
            DistError::Env { .. }
                | DistError::Flag { .. }
                | DistError::OutOfStep { .. }
                | DistError::Tensor { .. }
        )
    }
}

/// A duration printed the way people write timeouts: `5s`, `1.5s`, `250ms`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Secs(pub Duration);

impl fmt::Display for Secs {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let d = self.0;
        if d.subsec_nanos() == 0 {
            write!(f, "{}s", d.as_secs())
        } else if d < Duration::from_secs(1) {
            write!(f, "{}ms", d.as_millis())
        } else {
            write!(f, "{:.1}s", d.as_secs_f64())
        }
    }
}

impl From<Duration> for Secs {
    fn from(d: Duration) -> Self {
        Secs(d)
    }
}
