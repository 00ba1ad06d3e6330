//! `corrmoe-launch prune` and `export` as a user runs them, with a tiny model trained on CPU.

mod common;

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use common::*;
use corrmoe_data::{Dump, Pair, write_dump};
use corrmoe_geometry::{Pose, pose_error};
use nalgebra::{Matrix3, Vector3};
use serde_json::Value;

/// A tiny run trained for 8 iterations; its run directory.
fn trained(dir: &Path) -> PathBuf {
    let exp = tiny(dir, "run", 8, "");
    ok(&launch(&[exp.to_str().unwrap()], dir));
    dir.join("run")
}

fn prune(args: &[&str], cwd: &Path) -> String {
    let mut all = vec!["prune"];
    all.extend_from_slice(args);
    ok(&launch(&all, cwd))
}

fn read_json(path: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn fixture_pairs(count: usize) -> Vec<Pair> {
    with_hdf5(|| {
        let dump = Dump::open(fixture(), 0).unwrap();
        (0..count).map(|i| dump.read_pair(i).unwrap()).collect()
    })
}

/// Writes `pairs` as a dump at `path`.
fn dump(path: PathBuf, pairs: &[Pair]) {
    with_hdf5(|| write_dump(path, pairs)).unwrap();
}

fn floats(v: &Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap_or(f64::INFINITY))
        .collect()
}

fn bools(v: &Value) -> Vec<bool> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_bool().unwrap())
        .collect()
}

fn matrix(v: &Value) -> Vec<f64> {
    v.as_array().unwrap().iter().flat_map(floats).collect()
}

fn pose(v: &Value) -> Option<Pose> {
    (!v.is_null()).then(|| Pose {
        r: Matrix3::from_row_slice(&matrix(&v["r"])),
        t: Vector3::from_row_slice(&floats(&v["t"])),
    })
}

fn same_mask(a: &[bool], b: &[bool], what: &str) {
    assert_eq!(a.len(), b.len(), "{what}");
    let differ = a.iter().zip(b).filter(|(x, y)| x != y).count();
    assert_eq!(
        differ,
        0,
        "{what}: {differ} of {} mask entries differ",
        a.len()
    );
}

fn close(a: &[f64], b: &[f64], tol: f64, what: &str) {
    assert_eq!(a.len(), b.len(), "{what}");
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!((x - y).abs() <= tol, "{what}[{i}]: {x} vs {y}");
    }
}

/// Our pose error against `eval`'s per-pair entry (`null` = failure).
fn same_pose_error(est: Option<Pose>, gt: &Pose, eval: &Value, what: &str) {
    match est {
        None => assert!(eval["rotation_deg"].is_null(), "{what}: eval found a pose"),
        Some(p) => {
            let e = pose_error(&p, gt);
            let (r, t) = (
                eval["rotation_deg"].as_f64(),
                eval["translation_deg"].as_f64(),
            );
            let r = r.unwrap_or_else(|| panic!("{what}: eval failed, prune did not"));
            // within f32's resolution of an angle (1e-7 rad is 6e-6 degrees): the two commands
            // run the network on different batches, whose sums round differently
            assert!(
                (e.rotation - r).abs() < 2e-5,
                "{what}: {} vs {r}",
                e.rotation
            );
            assert!((e.translation - t.unwrap()).abs() < 2e-5, "{what}");
        }
    }
}

/// The weighted eight-point solve (the smallest eigenvector of `sum w r r^T`, `r` the design row
/// with `r . vec(E) = x2^T E x1`), row-major.
fn eight_point(xs: &[[f32; 4]], w: &[f64]) -> Vec<f64> {
    let mut a = nalgebra::SMatrix::<f64, 9, 9>::zeros();
    for (c, &w) in xs.iter().zip(w) {
        let [x1, y1, x2, y2] = c.map(f64::from);
        let r = nalgebra::SVector::<f64, 9>::from([
            x2 * x1,
            x2 * y1,
            x2,
            y2 * x1,
            y2 * y1,
            y2,
            x1,
            y1,
            1.0,
        ]);
        a += r * r.transpose() * w;
    }
    let eig = a.symmetric_eigen();
    eig.eigenvectors
        .column(eig.eigenvalues.imin())
        .iter()
        .copied()
        .collect()
}

