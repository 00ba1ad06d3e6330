//! End-to-end checks of `corrmoe-launch` as a user runs it, on CPU with tiny configurations.

mod common;

use common::*;

#[test]
fn info_prints_the_paper_parameter_count() {
    let text = ok(&launch(&["info", "experiments/yfcc.toml"], &repo()));
    assert!(text.contains("parameters: 9961319"), "{text}");
    assert!(text.contains("stack_depth = 4"), "{text}");
    let text = ok(&launch(
        &["info", "experiments/yfcc.toml", "--set", "model.width=128"],
        &repo(),
    ));
    assert!(text.contains("parameters: 3619943"), "{text}");
    let text = failed(&launch(
        &["info", "experiments/yfcc.toml", "--set", "model.top_k=4"],
        &repo(),
    ));
    assert!(text.contains("model.top_k"), "{text}");
}

#[test]
fn a_run_trains_writes_checkpoints_tensorboard_and_metrics() {
    let tmp = tempfile::tempdir().unwrap();
    let exp = tiny(tmp.path(), "run", 12, "");
    let text = ok(&launch(&[exp.to_str().unwrap()], tmp.path()));
    let run = tmp.path().join("run");
    assert!(run.join("config.resolved.toml").is_file());
    let ckpts: Vec<_> = std::fs::read_dir(run.join("checkpoints"))
        .unwrap()
        .flatten()
        .map(|e| e.file_name())
        .collect();
    assert!(
        ckpts.iter().any(|n| n == "ckpt-000000012.corrmoe"),
        "{ckpts:?}"
    );
    assert!(ckpts.iter().any(|n| n == "best.corrmoe"), "{ckpts:?}");
    let tb: Vec<_> = std::fs::read_dir(run.join("tb"))
        .unwrap()
        .flatten()
        .collect();
    assert!(
        tb.iter()
            .any(|e| e.file_name().to_string_lossy().contains("tfevents"))
    );
    let metrics = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    assert_eq!(metrics.lines().count(), 2, "validation at 6 and 12");
    assert!(text.contains("validation @ 12"), "{text}");
    let info = ok(&launch(&["info", run.to_str().unwrap()], tmp.path()));
    assert!(info.contains("iteration: 12"), "{info}");
}

#[test]
fn resume_is_bit_identical_to_an_uninterrupted_run() {
    let tmp = tempfile::tempdir().unwrap();
    let straight = tiny(tmp.path(), "straight", 10, "");
    ok(&launch(&[straight.to_str().unwrap()], tmp.path()));
    let split = tiny(tmp.path(), "split", 10, "stop_after = 5");
    let text = ok(&launch(&[split.to_str().unwrap()], tmp.path()));
    assert!(text.contains("stopped at iteration 5"), "{text}");
    ok(&launch(
        &[
            split.to_str().unwrap(),
            "--resume",
            "--set",
            "train.stop_after=10",
        ],
        tmp.path(),
    ));
    assert_eq!(
        digest(&tmp.path().join("straight"), tmp.path()),
        digest(&tmp.path().join("split"), tmp.path())
    );
    // a fresh start in a directory with checkpoints is refused, so is a resume that changes the model
    let text = failed(&launch(&[split.to_str().unwrap()], tmp.path()));
    assert!(text.contains("--resume"), "{text}");
    let text = failed(&launch(
        &[
            split.to_str().unwrap(),
            "--resume",
            "--set",
            "model.experts=2",
        ],
        tmp.path(),
    ));
    assert!(text.contains("model.experts"), "{text}");
}

#[test]
fn resume_without_a_checkpoint_says_so_and_must_refuses() {
    let tmp = tempfile::tempdir().unwrap();
    let exp = tiny(tmp.path(), "fresh", 4, "");
    let e = exp.to_str().unwrap();
    // A job chain that demands a checkpoint fails at once, naming the directory, and trains nothing.
    let text = failed(&launch(&[e, "--resume=must"], tmp.path()));
    let dir = tmp.path().join("fresh");
    assert!(
        text.contains(&format!(
            "{}: --resume=must, but the run directory holds no checkpoint",
            dir.display()
        )),
        "{text}"
    );
    assert!(
        !dir.join("checkpoints").exists(),
        "a refused resume wrote checkpoints"
    );
    // Plain --resume starts, in one unmistakable line (what restarts before a checkpoint need);
    // given twice (a launcher restart appends it) the last wins.
    let text = ok(&launch(&[e, "--resume", "--resume"], tmp.path()));
    assert!(
        text.contains("holds no checkpoint, so this starts a NEW run at iteration 0"),
        "{text}"
    );
    let text = ok(&launch(
        &[e, "--resume=must", "--set", "train.iterations=6"],
        tmp.path(),
    ));
    assert!(!text.contains("NEW run"), "{text}");
    assert!(ok(&launch(&["info", dir.to_str().unwrap()], tmp.path())).contains("iteration: 6"));
}

