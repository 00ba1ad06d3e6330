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
    /// fusion's server threads (`DSU-*`) and the runtime's (`DSD-*`)
    servers: [Duration; 2],
    ops: u64,
    blocks: u64,
    in_blocks_ns: u64,
}

/// What the host did between two marks.
#[derive(Clone, Copy, Default)]
pub struct HostCost {
    /// CPU time of the thread that runs the step (ours, burn's autodiff, fusion's client).
    pub main_ms: f64,
    /// CPU time of cubecl's device server threads (`DSU-*` fusion, `DSD-*` the runtime).
    pub servers_ms: f64,
    /// The part of it on fusion's server threads (`DSU-*`): taking in the operations, matching
    /// them to its plans, running the blocks.
    pub fusion_ms: f64,
    /// Tensor operations recorded (the GPU backends; 0 on the CPU).
    pub ops: u64,
    /// Blocks those operations ran in: fused kernels or operations run alone.
    pub blocks: u64,
    /// Fusion's server's time inside those blocks (wall clock, from a block's start to its end):
    /// building and launching its kernels, and any wait for the device it holds. The rest of the
    /// server's time is taking in the operations and matching them to its plans.
    pub blocks_ms: f64,
}

impl std::fmt::Display for HostCost {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "host CPU {:.0} ms main thread, {:.0} ms device threads ({:.0} ms fusion's server)",
            self.main_ms, self.servers_ms, self.fusion_ms
        )?;
        if self.ops > 0 {
            write!(
                f,
                ", {} operations in {} blocks ({:.0} ms running them)",
                self.ops, self.blocks, self.blocks_ms
            )?;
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
        let (ops, blocks, in_blocks_ns) = self.counts.read();
        #[cfg(not(any(feature = "wgpu", feature = "cuda")))]
        let (ops, blocks, in_blocks_ns) = (0, 0, 0);
        Mark {
            main: thread_cpu_time(),
            servers: [
                server_threads_cpu_time("DSU"),
                server_threads_cpu_time("DSD"),
            ],
            ops,
            blocks,
            in_blocks_ns,
        }
    }

    pub fn since(&self, from: Mark) -> HostCost {
        let to = self.mark();
        let ms = |d: Duration| d.as_secs_f64() * 1e3;
        HostCost {
            main_ms: ms(to.main.saturating_sub(from.main)),
            servers_ms: ms(
                (to.servers[0] + to.servers[1]).saturating_sub(from.servers[0] + from.servers[1])
            ),
            fusion_ms: ms(to.servers[0].saturating_sub(from.servers[0])),
            ops: to.ops - from.ops,
            blocks: to.blocks - from.blocks,
            blocks_ms: (to.in_blocks_ns - from.in_blocks_ns) as f64 / 1e6,
        }
    }

    /// From now on, until switched off, each block's kind is recorded with the time it took
    /// (on the GPU backends).
    pub fn record_block_kinds(&self, on: bool) {
        #[cfg(any(feature = "wgpu", feature = "cuda"))]
        self.counts.record_kinds(on);
        let _ = on;
    }

    /// The kinds of block recorded, with how many ran and the server's milliseconds in them, most
    /// time first: one operation by its kind, several as `fused N: KIND ..`.
    pub fn block_kinds(&self) -> Vec<(String, u64, f64)> {
        #[cfg(any(feature = "wgpu", feature = "cuda"))]
        let mut kinds: Vec<(String, u64, f64)> = self
            .counts
            .kinds()
            .into_iter()
            .map(|(kind, (n, ns))| (kind, n, ns as f64 / 1e6))
            .collect();
        #[cfg(not(any(feature = "wgpu", feature = "cuda")))]
        let mut kinds: Vec<(String, u64, f64)> = Vec::new();
        kinds.sort_by(|a, b| b.2.total_cmp(&a.2));
        kinds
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

/// CPU time of this process's cubecl device server threads whose names start with `prefix`
/// (`DSU` or `DSD`), from `/proc/self/task/*/stat` (in clock ticks, 10 ms on Linux); zero where
/// there is no `/proc`.
fn server_threads_cpu_time(prefix: &str) -> Duration {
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
            name.starts_with(prefix).then_some(())?;
            let fields: Vec<&str> = rest.split_whitespace().collect();
            // utime and stime are the 14th and 15th fields of the line, 12th and 13th after comm
            Some(fields.get(11)?.parse::<u64>().ok()? + fields.get(12)?.parse::<u64>().ok()?)
        })
        .sum();
    Duration::from_secs_f64(total as f64 / ticks)
}