#[test]
fn pruning_the_fixture_gives_evals_numbers() {
    let tmp = tempfile::tempdir().unwrap();
    let run = trained(tmp.path());
    let (run, data) = (run.to_str().unwrap(), fixture());
    let data = data.to_str().unwrap();
    prune(
        &[run, "--input", data, "--output", "p.json", "--ransac"],
        tmp.path(),
    );
    ok(&launch(
        &["eval", run, "--data", data, "--json", "e.json", "--ransac"],
        tmp.path(),
    ));
    let (p, e) = (
        read_json(&tmp.path().join("p.json")),
        read_json(&tmp.path().join("e.json")),
    );
    let pose_th = p["pose_threshold"].as_f64().unwrap();
    let inlier_th = p["inlier_threshold"].as_f64().unwrap();
    assert_eq!(pose_th, e["eval"]["pose_threshold"].as_f64().unwrap());
    assert_eq!(inlier_th, e["eval"]["inlier_threshold"].as_f64().unwrap());
    assert_eq!(p["ransac_guided"], true);
    assert_eq!(p["ransac_guided"], e["eval"]["ransac_guided"]);
    let (pairs, per_pair) = (
        p["pairs"].as_array().unwrap(),
        e["per_pair"].as_array().unwrap(),
    );
    assert_eq!(pairs.len(), 40);
    assert_eq!(pairs.len(), per_pair.len());
    let mut ns: Vec<usize> = Vec::new();
    for (i, ((pp, ep), gt)) in pairs
        .iter()
        .zip(per_pair)
        .zip(fixture_pairs(40))
        .enumerate()
    {
        let what = format!("pair {i}");
        let n = pp["n"].as_u64().unwrap() as usize;
        ns.push(n);
        assert_eq!(pp["index"], ep["index"], "{what}");
        assert_eq!(n as u64, ep["n"].as_u64().unwrap(), "{what}");
        let y_hat = floats(&pp["y_hat"]);
        let mask = bools(&pp["mask"]);
        assert_eq!(
            y_hat.iter().filter(|&&y| y < pose_th).count() as u64,
            ep["pose_mask"].as_u64().unwrap(),
            "{what}"
        );
        let below: Vec<bool> = y_hat.iter().map(|&y| y < inlier_th).collect();
        same_mask(&mask, &below, &what);
        // precision / recall of the mask against the fixture's labels
        let gt_in: Vec<bool> = gt.ys.iter().map(|&y| f64::from(y) < inlier_th).collect();
        let tp = mask.iter().zip(&gt_in).filter(|(a, b)| **a && **b).count() as f64;
        let np = mask.iter().filter(|&&m| m).count() as f64;
        let ng = gt_in.iter().filter(|&&g| g).count() as f64;
        close(
            &[tp / (np + 1e-15), tp / (ng + 1e-15)],
            &[
                ep["precision"].as_f64().unwrap(),
                ep["recall"].as_f64().unwrap(),
            ],
            1e-12,
            &what,
        );
        let gt_pose = Pose {
            r: gt.rotation(),
            t: gt.translation(),
        };
        same_pose_error(pose(&pp["pose"]), &gt_pose, &ep["direct"], &what);
        same_pose_error(pose(&pp["ransac_pose"]), &gt_pose, &ep["ransac"], &what);
        // the solver's weights: normalised over the matches both stages kept, and E-hat is
        // their weighted eight-point solution
        let w = floats(&pp["weights"]);
        assert!((w.iter().sum::<f64>() - 1.0).abs() < 1e-3, "{what}");
        assert!(w.iter().filter(|&&x| x > 0.0).count() <= n / 4, "{what}");
        let dot: f64 = eight_point(&gt.xs, &w)
            .iter()
            .zip(matrix(&pp["e_hat"]))
            .map(|(a, b)| a * b)
            .sum();
        assert!(
            dot.abs() > 1.0 - 1e-4,
            "{what}: E-hat . eight-point = {dot}"
        );
    }
    // pairs of equal N ran batched, yet agree with eval's one-at-a-time pass
    ns.sort();
    assert!(ns.windows(2).any(|w| w[0] == w[1]), "{ns:?}");
    // `--seed` draws other RANSAC samples; the network's own pose does not depend on it
    ok(&launch(
        &[
            "eval", run, "--data", data, "--json", "s.json", "--ransac", "--seed", "1",
        ],
        tmp.path(),
    ));
    let reseeded = read_json(&tmp.path().join("s.json"));
    let paths = |v: &serde_json::Value, key: &str| -> Vec<String> {
        let pairs = v["per_pair"].as_array().unwrap();
        pairs.iter().map(|p| p[key].to_string()).collect()
    };
    assert_eq!(paths(&reseeded, "direct"), paths(&e, "direct"));
    assert_ne!(
        paths(&reseeded, "ransac"),
        paths(&e, "ransac"),
        "--seed 1 gave seed 0's RANSAC poses on every pair"
    );
}

