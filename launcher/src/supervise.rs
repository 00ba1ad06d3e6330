//! The launcher's side of a multi-worker run on one node: start one worker process per local
//! rank, relay their output (rank-prefixed, to our stderr and the run's log file), and when one
//! dies stop the rest and start the whole group again from the latest checkpoint, a bounded
//! number of times. Knows nothing of the model: a worker is a program, arguments and the rank
//! variables of [`LaunchPlan::worker_env`].

use std::ffi::OsString;
use std::fs::{File, OpenOptions};
use std::io::{BufRead, BufReader, ErrorKind, Read, Write};
use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, mpsc};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use corrmoe_dist::{LaunchPlan, WorkerRank};

/// The environment variable that tells a worker how many times its group was restarted.
pub const RESTART_VAR: &str = "CORRMOE_RESTART";

/// The environment variable naming the file where a worker leaves its final error
/// ([`leave_error`]): the supervisor's source for why a worker failed (its output is for people).
/// Absent where no supervisor of ours started the worker (torchrun, srun, a plain run).
pub const ERROR_FILE_VAR: &str = "CORRMOE_ERROR_FILE";

/// A worker's exit status for an error that a restart would repeat (a configuration error, ranks
/// out of step): the group stops at once instead of restarting.
pub const EXIT_FATAL: u8 = 3;

/// How long a worker has between SIGTERM and SIGKILL by default.
pub const DEFAULT_GRACE: Duration = Duration::from_secs(10);

/// What to run as a worker. Each one also gets `RANK`, `LOCAL_RANK`, `WORLD_SIZE`, ... from the
/// plan, [`RESTART_VAR`] and [`ERROR_FILE_VAR`]; its `LOCAL_RANK` is the GPU it should use.
///
/// The arguments must not make the worker a launcher again (no `--nproc-per-node`/`--nnodes`/
/// `--node-rank`): those flags take precedence over the rank variables in `plan_launch`.
#[derive(Clone, Debug)]
pub struct WorkerSpec {
    pub program: PathBuf,
    pub args: Vec<OsString>,
    /// Appended to `args` when the group is restarted (e.g. `--resume`).
    pub restart_args: Vec<OsString>,
    /// Extra environment for every worker.
    pub env: Vec<(OsString, OsString)>,
    /// SIGTERM to SIGKILL.
    pub grace: Duration,
    /// Set by the launcher's SIGTERM/SIGUSR1 handler: passed on to the workers once (they write
    /// a checkpoint and exit 0) and no restart follows.
    pub stop: Arc<AtomicBool>,
}

impl WorkerSpec {
    /// This very executable with `args`.
    pub fn current_exe<I, S>(args: I) -> Result<Self>
    where
        I: IntoIterator<Item = S>,
        S: Into<OsString>,
    {
        Ok(WorkerSpec {
            program: std::env::current_exe().context("finding the launcher's own executable")?,
            args: args.into_iter().map(Into::into).collect(),
            restart_args: Vec::new(),
            env: Vec::new(),
            grace: DEFAULT_GRACE,
            stop: Arc::new(AtomicBool::new(false)),
        })
    }
}

/// How a supervised group ended: success, or the exit status of the worker that failed first and
/// the error it left ([`ERROR_FILE_VAR`]; none when it was killed by a signal, or is a program
/// that does not leave one).
#[derive(Debug)]
pub struct Ended {
    pub status: ExitStatus,
    pub error: Option<String>,
}

/// A worker's side of [`ERROR_FILE_VAR`]: leaves `message` for the supervisor, just before the
/// worker exits with an error. Does nothing when no supervisor of ours started this process.
pub fn leave_error(message: &str) {
    let Some(path) = std::env::var_os(ERROR_FILE_VAR).map(PathBuf::from) else {
        return;
    };
    if let Err(e) = corrmoe_data::write_atomic(&path, message.as_bytes()) {
        eprintln!(
            "corrmoe: writing the error for the launcher to {}: {e}",
            path.display()
        );
    }
}

