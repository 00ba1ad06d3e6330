use std::path::{Path, PathBuf};

use corrmoe_config::{
    ConfigError, DataSource, DeviceSpec, Experiment, Gate, Loader, ModelConfig, Split, SweepConfig,
    model_diff,
};

fn experiments() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../experiments")
}

/// A loader that sees no process environment, so tests never depend on the shell.
fn clean() -> Loader {
    Loader::with_env(Vec::<(String, String)>::new())
}

fn write(dir: &tempfile::TempDir, name: &str, text: &str) -> PathBuf {
    let p = dir.path().join(name);
    std::fs::write(&p, text).unwrap();
    p
}

fn sets(s: &[&str]) -> Vec<String> {
    s.iter().map(|s| s.to_string()).collect()
}

/// Loads `text` from a temp file with `--set` strings; returns the error and the file path.
fn load_err(text: &str, set: &[&str]) -> (ConfigError, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let p = write(&dir, "exp.toml", text);
    let e = clean().set(&sets(set)).load(&p).unwrap_err();
    (e, p)
}

fn assert_names(e: &ConfigError, file: &Path, key: &str) {
    assert_eq!(e.key(), Some(key), "{e}");
    assert_eq!(e.file(), file, "{e}");
    let msg = e.to_string();
    assert!(msg.contains(&file.display().to_string()), "{msg}");
    assert!(msg.contains(key), "{msg}");
}

// ---- shipped files -------------------------------------------------------------------------

#[test]
fn shipped_experiments_load_and_validate() {
    let mut n = 0;
    for entry in std::fs::read_dir(experiments()).unwrap() {
        let p = entry.unwrap().path();
        if p.extension().is_some_and(|e| e == "toml") {
            let exp = clean()
                .load(&p)
                .unwrap_or_else(|e| panic!("{}: {e}", p.display()));
            if exp.sweep.is_some() {
                clean().load_sweep(&p).unwrap();
            }
            n += 1;
        }
    }
    assert!(
        n >= 4,
        "expected the four shipped experiment files, found {n}"
    );
}

#[test]
fn yfcc_and_sun3d_are_the_paper_config() {
    for (file, name, stem) in [
        ("yfcc.toml", "yfcc", "yfcc"),
        ("sun3d.toml", "sun3d", "sun3d"),
    ] {
        let exp = clean().load(&experiments().join(file)).unwrap();
        let mut paper = Experiment::default();
        paper.run.name = name.into();
        paper.run.dir = PathBuf::from("runs").join(name);
        paper.data.train = Some(format!("data/{stem}-sift-2000-train.hdf5").into());
        paper.data.val = Some(format!("data/{stem}-sift-2000-val.hdf5").into());
        paper.data.test = Some(format!("data/{stem}-sift-2000-test.hdf5").into());
        // The papers' RANSAC: 1e-3 in normalised coordinates, at most 10,000 samples, unguided.
        paper.eval.ransac_protocol = corrmoe_config::RansacProtocol::Normalised;
        paper.eval.ransac_max_iters = 10_000;
        paper.eval.ransac_guided = false;
        assert_eq!(exp, paper, "{file} drifted from the defaults");
    }
}

#[test]
fn quickstart_is_small_and_synthetic() {
    let exp = clean()
        .load(&experiments().join("quickstart.toml"))
        .unwrap();
    assert_eq!(exp.run.device_spec().unwrap(), DeviceSpec::Cpu);
    assert_eq!(exp.data.source, DataSource::Synthetic);
    assert_eq!(exp.data.dump_path(Split::Train).unwrap(), None);
    let m = &exp.model;
    assert_eq!(
        (
            m.channels,
            m.clusters,
            m.width,
            m.stack_depth,
            m.experts,
            m.top_k,
            m.heads
        ),
        (32, 16, 64, 2, 3, 1, 4)
    );
    assert_eq!(
        (m.stem_resblocks, exp.data.n, m.k.clone()),
        (1, 256, vec![9, 6])
    );
    let t = &exp.train;
    assert_eq!((t.batch_size, t.iterations), (8, 300));
    assert_eq!(
        (t.checkpoint_every, t.val_every, t.log_every),
        (100, 100, 10)
    );
    assert_eq!((t.ess_start, t.lr_decay_every), (100, 100));
}