/// `x = K x_n` for `K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`.
fn pixel(k: [f64; 4], x: f32, y: f32) -> (f64, f64) {
    (k[0] * f64::from(x) + k[2], k[1] * f64::from(y) + k[3])
}

#[test]
fn a_text_file_with_intrinsics_gives_the_result_of_the_equivalent_dump() {
    let tmp = tempfile::tempdir().unwrap();
    let run = trained(tmp.path());
    let run = run.to_str().unwrap();
    let pair = fixture_pairs(1).remove(0);
    dump(tmp.path().join("one.h5"), std::slice::from_ref(&pair));
    let (k1, k2) = (
        [1024.0, 512.0, 320.0, 240.0],
        [2048.0, 1024.0, 300.0, 200.0],
    );
    let mut text = String::from("# x1 y1 x2 y2 (pixels)\n\n");
    for (i, c) in pair.xs.iter().enumerate() {
        let ((x1, y1), (x2, y2)) = (pixel(k1, c[0], c[1]), pixel(k2, c[2], c[3]));
        if i % 2 == 0 {
            writeln!(text, "{x1} {y1}\t{x2}  {y2}").unwrap();
        } else {
            writeln!(text, "{x1},{y1}, {x2},{y2} # match {i}").unwrap();
        }
    }
    std::fs::write(tmp.path().join("matches.txt"), text).unwrap();
    std::fs::write(
        tmp.path().join("cameras.txt"),
        "# image 1: fx fy cx cy\n1024 512 320 240\n# image 2: K row by row\n2048 0 300  0 1024 200  0 0 1\n",
    )
    .unwrap();

    prune(
        &[run, "--input", "one.h5", "--output", "dump.json"],
        tmp.path(),
    );
    prune(
        &[
            run,
            "--input",
            "matches.txt",
            "--k1",
            "1024,512,320,240",
            "--k2",
            "2048,1024,300,200",
            "--output",
            "text.h5",
        ],
        tmp.path(),
    );
    prune(
        &[
            run,
            "--input",
            "matches.txt",
            "--cameras",
            "cameras.txt",
            "--output",
            "cams.json",
        ],
        tmp.path(),
    );
    let dump = &read_json(&tmp.path().join("dump.json"))["pairs"][0];
    let cams = &read_json(&tmp.path().join("cams.json"))["pairs"][0];
    same_mask(&bools(&dump["mask"]), &bools(&cams["mask"]), "mask");
    close(
        &floats(&dump["weights"]),
        &floats(&cams["weights"]),
        1e-5,
        "weights",
    );
    close(
        &matrix(&dump["e_hat"]),
        &matrix(&cams["e_hat"]),
        1e-5,
        "e_hat",
    );
    assert_eq!(cams["name"], "matches.txt");

    let written: std::collections::HashMap<&str, Vec<f64>> = with_hdf5(|| {
        let file = hdf5::File::open(tmp.path().join("text.h5")).unwrap();
        let guided = file.attr("ransac_guided").unwrap();
        assert_eq!(guided.read_scalar::<u8>().unwrap(), 1);
        let g = file.group("0").unwrap();
        ["mask", "weights", "e_hat", "R", "t"]
            .map(|key| (key, g.dataset(key).unwrap().read_raw::<f64>().unwrap()))
            .into()
    });
    let read = |key: &str| written[key].clone();
    let mask: Vec<bool> = read("mask").iter().map(|&m| m == 1.0).collect();
    same_mask(&mask, &bools(&dump["mask"]), "HDF5 mask");
    assert!(mask.iter().any(|&m| m) && mask.iter().any(|&m| !m));
    close(&read("weights"), &floats(&dump["weights"]), 1e-5, "weights");
    close(&read("e_hat"), &matrix(&dump["e_hat"]), 1e-5, "e_hat");
    let direct = pose(&dump["pose"]).expect("the dump's pair has a pose");
    close(&read("R"), direct.r.transpose().as_slice(), 1e-5, "R");
    close(&read("t"), direct.t.as_slice(), 1e-5, "t");
}