/// Runs `plan.workers` as processes until all exit. Returns success if they all succeed;
/// otherwise, once `max_restarts` restarts of the whole group are used up (or at once when a
/// worker exits with [`EXIT_FATAL`]), the worker that failed first. `Err` only when a worker
/// cannot be started, the log not written or a worker's error file not read.
///
/// Spawn from a thread that outlives the workers (the main thread): see [`tie_to_parent`].
pub fn supervise(
    spec: &WorkerSpec,
    plan: &LaunchPlan,
    max_restarts: u32,
    log: &Path,
) -> Result<Ended> {
    let log = Log::open(log)?;
    let mut restart = 0;
    loop {
        match run_group(spec, plan, restart, &log)? {
            Outcome::Finished(status) => {
                log.note(&format!(
                    "all {} workers finished{}",
                    plan.workers.len(),
                    if restart > 0 {
                        format!(" after {restart} restart(s)")
                    } else {
                        String::new()
                    }
                ));
                return Ok(Ended {
                    status,
                    error: None,
                });
            }
            Outcome::Failed { rank, status } if status.code() == Some(EXIT_FATAL.into()) => {
                let error = log.worker_error(rank)?;
                log.note(&format!(
                    "rank {rank} stopped with an error that a restart would repeat: {}",
                    error.as_deref().unwrap_or("(no message)")
                ));
                return Ok(Ended { status, error });
            }
            Outcome::Failed { rank, status }
                if restart < max_restarts && !spec.stop.load(Ordering::Relaxed) =>
            {
                restart += 1;
                log.note(&format!(
                    "rank {rank} {}; restart {restart} of {max_restarts} from the latest checkpoint",
                    describe(status)
                ));
            }
            Outcome::Failed { rank, status } => {
                log.note(&format!(
                    "rank {rank} {}; no restarts left ({max_restarts} allowed)",
                    describe(status)
                ));
                return Ok(Ended {
                    status,
                    error: log.worker_error(rank)?,
                });
            }
        }
    }
}

enum Outcome {
    Finished(ExitStatus),
    Failed { rank: usize, status: ExitStatus },
}

struct Worker {
    rank: WorkerRank,
    child: Child,
    status: Option<ExitStatus>,
}

/// One launch of the whole group, to its end.
fn run_group(spec: &WorkerSpec, plan: &LaunchPlan, restart: u32, log: &Log) -> Result<Outcome> {
    let (mut workers, relays) = spawn_group(spec, plan, restart, log)?;
    let outcome = match watch(&mut workers, &spec.stop, log)? {
        Watched::Ended(last) => Outcome::Finished(last.unwrap_or(ExitStatus::from_raw(0))),
        Watched::Failed(dead) => {
            let (rank, status) = blame(&mut workers, dead, log);
            stop(&mut workers, spec.grace, log);
            Outcome::Failed { rank, status }
        }
    };
    relays.wait();
    Ok(outcome)
}

/// Starts a worker per rank of `plan`, each of its pipes relayed to `log` by a thread of its own.
/// If one cannot be started, those already running are stopped.
fn spawn_group(
    spec: &WorkerSpec,
    plan: &LaunchPlan,
    restart: u32,
    log: &Log,
) -> Result<(Vec<Worker>, Relays)> {
    let (done_tx, done_rx) = mpsc::channel::<()>();
    let mut workers: Vec<Worker> = Vec::with_capacity(plan.workers.len());
    let mut readers = 0;
    for rank in &plan.workers {
        let child = match spawn(spec, plan, rank, restart, &log.error_file(rank.rank)) {
            Ok(child) => child,
            Err(e) => {
                stop(&mut workers, spec.grace, log);
                return Err(e);
            }
        };
        let mut worker = Worker {
            rank: *rank,
            child,
            status: None,
        };
        let prefix = format!("[rank {}] ", rank.rank);
        for pipe in [
            worker
                .child
                .stdout
                .take()
                .map(|p| Box::new(p) as Box<dyn Read + Send>),
            worker
                .child
                .stderr
                .take()
                .map(|p| Box::new(p) as Box<dyn Read + Send>),
        ]
        .into_iter()
        .flatten()
        {
            let (log, prefix, done) = (log.clone(), prefix.clone(), done_tx.clone());
            readers += 1;
            std::thread::spawn(move || {
                relay(pipe, &prefix, &log);
                let _ = done.send(());
            });
        }
        workers.push(worker);
    }
    Ok((
        workers,
        Relays {
            done: done_rx,
            count: readers,
        },
    ))
}

