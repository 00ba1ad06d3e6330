//! The evaluation protocol: the RANSAC baseline on the real fixture against OpenCV's numbers,
//! a GT predictor on synthetic data, failures, errors naming the pair, and the JSON result.

use std::path::{Path, PathBuf};
use std::time::Instant;

use corrmoe_config::{EightPoint, EvalConfig, RansacProtocol};
use corrmoe_data::{Batch, EvalItem, EvalPairs, Source, SyntheticParams, synthetic};
use corrmoe_geometry::{Pose, essential_from_pose, estimate_pose, pose_error};
use corrmoe_model::eight_point::weighted_eight_point;
use corrmoe_train::eval::{
    BASELINE, Evaluation, Prediction, evaluate, pair_seed, ransac_baseline, ransac_params,
};
use corrmoe_train::predict::refine;
use corrmoe_train::{Result, TrainError};
use nalgebra::{Matrix3, Vector3};
use serde_json::Value;

fn fixture(file: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../tests/fixtures/realpairs")
        .join(file)
}

fn gt(b: &Batch) -> Pose {
    Pose {
        r: Matrix3::from_fn(|i, j| f64::from(b.rs[3 * i + j])),
        t: Vector3::from_fn(|i, _| f64::from(b.ts[i])),
    }
}

fn points(b: &Batch) -> (Vec<[f64; 2]>, Vec<[f64; 2]>) {
    b.xs.chunks_exact(4)
        .map(|c| {
            (
                [f64::from(c[0]), f64::from(c[1])],
                [f64::from(c[2]), f64::from(c[3])],
            )
        })
        .unzip()
}

/// An error and its causes, as the launcher prints them.
fn as_printed(e: TrainError) -> String {
    format!("{:#}", anyhow::Error::from(e))
}

/// The GT essential matrix and the distances under it.
fn gt_predictor(b: &Batch) -> Result<Prediction> {
    let p = gt(b);
    Prediction::from_essential(b, &essential_from_pose(&p.r, &p.t))
}

fn gt_item(item: &EvalItem) -> Result<Prediction> {
    gt_predictor(&item.batch)
}

fn synthetic_pairs(pairs: usize, n: usize, seed: u64) -> EvalPairs {
    synthetic_pairs_with_outliers(pairs, n, 0.5, seed)
}

fn synthetic_pairs_with_outliers(pairs: usize, n: usize, outliers: f64, seed: u64) -> EvalPairs {
    let params = SyntheticParams {
        pairs,
        n,
        outlier_ratio: [outliers, outliers],
        focal_ratio: corrmoe_data::synthetic::FOCAL_RATIO,
        noise_px: 1.0,
        seed,
    };
    let source = Source::memory(synthetic::generate(&params).unwrap(), 8).unwrap();
    EvalPairs::new(source, 2).unwrap()
}

fn opencv_all_auc() -> [f64; 3] {
    let text = std::fs::read_to_string(fixture("temple_ring-opencv-baseline.json")).unwrap();
    // Python's json writes non-finite floats as bare tokens.
    let text = text
        .replace("-Infinity", "null")
        .replace("Infinity", "null")
        .replace("NaN", "null");
    let v: Value = serde_json::from_str(&text).unwrap();
    let auc = &v["subsets"]["all"]["auc"];
    std::array::from_fn(|i| auc[i].as_f64().unwrap())
}