#[test]
fn exported_safetensors_round_trip_the_parameters() {
    let tmp = tempfile::tempdir().unwrap();
    let run = trained(tmp.path());
    let run_s = run.to_str().unwrap();
    dump(tmp.path().join("two.h5"), &fixture_pairs(2));
    ok(&launch(
        &["export", run_s, "--out", "m.safetensors"],
        tmp.path(),
    ));
    prune(
        &[run_s, "--input", "two.h5", "--output", "ckpt.json"],
        tmp.path(),
    );
    prune(
        &["m.safetensors", "--input", "two.h5", "--output", "st.json"],
        tmp.path(),
    );
    let (ckpt, st) = (
        read_json(&tmp.path().join("ckpt.json")),
        read_json(&tmp.path().join("st.json")),
    );
    assert_eq!(
        st["param_digest"].as_str().unwrap(),
        digest(&run, tmp.path())
    );
    assert_eq!(st["param_digest"], ckpt["param_digest"]);
    assert_eq!(st["iteration"], 8);
    assert_eq!(st["pairs"], ckpt["pairs"]);
    // `info` and `eval` read the exported file too.
    let st_digest = digest(&tmp.path().join("m.safetensors"), tmp.path());
    assert_eq!(st_digest, digest(&run, tmp.path()));
    let eval = |model: &str| {
        ok(&launch(&["eval", model, "--data", "two.h5"], tmp.path()))
            .lines()
            .filter(|l| l.contains("AUC") || l.contains("overall"))
            .map(str::to_string)
            .collect::<Vec<_>>()
    };
    let (from_run, from_st) = (eval(run_s), eval("m.safetensors"));
    assert!(!from_run.is_empty());
    assert_eq!(from_run, from_st);
    let text = failed(&launch(&["export", run_s, "--out", "m.bin"], tmp.path()));
    assert!(text.contains(".safetensors"), "{text}");
    // an evaluation setting the file carries: the same weights, the threshold that prune reports
    ok(&launch(
        &[
            "export",
            run_s,
            "--out",
            "t.safetensors",
            "--set",
            "eval.pose_threshold=3e-4",
        ],
        tmp.path(),
    ));
    assert_eq!(
        digest(&tmp.path().join("t.safetensors"), tmp.path()),
        st_digest
    );
    prune(
        &["t.safetensors", "--input", "two.h5", "--output", "t.json"],
        tmp.path(),
    );
    let t = read_json(&tmp.path().join("t.json"));
    assert_eq!(t["pose_threshold"], 3e-4, "{t}");
    assert_eq!(st["pose_threshold"], 3e-5, "{st}");
    let text = failed(&launch(
        &[
            "export",
            run_s,
            "--out",
            "u.safetensors",
            "--set",
            "model.experts=4",
        ],
        tmp.path(),
    ));
    assert!(text.contains("model.experts=4"), "{text}");
}