// ---- defaults ------------------------------------------------------------------------------

#[test]
fn defaults_are_the_papers() {
    let e = Experiment::from_toml_str("").unwrap();
    assert_eq!(e, Experiment::default());
    assert_eq!(e.run.name, "corrmoe");
    assert_eq!(e.run.dir, PathBuf::from("runs/corrmoe"));
    assert_eq!(e.run.device_spec().unwrap(), DeviceSpec::Cuda(0));
    assert_eq!(e.data.source, DataSource::Dump);
    assert_eq!((e.data.n, e.data.prefetch), (2000, 4));
    let s = &e.data.synthetic;
    assert_eq!((s.train_pairs, s.val_pairs, s.seed), (2000, 100, 1234));
    assert_eq!((s.outlier_ratio.bounds(), s.noise_px), ([0.55, 0.55], 1.0));
    let m = &e.model;
    assert_eq!(
        (m.channels, m.clusters, m.k.clone()),
        (128, 250, vec![9, 6])
    );
    assert_eq!(
        (m.stack_depth, m.experts, m.top_k, m.width, m.heads),
        (4, 3, 1, 256, 4)
    );
    assert_eq!(m.gate, Gate::Paper);
    assert_eq!(
        (m.oa_filters, m.stem_resblocks, m.expert_mult, m.router_div),
        (2, 4, 2, 4)
    );
    assert_eq!((m.prune_ratio, m.flow_eps, m.ln_eps), (0.5, 1e-6, 1e-5));
    assert_eq!(
        (m.pmix.alpha, m.pmix.p_start, m.pmix.p_end, m.pmix.eps),
        (0.1, 0.2, 0.5, 1e-6)
    );
    let t = &e.train;
    assert_eq!((t.iterations, t.batch_size), (500_000, 32));
    assert_eq!(
        (t.lr, t.lr_decay, t.lr_decay_every, t.adam_eps),
        (1e-3, 0.9, 20_000, 1e-8)
    );
    assert_eq!(
        (t.ess_weight, t.ess_start, t.ess_margin),
        (0.5, 20_000, 0.1)
    );
    assert_eq!(t.label_threshold, 1e-4);
    assert_eq!(
        (t.checkpoint_every, t.keep_last, t.val_every),
        (10_000, 3, 10_000)
    );
    assert_eq!(t.select_metric, corrmoe_config::SelectMetric::Auc5);
    assert_eq!(
        (t.stop_after, t.seed, t.log_every, t.deterministic),
        (None, 0, 100, false)
    );
    let v = &e.eval;
    assert_eq!(
        (v.pose_threshold, v.inlier_threshold, v.ransac_threshold),
        (3e-5, 1e-4, 1e-3)
    );
    assert_eq!(
        (v.ransac_confidence, v.ransac_max_iters),
        (0.99999, 100_000)
    );
    assert_eq!(
        (v.ransac_protocol, v.ransac_threshold_px),
        (corrmoe_config::RansacProtocol::Pixels, 3.0)
    );
    assert!(v.ransac_guided);
    let d = &e.dist;
    assert_eq!(
        (d.nproc_per_node, d.max_restarts, d.bucket_mb),
        (None, 3, 25)
    );
    assert_eq!(
        (
            d.rendezvous_timeout_s,
            d.collective_timeout_s,
            d.check_params_every
        ),
        (300, 600, 0)
    );
    assert!(e.sweep.is_none());
    assert_eq!(SweepConfig::default().gpus_per_run, 1);
}

// ---- precedence ----------------------------------------------------------------------------

#[test]
fn env_then_set_precedence() {
    let dir = tempfile::tempdir().unwrap();
    let p = write(
        &dir,
        "exp.toml",
        "[model]\nexperts = 3\n[train]\niterations = 7\n",
    );
    let env = [
        ("CORRMOE_MODEL__EXPERTS", "4"),
        ("CORRMOE_TRAIN__ITERATIONS", "10"),
        ("CORRMOE_MODEL__PMIX__ALPHA", "0.2"),
        ("CORRMOE_RANK", "3"), // not a config key: left for other tools
        ("PATH", "/usr/bin"),
    ];
    let e = Loader::with_env(env).load(&p).unwrap();
    assert_eq!(
        (e.model.experts, e.train.iterations, e.model.pmix.alpha),
        (4, 10, 0.2)
    );

    let e = Loader::with_env(env)
        .set(&["model.experts=5", "model.experts=6", "train.lr=1"])
        .load(&p)
        .unwrap();
    assert_eq!(
        e.model.experts, 6,
        "--set beats env, later --set beats earlier"
    );
    assert_eq!(e.train.iterations, 10);
    assert_eq!(e.train.lr, 1.0, "integers are accepted for floats");
}