/// How watching a group ended.
enum Watched {
    /// Every worker ended successfully; the status last seen (none in an empty group).
    Ended(Option<ExitStatus>),
    /// Every failed worker (at least one), in the order its exit was seen (several can be seen
    /// in one poll).
    Failed(Vec<(usize, ExitStatus)>),
}

/// Polls the workers until one fails or all have ended, passing a stop request on to them once
/// (SIGTERM).
fn watch(workers: &mut [Worker], stop_requested: &AtomicBool, log: &Log) -> Result<Watched> {
    let mut dead: Vec<(usize, ExitStatus)> = Vec::new();
    let mut last_ok = None;
    let mut forwarded = false;
    while dead.is_empty() && workers.iter().any(|w| w.status.is_none()) {
        if !forwarded && stop_requested.load(Ordering::Relaxed) {
            log.note("stop requested; passing SIGTERM to the workers");
            signal(workers, libc::SIGTERM);
            forwarded = true;
        }
        for w in workers.iter_mut().filter(|w| w.status.is_none()) {
            if let Some(status) = w.child.try_wait().context("waiting for a worker")? {
                w.status = Some(status);
                if status.success() {
                    last_ok = Some(status);
                } else {
                    dead.push((w.rank.rank, status));
                }
            }
        }
        if dead.is_empty() {
            std::thread::sleep(Duration::from_millis(25));
        }
    }
    Ok(match dead.is_empty() {
        true => Watched::Ended(last_ok),
        false => Watched::Failed(dead),
    })
}

/// Which of the `dead` (at least one, in the order seen) caused the group's failure, noted in
/// the log with the others.
///
/// Peers of a dead worker fail within moments (their sockets close), and the dead one may be
/// reaped after them (a killed process with a large heap takes a while to go): whichever exit was
/// polled first, the cause is a worker that stopped on a deterministic error, or else one killed
/// by a signal, if one shows up soon.
fn blame(
    workers: &mut [Worker],
    mut dead: Vec<(usize, ExitStatus)>,
    log: &Log,
) -> (usize, ExitStatus) {
    let first = dead[0];
    let fatal = |s: &ExitStatus| s.code() == Some(EXIT_FATAL.into());
    let deadline = Instant::now() + Duration::from_secs(2);
    while !dead.iter().any(|(_, s)| s.signal().is_some() || fatal(s))
        && workers.iter().any(|w| w.status.is_none())
        && Instant::now() < deadline
    {
        std::thread::sleep(Duration::from_millis(25));
        for w in workers.iter_mut().filter(|w| w.status.is_none()) {
            if let Ok(Some(status)) = w.child.try_wait() {
                w.status = Some(status);
                if !status.success() {
                    dead.push((w.rank.rank, status));
                }
            }
        }
    }
    let cause = (dead.iter().find(|(_, s)| fatal(s)))
        .or_else(|| dead.iter().find(|(_, s)| s.signal().is_some()))
        .copied()
        .unwrap_or(first);
    let others: Vec<String> = dead
        .iter()
        .filter(|d| d.0 != cause.0)
        .map(|(r, s)| format!("rank {r} {}", describe(*s)))
        .collect();
    let also = if others.is_empty() {
        String::new()
    } else {
        format!(" ({})", others.join(", "))
    };
    log.note(&format!(
        "rank {} {}{also}; stopping the others",
        cause.0,
        describe(cause.1)
    ));
    cause
}

/// The threads relaying a group's output; each says when its pipe ends.
struct Relays {
    done: mpsc::Receiver<()>,
    count: usize,
}

impl Relays {
    /// Returns once every relay has reached EOF, or after 2 s: a grandchild still holding a pipe
    /// must not hold us forever.
    fn wait(self) {
        let deadline = Instant::now() + Duration::from_secs(2);
        for _ in 0..self.count {
            let left = deadline.saturating_duration_since(Instant::now());
            if self.done.recv_timeout(left).is_err() {
                break;
            }
        }
    }
}