#[test]
fn a_missing_training_dump_is_one_line_naming_file_key_and_remedy() {
    let tmp = tempfile::tempdir().unwrap();
    let exp = repo().join("experiments/yfcc.toml");
    let text = failed(&launch(
        &[
            exp.to_str().unwrap(),
            "--device",
            "cpu",
            "--set",
            "run.dir=\"r\"",
        ],
        tmp.path(),
    ));
    let line = "data/yfcc-sift-2000-train.hdf5 (set by data.train): no such file; make one";
    assert_eq!(text.matches(line).count(), 1, "{text}");
    assert!(
        text.contains("corrmoe-launch dump") && !text.contains("H5Fopen"),
        "{text}"
    );
}

#[test]
fn corrupted_or_truncated_checkpoints_are_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let exp = tiny(tmp.path(), "c", 4, "");
    ok(&launch(&[exp.to_str().unwrap()], tmp.path()));
    let ck = tmp.path().join("c/checkpoints/ckpt-000000004.corrmoe");
    let bytes = std::fs::read(&ck).unwrap();
    let bad = tmp.path().join("flipped.corrmoe");
    let mut flipped = bytes.clone();
    let mid = flipped.len() / 2;
    flipped[mid] ^= 0x40;
    std::fs::write(&bad, &flipped).unwrap();
    let text = failed(&launch(&["info", bad.to_str().unwrap()], tmp.path()));
    assert!(
        text.contains("corrupted") && text.contains("flipped.corrmoe"),
        "{text}"
    );
    let cut = tmp.path().join("cut.corrmoe");
    std::fs::write(&cut, &bytes[..bytes.len() / 3]).unwrap();
    let text = failed(&launch(&["info", cut.to_str().unwrap()], tmp.path()));
    assert!(
        text.contains("cut.corrmoe") && (text.contains("truncated") || text.contains("corrupted")),
        "{text}"
    );
}

#[test]
fn eval_on_the_real_pairs_fixture_prints_and_writes_the_metrics() {
    let tmp = tempfile::tempdir().unwrap();
    let exp = tiny(tmp.path(), "e", 4, "");
    ok(&launch(&[exp.to_str().unwrap()], tmp.path()));
    let json = tmp.path().join("eval.json");
    let data = fixture();
    let plot = tmp.path().join("curves.png");
    let mut first = vec![
        "eval",
        "e",
        "--data",
        data.to_str().unwrap(),
        "--json",
        json.to_str().unwrap(),
        "--ransac",
    ];
    if cfg!(feature = "vision") {
        first.extend(["--plot", plot.to_str().unwrap()]);
    }
    let text = ok(&launch(&first, tmp.path()));
    assert!(text.contains("AUC"), "{text}");
    // the direct path says how its E-hat was made
    let estimator =
        "the network's weighted eight-point in normalised coordinates as given, unrefined";
    assert!(text.contains(estimator), "{text}");
    if cfg!(feature = "vision") {
        // The baseline's curve, the model's direct one and its RANSAC one.
        let counts = curve_pixels(&std::fs::read(&plot).unwrap());
        assert!(counts.iter().all(|&c| c > 100), "curve pixels {counts:?}");
    }
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(v["direct_estimator"], estimator);
    assert_eq!(v["pairs"], 40);
    assert_eq!(v["auc"].as_array().unwrap().len(), 3);
    assert_eq!(v["map"].as_array().unwrap().len(), 3);
    for key in ["precision", "recall", "f1", "scenes", "ransac"] {
        assert!(!v[key].is_null(), "{key} missing in {v}");
    }
    assert!(
        !v["scenes"].as_array().unwrap().is_empty(),
        "per-scene table: {v}"
    );
    // an evaluation setting changed from the command line: a looser inlier threshold recalls more
    let looser = tmp.path().join("looser.json");
    let args = |extra: &[&str]| {
        let mut a = vec!["eval", "e", "--data", data.to_str().unwrap()];
        a.extend(extra);
        a.iter().map(|s| s.to_string()).collect::<Vec<_>>()
    };
    let run = |a: Vec<String>| {
        launch(
            &a.iter().map(String::as_str).collect::<Vec<_>>(),
            tmp.path(),
        )
    };
    let text = ok(&run(args(&[
        "--set",
        "eval.inlier_threshold=1e-2",
        "--json",
        looser.to_str().unwrap(),
    ])));
    assert!(text.contains("y_hat < 1e-2"), "{text}");
    let w: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&looser).unwrap()).unwrap();
    assert!(
        w["recall"].as_f64() > v["recall"].as_f64(),
        "{w} against {v}"
    );
    assert_eq!(
        w["auc"], v["auc"],
        "the pose does not use the inlier threshold"
    );
    let text = failed(&run(args(&["--set", "model.experts=4"])));
    assert!(
        text.contains("model.experts=4") && text.contains("eval.*"),
        "{text}"
    );
    let text = failed(&run(args(&["--set", "eval.pose_threshold=-1"])));
    assert!(text.contains("eval.pose_threshold"), "{text}");
    // the solver for E-hat and its refinement have no parameters: another one gives another
    // E-hat, so other y_hat; an unknown one is named
    for (key, other, unknown) in [
        ("model.eight_point", "hartley", "fancy"),
        ("model.refine", "sampson", "newton"),
    ] {
        let json = tmp.path().join(format!("{other}.json"));
        let set = format!("{key}=\"{other}\"");
        ok(&run(args(&[
            "--set",
            &set,
            "--json",
            json.to_str().unwrap(),
        ])));
        let h: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
        assert_ne!(h["precision"], v["precision"], "{key}: {h} against {v}");
        let text = failed(&run(args(&["--set", &format!("{key}=\"{unknown}\"")])));
        let leaf = key.rsplit('.').next().unwrap();
        assert!(text.contains(leaf) && text.contains(unknown), "{text}");
    }
}