#[test]
fn set_value_syntax() {
    let e = clean().load_str("x.toml", "").unwrap();
    assert_eq!(e.model.k, vec![9, 6]);
    let e = clean()
        .set(&[
            "model.k=[12,6]",
            "run.dir=some/dir",
            "run.name=\"quoted\"",
            "model.gate=switch",
            "train.stop_after=100",
            "dist.nproc_per_node=2",
            "train.lr=.002",
        ])
        .load_str("x.toml", "")
        .unwrap();
    assert_eq!(e.model.k, vec![12, 6]);
    assert_eq!(e.run.dir, PathBuf::from("some/dir"));
    assert_eq!(e.run.name, "quoted");
    assert_eq!(e.model.gate, Gate::Switch);
    assert_eq!(e.train.stop_after, Some(100));
    assert_eq!(e.dist.nproc_per_node, Some(2));
    assert_eq!(e.train.lr, 0.002);

    // A fraction or a range of them.
    for (value, bounds) in [
        ("0.7", [0.7, 0.7]),
        ("[0.5,0.9]", [0.5, 0.9]),
        ("1", [1.0, 1.0]),
    ] {
        let e = clean()
            .set(&[format!("data.synthetic.outlier_ratio={value}")])
            .load_str("x.toml", "")
            .unwrap();
        assert_eq!(e.data.synthetic.outlier_ratio.bounds(), bounds, "{value}");
    }

    // run.dir follows run.name unless given.
    let e = clean()
        .set(&["run.name=foo"])
        .load_str("x.toml", "")
        .unwrap();
    assert_eq!(e.run.dir, PathBuf::from("runs/foo"));
}

#[test]
fn env_typo_with_single_underscore_is_rejected() {
    let e = Loader::with_env([("CORRMOE_MODEL_EXPERTS", "4")])
        .load_str("x.toml", "")
        .unwrap_err();
    assert!(matches!(e, ConfigError::Override { .. }), "{e}");
    assert!(e.to_string().contains("CORRMOE_MODEL__EXPERTS"), "{e}");
    assert_eq!(e.file(), Path::new("x.toml"));
}

#[test]
fn set_without_equals_is_rejected() {
    let (e, p) = load_err("", &["model.experts"]);
    assert!(matches!(e, ConfigError::Override { .. }), "{e}");
    assert_names(&e, &p, "model.experts");
}

// ---- errors name the file and the key ------------------------------------------------------

#[test]
fn unknown_key_in_file() {
    let (e, p) = load_err("[model]\nexpertz = 4\n", &[]);
    assert!(matches!(e, ConfigError::UnknownKey { .. }), "{e}");
    assert_names(&e, &p, "model.expertz");
    assert!(
        e.to_string().contains("experts"),
        "lists the known keys: {e}"
    );

    let (e, p) = load_err("[modle]\nexperts = 4\n", &[]);
    assert_names(&e, &p, "modle");

    let (e, p) = load_err("[model.pmix]\nbeta = 4\n", &[]);
    assert_names(&e, &p, "model.pmix.beta");
}

#[test]
fn unknown_key_in_set_and_env_names_the_origin() {
    let (e, p) = load_err("", &["train.iteratons=10"]);
    assert_names(&e, &p, "train.iteratons");
    assert!(e.to_string().contains("--set train.iteratons=10"), "{e}");

    let dir = tempfile::tempdir().unwrap();
    let p = write(&dir, "exp.toml", "");
    let e = Loader::with_env([("CORRMOE_TRAIN__ITERATONS", "10")])
        .load(&p)
        .unwrap_err();
    assert_names(&e, &p, "train.iteratons");
    assert!(e.to_string().contains("CORRMOE_TRAIN__ITERATONS"), "{e}");
}