/// The baseline on the real fixture at 1 px (with the dump's intrinsics): PoseLib 2.0.5 scores
/// 61.1 AUC@5 there (mean of seeds 0-7, README), corrmoe's estimator before its LM local
/// optimisation 56.4; OpenCV's default call 27.4.
#[test]
fn ransac_baseline_on_the_real_fixture_is_at_poselibs_level() {
    let data = fixture("temple_ring-sift-2000-test.hdf5");
    let cfg = EvalConfig {
        ransac_threshold_px: 1.0,
        ..EvalConfig::default()
    };
    let pairs = EvalPairs::new(Source::dump(&data, 5).unwrap(), 2).unwrap();
    let start = Instant::now();
    let ev = evaluate(pairs, &cfg, None, |item| ransac_baseline(item, &cfg, 0))
        .unwrap()
        .labelled("ransac-baseline", &data);
    let elapsed = start.elapsed();
    println!("{}", ev.to_table());
    println!("40 pairs in {elapsed:.2?}");
    let opencv = opencv_all_auc();
    let ours = ev.direct.overall.auc;
    println!("AUC@5/10/20: ours {ours:.2?}, OpenCV {opencv:.2?}");
    assert_eq!(ev.direct.overall.pairs, 40);
    assert!(ev.ransac.is_none());
    assert!(ours[0] >= 59.0, "AUC@5 {:.2}", ours[0]);
    assert!(
        ours[2] >= opencv[2] + 10.0,
        "AUC@20 {:.2} vs OpenCV {:.2}",
        ours[2],
        opencv[2]
    );

    // The baseline's pose (recover_pose on ŷ < 3e-5 under the RANSAC Ê) is the estimator's own
    // (recover_pose on its inliers, seeded as the baseline seeds each pair) on practically
    // every pair.
    let mut differ = 0;
    for (item, res) in EvalPairs::new(Source::dump(&data, 5).unwrap(), 2)
        .unwrap()
        .zip(&ev.per_pair)
    {
        let item = item.unwrap();
        let seed = pair_seed(0, res.index);
        let params = ransac_params(&cfg, item.intrinsics.as_ref(), seed).unwrap();
        let (p1, p2) = points(&item.batch);
        let own = estimate_pose(&p1, &p2, &params).unwrap();
        let e = pose_error(&own.pose, &gt(&item.batch)).max();
        if (e - res.direct.max()).abs() > 1e-6 {
            differ += 1;
        }
    }
    println!("pairs whose pose differs from the estimator's own: {differ}");
    assert!(differ <= 2, "{differ} of 40 pairs differ");
}

/// A threshold in pixels needs the pair's intrinsics: without them the pass stops with an error
/// that says how to choose the normalised protocol; with it, the same pairs evaluate.
#[test]
fn pixel_thresholds_need_intrinsics_and_normalised_ones_do_not() {
    let mut pairs = synthetic::generate(&SyntheticParams {
        pairs: 2,
        n: 100,
        ..SyntheticParams::default()
    })
    .unwrap();
    for p in &mut pairs {
        p.intrinsics = None;
    }
    let source = || EvalPairs::new(Source::memory(pairs.clone(), 8).unwrap(), 2).unwrap();
    let cfg = EvalConfig::default();
    let err = evaluate(source(), &cfg, None, |item| ransac_baseline(item, &cfg, 0)).unwrap_err();
    let msg = as_printed(err);
    assert!(
        msg.contains("pair 0") && msg.contains("eval.ransac_protocol = \"normalised\""),
        "{msg}"
    );
    let cfg = EvalConfig {
        ransac_protocol: RansacProtocol::Normalised,
        ..EvalConfig::default()
    };
    let ev = evaluate(source(), &cfg, None, |item| ransac_baseline(item, &cfg, 0))
        .unwrap()
        .labelled(BASELINE, "synthetic.hdf5");
    assert_eq!(ev.direct.overall.pairs, 2);
    assert!(
        ev.to_table().contains("threshold 1e-3 normalised"),
        "{}",
        ev.to_table()
    );
}

#[test]
fn gt_essential_gives_zero_pose_error_and_perfect_labels() {
    let cfg = EvalConfig::default();
    let ev = evaluate(synthetic_pairs(6, 400, 3), &cfg, Some(0), gt_item).unwrap();
    assert_eq!(ev.direct.overall.pairs, 6);
    for p in &ev.per_pair {
        assert!(p.direct.max() < 0.01, "pair {}: {:?}", p.index, p.direct);
        let r = p.ransac.unwrap();
        // 1 px noise: a few degrees on the weaker pairs.
        assert!(r.max() < 5.0, "pair {}: RANSAC {r:?}", p.index);
        // ŷ under the GT E reproduces the labels, so P = R = 1.
        assert!(p.precision > 0.999 && p.recall > 0.999, "{p:?}");
        assert!(p.pose_mask > 0 && p.pose_mask < p.n);
    }
    let o = &ev.direct.overall;
    assert!(o.auc.iter().all(|&a| a > 99.8), "{:?}", o.auc);
    assert!(
        o.map.iter().all(|&a| (a - 100.0).abs() < 1e-9),
        "{:?}",
        o.map
    );
    for v in [o.precision, o.recall, o.f1, o.f1_mean] {
        assert!(v.unwrap() > 99.9, "{o:?}");
    }
    let r = ev.ransac.as_ref().unwrap();
    assert!(r.overall.auc[2] > 90.0, "{:?}", r.overall.auc);
    // P/R belong to ŷ, not to the pose path.
    assert_eq!(r.overall.precision, o.precision);
    assert_eq!(ev.direct.scenes.len(), 1);
    assert_eq!(ev.direct.scenes[0].scene, synthetic::SCENE);
}