/// `--seeds`: each seed's AUC is the one `--seed` alone gives, their mean is reported, and the
/// rest of the result is the first seed's; a model's direct pose has nothing to seed.
#[test]
fn eval_over_seeds_gives_each_seeds_auc_and_their_mean() {
    let tmp = tempfile::tempdir().unwrap();
    let data = fixture();
    let eval = |extra: &[&str], name: &str| -> serde_json::Value {
        let json = tmp.path().join(name);
        let mut args = vec![
            "eval",
            "--baseline",
            "ransac",
            "--data",
            data.to_str().unwrap(),
        ];
        args.extend(["--json", json.to_str().unwrap()]);
        args.extend(extra);
        ok(&launch(&args, tmp.path()));
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap()
    };
    let both = eval(&["--seeds", "2"], "both.json");
    let second = eval(&["--seed", "1"], "second.json");
    let runs = &both["seed_runs"];
    assert_eq!(runs["path"], "direct");
    assert_eq!(runs["seeds"], serde_json::json!([0, 1]));
    assert_eq!(runs["auc"][0], both["auc"]);
    assert_eq!(runs["auc"][1], second["auc"]);
    assert_ne!(
        runs["auc"][0], runs["auc"][1],
        "the two seeds should differ here"
    );
    assert!(second.get("seed_runs").is_none(), "{second}");
    for k in 0..3 {
        let auc = |i: usize| runs["auc"][i][k].as_f64().unwrap();
        let mean = runs["mean"][k].as_f64().unwrap();
        assert!((mean - (auc(0) + auc(1)) / 2.0).abs() < 1e-9, "{runs}");
        assert_eq!(runs["min"][k].as_f64().unwrap(), auc(0).min(auc(1)));
        assert_eq!(runs["max"][k].as_f64().unwrap(), auc(0).max(auc(1)));
    }
    let model = repo().join("models/corrmoe-compact-real.safetensors");
    let text = failed(&launch(
        &[
            "eval",
            model.to_str().unwrap(),
            "--data",
            data.to_str().unwrap(),
            "--seeds",
            "2",
        ],
        tmp.path(),
    ));
    assert!(
        text.contains("--seeds 2") && text.contains("--ransac"),
        "{text}"
    );
}