#[test]
fn wrong_type_names_key_and_value() {
    let (e, p) = load_err("[model]\nexperts = \"three\"\n", &[]);
    assert!(matches!(e, ConfigError::Invalid { .. }), "{e}");
    assert_names(&e, &p, "model.experts");
    assert!(e.to_string().contains("three"), "{e}");

    let (e, p) = load_err("", &["train.iterations=1.5"]);
    assert_names(&e, &p, "train.iterations");
    assert!(e.to_string().contains("--set"), "{e}");

    let (e, p) = load_err("[model]\ngate = \"dense\"\n", &[]);
    assert_names(&e, &p, "model.gate");
    assert!(e.to_string().contains("dense"), "{e}");

    let (e, p) = load_err("[data]\nsource = \"hdf5\"\n", &[]);
    assert_names(&e, &p, "data.source");

    let (e, p) = load_err("[data.synthetic]\noutlier_ratio = \"most\"\n", &[]);
    assert_names(&e, &p, "data.synthetic.outlier_ratio");
    assert!(e.to_string().contains("a range such as [0.5, 0.9]"), "{e}");
}

#[test]
fn invalid_values_name_the_key() {
    let cases: &[(&str, &[&str], &str, &str)] = &[
        ("[model]\nexperts = 2\ntop_k = 3\n", &[], "model.top_k", "3"),
        ("", &["model.top_k=0"], "model.top_k", "0"),
        (
            "[data]\nn = 256\n[model]\nk = [300, 6]\n",
            &[],
            "model.k",
            "300",
        ),
        (
            "[data]\nn = 256\n[model]\nk = [9, 201]\n",
            &[],
            "model.k",
            "201",
        ),
        ("[model]\nk = [9]\n", &[], "model.k", "9"),
        ("[model]\nk = [8, 6]\n", &[], "model.k", "multiple of 3"),
        ("[data]\nn = 30\n[model]\nk = [3, 3]\n", &[], "data.n", "30"),
        ("[model]\nclusters = 0\n", &[], "model.clusters", "0"),
        ("", &["train.batch_size=0"], "train.batch_size", "0"),
        ("", &["model.width=250"], "model.width", "250"),
        ("", &["model.prune_ratio=1.0"], "model.prune_ratio", "1.0"),
        ("", &["model.pmix.p_end=1.5"], "model.pmix.p_end", "1.5"),
        ("", &["train.lr=0"], "train.lr", "0"),
        (
            "",
            &["train.balance_weight=-0.01"],
            "train.balance_weight",
            "-0.01",
        ),
        (
            "",
            &["train.select_metric=auc7"],
            "train.select_metric",
            "auc7",
        ),
        ("", &["run.device=gpu"], "run.device", "gpu"),
        (
            "",
            &["dist.nproc_per_node=5", "train.batch_size=4"],
            "train.batch_size",
            "4",
        ),
        (
            "",
            &["train.stop_after=600000"],
            "train.stop_after",
            "600000",
        ),
        ("[data]\ntrain = \"\"\n", &[], "data.train", "\"\""),
        ("[train]\ninit = \"\"\n", &[], "train.init", "\"\""),
        (
            "",
            &["data.synthetic.outlier_ratio=[0.9,0.5]"],
            "data.synthetic.outlier_ratio",
            "0.9",
        ),
        (
            "",
            &["data.synthetic.outlier_ratio=1.2"],
            "data.synthetic.outlier_ratio",
            "1.2",
        ),
        (
            "",
            &["data.synthetic.focal_ratio=[2.0,1.0]"],
            "data.synthetic.focal_ratio",
            "2.0",
        ),
    ];
    for (text, set, key, value) in cases {
        let (e, p) = load_err(text, set);
        assert!(matches!(e, ConfigError::Invalid { .. }), "{key}: {e}");
        assert_names(&e, &p, key);
        assert!(
            e.to_string().contains(value),
            "{key}: value {value} missing in: {e}"
        );
    }
}

#[test]
fn validation_error_says_where_the_value_came_from() {
    let (e, _) = load_err("", &["model.top_k=4"]);
    assert!(e.to_string().contains("--set model.top_k=4"), "{e}");
    let (e, _) = load_err("[model]\ntop_k = 4\n", &[]);
    assert!(e.to_string().contains("the file"), "{e}");
}

