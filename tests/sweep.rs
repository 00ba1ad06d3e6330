//! Sweeps as a user runs them: `corrmoe-launch <file with [sweep]>`, interrupted and re-run,
//! then `corrmoe-launch summary`.

mod common;

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use common::*;

const GRID: &str = r#"
[sweep]
grid = { "model.experts" = [2, 3], "model.stack_depth" = [1, 2] }
"#;

fn sweep_file(dir: &Path, name: &str) -> PathBuf {
    let path = tiny(dir, name, 12, "");
    let text = std::fs::read_to_string(&path).unwrap() + GRID;
    std::fs::write(&path, text).unwrap();
    path
}

fn manifest(dir: &Path) -> serde_json::Value {
    std::fs::read_to_string(dir.join("sweep.json"))
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or_default()
}

fn statuses(dir: &Path) -> Vec<String> {
    manifest(dir)["members"]
        .as_array()
        .map(|m| {
            m.iter()
                .map(|e| e["status"].as_str().unwrap_or("").to_string())
                .collect()
        })
        .unwrap_or_default()
}

#[test]
fn an_interrupted_sweep_resumes_and_the_summary_has_every_member() {
    let tmp = tempfile::tempdir().unwrap();
    let file = sweep_file(tmp.path(), "grid");
    let dir = tmp.path().join("grid");
    let info = ok(&launch(&["info", file.to_str().unwrap()], tmp.path()));
    for name in [
        "experts-2_stack_depth-1",
        "experts-2_stack_depth-2",
        "experts-3_stack_depth-1",
        "experts-3_stack_depth-2",
    ] {
        assert!(info.contains(name), "{name} not listed:\n{info}");
    }

    let mut child = spawn_quiet(&[file.to_str().unwrap()], tmp.path());
    // Stop the sweep (as SLURM would, with SIGTERM) once the first member is finished and the
    // second has a checkpoint.
    let deadline = Instant::now() + Duration::from_secs(300);
    loop {
        assert!(
            Instant::now() < deadline,
            "sweep made no progress: {:?}",
            statuses(&dir)
        );
        let second = dir.join("experts-2_stack_depth-2/checkpoints/ckpt-000000004.corrmoe");
        if statuses(&dir).first().is_some_and(|s| s == "finished") && second.is_file() {
            break;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    assert!(child.wait().unwrap().success());
    let after_stop = statuses(&dir);
    assert_eq!(after_stop[0], "finished", "{after_stop:?}");
    assert_eq!(after_stop[1], "interrupted", "{after_stop:?}");
    assert!(
        after_stop[2..].iter().all(|s| s == "pending"),
        "{after_stop:?}"
    );

    let text = ok(&launch(&[file.to_str().unwrap()], tmp.path()));
    assert!(text.contains("4 members"), "{text}");
    assert!(text.contains("(1 finished)"), "{text}");
    assert!(
        statuses(&dir).iter().all(|s| s == "finished"),
        "{:?}",
        statuses(&dir)
    );
    // The interrupted member resumed from its checkpoint rather than starting over.
    let log = std::fs::read_to_string(dir.join("experts-2_stack_depth-2/train.log")).unwrap();
    assert!(log.contains("stop requested; checkpoint written"), "{log}");
    assert_eq!(log.matches("iter       2/12").count(), 1, "{log}");

    // A re-run of a finished sweep does nothing.
    let text = ok(&launch(&[file.to_str().unwrap()], tmp.path()));
    assert!(text.contains("(4 finished)"), "{text}");

    let table = ok(&launch(&["summary", dir.to_str().unwrap()], tmp.path()));
    let rows: Vec<&str> = table.lines().filter(|l| l.contains("experts-")).collect();
    assert_eq!(rows.len(), 4, "{table}");
    assert!(rows.iter().all(|r| r.contains("finished")), "{table}");
    let csv = std::fs::read_to_string(dir.join("summary.csv")).unwrap();
    assert_eq!(csv.lines().count(), 5, "{csv}");
    assert!(dir.join("summary.md").is_file());
    for member in ["experts-3_stack_depth-2", "experts-2_stack_depth-1"] {
        assert!(dir.join(member).join("tb").is_dir());
    }
}

#[test]
fn a_bad_sweep_key_is_rejected_before_anything_runs() {
    let tmp = tempfile::tempdir().unwrap();
    let file = sweep_file(tmp.path(), "bad");
    let text = failed(&launch(
        &[
            file.to_str().unwrap(),
            "--set",
            r#"sweep.grid={"model.expert"=[2,3]}"#,
        ],
        tmp.path(),
    ));
    assert!(text.contains("model.expert"), "{text}");
    assert!(!tmp.path().join("bad").exists(), "something ran");
}

#[test]
fn a_slurm_array_task_runs_its_member_alone() {
    let tmp = tempfile::tempdir().unwrap();
    let file = sweep_file(tmp.path(), "array");
    let dir = tmp.path().join("array");
    let member = |task: &str| {
        run(command(&[file.to_str().unwrap()], tmp.path()).env("SLURM_ARRAY_TASK_ID", task))
    };
    let out = member("2");
    let text = ok(&out);
    assert!(
        text.contains("sweep member 2 of 4: experts-3_stack_depth-1"),
        "{text}"
    );
    let ran: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .flatten()
        .filter(|e| e.path().join("checkpoints").is_dir())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(ran, ["experts-3_stack_depth-1"], "{text}");
    assert!(failed(&member("4")).contains("the sweep has 4 members"));
}