/// What the network's direct path makes of perfect weights: the model's own weighted eight-point
/// solver, with weight only on the correspondences labelled `y < threshold`, then `Ê`'s
/// distances for all N.
fn weights_on_labels(b: &Batch, threshold: f64, solver: EightPoint) -> Result<Prediction> {
    use burn::prelude::{Device, Tensor, TensorData};
    let device = Device::flex();
    let x = Tensor::<3>::from_data(TensorData::new(b.xs.clone(), [1, b.n, 4]), &device);
    let logits: Vec<f32> =
        b.ys.iter()
            .flat_map(|&y| {
                if f64::from(y) < threshold {
                    [8.0, 0.0]
                } else {
                    [-8.0, -40.0]
                }
            })
            .collect();
    let w2 = Tensor::<3>::from_data(TensorData::new(logits, [1, b.n, 2]), &device);
    let e: Vec<f32> = weighted_eight_point(x, w2, solver)
        .into_data()
        .try_to_vec()
        .unwrap();
    let e = Matrix3::from_row_slice(&e.iter().map(|&v| f64::from(v)).collect::<Vec<_>>());
    Prediction::from_essential(b, &e)
}

#[test]
fn the_direct_path_with_the_true_labels_as_weights_recovers_the_pose() {
    // The headline pose path (no RANSAC) is only as good as the weights: with perfect ones it
    // must give near-zero error, on realistic pairs (1 px noise, 50-90 % outliers).
    let cfg = EvalConfig::default();
    for (ratio, seed) in [(0.5, 21), (0.9, 22)] {
        let params = SyntheticParams {
            pairs: 6,
            n: 1000,
            outlier_ratio: [ratio, ratio],
            focal_ratio: corrmoe_data::synthetic::FOCAL_RATIO,
            noise_px: 1.0,
            seed,
        };
        let source = Source::memory(synthetic::generate(&params).unwrap(), 8).unwrap();
        let pairs = EvalPairs::new(source, 2).unwrap();
        let ev = evaluate(pairs, &cfg, None, |item: &EvalItem| {
            let b = &item.batch;
            weights_on_labels(b, 1e-4, EightPoint::Plain)
        })
        .unwrap();
        for p in &ev.per_pair {
            assert!(
                p.direct.max() < 3.0,
                "{ratio}: pair {}: {:?}",
                p.index,
                p.direct
            );
        }
        let auc = ev.direct.overall.auc;
        println!("outlier ratio {ratio}: direct AUC@5/10/20 {auc:?}");
        assert!(auc[0] > 70.0, "{ratio}: {auc:?}");
    }
}

#[test]
fn labels_as_predictions_score_perfect_precision_recall() {
    // A method predicting exactly the GT distances: P = R = F = 100 however E is chosen.
    let cfg = EvalConfig::default();
    let ev = evaluate(synthetic_pairs(3, 200, 5), &cfg, None, |item: &EvalItem| {
        let b = &item.batch;
        let mut p = gt_predictor(b)?;
        p.y_hat = b.ys.clone();
        Ok(p)
    })
    .unwrap();
    let o = &ev.direct.overall;
    assert!((o.precision.unwrap() - 100.0).abs() < 1e-9);
    assert!((o.recall.unwrap() - 100.0).abs() < 1e-9);
    assert!((o.f1.unwrap() - 100.0).abs() < 1e-9);
}

#[test]
fn the_ransac_seed_reproduces_its_numbers_and_another_draws_other_samples() {
    let cfg = EvalConfig::default();
    let run = |seed| evaluate(synthetic_pairs(4, 400, 3), &cfg, Some(seed), gt_item).unwrap();
    let poses =
        |ev: &Evaluation| -> Vec<_> { ev.per_pair.iter().map(|p| p.ransac.unwrap()).collect() };
    let (first, again, other) = (run(0), run(0), run(1));
    assert_eq!(poses(&first), poses(&again));
    assert_ne!(poses(&first), poses(&other), "seed 1 drew seed 0's samples");
    let direct = |ev: &Evaluation| -> Vec<_> { ev.per_pair.iter().map(|p| p.direct).collect() };
    assert_eq!(direct(&first), direct(&other));
}