#[test]
fn syntax_and_missing_file_name_the_file() {
    let (e, p) = load_err("[model\n", &[]);
    assert!(matches!(e, ConfigError::Syntax { .. }), "{e}");
    assert!(e.to_string().contains(&p.display().to_string()));

    let missing = Path::new("/nonexistent/exp.toml");
    let e = clean().load(missing).unwrap_err();
    assert!(matches!(e, ConfigError::Read { .. }), "{e}");
    assert_eq!(e.file(), missing);
}

#[test]
fn device_spec_parsing() {
    assert_eq!("cpu".parse::<DeviceSpec>().unwrap(), DeviceSpec::Cpu);
    assert_eq!("cuda".parse::<DeviceSpec>().unwrap(), DeviceSpec::Cuda(0));
    assert_eq!("cuda:3".parse::<DeviceSpec>().unwrap(), DeviceSpec::Cuda(3));
    assert_eq!(DeviceSpec::Cuda(1).for_local_rank(2), DeviceSpec::Cuda(3));
    assert_eq!(DeviceSpec::Cuda(3).to_string(), "cuda:3");
    assert_eq!("wgpu".parse::<DeviceSpec>().unwrap(), DeviceSpec::Wgpu);
    assert_eq!(DeviceSpec::Wgpu.to_string(), "wgpu");
    for bad in ["gpu", "cuda:", "cuda:x", "cuda:-1", ""] {
        let e = bad.parse::<DeviceSpec>().unwrap_err();
        assert_eq!(e.key(), Some("run.device"), "{bad}: {e}");
    }
}

#[test]
fn dump_path_is_checked_lazily() {
    let e = Experiment::from_toml_str("[data]\ntest = \"t.hdf5\"\n").unwrap();
    assert_eq!(
        e.data.dump_path(Split::Test).unwrap(),
        Some(Path::new("t.hdf5"))
    );
    let err = e.data.dump_path(Split::Train).unwrap_err();
    assert_eq!(err.key(), Some("data.train"));
}

#[test]
fn validate_catches_edits_in_code() {
    let mut e = Experiment::default();
    e.validate().unwrap();
    e.model.heads = 3;
    assert_eq!(e.validate().unwrap_err().key(), Some("model.width"));
    let mut e = Experiment::default();
    e.train.seed = u64::MAX;
    assert_eq!(e.validate().unwrap_err().key(), Some("train.seed"));
}

// ---- round trip and model_diff -------------------------------------------------------------

#[test]
fn to_toml_round_trips() {
    let dir = tempfile::tempdir().unwrap();
    let mut exps: Vec<Experiment> = [
        "yfcc.toml",
        "sun3d.toml",
        "quickstart.toml",
        "sweep-moe.toml",
    ]
    .iter()
    .map(|f| clean().load(&experiments().join(f)).unwrap())
    .collect();
    exps.push(
        clean()
            .set(&[
                "train.stop_after=5",
                "dist.nproc_per_node=4",
                "model.gate=switch",
                "sweep.zip={\"model.width\"=[64,128],\"model.heads\"=[2,4]}",
                "sweep.seeds=[1,2]",
                "model.flow_eps=1.5e-7",
                "train.init=\"runs/a/checkpoints/best.corrmoe\"",
            ])
            .load_str("x.toml", "")
            .unwrap(),
    );
    for exp in exps {
        let text = exp.to_toml();
        let p = write(&dir, "resolved.toml", &text);
        let back = clean().load(&p).unwrap_or_else(|e| panic!("{e}\n{text}"));
        assert_eq!(back, exp, "{text}");
    }
}

#[test]
fn model_diff_lists_changed_keys() {
    let a = ModelConfig::default();
    assert!(model_diff(&a, &a.clone()).is_empty());
    let mut b = a.clone();
    b.experts = 4;
    b.pmix.alpha = 0.3;
    assert_eq!(
        model_diff(&a, &b),
        vec!["model.experts", "model.pmix.alpha"]
    );
    let mut c = a.clone();
    c.k = vec![9, 5];
    c.gate = Gate::Switch;
    assert_eq!(model_diff(&a, &c), vec!["model.gate", "model.k"]);
}

// ---- sweeps --------------------------------------------------------------------------------