#[test]
fn the_ransac_baseline_has_the_same_format() {
    let tmp = tempfile::tempdir().unwrap();
    let json = tmp.path().join("b.json");
    let data = fixture();
    ok(&launch(
        &[
            "eval",
            "--baseline",
            "ransac",
            "--data",
            data.to_str().unwrap(),
            "--json",
            json.to_str().unwrap(),
        ],
        tmp.path(),
    ));
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(v["method"], "ransac-baseline");
    assert_eq!(
        v["direct_estimator"],
        "corrmoe's RANSAC on all matches, 3 px"
    );
    assert!(v["auc"][2].as_f64().unwrap() > 48.0, "{}", v["auc"]);
    // --plot: the baseline's curve alone.
    let plot = tmp.path().join("b.png");
    let args = [
        "eval",
        "--baseline",
        "ransac",
        "--data",
        data.to_str().unwrap(),
        "--plot",
        plot.to_str().unwrap(),
    ];
    if cfg!(feature = "vision") {
        ok(&launch(&args, tmp.path()));
        let [baseline, direct, ransac] = curve_pixels(&std::fs::read(&plot).unwrap());
        assert!(
            baseline > 100 && direct == 0 && ransac == 0,
            "curve pixels {:?}",
            [baseline, direct, ransac]
        );
    } else {
        let text = failed(&launch(&args, tmp.path()));
        assert!(text.contains("--features vision"), "{text}");
        assert!(!plot.exists());
    }
    // A plot that is not a .png is refused before any work, naming the flag; nothing is written.
    let (bad, json) = (tmp.path().join("b.jpg"), tmp.path().join("c.json"));
    let text = failed(&launch(
        &[
            "eval",
            "--baseline",
            "ransac",
            "--data",
            data.to_str().unwrap(),
            "--json",
            json.to_str().unwrap(),
            "--plot",
            bad.to_str().unwrap(),
        ],
        tmp.path(),
    ));
    assert!(text.contains("--plot") && text.contains("b.jpg"), "{text}");
    assert!(
        !text.contains("AUC") && !bad.exists() && !json.exists(),
        "{text}"
    );
    let text = failed(&launch(
        &["eval", "--baseline", "ransac", "--data", "missing.hdf5"],
        tmp.path(),
    ));
    assert!(text.contains("missing.hdf5"), "{text}");
}

/// Pixels of an `eval --plot` picture in each of its first three curves' colours (RGB): the
/// baseline's, a model's direct and its RANSAC curve.
fn curve_pixels(png: &[u8]) -> [usize; 3] {
    let (w, h, _, pixels) = decode_png(png);
    assert_eq!(w, 900, "the plot's width");
    assert!((500..900).contains(&h), "the plot's height: {h}");
    let near = |c: [u8; 3]| {
        pixels
            .chunks(3)
            .filter(|p| p.iter().zip(c).all(|(a, b)| a.abs_diff(b) < 12))
            .count()
    };
    [[31, 119, 180], [255, 127, 14], [44, 160, 44]].map(near)
}

#[test]
fn synth_writes_a_dump_that_reads_back() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("s.hdf5");
    let text = ok(&launch(
        &[
            "synth",
            "--out",
            out.to_str().unwrap(),
            "--pairs",
            "3",
            "--n",
            "200",
            "--outlier-ratio",
            "0.4",
            "--seed",
            "5",
        ],
        tmp.path(),
    ));
    assert!(text.contains("wrote 3 pairs"), "{text}");
    let (len, pair) = with_hdf5(|| {
        let dump = corrmoe_data::Dump::open(&out, 8).unwrap();
        (dump.len(), dump.read_pair(0).unwrap())
    });
    assert_eq!(len, 3);
    assert_eq!(pair.xs.len(), 200);
    assert!(
        (pair.inlier_ratio() - 0.6).abs() < 0.1,
        "{}",
        pair.inlier_ratio()
    );
}

/// `--set` overrides that shrink the paper's model (the default of `bench` and `check`).