/// A prediction's weights reach its RANSAC path: at 85 % outliers and 40 samples, weights on
/// the true inliers find the poses that uniform sampling of the same kept points misses; under
/// `eval.ransac_guided = false` they are ignored.
#[test]
fn the_ransac_path_is_guided_by_the_predictions_weights() {
    let cfg = EvalConfig {
        ransac_protocol: RansacProtocol::Normalised,
        ransac_max_iters: 40,
        ..EvalConfig::default()
    };
    let ransac_auc = |weighted: bool, cfg: &EvalConfig| {
        let pairs = synthetic_pairs_with_outliers(6, 400, 0.85, 4);
        let ev = evaluate(pairs, cfg, Some(0), |item: &EvalItem| {
            let b = &item.batch;
            // every point kept (y_hat 0), the weights on the labels
            let labels = b.ys.iter().map(|&y| f32::from(y < 1e-4)).collect();
            Ok(Prediction {
                y_hat: vec![0.0; b.n],
                weights: weighted.then_some(labels),
                ..gt_predictor(b)?
            })
        })
        .unwrap();
        ev.ransac.unwrap().overall.auc
    };
    let (guided, uniform) = (ransac_auc(true, &cfg), ransac_auc(false, &cfg));
    assert!(
        guided[0] > 60.0 && uniform[0] < 30.0,
        "AUC guided {guided:?}, uniform {uniform:?}"
    );
    // eval.ransac_guided = false: the papers' protocol, the weights ignored
    let papers = EvalConfig {
        ransac_guided: false,
        ..cfg
    };
    assert_eq!(ransac_auc(true, &papers), uniform);
}

#[test]
fn failed_predictions_count_as_infinite_errors() {
    let cfg = EvalConfig::default();
    let ev = evaluate(
        synthetic_pairs(4, 100, 7),
        &cfg,
        Some(0),
        |item: &EvalItem| Ok(Prediction::failure(item.batch.n)),
    )
    .unwrap();
    for p in &ev.per_pair {
        assert!(p.direct.max().is_infinite() && p.ransac.unwrap().max().is_infinite());
        assert_eq!(p.pose_mask, 0);
        assert_eq!((p.precision, p.recall), (0.0, 0.0));
    }
    assert_eq!(ev.direct.overall.auc, [0.0; 3]);
    assert_eq!(ev.ransac.unwrap().overall.map, [0.0; 3]);

    // Fewer than 5 masked points: the RANSAC path fails, the direct path still runs.
    let ev = evaluate(
        synthetic_pairs(2, 100, 7),
        &cfg,
        Some(0),
        |item: &EvalItem| {
            let b = &item.batch;
            let mut p = gt_predictor(b)?;
            let keep: Vec<usize> = (0..b.n).filter(|&i| b.ys[i] < 1e-6).take(4).collect();
            for (i, y) in p.y_hat.iter_mut().enumerate() {
                if !keep.contains(&i) {
                    *y = 1.0;
                }
            }
            Ok(p)
        },
    )
    .unwrap();
    for p in &ev.per_pair {
        assert_eq!(p.pose_mask, 4);
        assert!(p.direct.max() < 0.01, "{p:?}");
        assert!(p.ransac.unwrap().max().is_infinite(), "{p:?}");
    }
}

#[test]
fn errors_name_the_pair() {
    let cfg = EvalConfig::default();
    let err = evaluate(synthetic_pairs(2, 50, 1), &cfg, None, |item: &EvalItem| {
        let b = &item.batch;
        let mut p = gt_predictor(b)?;
        p.y_hat.pop();
        Ok(p)
    })
    .unwrap_err();
    let msg = as_printed(err);
    assert!(msg.contains("evaluation pair 0 (seed1/pair0)"), "{msg}");
    assert!(msg.contains("49 distances for 50"), "{msg}");

    let err = evaluate(synthetic_pairs(3, 50, 1), &cfg, None, |item: &EvalItem| {
        let b = &item.batch;
        if b.indices[0] == 2 {
            return Err(TrainError::Invalid("model blew up".into()));
        }
        gt_predictor(b)
    })
    .unwrap_err();
    let msg = as_printed(err);
    assert!(
        msg.contains("predicting evaluation pair 2") && msg.contains("model blew up"),
        "{msg}"
    );
}

