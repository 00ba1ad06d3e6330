//! Training as users run it: the shipped experiment files on several workers, one owner per run
//! directory, Ctrl-C at a terminal, torchrun, and every command with burn's default device
//! unusable (as in a CUDA build on a machine without a GPU).

mod common;

use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::*;

fn quickstart() -> PathBuf {
    repo().join("experiments/quickstart.toml")
}

fn checkpoint(run: &Path, iteration: u64) -> PathBuf {
    run.join(format!("checkpoints/ckpt-{iteration:09}.corrmoe"))
}

fn wait_for(what: &str, limit: Duration, mut done: impl FnMut() -> bool) {
    let deadline = Instant::now() + limit;
    while !done() {
        assert!(
            Instant::now() < deadline,
            "{what} did not happen within {limit:?}"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Waits until `log` shows a training step.
fn wait_for_a_step(log: &Path) {
    let read = || String::from_utf8_lossy(&std::fs::read(log).unwrap_or_default()).into_owned();
    let deadline = Instant::now() + Duration::from_secs(120);
    while !read().contains("iter ") {
        assert!(
            Instant::now() < deadline,
            "no step within 120 s:\n{}",
            read()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// The shipped quickstart, unchanged but for its length and run directory, on `workers`
/// processes with the replicas compared every 2 steps. Under its sparse top-1 dispatch an expert
/// that gets no token on one rank has no gradient there (the run used to die at the first
/// all-reduce with "rank 1 is out of step").
fn quickstart_on(workers: &str) {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("q");
    let text = ok(&launch(
        &[
            quickstart().to_str().unwrap(),
            "--nproc-per-node",
            workers,
            "--set",
            "train.iterations=4",
            "--set",
            &format!("run.dir={:?}", dir.display().to_string()),
            "--set",
            "dist.check_params_every=2",
        ],
        tmp.path(),
    ));
    assert!(
        text.contains(&format!(
            "parameters identical on all {workers} ranks at iteration 4"
        )),
        "{text}"
    );
    assert!(checkpoint(&dir, 4).is_file(), "{text}");
    assert!(!text.contains("restart 1 of"), "{text}");
}

#[test]
fn the_shipped_quickstart_trains_on_two_workers() {
    quickstart_on("2");
}

#[test]
fn the_shipped_quickstart_trains_on_three_workers_with_uneven_shares() {
    // batch_size = 8 over 3 workers: shares of 2, 3 and 3 pairs.
    quickstart_on("3");
}

#[test]
fn experts_that_get_no_token_on_one_rank_only_still_reduce_alike() {
    // 16 experts, one pair per rank: each rank routes its few tokens to a different subset.
    let tmp = tempfile::tempdir().unwrap();
    let exp = tiny(tmp.path(), "sparse", 4, "");
    let text = ok(&launch(
        &[
            exp.to_str().unwrap(),
            "--nproc-per-node",
            "2",
            "--set",
            "train.batch_size=2",
            "--set",
            "model.experts=16",
            "--set",
            "model.top_k=1",
            "--set",
            "model.dispatch=\"sparse\"",
            "--set",
            "dist.check_params_every=1",
        ],
        tmp.path(),
    ));
    assert!(
        text.contains("parameters identical on all 2 ranks at iteration 4"),
        "{text}"
    );
}

#[test]
fn a_validation_pass_longer_than_the_collective_timeout_is_no_failure() {
    // Validation (about 10 s here) outlasts `dist.collective_timeout_s` (4 s), as a first pass on
    // a GPU, compiling its kernels, can: a rank that waited for rank 0's pass would time out.
    // The ranks' passes end within a fraction of that of each other.
    let tmp = tempfile::tempdir().unwrap();
    let exp = tiny(tmp.path(), "val", 6, "");
    let text = ok(&launch(
        &[
            exp.to_str().unwrap(),
            "--nproc-per-node",
            "2",
            "--set",
            "data.synthetic.val_pairs=4000",
            "--set",
            "dist.collective_timeout_s=4",
            "--set",
            "dist.max_restarts=0",
        ],
        tmp.path(),
    ));
    let validated = tmp.path().join("val/metrics.jsonl");
    let records = std::fs::read_to_string(&validated).unwrap_or_default();
    assert_eq!(records.lines().count(), 1, "{text}\n{records}");
    assert!(!text.contains("restart"), "{text}");
}

#[test]
fn a_worker_error_that_a_restart_would_repeat_stops_the_group_at_once() {
    let tmp = tempfile::tempdir().unwrap();
    let exp = tiny(tmp.path(), "fatal", 4, "");
    // One pair for two workers: each worker's loader refuses the configuration.
    let out = launch(
        &[
            exp.to_str().unwrap(),
            "--nproc-per-node",
            "2",
            "--set",
            "train.batch_size=1",
        ],
        tmp.path(),
    );
    let text = failed(&out);
    assert!(text.contains("smaller than the world size 2"), "{text}");
    assert!(
        text.contains("stopped with an error that a restart would repeat"),
        "{text}"
    );
    assert!(!text.contains("restart 1 of"), "{text}");
    let last = text.lines().last().unwrap_or_default();
    assert!(
        last.starts_with("error: training failed: ")
            && last.contains("smaller than the world size"),
        "{text}"
    );
}

#[test]
fn a_run_directory_has_one_owner_and_a_killed_owner_leaves_no_stale_lock() {
    let tmp = tempfile::tempdir().unwrap();
    let exp = tiny(tmp.path(), "owned", 100_000, "");
    let run = tmp.path().join("owned");
    let mut first = spawn_quiet(&[exp.to_str().unwrap()], tmp.path());
    wait_for("the first checkpoint", Duration::from_secs(120), || {
        checkpoint(&run, 4).is_file()
    });
    for args in [
        vec![exp.to_str().unwrap()],
        vec![exp.to_str().unwrap(), "--resume"],
        vec![exp.to_str().unwrap(), "--nproc-per-node", "2", "--resume"],
    ] {
        let text = failed(&launch(&args, tmp.path()));
        let host = gethostname();
        assert!(
            text.contains(&format!(
                "{}: run directory is in use by pid {} on host {host}",
                run.display(),
                first.id()
            )),
            "{args:?}: {text}"
        );
    }
    first.kill().unwrap();
    first.wait().unwrap();
    // The kernel dropped the lock with the process: the run resumes.
    let text = ok(&launch(
        &[
            exp.to_str().unwrap(),
            "--resume",
            "--set",
            "train.stop_after=6",
        ],
        tmp.path(),
    ));
    assert!(text.contains("stopped at iteration"), "{text}");
}

fn gethostname() -> String {
    let out = Command::new("hostname").output().unwrap();
    String::from_utf8_lossy(&out.stdout).trim().to_string()
}

/// `corrmoe-launch` as a terminal starts it: a process group of its own, in the foreground, with
/// the default SIGINT disposition (a shell's background jobs ignore SIGINT; a terminal's Ctrl-C
/// is not ignored).
fn at_a_terminal(args: &[&str], cwd: &Path, log: &Path) -> std::process::Child {
    let mut cmd = command(args, cwd);
    let file = std::fs::File::create(log).unwrap();
    cmd.stdin(Stdio::null())
        .stdout(file.try_clone().unwrap())
        .stderr(file);
    // SAFETY: only async-signal-safe calls between fork and exec.
    unsafe {
        cmd.pre_exec(|| {
            libc::setpgid(0, 0);
            libc::signal(libc::SIGINT, libc::SIG_DFL);
            Ok(())
        });
    }
    spawn(&mut cmd)
}

/// Ctrl-C: the terminal sends SIGINT to the whole foreground process group.
fn ctrl_c(child: &std::process::Child) {
    // SAFETY: plain kill(2) on the group the child leads.
    unsafe { libc::kill(-(child.id() as libc::pid_t), libc::SIGINT) };
}

#[test]
fn ctrl_c_writes_a_checkpoint_and_exits_0_and_a_second_stops_at_once() {
    let tmp = tempfile::tempdir().unwrap();
    for workers in [&[][..], &["--nproc-per-node", "2"]] {
        let name = format!("ctrlc{}", workers.len());
        let exp = tiny(tmp.path(), &name, 100_000, "");
        let run = tmp.path().join(&name);
        let log = tmp.path().join(format!("{name}.log"));
        let mut args = vec![exp.to_str().unwrap()];
        args.extend(workers);
        let mut child = at_a_terminal(&args, tmp.path(), &log);
        wait_for_a_step(&log);
        ctrl_c(&child);
        let status = child.wait().unwrap();
        let text = std::fs::read_to_string(&log).unwrap();
        assert!(status.success(), "{workers:?}: {status}\n{text}");
        let stopped: u64 = text
            .lines()
            .find_map(|l| l.split("stopped at iteration ").nth(1))
            .and_then(|rest| rest.split(';').next()?.parse().ok())
            .unwrap_or_else(|| panic!("no stop line:\n{text}"));
        assert!(checkpoint(&run, stopped).is_file(), "{text}");
    }
    // Twice: the launcher and its workers end at once, without the checkpoint.
    let exp = tiny(tmp.path(), "twice", 100_000, "");
    let log = tmp.path().join("twice.log");
    let args = [exp.to_str().unwrap(), "--nproc-per-node", "2"];
    let mut child = at_a_terminal(&args, tmp.path(), &log);
    wait_for_a_step(&log);
    ctrl_c(&child);
    std::thread::sleep(Duration::from_millis(50));
    ctrl_c(&child);
    let start = Instant::now();
    let status = child.wait().unwrap();
    assert_eq!(
        status.code(),
        Some(130),
        "{}",
        std::fs::read_to_string(&log).unwrap()
    );
    assert!(
        start.elapsed() < Duration::from_secs(5),
        "{:?}",
        start.elapsed()
    );
    // No worker outlives it (their parent-death signal is SIGKILL).
    wait_for("the workers to go", Duration::from_secs(5), || {
        !std::fs::read_dir("/proc").unwrap().flatten().any(|e| {
            std::fs::read(e.path().join("environ")).is_ok_and(|env| {
                env.split(|&b| b == 0)
                    .any(|kv| kv == format!("CORRMOE_LOCK_HOLDER={}", child.id()).as_bytes())
            })
        })
    });
}

/// Every CPU command with burn's default device made unusable (`BURN_DEVICE` naming no backend
/// panics wherever it is used): what a CUDA build meets on a machine without a GPU, where the
/// default device is CUDA. Every tensor must live on the device the command was given.
#[test]
fn every_cpu_command_runs_without_burn_s_default_device() {
    let tmp = tempfile::tempdir().unwrap();
    let cwd = tmp.path();
    let no_default = |args: &[&str]| {
        let mut cmd = command(args, cwd);
        cmd.env("BURN_DEVICE", "none-corrmoe-names-its-devices");
        ok(&run(&mut cmd))
    };
    let exp = tiny(cwd, "nodefault", 8, "");
    let e = exp.to_str().unwrap();
    let run_dir = cwd.join("nodefault");
    let r = run_dir.to_str().unwrap();
    no_default(&[e, "--set", "train.stop_after=4"]);
    no_default(&[e, "--resume"]);
    no_default(&[
        e,
        "--nproc-per-node",
        "2",
        "--set",
        "run.dir=\"nodefault2\"",
    ]);
    no_default(&["info", r]);
    no_default(&["info", e]);
    let dump = cwd.join("pairs.hdf5");
    let d = dump.to_str().unwrap();
    no_default(&[
        "synth", "--out", d, "--pairs", "2", "--n", "96", "--seed", "3",
    ]);
    no_default(&["eval", r, "--data", d, "--ransac"]);
    no_default(&["prune", r, "--input", d, "--output", "pruned.json"]);
    no_default(&["export", r, "--out", "model.safetensors"]);
    no_default(&[
        "prune",
        "model.safetensors",
        "--input",
        d,
        "--output",
        "p2.json",
    ]);
    let mut bench = vec![
        "bench", "--batch", "2", "--n", "96", "--steps", "1", "--warmup", "0",
    ];
    for set in TINY_MODEL {
        bench.extend(["--set", set]);
    }
    no_default(&bench);
    let sweep = cwd.join("sweep.toml");
    let text = std::fs::read_to_string(tiny(cwd, "sw", 2, "")).unwrap()
        + "[sweep]\ngrid = { \"model.experts\" = [2, 3] }\n";
    std::fs::write(&sweep, text).unwrap();
    no_default(&[sweep.to_str().unwrap()]);
    assert!(cwd.join("sw/sweep.json").is_file());
}

/// torchrun from PyTorch (its agent serves its own store on MASTER_PORT): `CORRMOE_TORCHRUN`, or
/// `torchrun` on the PATH. CI installs it (`.ci/run`); elsewhere the test says it was skipped.
fn torchrun() -> Option<PathBuf> {
    if let Some(path) = std::env::var_os("CORRMOE_TORCHRUN") {
        return Some(path.into());
    }
    let found = Command::new("sh")
        .args(["-c", "command -v torchrun"])
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map(|o| PathBuf::from(String::from_utf8_lossy(&o.stdout).trim()));
    if found.is_none() {
        assert!(
            std::env::var_os("CI").is_none(),
            "CI must provide torchrun (.ci/run installs PyTorch)"
        );
        eprintln!("torchrun not found (set CORRMOE_TORCHRUN): test skipped");
    }
    found
}

#[test]
fn torchrun_hosts_the_workers() {
    let Some(torchrun) = torchrun() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let exp = tiny(tmp.path(), "torchrun", 4, "");
    let mut cmd = Command::new(&torchrun);
    cmd.args(["--nproc_per_node", "2", "--no-python"])
        .arg(env!("CARGO_BIN_EXE_corrmoe-launch"))
        .arg(&exp)
        .args(["--device", "cpu", "--set", "dist.check_params_every=2"])
        .current_dir(tmp.path())
        .env_remove("RANK")
        .env_remove("WORLD_SIZE")
        .env_remove("MASTER_PORT");
    let text = ok(&run(&mut cmd));
    assert!(
        text.contains("parameters identical on all 2 ranks at iteration 4"),
        "{text}"
    );
    assert!(
        checkpoint(&tmp.path().join("torchrun"), 4).is_file(),
        "{text}"
    );
}
