//! What the host spends on a step: CPU time by thread, and on the GPU backends the tensor
//! operations the step records and the blocks (fused kernels, or single operations) fusion runs
//! them in.
//!
//! A GPU step whose calling thread is busy for most of the step, while the device's server
//! threads and the GPU idle, is host-bound; an operation count that grows with the batch points at
//! per-sample work. Both are properties of the software, so they read the same over lavapipe as on
//! an H200, apart from the CPU time the main thread spends waiting for a slow device.

use std::time::Duration;

/// CPU time and work counted up to a moment.
#[derive(Clone, Copy)]
pub struct Mark {
    main: Duration,
    servers: Duration,
    ops: u64,
    blocks: u64,
}

/// What the host did between two marks.
#[derive(Clone, Copy, Default)]
pub struct HostCost {
    /// CPU time of the thread that runs the step (ours, burn's autodiff, fusion's client).
    pub main_ms: f64,
    /// CPU time of cubecl's device server threads (`DSU-*` fusion, `DSD-*` the runtime).
    pub servers_ms: f64,
    /// Tensor operations recorded (the GPU backends; 0 on the CPU).
    pub ops: u64,
    /// Blocks those operations ran in: fused kernels or operations run alone.
    pub blocks: u64,
}

impl std::fmt::Display for HostCost {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "host CPU {:.0} ms main thread, {:.0} ms device threads",
            self.main_ms, self.servers_ms
        )?;
        if self.ops > 0 {
            write!(f, ", {} operations in {} blocks", self.ops, self.blocks)?;
        }
        Ok(())
    }
}

/// Measures [`HostCost`]s of the calling thread: make it on the thread that runs the steps.
pub struct HostMeter {
    #[cfg(any(feature = "wgpu", feature = "cuda"))]
    counts: std::sync::Arc<counting::Counts>,
    #[cfg(any(feature = "wgpu", feature = "cuda"))]
    _observation: burn_fusion::observer::FusionObservation,
}

impl HostMeter {
    pub fn install() -> Self {
        #[cfg(any(feature = "wgpu", feature = "cuda"))]
        {
            let counts = std::sync::Arc::new(counting::Counts::default());
            let _observation = burn_fusion::observer::FusionObservation::new(counts.clone());
            Self {
                counts,
                _observation,
            }
        }
        #[cfg(not(any(feature = "wgpu", feature = "cuda")))]
        Self {}
    }

    /// Now. Counts are exact once the device has been synced: fusion's server counts an
    /// operation when it processes it, which lags the call that recorded it.
    pub fn mark(&self) -> Mark {
        #[cfg(any(feature = "wgpu", feature = "cuda"))]
        let (ops, blocks) = self.counts.read();
        #[cfg(not(any(feature = "wgpu", feature = "cuda")))]
        let (ops, blocks) = (0, 0);
        Mark {
            main: thread_cpu_time(),
            servers: server_threads_cpu_time(),
            ops,
            blocks,
        }
    }

    pub fn since(&self, from: Mark) -> HostCost {
        let to = self.mark();
        let ms = |d: Duration| d.as_secs_f64() * 1e3;
        HostCost {
            main_ms: ms(to.main.saturating_sub(from.main)),
            servers_ms: ms(to.servers.saturating_sub(from.servers)),
            ops: to.ops - from.ops,
            blocks: to.blocks - from.blocks,
        }
    }
}

/// The calling thread's CPU time (user and system), to the nanosecond.
fn thread_cpu_time() -> Duration {
    let mut t = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `t` is a valid timespec to write to; the clock id is a constant of the platform.
    let ok = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut t) } == 0;
    match ok {
        true => Duration::new(t.tv_sec as u64, t.tv_nsec as u32),
        false => Duration::ZERO,
    }
}

/// CPU time of this process's cubecl device server threads (named `DSU-*` and `DSD-*`), from
/// `/proc/self/task/*/stat` (in clock ticks, 10 ms on Linux); zero where there is no `/proc`.
fn server_threads_cpu_time() -> Duration {
    // SAFETY: sysconf has no preconditions.
    let ticks = unsafe { libc::sysconf(libc::_SC_CLK_TCK) }.max(1) as f64;
    let Ok(tasks) = std::fs::read_dir("/proc/self/task") else {
        return Duration::ZERO;
    };
    let total: u64 = tasks
        .flatten()
        .filter_map(|task| std::fs::read_to_string(task.path().join("stat")).ok())
        .filter_map(|stat| {
            // `pid (comm) state ...`: the name may hold spaces, the fields after it do not
            let (name, rest) = stat.split_once(" (")?.1.rsplit_once(") ")?;
            name.starts_with("DS").then_some(())?;
            let fields: Vec<&str> = rest.split_whitespace().collect();
            // utime and stime are the 14th and 15th fields of the line, 12th and 13th after comm
            Some(fields.get(11)?.parse::<u64>().ok()? + fields.get(12)?.parse::<u64>().ok()?)
        })
        .sum();
    Duration::from_secs_f64(total as f64 / ticks)
}

/// Fusion's observer, counting what its server registers and runs.
#[cfg(any(feature = "wgpu", feature = "cuda"))]
mod counting {
    use std::sync::atomic::{AtomicU64, Ordering};

    use burn_fusion::observer::{BlockOperations, FusionObserver};

    #[derive(Default)]
    pub struct Counts {
        ops: AtomicU64,
        blocks: AtomicU64,
    }

    impl Counts {
        pub fn read(&self) -> (u64, u64) {
            (
                self.ops.load(Ordering::Relaxed),
                self.blocks.load(Ordering::Relaxed),
            )
        }
    }

    impl FusionObserver for Counts {
        fn registered(&self, _: &burn_ir::OperationIr) {
            self.ops.fetch_add(1, Ordering::Relaxed);
        }

        fn block_starts(&self, _: BlockOperations<'_>) {
            self.blocks.fetch_add(1, Ordering::Relaxed);
        }

        fn block_ran(&self) {}
    }
}