fn spawn(
    spec: &WorkerSpec,
    plan: &LaunchPlan,
    rank: &WorkerRank,
    restart: u32,
    error_file: &Path,
) -> Result<Child> {
    // A message left by an earlier launch must not be taken for this one's.
    match std::fs::remove_file(error_file) {
        Err(e) if e.kind() != ErrorKind::NotFound => {
            return Err(e).with_context(|| {
                format!(
                    "removing rank {}'s old error {}",
                    rank.rank,
                    error_file.display()
                )
            });
        }
        _ => {}
    }
    let mut cmd = Command::new(&spec.program);
    cmd.args(&spec.args);
    if restart > 0 {
        cmd.args(&spec.restart_args);
    }
    cmd.envs(spec.env.iter().map(|(k, v)| (k, v)))
        .envs(plan.worker_env(rank))
        .env(RESTART_VAR, restart.to_string())
        .env(ERROR_FILE_VAR, error_file)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    tie_to_parent(&mut cmd);
    cmd.spawn()
        .with_context(|| format!("starting rank {} ({})", rank.rank, spec.program.display()))
}

/// Prepares `cmd` for a child this process supervises: the child gets a process group of its own,
/// so a terminal's Ctrl-C reaches only us and we decide what the child hears (SIGTERM: write a
/// checkpoint and stop); and it is SIGKILLed when the spawning thread dies, so a launcher that is
/// killed, or ended by a second Ctrl-C, leaves no orphans.
pub fn tie_to_parent(cmd: &mut Command) {
    let parent = std::process::id() as libc::pid_t;
    // SAFETY: only async-signal-safe calls (setpgid, prctl, getppid, _exit) between fork and exec.
    unsafe {
        cmd.pre_exec(move || {
            libc::setpgid(0, 0);
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL);
            if libc::getppid() != parent {
                libc::_exit(1); // the parent died before the request took hold
            }
            Ok(())
        });
    }
}

/// `sig` to every worker still running.
fn signal(workers: &mut [Worker], sig: libc::c_int) {
    for w in workers.iter_mut().filter(|w| w.status.is_none()) {
        // SAFETY: still unreaped, so the pid cannot have been reused.
        unsafe { libc::kill(w.child.id() as libc::pid_t, sig) };
    }
}