#[test]
fn bench_prints_its_table_and_json_with_overrides_on_the_default_model() {
    let tmp = tempfile::tempdir().unwrap();
    let mut args = vec![
        "bench", "--batch", "2", "--n", "64", "--steps", "1", "--warmup", "1", "--json", "b.json",
    ];
    for set in TINY_MODEL.iter().chain(&["model.dispatch=\"dense\""]) {
        args.extend(["--set", set]);
    }
    let text = ok(&launch(&args, tmp.path()));
    for row in [
        "| train step (fwd+loss+bwd+reduce+adam) |",
        "| infer (B=1) |",
        "| - the closing sync's wait for the device |",
        "| prune (B=2",
        // each step is reported as it ends, so a long first (compiling) step is not silent
        "bench: train 1/2 (warm-up):",
        "bench: train 2/2:",
        "bench: infer 2/2:",
        "bench: prune 2/2:",
    ] {
        assert!(text.contains(row), "{row} in\n{text}");
    }
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(tmp.path().join("b.json")).unwrap()).unwrap();
    assert!(json["train_ms"].as_f64().unwrap() > 0.0, "{json}");
    assert!(json["prune_pairs_per_s"].as_f64().unwrap() > 0.0, "{json}");
    assert!(
        json["train_closing_sync_ms"].as_f64().unwrap() >= 0.0,
        "{json}"
    );
    assert_eq!(json["losses"].as_array().unwrap().len(), 1);
    let bad = failed(&launch(
        &["bench", "--set", "model.dispatch=\"fast\""],
        tmp.path(),
    ));
    assert!(bad.contains("model.dispatch"), "{bad}");
    // a GPU this build (or, in a CUDA build, this machine) lacks: the key and the way out
    let no_gpu = failed(&launch(&["bench", "--device", "cuda"], tmp.path()));
    assert!(
        no_gpu.contains("run.device = \"cuda:0\"") && no_gpu.contains("--device cpu"),
        "{no_gpu}"
    );
}

#[test]
fn check_compares_outputs_loss_and_gradients_with_the_cpu() {
    // the CPU against itself: every compared quantity is present and passes
    let tmp = tempfile::tempdir().unwrap();
    assert_check_passes(command(&check_args("cpu"), tmp.path()));
}

fn check_args(device: &str) -> Vec<&str> {
    let mut args = vec!["check", "--device", device, "--batch", "2", "--n", "64"];
    for set in TINY_MODEL {
        args.extend(["--set", set]);
    }
    args
}

/// Every quantity `check` compares is in its table, compared (not skipped) and within tolerance;
/// returns what it printed.
fn assert_check_passes(mut cmd: std::process::Command) -> String {
    let text = ok(&run(&mut cmd));
    for row in [
        "| kNN graph of the input (k=9), neighbour distances |",
        "| stage 1 logits w0 |",
        "| stage 2 logits w1 |",
        "| E-hat (1 - |cos|, worst pair) |",
        "| training loss |",
        "| gradient of every parameter |",
    ] {
        let line = text.lines().find(|l| l.starts_with(row));
        assert!(
            line.is_some_and(|l| l.ends_with("| ok |")),
            "{row} in\n{text}"
        );
    }
    // shown, not judged: the fraction of neighbour indices that differ
    assert!(
        text.lines().any(
            |l| l.starts_with("| kNN graph of the input (k=9), indices differing |")
                && l.ends_with("| information |")
        ),
        "{text}"
    );
    assert!(text.contains("check passed"), "{text}");
    text
}

/// The GPU code path (burn-cubecl and its kernel fusion, which CUDA shares with wgpu) against the
/// CPU, over Mesa's lavapipe (a Vulkan driver on the CPU): the comparison that found the kNN and
/// order-aware filter bugs of the GPU path, kept as a test so that a model change cannot bring
/// such a bug back unseen. Needs the `wgpu` feature and `mesa-vulkan-drivers` (.ci/run has both).
#[cfg(feature = "wgpu")]
#[test]
fn check_on_the_gpu_code_path_over_lavapipe_agrees_with_the_cpu() {
    let tmp = lavapipe_dir();
    let mut cmd = command(&check_args("wgpu"), tmp.path());
    cmd.env("CUBECL_WGPU_DEFAULT_DEVICE", "Cpu")
        .env("RUST_LOG", "info,cubecl_wgpu=debug");
    let text = assert_check_passes(cmd);
    assert!(text.contains("wgpu: the first steps compile"), "{text}");
    // cubecl's own log records reach the log, with their source (the adapter request's flags)
    assert!(
        text.lines().any(|l| l.contains("cubecl_wgpu::runtime")),
        "no cubecl log record under RUST_LOG=cubecl_wgpu=debug in\n{text}"
    );
}

/// A working directory for a cold run over lavapipe. cubecl reads cubecl.toml from it: in a build
/// with `autotune`, the least autotuning there is (one sample per candidate, no persistent cache)
/// takes the cold run of `check` from 11.5 to 4.5 minutes.
#[cfg(feature = "wgpu")]
fn lavapipe_dir() -> tempfile::TempDir {
    let tmp = tempfile::tempdir().unwrap();
    std::fs::write(
        tmp.path().join("cubecl.toml"),
        "[autotune]\nlevel = \"minimal\"\ndisable_cache = true\n\
         [autotune.bench]\nmin_samples = 1\nmax_samples = 1\nadaptive = false\n",
    )
    .unwrap();
    tmp
}

