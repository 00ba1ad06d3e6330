//! What the CLI tests share: running `corrmoe-launch`, checking its exit, tiny experiments.
#![allow(dead_code)] // each test file uses its own subset

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};

pub fn launch(args: &[&str], cwd: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_corrmoe-launch"))
        .args(args)
        .current_dir(cwd)
        .env_remove("RANK")
        .env_remove("WORLD_SIZE")
        .output()
        .expect("corrmoe-launch runs")
}

/// `corrmoe-launch args` in the background, its output discarded.
pub fn spawn_quiet(args: &[&str], cwd: &Path) -> Child {
    Command::new(env!("CARGO_BIN_EXE_corrmoe-launch"))
        .args(args)
        .current_dir(cwd)
        .env_remove("RANK")
        .env_remove("WORLD_SIZE")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("corrmoe-launch starts")
}

pub fn ok(out: &Output) -> String {
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success(), "corrmoe-launch failed:\n{text}");
    text
}

pub fn failed(out: &Output) -> String {
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        !out.status.success(),
        "corrmoe-launch should have failed:\n{text}"
    );
    text
}

pub fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

pub fn fixture() -> PathBuf {
    repo().join("../shared/data/realpairs/temple_ring-sift-2000-test.hdf5")
}

/// A tiny experiment that trains on synthetic data in seconds.
pub fn tiny(dir: &Path, name: &str, iterations: u64, extra: &str) -> PathBuf {
    let text = format!(
        r#"
[run]
name = "{name}"
dir = "{dir}/{name}"
device = "cpu"
[data]
source = "synthetic"
n = 96
prefetch = 2
[data.synthetic]
train_pairs = 32
val_pairs = 4
outlier_ratio = 0.5
[model]
channels = 8
clusters = 4
width = 16
stack_depth = 1
heads = 2
stem_resblocks = 1
[train]
iterations = {iterations}
batch_size = 4
checkpoint_every = 4
val_every = 6
log_every = 2
ess_start = 4
lr_decay_every = 5
{extra}
"#,
        dir = dir.display()
    );
    let path = dir.join(format!("{name}.toml"));
    std::fs::write(&path, text).unwrap();
    path
}

pub fn digest(run: &Path, cwd: &Path) -> String {
    let text = ok(&launch(&["info", run.to_str().unwrap()], cwd));
    text.lines()
        .find_map(|l| l.strip_prefix("param-digest: "))
        .expect("digest line")
        .to_string()
}