#[test]
fn sweep_moe_expands_to_nine_unique_members() {
    let path = experiments().join("sweep-moe.toml");
    let members = clean().load_sweep(&path).unwrap();
    assert_eq!(members.len(), 9);
    let mut names: Vec<&str> = members.iter().map(|(m, _)| m.name.as_str()).collect();
    assert!(names.contains(&"experts-2_stack_depth-3"), "{names:?}");
    names.sort();
    names.dedup();
    assert_eq!(names.len(), 9);
    let mut combos: Vec<(usize, usize)> = members
        .iter()
        .map(|(_, e)| (e.model.stack_depth, e.model.experts))
        .collect();
    combos.sort();
    let mut want = vec![];
    for d in [3, 4, 5] {
        for x in [2, 3, 4] {
            want.push((d, x));
        }
    }
    assert_eq!(combos, want);
    let (m, e) = &members[0];
    assert_eq!(m.overrides, vec!["model.experts=2", "model.stack_depth=3"]);
    assert_eq!(e.run.name, format!("sweep-moe/{}", m.name));
    assert_eq!(e.run.dir, PathBuf::from("runs/sweep-moe").join(&m.name));
    assert!(e.sweep.is_none(), "a member's own config is a plain run");
}

#[test]
fn sweep_zip_and_seeds() {
    let sweep: SweepConfig = toml::from_str(
        r#"
        grid = { "model.experts" = [2, 3] }
        zip = { "model.width" = [64, 128, 256], "model.heads" = [2, 4, 8] }
        seeds = [0, 1]
        "#,
    )
    .unwrap();
    let members = sweep.expand().unwrap();
    assert_eq!(members.len(), 2 * 3 * 2);
    let mut names: Vec<&str> = members.iter().map(|m| m.name.as_str()).collect();
    assert_eq!(names[0], "experts-2_heads-2_width-64_seed-0");
    assert_eq!(
        members[0].overrides,
        vec![
            "model.experts=2",
            "model.heads=2",
            "model.width=64",
            "train.seed=0"
        ]
    );
    names.sort();
    names.dedup();
    assert_eq!(names.len(), 12);
    // zipped values stay together
    for m in &members {
        let w = m
            .overrides
            .iter()
            .find(|o| o.starts_with("model.width="))
            .unwrap();
        let h = m
            .overrides
            .iter()
            .find(|o| o.starts_with("model.heads="))
            .unwrap();
        let pair = (w.as_str(), h.as_str());
        assert!(
            [
                ("model.width=64", "model.heads=2"),
                ("model.width=128", "model.heads=4"),
                ("model.width=256", "model.heads=8")
            ]
            .contains(&pair),
            "{pair:?}"
        );
    }

    let seeds_only: SweepConfig = toml::from_str("seeds = [3, 4, 5]").unwrap();
    let names: Vec<String> = seeds_only
        .expand()
        .unwrap()
        .into_iter()
        .map(|m| m.name)
        .collect();
    assert_eq!(names, vec!["seed-3", "seed-4", "seed-5"]);
}

#[test]
fn sweep_names_disambiguate_and_sanitise() {
    let sweep: SweepConfig = toml::from_str(
        r#"grid = { "train.seed" = [1], "data.synthetic.seed" = [2], "model.k" = [[9, 6]], "train.select_metric" = ["auc10"] }"#,
    )
    .unwrap();
    let m = sweep.expand().unwrap();
    assert_eq!(
        m[0].name,
        "synthetic.seed-2_k-9+6_train.seed-1_select_metric-auc10"
    );
    assert!(
        m[0].overrides.contains(&"model.k=[9, 6]".to_string()),
        "{:?}",
        m[0].overrides
    );
    assert!(
        m[0].overrides
            .contains(&"train.select_metric=\"auc10\"".to_string())
    );
}