/// Fusion's observer, counting what its server registers and runs, and timing the blocks.
#[cfg(any(feature = "wgpu", feature = "cuda"))]
mod counting {
    use std::collections::HashMap;
    use std::sync::Mutex;
    use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
    use std::time::Instant;

    use burn_fusion::observer::{BlockOperations, FusionObserver};
    use burn_ir::OperationIr;

    #[derive(Default)]
    pub struct Counts {
        ops: AtomicU64,
        blocks: AtomicU64,
        in_blocks_ns: AtomicU64,
        /// The running block's start and, while kinds are recorded, its kind.
        running: Mutex<Option<(Instant, Option<String>)>>,
        recording: AtomicBool,
        /// Per kind of block: how many ran and the server's nanoseconds in them.
        kinds: Mutex<HashMap<String, (u64, u64)>>,
    }

    impl Counts {
        pub fn read(&self) -> (u64, u64, u64) {
            (
                self.ops.load(Ordering::Relaxed),
                self.blocks.load(Ordering::Relaxed),
                self.in_blocks_ns.load(Ordering::Relaxed),
            )
        }

        pub fn record_kinds(&self, on: bool) {
            self.recording.store(on, Ordering::Relaxed);
        }

        pub fn kinds(&self) -> HashMap<String, (u64, u64)> {
            self.kinds.lock().unwrap().clone()
        }
    }

    /// `Float(F32, Matmul(..))` as `Float.Matmul`: the variant names that open an operation's
    /// Debug form (each a name directly followed by its parenthesis), read from its first 120
    /// characters only, so that the server's time is not spent writing out tensor descriptions.
    fn op_kind(op: &OperationIr) -> String {
        let mut head = Head(String::new());
        let _ = std::fmt::Write::write_fmt(&mut head, format_args!("{op:?}"));
        let mut names = Vec::new();
        let mut word = String::new();
        for c in head.0.chars() {
            match c {
                c if c.is_alphanumeric() || c == '_' => word.push(c),
                '(' if !word.is_empty() && names.len() < 2 => names.push(std::mem::take(&mut word)),
                _ => word.clear(),
            }
        }
        names.join(".")
    }

    /// A writer that keeps the first [`Head::LEN`] bytes and then stops the formatting.
    struct Head(String);

    impl Head {
        const LEN: usize = 120;
    }

    impl std::fmt::Write for Head {
        fn write_str(&mut self, s: &str) -> std::fmt::Result {
            let mut room = Self::LEN.saturating_sub(self.0.len()).min(s.len());
            while !s.is_char_boundary(room) {
                room -= 1;
            }
            self.0.push_str(&s[..room]);
            match self.0.len() < Self::LEN {
                true => Ok(()),
                false => Err(std::fmt::Error),
            }
        }
    }

    /// One operation by its kind; several as `fused N: KIND KIND ..`, their distinct kinds sorted.
    fn block_kind(block: &BlockOperations<'_>) -> String {
        let mut kinds: Vec<String> = block.iter().map(op_kind).collect();
        if kinds.len() == 1 {
            return kinds.remove(0);
        }
        let n = kinds.len();
        kinds.sort();
        kinds.dedup();
        format!("fused {n}: {}", kinds.join(" "))
    }

    impl FusionObserver for Counts {
        fn registered(&self, _: &OperationIr) {
            self.ops.fetch_add(1, Ordering::Relaxed);
        }

        fn block_starts(&self, block: BlockOperations<'_>) {
            self.blocks.fetch_add(1, Ordering::Relaxed);
            let kind = self
                .recording
                .load(Ordering::Relaxed)
                .then(|| block_kind(&block));
            *self.running.lock().unwrap() = Some((Instant::now(), kind));
        }

        fn block_ran(&self) {
            let Ok(mut running) = self.running.lock() else {
                return;
            };
            if let Some((start, kind)) = running.take() {
                let ns = start.elapsed().as_nanos() as u64;
                self.in_blocks_ns.fetch_add(ns, Ordering::Relaxed);
                if let (Some(kind), Ok(mut kinds)) = (kind, self.kinds.lock()) {
                    let entry = kinds.entry(kind).or_default();
                    entry.0 += 1;
                    entry.1 += ns;
                }
            }
        }
    }
}