#[test]
fn json_has_the_required_keys_and_is_written_atomically() {
    let cfg = EvalConfig::default();
    let ev = evaluate(
        synthetic_pairs(3, 100, 9),
        &cfg,
        Some(0),
        |item: &EvalItem| {
            let b = &item.batch;
            // One failure so that `null` errors are exercised.
            if b.indices[0] == 1 {
                Ok(Prediction::failure(b.n))
            } else {
                gt_predictor(b)
            }
        },
    )
    .unwrap()
    .labelled("gt", "synthetic.hdf5");
    let table = ev.to_table();
    println!("{table}");
    for s in [
        "gt",
        "synthetic.hdf5",
        "AUC@5",
        "AUC@20",
        "mAP@10",
        "overall",
        "  synthetic",
        "RANSAC",
    ] {
        assert!(table.contains(s), "{s:?} missing from\n{table}");
    }

    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("eval.json");
    std::fs::write(&path, "stale").unwrap();
    ev.write_json(&path).unwrap();
    let names: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    assert_eq!(names, ["eval.json"], "no temporary file left behind");

    let v: Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    assert_eq!(v["method"], "gt");
    assert_eq!(v["data"], "synthetic.hdf5");
    assert_eq!(v["pairs"], 3);
    for block in [&v, &v["ransac"]] {
        for key in ["auc", "map"] {
            assert_eq!(block[key].as_array().unwrap().len(), 3, "{key}");
        }
        for key in ["precision", "recall", "f1", "f1_mean"] {
            assert!(block[key].is_f64(), "{key}: {}", block[key]);
        }
        let scene = &block["scenes"][0];
        for key in [
            "scene",
            "pairs",
            "auc",
            "map",
            "precision",
            "recall",
            "f1",
            "f1_mean",
        ] {
            assert!(!scene[key].is_null(), "scene {key}");
        }
    }
    assert_eq!(v["thresholds_deg"], serde_json::json!([5.0, 10.0, 20.0]));
    assert!(v["per_pair"][1]["direct"]["rotation_deg"].is_null());
    // It reads back as written (failures as ∞; floats to the last digit or so).
    let back = Evaluation::read_json(&path).unwrap();
    assert_eq!((&back.method, &back.data), (&ev.method, &ev.data));
    assert_eq!(back.direct.scenes.len(), 1);
    assert_eq!(back.direct.overall.pairs, ev.direct.overall.pairs);
    assert!(
        (back.ransac.unwrap().overall.auc[2] - ev.ransac.as_ref().unwrap().overall.auc[2]).abs()
            < 1e-9
    );
    assert_eq!(back.per_pair.len(), 3);
    assert!(back.per_pair[1].direct.max().is_infinite());
    assert!(
        (back.per_pair[0].ransac.unwrap().max() - ev.per_pair[0].ransac.unwrap().max()).abs()
            < 1e-9
    );
    assert_eq!(back.eval, ev.eval);

    // Without RANSAC the key is there and null.
    let plain = evaluate(synthetic_pairs(1, 50, 9), &cfg, None, gt_item).unwrap();
    plain.write_json(&path).unwrap();
    let v: Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    assert!(v.as_object().unwrap().contains_key("ransac") && v["ransac"].is_null());

    // An unwritable destination (its parent is a file) is an error naming it; nothing is left.
    let bad = path.join("eval.json");
    let msg = as_printed(ev.write_json(&bad).unwrap_err());
    assert!(msg.contains(&bad.display().to_string()), "{msg}");
    let count = std::fs::read_dir(dir.path()).unwrap().count();
    assert_eq!(count, 1);
}