#[test]
fn a_pair_too_small_is_an_error_naming_it_or_skipped() {
    let tmp = tempfile::tempdir().unwrap();
    let run = trained(tmp.path());
    let run = run.to_str().unwrap();
    let mut pairs = fixture_pairs(2);
    let mut small = pairs[0].clone();
    small.xs.truncate(20);
    small.ys.truncate(20);
    small.name = Some("small pair".into());
    pairs.insert(1, small);
    dump(tmp.path().join("three.h5"), &pairs);
    std::fs::write(tmp.path().join("out.json"), "old").unwrap();
    let before = std::fs::read_dir(tmp.path()).unwrap().count();

    let text = failed(&launch(
        &["prune", run, "--input", "three.h5", "--output", "out.json"],
        tmp.path(),
    ));
    assert!(
        text.contains("pair 1 (small pair): only 20 matches"),
        "{text}"
    );
    assert!(text.contains("--skip-invalid"), "{text}");
    assert_eq!(
        std::fs::read_to_string(tmp.path().join("out.json")).unwrap(),
        "old"
    );
    let text = failed(&launch(
        &["prune", run, "--input", "three.h5", "--output", "new.h5"],
        tmp.path(),
    ));
    assert!(text.contains("pair 1 (small pair)"), "{text}");
    assert_eq!(
        std::fs::read_dir(tmp.path()).unwrap().count(),
        before,
        "a file was left"
    );

    let text = prune(
        &[
            run,
            "--input",
            "three.h5",
            "--output",
            "out.json",
            "--skip-invalid",
        ],
        tmp.path(),
    );
    assert!(
        text.contains("warning: ") && text.contains("small pair"),
        "{text}"
    );
    let out = read_json(&tmp.path().join("out.json"));
    let indices: Vec<u64> = out["pairs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["index"].as_u64().unwrap())
        .collect();
    assert_eq!(indices, [0, 2]);
    assert_eq!(out["skipped"][0]["index"], 1);
    assert_eq!(out["skipped"][0]["n"], 20);

    std::fs::write(tmp.path().join("few.txt"), "1 2 3 4\n5 6 7 8\n").unwrap();
    let text = failed(&launch(
        &[
            "prune",
            run,
            "--input",
            "few.txt",
            "--k1",
            "500,500,320,240",
            "--k2",
            "500,500,320,240",
            "--output",
            "few.json",
        ],
        tmp.path(),
    ));
    assert!(
        text.contains("few.txt: pair 0 (few.txt): only 2 matches"),
        "{text}"
    );
    assert!(!tmp.path().join("few.json").exists());
}

/// A model shipped in `models/` (card: `models/README.md`) and its recorded `inliers` and
/// `e_hat` on the example pair, with the network's current code (a change that is exact in
/// arithmetic but rounds differently moves E-hat by more than the test allows: re-record it
/// then, and say so).
struct Shipped {
    file: &'static str,
    inliers: u64,
    e_hat: [f64; 9],
    /// Its direct pose (E-hat itself, no RANSAC) is close to the truth on this pair too.
    direct_pose: bool,
}

const SHIPPED_MODELS: [Shipped; 2] = [
    Shipped {
        file: "models/corrmoe-compact-synthetic.safetensors",
        inliers: 1007,
        e_hat: [
            0.018811751157045364,
            -0.6834372878074646,
            -0.10487821698188782,
            0.7146646976470947,
            -0.015252442099153996,
            0.003243278479203582,
            0.10281684249639511,
            0.00026114468346349895,
            3.4898002923000604e-05,
        ],
        direct_pose: false,
    },
    Shipped {
        file: "models/corrmoe-compact-real.safetensors",
        inliers: 1120,
        e_hat: [
            0.00020558626100344141,
            0.03943756248545314,
            0.7059567277151931,
            0.054732522917085524,
            -7.040841898069249e-05,
            -0.00835067833609159,
            -0.7049668130120474,
            -0.005110298863730361,
            -0.00015665064523827268,
        ],
        direct_pose: true,
    },
];
/// The synthetic model, which the fine-tuning tests start from.
const SHIPPED: &str = SHIPPED_MODELS[0].file;
/// Pair 0 of the real fixture as a user's text file of pixel matches, and its cameras.
const EXAMPLE: &str = "models/example/templeR0001-templeR0029.txt";
const TEMPLE_K: &str = "1520.4,1525.9,302.32,246.87";

#[test]
fn the_shipped_models_are_the_files_their_card_names() {
    use sha2::Digest;
    let card = std::fs::read_to_string(repo().join("models/README.md")).unwrap();
    for shipped in &SHIPPED_MODELS {
        let bytes = std::fs::read(repo().join(shipped.file)).unwrap();
        let digest: String = sha2::Sha256::digest(&bytes)
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect();
        assert!(
            card.contains(&format!("sha256 `{digest}`")),
            "models/README.md does not name {}'s sha256 {digest}",
            shipped.file
        );
        assert!(bytes.len() <= 16 << 20, "{} bytes", bytes.len());
    }
}

#[test]
fn the_shipped_models_prune_the_example_pair_of_real_photographs() {
    for shipped in &SHIPPED_MODELS {
        prunes_the_example_pair(shipped);
    }
}

fn prunes_the_example_pair(shipped: &Shipped) {
    // What the model card's command does on a fresh clone: a text file of pixel matches.
    let tmp = tempfile::tempdir().unwrap();
    let (model, example) = (repo().join(shipped.file), repo().join(EXAMPLE));
    let text = prune(
        &[
            model.to_str().unwrap(),
            "--input",
            example.to_str().unwrap(),
            "--k1",
            TEMPLE_K,
            "--k2",
            TEMPLE_K,
            "--ransac",
            "--output",
            "pruned.json",
        ],
        tmp.path(),
    );
    let out = read_json(&tmp.path().join("pruned.json"));
    let pair = &out["pairs"][0];
    let truth = fixture_pairs(1).remove(0);
    let gt = Pose {
        r: truth.rotation(),
        t: truth.translation(),
    };
    // The recorded output of this file on this pair (any change of the model or the pruning
    // shows here): the inlier count and E-hat up to sign.
    let inliers = pair["inliers"].as_u64().unwrap();
    assert!(
        inliers.abs_diff(shipped.inliers) <= 2,
        "{}: {inliers} inliers\n{text}",
        shipped.file
    );
    let e = matrix(&pair["e_hat"]);
    let cos: f64 = e
        .iter()
        .zip(shipped.e_hat)
        .map(|(a, b)| a * b)
        .sum::<f64>()
        .abs()
        / (e.iter().map(|a| a * a).sum::<f64>().sqrt()
            * shipped.e_hat.iter().map(|a| a * a).sum::<f64>().sqrt());
    assert!(cos > 1.0 - 1e-6, "{}: E-hat moved: {e:?}", shipped.file);
    // And it is right: the mask keeps mostly true matches, the RANSAC pose is close.
    let mask = bools(&pair["mask"]);
    let true_kept = mask
        .iter()
        .zip(&truth.ys)
        .filter(|(m, y)| **m && f64::from(**y) < corrmoe_geometry::INLIER_THRESHOLD)
        .count();
    assert!(
        true_kept as f64 > 0.8 * inliers as f64,
        "{true_kept} of {inliers}"
    );
    let e = pose_error(&pose(&pair["ransac_pose"]).expect("a RANSAC pose"), &gt);
    assert!(e.rotation < 2.0 && e.translation < 5.0, "{e:?}");
    if shipped.direct_pose {
        let e = pose_error(&pose(&pair["pose"]).expect("a direct pose"), &gt);
        assert!(e.rotation < 2.0 && e.translation < 5.0, "direct: {e:?}");
    }
}

/// The shipped experiment started from the shipped weights (`train.init`), as a user fine-tunes
/// the model on their own pairs: `args` are extra `--set` overrides.
fn fine_tune(dir: &Path, args: &[&str]) -> std::process::Output {
    let (exp, model) = (
        repo().join("experiments/synthetic-pretrain.toml"),
        repo().join(SHIPPED),
    );
    let init = format!("train.init={:?}", model.to_str().unwrap());
    let mut all = vec![exp.to_str().unwrap(), "--set", &init];
    for set in [
        "run.dir=\"run\"",
        "data.n=256",
        "data.synthetic.train_pairs=4",
        "data.synthetic.val_pairs=2",
        "train.iterations=2",
        "train.batch_size=1",
        "train.log_every=1",
    ]
    .iter()
    .chain(args)
    {
        all.extend(["--set", set]);
    }
    launch(&all, dir)
}

#[test]
fn training_starts_from_the_shipped_weights_when_asked() {
    let tmp = tempfile::tempdir().unwrap();
    let text = ok(&fine_tune(tmp.path(), &[]));
    // the digest of the file's parameters as loaded, which the model's card names
    let card = std::fs::read_to_string(repo().join("models/README.md")).unwrap();
    let card_digest = card
        .split("# corrmoe-compact-synthetic")
        .nth(1)
        .unwrap()
        .split("param-digest `")
        .nth(1)
        .and_then(|s| s.split('`').next())
        .unwrap();
    assert!(
        text.contains(&format!("(param digest {card_digest})")),
        "{text}"
    );
    // a trained start: a random one's first loss is above 3 on these pairs
    let first_loss: f64 = text
        .lines()
        .find(|l| l.starts_with("iter       1/2"))
        .and_then(|l| l.split("loss ").nth(1))
        .and_then(|s| s.split_whitespace().next())
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("no first loss in\n{text}"));
    assert!(first_loss < 2.0, "first loss {first_loss}\n{text}");
    assert!(tmp.path().join("run/checkpoints").is_dir(), "{text}");

    // weights of another network: refused, naming the key, the file and what differs
    let tmp = tempfile::tempdir().unwrap();
    let text = failed(&fine_tune(tmp.path(), &["model.width=64"]));
    assert!(
        text.contains("error: train.init = ")
            && text.contains("corrmoe-compact-synthetic.safetensors")
            && text.contains("keys that differ: model.width"),
        "{text}"
    );
    assert!(!tmp.path().join("run/checkpoints").exists());

    // another solver for E-hat is no other network: the weights are the same
    let tmp = tempfile::tempdir().unwrap();
    let text = ok(&fine_tune(tmp.path(), &["model.eight_point=\"hartley\""]));
    assert!(
        text.contains(&format!("(param digest {card_digest})")),
        "{text}"
    );
}