/// SIGTERM to every running worker, SIGKILL to those still running after `grace`, then reap.
fn stop(workers: &mut [Worker], grace: Duration, log: &Log) {
    let poll = |workers: &mut [Worker]| {
        for w in workers.iter_mut().filter(|w| w.status.is_none()) {
            if let Ok(Some(status)) = w.child.try_wait() {
                w.status = Some(status);
            }
        }
        workers.iter().all(|w| w.status.is_some())
    };
    if poll(workers) {
        return;
    }
    signal(workers, libc::SIGTERM);
    let deadline = Instant::now() + grace;
    while Instant::now() < deadline {
        if poll(workers) {
            return;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let stubborn: Vec<usize> = workers
        .iter()
        .filter(|w| w.status.is_none())
        .map(|w| w.rank.rank)
        .collect();
    log.note(&format!(
        "ranks {stubborn:?} ignored SIGTERM for {:.1}s; sending SIGKILL",
        grace.as_secs_f64()
    ));
    signal(workers, libc::SIGKILL);
    for w in workers.iter_mut().filter(|w| w.status.is_none()) {
        w.status = w.child.wait().ok();
    }
}

/// "exited with status 3" / "was killed by signal 9 (SIGKILL)".
pub fn describe(status: ExitStatus) -> String {
    match (status.code(), status.signal()) {
        (Some(code), _) => format!("exited with status {code}"),
        (None, Some(sig)) => {
            let name = match sig {
                libc::SIGHUP => " (SIGHUP)",
                libc::SIGINT => " (SIGINT)",
                libc::SIGQUIT => " (SIGQUIT)",
                libc::SIGILL => " (SIGILL)",
                libc::SIGABRT => " (SIGABRT)",
                libc::SIGBUS => " (SIGBUS)",
                libc::SIGFPE => " (SIGFPE)",
                libc::SIGKILL => " (SIGKILL)",
                libc::SIGSEGV => " (SIGSEGV)",
                libc::SIGPIPE => " (SIGPIPE)",
                libc::SIGTERM => " (SIGTERM)",
                _ => "",
            };
            format!("was killed by signal {sig}{name}")
        }
        (None, None) => format!("ended ({status})"),
    }
}

/// Copies a worker's pipe to the log line by line, with the rank prefix. Bytes pass unchanged
/// (no UTF-8 requirement); a last line without newline is still written.
fn relay(pipe: Box<dyn Read + Send>, prefix: &str, log: &Log) {
    let mut reader = BufReader::new(pipe);
    let mut line = Vec::new();
    loop {
        line.clear();
        match reader.read_until(b'\n', &mut line) {
            Ok(0) | Err(_) => return,
            Ok(_) => {
                if line.last() == Some(&b'\n') {
                    line.pop();
                }
                log.line(prefix.as_bytes(), &line);
            }
        }
    }
}

/// Our stderr and the run's log file, written a whole line at a time; and beside the log, in a
/// directory named after it (each node's launcher has a log of its own), the file where each rank
/// leaves its final error.
#[derive(Clone)]
struct Log {
    file: Arc<Mutex<File>>,
    errors: PathBuf,
}

impl Log {
    fn open(path: &Path) -> Result<Self> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir)
                .with_context(|| format!("creating the log directory {}", dir.display()))?;
        }
        let file = OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .with_context(|| format!("opening the log {}", path.display()))?;
        let errors = path.with_extension("errors");
        std::fs::create_dir_all(&errors).with_context(|| {
            format!("creating the workers' error directory {}", errors.display())
        })?;
        Ok(Log {
            file: Arc::new(Mutex::new(file)),
            errors,
        })
    }

    /// The [`ERROR_FILE_VAR`] of rank `rank`.
    fn error_file(&self, rank: usize) -> PathBuf {
        self.errors.join(format!("rank{rank}"))
    }

    /// The message rank `rank` left in its error file, if it left one.
    fn worker_error(&self, rank: usize) -> Result<Option<String>> {
        let path = self.error_file(rank);
        match std::fs::read(&path) {
            Ok(bytes) => Ok(Some(String::from_utf8_lossy(&bytes).trim_end().to_owned())),
            Err(e) if e.kind() == ErrorKind::NotFound => Ok(None),
            Err(e) => Err(e)
                .with_context(|| format!("reading rank {rank}'s error from {}", path.display())),
        }
    }

    fn line(&self, prefix: &[u8], text: &[u8]) {
        let mut buf = Vec::with_capacity(prefix.len() + text.len() + 1);
        buf.extend_from_slice(prefix);
        buf.extend_from_slice(text);
        buf.push(b'\n');
        // One lock for both sinks keeps the two in the same order.
        let mut file = self.file.lock().unwrap_or_else(|p| p.into_inner());
        let _ = std::io::stderr().lock().write_all(&buf);
        let _ = file.write_all(&buf);
    }

    fn note(&self, text: &str) {
        self.line(b"[launcher] ", text.as_bytes());
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use corrmoe_dist::{LaunchFlags, plan_launch};
    use std::sync::atomic::{AtomicUsize, Ordering};

    fn plan(nproc: usize) -> LaunchPlan {
        let flags = LaunchFlags {
            nproc_per_node: Some(nproc),
            ..Default::default()
        };
        plan_launch(&flags, |_| None, 1).unwrap()
    }

    fn sh(script: &str) -> WorkerSpec {
        WorkerSpec {
            program: "sh".into(),
            args: vec!["-c".into(), script.into(), "worker".into()],
            restart_args: vec!["--resume".into()],
            env: vec![("CORRMOE_TEST_EXTRA".into(), "x".into())],
            grace: Duration::from_secs(5),
            stop: Arc::new(AtomicBool::new(false)),
        }
    }

    fn log_path(name: &str) -> PathBuf {
        static N: AtomicUsize = AtomicUsize::new(0);
        std::env::temp_dir()
            .join(format!(
                "corrmoe-supervise-{}-{}-{name}",
                std::process::id(),
                N.fetch_add(1, Ordering::SeqCst)
            ))
            .join("log.txt")
    }

    fn read(path: &Path) -> String {
        std::fs::read_to_string(path).unwrap()
    }

    #[test]
    fn output_is_prefixed_with_the_rank_and_success_is_success() {
        let log = log_path("ok");
        let spec = sh(
            r#"echo "out $RANK of $WORLD_SIZE on $LOCAL_RANK $CORRMOE_TEST_EXTRA"; echo "err $RANK" >&2; printf 'no newline'"#,
        );
        let status = supervise(&spec, &plan(2), 3, &log).unwrap().status;
        assert!(status.success());
        let text = read(&log);
        for needle in [
            "[rank 0] out 0 of 2 on 0 x\n",
            "[rank 1] out 1 of 2 on 1 x\n",
            "[rank 0] err 0\n",
            "[rank 1] err 1\n",
            "[rank 1] no newline\n",
            "[launcher] all 2 workers finished\n",
        ] {
            assert!(text.contains(needle), "{needle:?} missing from:\n{text}");
        }
    }

    #[test]
    fn the_first_failure_stops_the_others_and_is_returned() {
        let log = log_path("fail");
        let spec = sh(r#"if [ "$RANK" = 2 ]; then exit 5; fi; exec sleep 30"#);
        let start = Instant::now();
        let status = supervise(&spec, &plan(3), 0, &log).unwrap().status;
        assert_eq!(status.code(), Some(5));
        assert!(
            start.elapsed() < Duration::from_secs(10),
            "{:?}",
            start.elapsed()
        );
        let text = read(&log);
        assert!(
            text.contains("[launcher] rank 2 exited with status 5; no restarts left (0 allowed)"),
            "{text}"
        );
    }

    #[test]
    fn a_killed_worker_reaped_after_its_failing_peer_is_named_the_cause() {
        let log = log_path("cause");
        // Rank 0 fails at once, as a peer whose socket closed does; rank 1, the real casualty,
        // is only seen dead half a second later and leaves no error.
        let spec = sh(r#"if [ "$RANK" = 0 ]; then
                printf 'rank 0: rank 1 closed the connection' > "$CORRMOE_ERROR_FILE"; exit 1
            fi
            sleep 0.5; kill -9 $$"#);
        let ended = supervise(&spec, &plan(2), 0, &log).unwrap();
        assert_eq!(ended.status.signal(), Some(libc::SIGKILL));
        assert_eq!(ended.error, None);
        let text = read(&log);
        assert!(
            text.contains("[launcher] rank 1 was killed by signal 9 (SIGKILL) (rank 0 exited with status 1); stopping the others"),
            "{text}"
        );
    }

    #[test]
    fn a_killed_worker_seen_in_the_same_poll_as_its_failing_peer_is_named_the_cause() {
        let log = log_path("same-poll");
        // Both end together; rank 0, the peer that lost its connection, is polled first.
        let spec = sh(r#"sleep 0.3; if [ "$RANK" = 0 ]; then exit 1; fi; kill -9 $$"#);
        let status = supervise(&spec, &plan(2), 0, &log).unwrap().status;
        assert_eq!(status.signal(), Some(libc::SIGKILL), "{}", read(&log));
    }

    #[test]
    fn a_dead_worker_restarts_the_group_with_the_restart_args() {
        let log = log_path("restart");
        // Rank 1 kills itself on the first two launches; the third goes through.
        let spec = sh(r#"if [ "$CORRMOE_RESTART" -lt 2 ]; then
                if [ "$RANK" = 1 ]; then kill -9 $$; fi
                exec sleep 30
            fi
            echo "done restart=$CORRMOE_RESTART arg=$1""#);
        let status = supervise(&spec, &plan(2), 3, &log).unwrap().status;
        assert!(status.success());
        let text = read(&log);
        for needle in [
            "[launcher] rank 1 was killed by signal 9 (SIGKILL); restart 1 of 3 from the latest checkpoint",
            "[launcher] rank 1 was killed by signal 9 (SIGKILL); restart 2 of 3 from the latest checkpoint",
            "[rank 0] done restart=2 arg=--resume",
            "[rank 1] done restart=2 arg=--resume",
            "[launcher] all 2 workers finished after 2 restart(s)",
        ] {
            assert!(text.contains(needle), "{needle:?} missing from:\n{text}");
        }
        assert!(!text.contains("restart 3 of 3"), "{text}");
    }

    #[test]
    fn a_deterministic_error_stops_the_group_without_a_restart() {
        let log = log_path("fatal");
        // Rank 1 fails as an out-of-step all-reduce does; rank 0 then loses its peer. Each says
        // why on stderr and in its error file, as corrmoe's `main` does.
        let spec = sh(
            r#"fail() { echo "error: $1" >&2; printf '%s\n' "$1" > "$CORRMOE_ERROR_FILE"; }
            echo "try $CORRMOE_RESTART"
            if [ "$RANK" = 1 ]; then fail "rank 1: all-reduce: out of step"; exit 3; fi
            sleep 0.2; fail "rank 0: rank 1 closed the connection"; exit 1"#,
        );
        let ended = supervise(&spec, &plan(2), 3, &log).unwrap();
        assert_eq!(ended.status.code(), Some(3));
        assert_eq!(
            ended.error.as_deref(),
            Some("rank 1: all-reduce: out of step")
        );
        let text = read(&log);
        assert_eq!(text.matches("[rank 1] try ").count(), 1, "{text}");
        assert!(
            text.contains("[launcher] rank 1 stopped with an error that a restart would repeat: rank 1: all-reduce: out of step"),
            "{text}"
        );
    }

    #[test]
    fn a_worker_that_leaves_no_error_file_is_described_by_its_status_alone() {
        let log = log_path("no-file");
        // An `error: ` line on stderr is for people; the file of the first launch is not the
        // second's.
        let spec = sh(r#"echo "error: only on stderr" >&2
            if [ "$CORRMOE_RESTART" = 0 ]; then printf 'first launch' > "$CORRMOE_ERROR_FILE"; fi
            exit 5"#);
        let ended = supervise(&spec, &plan(1), 1, &log).unwrap();
        assert_eq!(ended.status.code(), Some(5));
        assert_eq!(ended.error, None);
        let text = read(&log);
        assert!(text.contains("[rank 0] error: only on stderr"), "{text}");
        assert!(
            text.contains("[launcher] rank 0 exited with status 5; no restarts left (1 allowed)"),
            "{text}"
        );
    }

    #[test]
    fn restarts_run_out() {
        let log = log_path("out");
        let spec = sh(r#"echo "try $CORRMOE_RESTART"; exit 5"#);
        let status = supervise(&spec, &plan(1), 2, &log).unwrap().status;
        assert_eq!(status.code(), Some(5));
        let text = read(&log);
        assert_eq!(text.matches("[rank 0] try ").count(), 3, "{text}");
        assert!(text.contains("restart 2 of 2"), "{text}");
        assert!(text.contains("no restarts left (2 allowed)"), "{text}");
    }

    #[test]
    fn a_worker_ignoring_sigterm_is_killed_after_the_grace() {
        let log = log_path("grace");
        let mut spec = sh(
            r#"if [ "$RANK" = 0 ]; then trap '' TERM; echo armed; exec sleep 5; fi; sleep 0.5; exit 7"#,
        );
        spec.grace = Duration::from_millis(300);
        let start = Instant::now();
        let status = supervise(&spec, &plan(2), 0, &log).unwrap().status;
        assert_eq!(status.code(), Some(7));
        assert!(
            start.elapsed() < Duration::from_secs(8),
            "{:?}",
            start.elapsed()
        );
        let text = read(&log);
        assert!(text.contains("ranks [0] ignored SIGTERM"), "{text}");
    }

    #[test]
    fn a_missing_program_is_an_error_naming_the_rank() {
        let log = log_path("missing");
        let mut spec = sh("true");
        spec.program = "/nonexistent/corrmoe-worker".into();
        let err = supervise(&spec, &plan(1), 0, &log).unwrap_err();
        assert!(format!("{err:#}").contains("starting rank 0"), "{err:#}");
    }
}