#[test]
fn on_real_pairs_the_direct_path_beats_opencv_once_the_weights_pick_the_accurate_matches() {
    // The spec's solver (no Hartley normalisation) on temple: weight on every labelled inlier
    // (y < 1e-4, up to ~10 px off its epipolar line at f = 1520) gives AUC@5 near 10; weight on
    // the most accurate ones only (y < 1e-6) beats OpenCV's RANSAC. So a trained head that
    // weights by accuracy, as the essential loss teaches, can beat it too. Hartley's frames
    // double what the loose weights give (measured: AUC@5 10 plain, 21 Hartley).
    let data = fixture("temple_ring-sift-2000-test.hdf5");
    let cfg = EvalConfig::default();
    let auc = |threshold: f64, solver| {
        let pairs = EvalPairs::new(Source::dump(&data, 5).unwrap(), 2).unwrap();
        let ev = evaluate(pairs, &cfg, None, |item: &EvalItem| {
            let b = &item.batch;
            weights_on_labels(b, threshold, solver)
        })
        .unwrap();
        ev.direct.overall.auc
    };
    let (loose, tight) = (auc(1e-4, EightPoint::Plain), auc(1e-6, EightPoint::Plain));
    let (loose_h, tight_h) = (
        auc(1e-4, EightPoint::Hartley),
        auc(1e-6, EightPoint::Hartley),
    );
    let opencv = opencv_all_auc();
    println!(
        "direct AUC, plain: labels y < 1e-4 {loose:?}, y < 1e-6 {tight:?}; Hartley: {loose_h:?}, \
         {tight_h:?}; OpenCV {opencv:?}"
    );
    assert!(
        tight[0] > opencv[0] + 10.0,
        "{tight:?} vs OpenCV {opencv:?}"
    );
    assert!(loose[0] < tight[0], "{loose:?} vs {tight:?}");
    assert!(
        loose_h[0] > loose[0] + 10.0,
        "Hartley {loose_h:?} vs plain {loose:?}"
    );
}

#[test]
fn the_sampson_refinement_turns_loose_weights_into_an_accurate_pose() {
    // Weight on every labelled inlier of temple (y < 1e-4, up to ~10 px off its line): the linear
    // fit stays near AUC@5 21 (Hartley); LM on the weighted Sampson residuals with the Cauchy
    // loss, from that fit, lets the accurate matches decide and beats OpenCV's RANSAC (measured:
    // AUC@5 21 -> 61, OpenCV 27).
    let data = fixture("temple_ring-sift-2000-test.hdf5");
    let cfg = EvalConfig::default();
    let auc = |refined: bool| {
        let pairs = EvalPairs::new(Source::dump(&data, 5).unwrap(), 2).unwrap();
        let ev = evaluate(pairs, &cfg, None, |item: &EvalItem| {
            let b = &item.batch;
            let linear = weights_on_labels(b, 1e-4, EightPoint::Hartley)?;
            if !refined {
                return Ok(linear);
            }
            let weights: Vec<f32> = b.ys.iter().map(|&y| f32::from(y < 1e-4)).collect();
            let weighted = Prediction {
                weights: Some(weights),
                ..linear
            };
            Ok(refine(weighted, &b.xs))
        })
        .unwrap();
        ev.direct.overall.auc
    };
    let (linear, refined, opencv) = (auc(false), auc(true), opencv_all_auc());
    println!("direct AUC: linear {linear:?}, refined {refined:?}; OpenCV {opencv:?}");
    assert!(
        refined[0] > linear[0] + 10.0 && refined[0] > opencv[0],
        "refined {refined:?} vs linear {linear:?}, OpenCV {opencv:?}"
    );
}

#[test]
fn hartley_frames_give_a_better_e_hat_than_the_plain_solver_from_the_same_weights() {
    // Weight spread over every inlier (1 px noise, the training set's cameras): the error of the
    // plain problem's algebraic residuals follows the coordinates' scale and offset, Hartley's
    // frames even it out (measured: AUC@5 67 plain, 81 Hartley).
    let cfg = EvalConfig::default();
    let auc = |solver| {
        let params = SyntheticParams {
            pairs: 24,
            n: 1000,
            outlier_ratio: [0.5, 0.5],
            noise_px: 1.0,
            seed: 31,
            ..SyntheticParams::default()
        };
        let source = Source::memory(synthetic::generate(&params).unwrap(), 8).unwrap();
        let pairs = EvalPairs::new(source, 2).unwrap();
        let ev = evaluate(pairs, &cfg, None, |item| {
            weights_on_labels(&item.batch, 1e-4, solver)
        })
        .unwrap();
        ev.direct.overall.auc
    };
    let (plain, hartley) = (auc(EightPoint::Plain), auc(EightPoint::Hartley));
    println!("direct AUC@5/10/20: plain {plain:?}, Hartley {hartley:?}");
    assert!(
        hartley[0] > plain[0] + 5.0,
        "Hartley {hartley:?} vs plain {plain:?}"
    );
}