/// A training step at fixed B and N compiles and tunes nothing once warm: otherwise a GPU spends
/// every step compiling (the sparse dispatch and the host-drawn PMix did, docs/performance.md).
/// `bench` counts both from cubecl's own logs and fails when a timed step compiled or tuned; the
/// first step's count shows that the counting works. About 5 minutes on 2 cores.
#[cfg(feature = "wgpu")]
#[test]
fn bench_over_lavapipe_compiles_and_tunes_nothing_after_the_warm_up() {
    let tmp = lavapipe_dir();
    let mut args = vec![
        "bench", "--device", "wgpu", "--batch", "2", "--n", "64", "--steps", "2", "--warmup", "3",
        "--blocks", "8",
    ];
    for set in TINY_MODEL {
        args.extend(["--set", set]);
    }
    let mut cmd = command(&args, tmp.path());
    cmd.env("CUBECL_WGPU_DEFAULT_DEVICE", "Cpu");
    let text = ok(&run(&mut cmd));
    assert!(
        text.contains("kernels compiled in timed steps: 0, autotune runs: 0"),
        "{text}"
    );
    let first = text
        .lines()
        .find(|l| l.starts_with("bench: train 1/5 (warm-up):"))
        .unwrap_or_else(|| panic!("no first training step in\n{text}"));
    let compiled: usize = first
        .split(", ")
        .find_map(|p| p.strip_suffix(" kernels compiled")?.parse().ok())
        .unwrap_or_else(|| panic!("no kernel count in {first}"));
    assert!(compiled > 100, "{first}");
    // the host's side of each step: the main thread's CPU time and fusion's operations
    let ops: usize = text
        .lines()
        .find_map(|l| l.strip_prefix("operations per training step: "))
        .and_then(|l| l.split(' ').next()?.parse().ok())
        .unwrap_or_else(|| panic!("no operation count in\n{text}"));
    assert!(ops > 1000, "{ops} operations per step in\n{text}");
    assert!(first.contains("ms main thread"), "{first}");
    assert!(first.contains("ms fusion's server"), "{first}");
    // --blocks: the kinds of block fusion's server spent the most time in, the operations of
    // corrmoe's own (linear layers, norms, flow attention: `Custom`) among them
    let table = text
        .split_once("fusion's blocks by kind")
        .unwrap_or_else(|| panic!("no table of blocks in\n{text}"))
        .1;
    // the rows after the header (`|---|..` does not end in " |")
    let rows: Vec<&str> = table
        .lines()
        .filter(|l| l.ends_with(" |"))
        .skip(1)
        .collect();
    assert!(rows.len() == 8, "{rows:?}");
    assert!(rows.iter().any(|r| r.ends_with("| Custom |")), "{rows:?}");
}

/// `bench --products` over lavapipe: one row per routine and product, cubek's default timed on
/// each of the network's six largest products (lavapipe has no tensor cores: the others decline).
#[cfg(feature = "wgpu")]
#[test]
fn bench_products_times_cubeks_routines_on_the_networks_products() {
    let tmp = lavapipe_dir();
    let args = [
        "bench",
        "--device",
        "wgpu",
        "--products",
        "--batch",
        "1",
        "--n",
        "64",
        "--steps",
        "1",
    ];
    let mut cmd = command(&args, tmp.path());
    cmd.env("CUBECL_WGPU_DEFAULT_DEVICE", "Cpu");
    let text = ok(&run(&mut cmd));
    let timed: Vec<&str> = text
        .lines()
        .filter(|l| l.contains("| default (cubek's Auto) |"))
        .collect();
    assert_eq!(timed.len(), 6, "{text}");
    for row in timed {
        let ms: f64 = row
            .split(" | ")
            .nth(4)
            .and_then(|c| c.parse().ok())
            .unwrap_or_else(|| panic!("no time in {row}"));
        assert!(ms > 0.0, "{row}");
    }
    // the edge layer's weight gradient is a batched product over the rows' groups
    assert!(
        text.contains("| edge layer's weight gradient | [24, 128, 24] | [24, 24, 128] |"),
        "{text}"
    );
}