#[test]
fn bad_sweep_keys_are_rejected_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let cases: &[(&str, &str)] = &[
        (r#"grid = { "model.expertz" = [2, 3] }"#, "model.expertz"),
        (r#"grid = { "model.experts" = ["two"] }"#, "model.experts"),
        (r#"grid = { "run.dir" = ["a", "b"] }"#, "run.dir"),
        (r#"grid = { "model.experts" = [] }"#, "model.experts"),
        (r#"grid = { "model.experts" = [2, 2] }"#, "model.experts"),
        (
            r#"zip = { "model.width" = [64, 128], "model.heads" = [2] }"#,
            "model.width",
        ),
        (
            "grid = { \"train.seed\" = [1] }\nseeds = [1, 2]",
            "train.seed",
        ),
        (
            r#"grid = { "model.k" = [[9, 6]] }
            zip = { "model.k" = [[9, 6]] }"#,
            "model.k",
        ),
        ("", "sweep"),
    ];
    for (body, key) in cases {
        let p = write(&dir, "s.toml", &format!("[sweep]\n{body}\n"));
        let e = clean().load(&p).unwrap_err();
        assert_eq!(e.key(), Some(*key), "{body}: {e}");
        assert_eq!(e.file(), p.as_path(), "{e}");
        assert!(e.to_string().contains(key), "{e}");
        let e = clean().load_sweep(&p).unwrap_err();
        assert_eq!(e.key(), Some(*key), "{body}: {e}");
    }
}

#[test]
fn invalid_member_is_rejected_before_anything_runs() {
    let dir = tempfile::tempdir().unwrap();
    let p = write(
        &dir,
        "s.toml",
        "[model]\ntop_k = 3\n[sweep]\ngrid = { \"model.experts\" = [3, 2] }\n",
    );
    clean().load(&p).unwrap(); // the base is fine
    let e = clean().load_sweep(&p).unwrap_err();
    assert_names(&e, &p, "model.top_k");
    assert!(e.to_string().contains("sweep member experts-2"), "{e}");
}

#[test]
fn member_precedence_and_conflicts() {
    let dir = tempfile::tempdir().unwrap();
    let p = write(
        &dir,
        "s.toml",
        "[run]\nname = \"abl\"\ndir = \"out/abl\"\n[sweep]\ngrid = { \"model.experts\" = [2, 4] }\n",
    );
    let members = SweepConfig {
        grid: [(
            "model.experts".to_string(),
            vec![toml::Value::Integer(2), toml::Value::Integer(4)],
        )]
        .into(),
        ..Default::default()
    }
    .expand()
    .unwrap();

    // A user override of an unswept key applies to every member.
    let e = clean()
        .set(&["train.iterations=50"])
        .load_member(&p, &members[1])
        .unwrap();
    assert_eq!((e.model.experts, e.train.iterations), (4, 50));
    assert_eq!(e.run.dir, PathBuf::from("out/abl/experts-4"));
    assert_eq!(e.run.name, "abl/experts-4");

    // A user override of a swept key is an error, not a silent win for either side.
    let e = clean()
        .set(&["model.experts=3"])
        .load_member(&p, &members[0])
        .unwrap_err();
    assert!(matches!(e, ConfigError::Sweep { .. }), "{e}");
    assert_names(&e, &p, "model.experts");
    assert!(e.to_string().contains("--set model.experts=3"), "{e}");
    let e = Loader::with_env([("CORRMOE_MODEL__EXPERTS", "3")])
        .load_sweep(&p)
        .unwrap_err();
    assert_names(&e, &p, "model.experts");

    // But --set may change the sweep itself.
    let all = clean()
        .set(&[r#"sweep.grid={"model.experts"=[1,2,3]}"#])
        .load_sweep(&p)
        .unwrap();
    assert_eq!(all.len(), 3);
}

#[test]
fn member_round_trips_through_its_resolved_file() {
    let members = clean()
        .load_sweep(&experiments().join("sweep-moe.toml"))
        .unwrap();
    let dir = tempfile::tempdir().unwrap();
    for (_, exp) in members {
        let p = write(&dir, "resolved.toml", &exp.to_toml());
        assert_eq!(clean().load(&p).unwrap(), exp);
    }
}

#[test]
fn select_metric_is_one_of_the_named_metrics_and_prints_as_written() {
    use corrmoe_config::SelectMetric;
    for (name, metric) in [
        ("auc10", SelectMetric::Auc10),
        ("map5", SelectMetric::Map5),
        ("f1", SelectMetric::F1),
    ] {
        let e = clean()
            .set(&[format!("train.select_metric={name}")])
            .load_str("x.toml", "")
            .unwrap();
        assert_eq!(e.train.select_metric, metric);
        assert_eq!(metric.to_string(), name);
    }
    let (e, _) = load_err("", &["train.select_metric=auc7"]);
    assert!(
        e.to_string().contains("auc20"),
        "the error lists the choices: {e}"
    );
}
