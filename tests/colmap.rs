//! COLMAP databases through corrmoe, with the real COLMAP (Debian's `colmap`, headless; CI
//! installs it): a folder of photographs to a database `colmap mapper` reconstructs, a database
//! COLMAP made pruned in place, and the bad inputs of both. The databases are read back here
//! with SQLite directly and checked against what the tests compute themselves: pair ids, blob
//! sizes, the kept matches, the poses of the reconstruction against the fixture's ground truth.
//!
//! The photographs are the three frames of `tests/fixtures/coke` (a training source, not
//! reserved data), whose COLMAP model holds their true poses.

mod common;

use std::collections::{BTreeMap, HashSet};
use std::path::{Path, PathBuf};
use std::process::Command;

use common::*;
use nalgebra::{Matrix3, Quaternion, UnitQuaternion, Vector3};
use rusqlite::Connection;
use serde_json::Value;

/// The fixture's OPENCV camera (cameras.txt) in OpenCV's pixel convention: fx, fy, cx - 0.5,
/// cy - 0.5. Its small distortion is left out: the databases get a PINHOLE camera.
const K_COKE: &str = "801.79408969915664,799.73187850794227,268.5235701052498,472.28808462624295";
/// The same camera in COLMAP's convention, for `colmap feature_extractor`.
const K_COKE_COLMAP: &str =
    "801.79408969915664,799.73187850794227,269.0235701052498,472.78808462624295";
const PAIR_ID_FACTOR: i64 = 2_147_483_647;
/// The most rotation and translation-direction error (degrees) of a relative pose. The frames are
/// 3-8 degrees apart with a short baseline and the camera's distortion is left out; COLMAP's own
/// extraction, matching and verification on them (PINHOLE camera, mapper as below) reached 14.0
/// and 21.8 degrees (one run); with the shipped model, mapper seeds 0-2, corrmoe's folder path
/// 1.2-2.0 and 17.3-18.5, `prune-database` 5.3-5.4 and 15.7-15.7. The mapper is not repeatable
/// from run to run (two threads): one run of `prune-database`'s database at seed 0 gave 17.4 and
/// 135.0.
const POSE_TOLERANCE: (f64, f64) = (8.0, 25.0);

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn coke() -> PathBuf {
    repo().join("tests/fixtures/coke")
}

fn real_model() -> String {
    s(&repo().join("models/corrmoe-compact-real.safetensors")).to_owned()
}

/// Runs COLMAP (`CORRMOE_COLMAP`, else `colmap` on the PATH) headless and returns its output;
/// a COLMAP that is missing or fails fails the test.
fn colmap(args: &[&str]) -> String {
    let program = std::env::var_os("CORRMOE_COLMAP").unwrap_or_else(|| "colmap".into());
    let out = Command::new(&program)
        .args(args)
        .env("QT_QPA_PLATFORM", "offscreen")
        .output()
        .unwrap_or_else(|e| {
            panic!(
                "cannot run {program:?} ({e}): these tests need COLMAP (Debian: apt-get install colmap; .ci/run installs it)"
            )
        });
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success(), "colmap {args:?} failed:\n{text}");
    text
}

/// `colmap mapper` with settings for three close frames (a small initial triangulation angle,
/// a model of three images kept), then the model as text.
fn mapper(db: &Path, images: &Path, out: &Path, seed: u32) -> PathBuf {
    let out = out.join(format!("seed-{seed}"));
    let sparse = out.join("sparse");
    std::fs::create_dir_all(&sparse).unwrap();
    colmap(&[
        "mapper",
        "--database_path",
        s(db),
        "--image_path",
        s(images),
        "--output_path",
        s(&sparse),
        "--Mapper.init_min_tri_angle",
        "4",
        "--Mapper.init_min_num_inliers",
        "30",
        "--Mapper.min_model_size",
        "3",
        "--Mapper.multiple_models",
        "0",
        "--Mapper.extract_colors",
        "0",
        "--Mapper.num_threads",
        "2",
        "--random_seed",
        &seed.to_string(),
    ]);
    let text = out.join("text");
    std::fs::create_dir_all(&text).unwrap();
    colmap(&[
        "model_converter",
        "--input_path",
        s(&sparse.join("0")),
        "--output_path",
        s(&text),
        "--output_type",
        "TXT",
    ]);
    text
}

/// World-to-camera poses by image name from a COLMAP text model's images.txt.
fn poses(model: &Path) -> BTreeMap<String, (Matrix3<f64>, Vector3<f64>)> {
    let text = std::fs::read_to_string(model.join("images.txt")).unwrap();
    let lines: Vec<&str> = text.lines().filter(|l| !l.starts_with('#')).collect();
    lines
        .chunks(2)
        .map(|two| {
            let f: Vec<&str> = two[0].split_whitespace().collect();
            let v: Vec<f64> = f[1..8].iter().map(|x| x.parse().unwrap()).collect();
            let q = UnitQuaternion::from_quaternion(Quaternion::new(v[0], v[1], v[2], v[3]));
            (
                f[9].to_string(),
                (
                    *q.to_rotation_matrix().matrix(),
                    Vector3::new(v[4], v[5], v[6]),
                ),
            )
        })
        .collect()
}

fn angle(a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
    (a.dot(b) / (a.norm() * b.norm()))
        .clamp(-1.0, 1.0)
        .acos()
        .to_degrees()
}

/// Every relative pose of the reconstruction against the ground truth: the largest rotation
/// error and the largest translation-direction error (degrees).
fn pose_errors(model: &Path) -> (usize, f64, f64) {
    let (truth, found) = (poses(&coke().join("text")), poses(model));
    let names: Vec<&String> = found.keys().collect();
    let (mut rot, mut dir) = (0.0f64, 0.0f64);
    for (i, a) in names.iter().enumerate() {
        for b in &names[i + 1..] {
            let relative = |m: &BTreeMap<String, (Matrix3<f64>, Vector3<f64>)>| {
                let ((ra, ta), (rb, tb)) = (m[*a], m[*b]);
                let r = rb * ra.transpose();
                (r, tb - r * ta)
            };
            let ((r1, t1), (r2, t2)) = (relative(&truth), relative(&found));
            let cos = (((r1.transpose() * r2).trace() - 1.0) / 2.0).clamp(-1.0, 1.0);
            rot = rot.max(cos.acos().to_degrees());
            dir = dir.max(angle(&t1, &t2));
        }
    }
    (names.len(), rot, dir)
}

fn floats<T: Copy>(blob: &[u8], from: impl Fn([u8; 4]) -> T) -> Vec<T> {
    blob.chunks_exact(4)
        .map(|c| from(c.try_into().unwrap()))
        .collect()
}

fn doubles(blob: &[u8]) -> Vec<f64> {
    blob.chunks_exact(8)
        .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
        .collect()
}

/// A database's tables as the tests read them: images by id, keypoints by image id, raw and
/// verified matches by pair id.
struct Tables {
    images: BTreeMap<i64, String>,
    keypoints: BTreeMap<i64, Vec<[f32; 2]>>,
    matches: BTreeMap<i64, Vec<[u32; 2]>>,
    /// pair id -> (config, matches, F, E, qvec, tvec)
    geometries: BTreeMap<
        i64,
        (
            i64,
            Vec<[u32; 2]>,
            Matrix3<f64>,
            Matrix3<f64>,
            Vec<f64>,
            Vec<f64>,
        ),
    >,
}

fn read_tables(db: &Path) -> Tables {
    let c = Connection::open(db).unwrap();
    let images = c
        .prepare("SELECT image_id, name FROM images")
        .unwrap()
        .query_map([], |r| Ok((r.get(0)?, r.get(1)?)))
        .unwrap()
        .map(Result::unwrap)
        .collect();
    let mut keypoints = BTreeMap::new();
    let mut stmt = c
        .prepare("SELECT image_id, rows, cols, data FROM keypoints")
        .unwrap();
    for row in stmt
        .query_map([], |r| {
            Ok((
                r.get::<_, i64>(0)?,
                r.get::<_, i64>(1)?,
                r.get::<_, i64>(2)?,
                r.get::<_, Vec<u8>>(3)?,
            ))
        })
        .unwrap()
    {
        let (id, rows, cols, data) = row.unwrap();
        assert_eq!(
            data.len() as i64,
            rows * cols * 4,
            "keypoints of image {id}: blob size"
        );
        let v = floats(&data, f32::from_le_bytes);
        keypoints.insert(
            id,
            v.chunks_exact(cols as usize)
                .map(|k| [k[0], k[1]])
                .collect(),
        );
    }
    let pairs = |blob: &[u8], rows: i64| -> Vec<[u32; 2]> {
        assert_eq!(
            blob.len() as i64,
            rows * 8,
            "a match blob holds rows x 2 u32"
        );
        floats(blob, u32::from_le_bytes)
            .chunks_exact(2)
            .map(|m| [m[0], m[1]])
            .collect()
    };
    let mut matches = BTreeMap::new();
    let mut stmt = c
        .prepare("SELECT pair_id, rows, cols, data FROM matches")
        .unwrap();
    for row in stmt
        .query_map([], |r| {
            Ok((
                r.get::<_, i64>(0)?,
                r.get::<_, i64>(1)?,
                r.get::<_, i64>(2)?,
                r.get::<_, Option<Vec<u8>>>(3)?,
            ))
        })
        .unwrap()
    {
        let (id, rows, cols, data) = row.unwrap();
        assert!(rows == 0 || cols == 2);
        matches.insert(id, pairs(&data.unwrap_or_default(), rows));
    }
    let mut geometries = BTreeMap::new();
    let mut stmt = c
        .prepare("SELECT pair_id, rows, data, config, F, E, qvec, tvec FROM two_view_geometries")
        .unwrap();
    for row in stmt
        .query_map([], |r| {
            Ok((
                r.get::<_, i64>(0)?,
                r.get::<_, i64>(1)?,
                r.get::<_, Option<Vec<u8>>>(2)?,
                r.get::<_, i64>(3)?,
                r.get::<_, Vec<u8>>(4)?,
                r.get::<_, Vec<u8>>(5)?,
                r.get::<_, Vec<u8>>(6)?,
                r.get::<_, Vec<u8>>(7)?,
            ))
        })
        .unwrap()
    {
        let (id, rows, data, config, f, e, q, t) = row.unwrap();
        assert_eq!(
            (f.len(), e.len(), q.len(), t.len()),
            (72, 72, 32, 24),
            "pair {id}: model blobs"
        );
        geometries.insert(
            id,
            (
                config,
                pairs(&data.unwrap_or_default(), rows),
                Matrix3::from_row_slice(&doubles(&f)),
                Matrix3::from_row_slice(&doubles(&e)),
                doubles(&q),
                doubles(&t),
            ),
        );
    }
    Tables {
        images,
        keypoints,
        matches,
        geometries,
    }
}

/// The verified matches of every pair: one-to-one, a subset of the raw matches, on their F
/// (pixels) and E = [t]x R of the stored pose. Returns the pairs with a geometry.
fn check_geometries(t: &Tables, calibrated: i64) -> usize {
    let mut verified = 0;
    for (&id, (config, kept, f, e, q, tv)) in &t.geometries {
        let raw: HashSet<[u32; 2]> = t.matches[&id].iter().copied().collect();
        let (id1, id2) = (id / PAIR_ID_FACTOR, id % PAIR_ID_FACTOR);
        assert!(id1 < id2 && t.images.contains_key(&id1) && t.images.contains_key(&id2));
        if *config == 1 {
            assert!(
                kept.is_empty(),
                "pair {id}: a DEGENERATE pair keeps no matches"
            );
            continue;
        }
        assert_eq!(*config, calibrated, "pair {id}: configuration");
        verified += 1;
        let (mut seen1, mut seen2) = (HashSet::new(), HashSet::new());
        let mut residual = Vec::new();
        for m in kept {
            assert!(
                raw.contains(m),
                "pair {id}: kept match {m:?} is not a raw match"
            );
            assert!(
                seen1.insert(m[0]) && seen2.insert(m[1]),
                "pair {id}: not one-to-one"
            );
            let (p, r) = (
                t.keypoints[&id1][m[0] as usize],
                t.keypoints[&id2][m[1] as usize],
            );
            let (x1, x2) = (
                Vector3::new(f64::from(p[0]), f64::from(p[1]), 1.0),
                Vector3::new(f64::from(r[0]), f64::from(r[1]), 1.0),
            );
            // The distance of x2 from x1's epipolar line, in pixels.
            let line = f * x1;
            residual.push((x2.dot(&line) / line.xy().norm()).abs());
        }
        residual.sort_by(f64::total_cmp);
        let median = residual[residual.len() / 2];
        assert!(
            median < 2.0,
            "pair {id}: median epipolar distance {median} px under F"
        );
        if q.iter().all(|&v| v == 0.0) {
            continue; // no pose: E is the network's E-hat
        }
        let rot = UnitQuaternion::from_quaternion(Quaternion::new(q[0], q[1], q[2], q[3]));
        let tt = Vector3::new(tv[0], tv[1], tv[2]);
        let tx = Matrix3::new(0.0, -tt.z, tt.y, tt.z, 0.0, -tt.x, -tt.y, tt.x, 0.0);
        let from_pose = tx * rot.to_rotation_matrix().matrix();
        let scale = from_pose.norm() / e.norm();
        assert!(
            (from_pose - e * scale).norm() < 1e-6 * from_pose.norm()
                || (from_pose + e * scale).norm() < 1e-6 * from_pose.norm(),
            "pair {id}: E is not [t]x R of the stored pose"
        );
    }
    verified
}

#[test]
fn a_folder_of_photographs_becomes_a_database_colmap_reconstructs_with_the_true_poses() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("coke.db");
    let images = coke().join("images");
    let model = real_model();
    let text = ok(&launch(
        &[
            "match",
            &model,
            "--images",
            s(&images),
            "--pairs",
            "exhaustive",
            "--k",
            K_COKE,
            "--database",
            s(&db),
            // One pair per pass, as `match` on two images below: the same arithmetic, so the
            // same mask to the last bit.
            "--batch",
            "1",
        ],
        dir.path(),
    ));
    assert!(
        text.contains("3 images") && text.contains("colmap mapper"),
        "{text}"
    );
    let t = read_tables(&db);
    let names: Vec<&str> = t.images.values().map(String::as_str).collect();
    assert_eq!(names, ["0001.jpg", "0005.jpg", "0009.jpg"]);

    let c = Connection::open(&db).unwrap();
    let (model_id, width, height, params, prior): (i64, i64, i64, Vec<u8>, i64) = c
        .query_row(
            "SELECT model, width, height, params, prior_focal_length FROM cameras",
            [],
            |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?, r.get(3)?, r.get(4)?)),
        )
        .unwrap();
    let want: Vec<f64> = K_COKE_COLMAP
        .split(',')
        .map(|v| v.parse().unwrap())
        .collect();
    assert_eq!(
        (model_id, width, height, prior),
        (1, 540, 960, 1),
        "one known PINHOLE camera"
    );
    for (got, want) in doubles(&params).iter().zip(&want) {
        assert!(
            (got - want).abs() < 1e-9,
            "COLMAP's principal point is OpenCV's + 0.5"
        );
    }
    let descriptors: Vec<(i64, i64, i64, i64)> = c
        .prepare("SELECT image_id, rows, cols, length(data) FROM descriptors")
        .unwrap()
        .query_map([], |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?, r.get(3)?)))
        .unwrap()
        .map(Result::unwrap)
        .collect();
    for (id, rows, cols, len) in descriptors {
        assert_eq!(
            (rows, cols, len),
            (t.keypoints[&id].len() as i64, 128, rows * 128)
        );
    }

    // The pairs under COLMAP's ids; every keypoint of the first image has its nearest neighbour.
    let ids: Vec<i64> = t.images.keys().copied().collect();
    let want: Vec<i64> = vec![
        ids[0] * PAIR_ID_FACTOR + ids[1],
        ids[0] * PAIR_ID_FACTOR + ids[2],
        ids[1] * PAIR_ID_FACTOR + ids[2],
    ];
    assert_eq!(t.matches.keys().copied().collect::<Vec<_>>(), want);
    assert_eq!(t.geometries.keys().copied().collect::<Vec<_>>(), want);
    for (&id, m) in &t.matches {
        assert_eq!(
            m.len(),
            t.keypoints[&(id / PAIR_ID_FACTOR)].len(),
            "pair {id}"
        );
    }
    assert!(check_geometries(&t, 2) >= 2, "at least two pairs verified");

    // `match` on the first pair says the same: keypoints (OpenCV's, + 0.5 in the database) and
    // the model's mask, of which the database keeps a one-to-one part.
    let json = dir.path().join("pair.json");
    ok(&launch(
        &[
            "match",
            &model,
            s(&images.join("0001.jpg")),
            s(&images.join("0005.jpg")),
            "--k1",
            K_COKE,
            "--k2",
            K_COKE,
            "--output",
            s(&json),
        ],
        dir.path(),
    ));
    let doc: Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let pair = &doc["pairs"][0];
    let keypoints = pair["keypoints"].as_array().unwrap();
    let mask: Vec<bool> = pair["mask"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m.as_bool().unwrap())
        .collect();
    let first = &t.keypoints[&ids[0]];
    assert_eq!(keypoints.len(), first.len());
    for (k, db_point) in keypoints.iter().zip(first) {
        for (c, got) in db_point.iter().enumerate() {
            let opencv = k[c].as_f64().unwrap();
            assert!(
                (f64::from(*got) - (opencv + 0.5)).abs() < 1e-3,
                "{k:?} vs {db_point:?}"
            );
        }
    }
    let kept = &t.geometries[&want[0]].1;
    let masked: HashSet<u32> = (0u32..)
        .zip(&mask)
        .filter(|(_, m)| **m)
        .map(|(i, _)| i)
        .collect();
    assert!(
        kept.iter().all(|m| masked.contains(&m[0])),
        "kept matches the model rejected"
    );
    let used2: HashSet<u32> = kept.iter().map(|m| m[1]).collect();
    let used1: HashSet<u32> = kept.iter().map(|m| m[0]).collect();
    let raw = &t.matches[&want[0]];
    for &i in &masked {
        assert!(
            used1.contains(&i) || used2.contains(&raw[i as usize][1]),
            "match {i} was kept by the model, is free, and is missing from the database"
        );
    }

    // COLMAP reconstructs from the database alone, with the fixture's true relative poses.
    assert_reconstructs_the_truth(&db, &images, dir.path());
}

#[test]
fn a_cameras_file_gives_each_image_its_intrinsics() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("coke.db");
    let images = coke().join("images");
    let (pairs, cameras) = (dir.path().join("pairs.txt"), dir.path().join("cameras.txt"));
    std::fs::write(&pairs, "0001.jpg 0005.jpg\n").unwrap();
    // Two images with the fixture's camera, one with another focal length (nine entries of K).
    let k = K_COKE.replace(',', " ");
    std::fs::write(
        &cameras,
        format!(
            "# name fx fy cx cy, or name and K\n0001.jpg {k}\n0009.jpg 900 0 268.5 0 900 472.5 0 0 1\n0005.jpg {k}\n"
        ),
    )
    .unwrap();
    let model = real_model();
    let text = ok(&launch(
        &[
            "match",
            &model,
            "--images",
            s(&images),
            "--pairs",
            s(&pairs),
            "--cameras",
            s(&cameras),
            "--database",
            s(&db),
        ],
        dir.path(),
    ));
    assert!(!text.contains("COLMAP's guess"), "{text}");
    let c = Connection::open(&db).unwrap();
    let cameras: Vec<(i64, Vec<f64>, i64)> = c
        .prepare(
            "SELECT images.name, cameras.model, cameras.params, cameras.prior_focal_length \
             FROM images JOIN cameras USING (camera_id) ORDER BY images.name",
        )
        .unwrap()
        .query_map([], |r| {
            Ok((r.get(1)?, doubles(&r.get::<_, Vec<u8>>(2)?), r.get(3)?))
        })
        .unwrap()
        .map(Result::unwrap)
        .collect();
    let coke: Vec<f64> = K_COKE_COLMAP
        .split(',')
        .map(|v| v.parse().unwrap())
        .collect();
    let want = [
        (1, coke.clone(), 1),
        (1, coke, 1),
        (1, vec![900.0, 900.0, 269.0, 473.0], 1),
    ];
    assert_eq!(cameras.len(), 3);
    for (got, want) in cameras.iter().zip(&want) {
        assert_eq!((got.0, got.2), (want.0, want.2), "a known PINHOLE camera");
        for (g, w) in got.1.iter().zip(&want.1) {
            assert!((g - w).abs() < 1e-9, "{got:?} vs {want:?}");
        }
    }
    let distinct: i64 = c
        .query_row("SELECT count(*) FROM cameras", [], |r| r.get(0))
        .unwrap();
    assert_eq!(distinct, 2, "one camera per image size and K");
}

/// `--device` reaches the network in the folder path: on the GPU code path (burn-cubecl over
/// Mesa's lavapipe, as CUDA runs it; feature `wgpu`) the model keeps the matches the CPU keeps.
#[cfg(feature = "wgpu")]
#[test]
fn a_folder_pruned_on_the_gpu_code_path_keeps_what_the_cpu_keeps() {
    let dir = tempfile::tempdir().unwrap();
    let images = coke().join("images");
    let pairs = dir.path().join("pairs.txt");
    std::fs::write(&pairs, "0001.jpg 0005.jpg\n").unwrap();
    let model = real_model();
    let kept = |device: &str| {
        let db = dir.path().join(format!("{device}.db"));
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_corrmoe-launch"));
        cmd.args([
            "match",
            &model,
            "--images",
            s(&images),
            "--pairs",
            s(&pairs),
        ])
        .args(["--k", K_COKE, "--database", s(&db), "--device", device])
        .env("CUBECL_WGPU_DEFAULT_DEVICE", "Cpu")
        .current_dir(dir.path());
        ok(&cmd.output().unwrap());
        let t = read_tables(&db);
        let (_, kept, ..) = t.geometries.into_values().next().expect("one pair");
        kept.into_iter().collect::<HashSet<[u32; 2]>>()
    };
    let (cpu, gpu) = (kept("cpu"), kept("wgpu"));
    let shared = cpu.intersection(&gpu).count();
    assert!(cpu.len() > 100, "the CPU kept {} matches", cpu.len());
    assert!(
        shared as f64 >= 0.95 * cpu.len().max(gpu.len()) as f64,
        "cpu kept {}, wgpu {}, both {shared}",
        cpu.len(),
        gpu.len()
    );
}

#[test]
fn a_database_colmap_made_is_pruned_in_place_and_reconstructs() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("colmap.db");
    let images = coke().join("images");
    colmap(&[
        "feature_extractor",
        "--database_path",
        s(&db),
        "--image_path",
        s(&images),
        "--ImageReader.camera_model",
        "PINHOLE",
        "--ImageReader.single_camera",
        "1",
        "--ImageReader.camera_params",
        K_COKE_COLMAP,
        "--SiftExtraction.use_gpu",
        "0",
        "--SiftExtraction.num_threads",
        "2",
    ]);
    colmap(&[
        "exhaustive_matcher",
        "--database_path",
        s(&db),
        "--SiftMatching.use_gpu",
        "0",
        "--SiftMatching.num_threads",
        "2",
    ]);
    let before = read_tables(&db);
    let text = ok(&launch(
        &[
            "prune-database",
            &real_model(),
            "--database",
            s(&db),
            "--images",
            s(&images),
        ],
        dir.path(),
    ));
    assert!(text.contains("matches kept"), "{text}");
    let after = read_tables(&db);
    assert_eq!(before.matches, after.matches, "the raw matches are kept");
    assert_eq!(before.keypoints, after.keypoints);
    let pairs: Vec<i64> = before
        .matches
        .iter()
        .filter(|(_, m)| !m.is_empty())
        .map(|(&id, _)| id)
        .collect();
    assert_eq!(after.geometries.keys().copied().collect::<Vec<_>>(), pairs);
    assert_ne!(
        before.geometries.values().map(|g| &g.1).collect::<Vec<_>>(),
        after.geometries.values().map(|g| &g.1).collect::<Vec<_>>(),
        "the geometries are the model's, not COLMAP's"
    );
    assert!(
        check_geometries(&after, 2) >= 2,
        "at least two pairs verified"
    );
    assert_reconstructs_the_truth(&db, &images, dir.path());
}

/// `colmap mapper` on `db` registers all three coke frames, with relative poses within
/// [`POSE_TOLERANCE`] of the fixture's, for at least two of the mapper's seeds 0-2: on three
/// frames and a few hundred matches one seed's RANSAC can settle elsewhere.
fn assert_reconstructs_the_truth(db: &Path, images: &Path, dir: &Path) {
    let runs: Vec<(usize, f64, f64)> = (0..3)
        .map(|seed| pose_errors(&mapper(db, images, dir, seed)))
        .collect();
    eprintln!("mapper seeds 0-2: (registered, rotation, translation direction) {runs:?}");
    let good = runs
        .iter()
        .filter(|(registered, rot, dir_err)| {
            *registered == 3 && *rot < POSE_TOLERANCE.0 && *dir_err < POSE_TOLERANCE.1
        })
        .count();
    assert!(
        good >= 2,
        "relative poses off the truth or images unregistered, mapper seeds 0-2: {runs:?}"
    );
}

/// A COLMAP database with two images and a match between them, made by COLMAP's own
/// `database_creator`; `keypoints` says whether it gets keypoints.
fn small_database(dir: &Path, name: &str, keypoints: bool) -> PathBuf {
    let db = dir.join(name);
    colmap(&["database_creator", "--database_path", s(&db)]);
    let c = Connection::open(&db).unwrap();
    let params: Vec<u8> = [500.0f64, 500.0, 270.0, 480.0]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    c.execute(
        "INSERT INTO cameras (model, width, height, params, prior_focal_length) VALUES (1, 540, 960, ?1, 1)",
        [params],
    )
    .unwrap();
    for name in ["0001.jpg", "0005.jpg"] {
        c.execute(
            "INSERT INTO images (name, camera_id) VALUES (?1, 1)",
            [name],
        )
        .unwrap();
        if keypoints {
            let points: Vec<u8> = (0..100)
                .flat_map(|i| [i as f32, 2.0 * i as f32])
                .flat_map(f32::to_le_bytes)
                .collect();
            c.execute(
                "INSERT INTO keypoints (image_id, rows, cols, data) VALUES ((SELECT image_id FROM images WHERE name = ?1), 100, 2, ?2)",
                rusqlite::params![name, points],
            )
            .unwrap();
        }
    }
    let matches: Vec<u8> = (0u32..100)
        .flat_map(|i| [i, i])
        .flat_map(u32::to_le_bytes)
        .collect();
    c.execute(
        "INSERT INTO matches (pair_id, rows, cols, data) VALUES (?1, 100, 2, ?2)",
        rusqlite::params![PAIR_ID_FACTOR + 2, matches],
    )
    .unwrap();
    db
}

#[test]
fn bad_databases_are_named_and_left_unchanged() {
    let dir = tempfile::tempdir().unwrap();
    let model = real_model();
    let missing = dir.path().join("missing.db");
    let text_file = dir.path().join("notes.db");
    std::fs::write(
        &text_file,
        "a text file that has nothing to do with COLMAP or SQLite at all",
    )
    .unwrap();
    let other = dir.path().join("other.db");
    Connection::open(&other)
        .unwrap()
        .execute_batch("CREATE TABLE things (x INTEGER)")
        .unwrap();
    let no_keypoints = small_database(dir.path(), "no-keypoints.db", false);
    let good = small_database(dir.path(), "good.db", true);
    let no_matches = small_database(dir.path(), "no-matches.db", true);
    Connection::open(&no_matches)
        .unwrap()
        .execute("DELETE FROM matches", [])
        .unwrap();
    let lacking = dir.path().join("lacking");
    std::fs::create_dir(&lacking).unwrap();
    std::fs::copy(coke().join("images/0001.jpg"), lacking.join("0001.jpg")).unwrap();

    let cases: Vec<(&Path, Vec<&str>, String)> = vec![
        (
            &missing,
            vec![],
            format!("{}: no such file", missing.display()),
        ),
        (
            &text_file,
            vec![],
            format!("{}: not an SQLite database", text_file.display()),
        ),
        (
            &other,
            vec![],
            format!(
                "{}: not a COLMAP database: no table cameras",
                other.display()
            ),
        ),
        (
            &no_keypoints,
            vec![],
            format!(
                "{}: image 0001.jpg has no keypoints",
                no_keypoints.display()
            ),
        ),
        (
            &no_matches,
            vec![],
            format!("{}: the database holds no matches", no_matches.display()),
        ),
        (
            &good,
            vec!["--images", s(&lacking)],
            format!(
                "{}: image 0005.jpg is not in {}",
                good.display(),
                lacking.display()
            ),
        ),
    ];
    for (db, extra, expected) in cases {
        let before = std::fs::read(db).ok();
        let mut args = vec!["prune-database", model.as_str(), "--database", s(db)];
        args.extend(extra);
        let text = failed(&launch(&args, dir.path()));
        assert!(
            text.contains(&expected),
            "expected {expected:?} in:\n{text}"
        );
        assert_eq!(std::fs::read(db).ok(), before, "{} changed", db.display());
    }

    // Locked by another program: named, and nothing written.
    let holder = Connection::open(&good).unwrap();
    holder.execute_batch("BEGIN EXCLUSIVE").unwrap();
    let text = failed(&launch(
        &["prune-database", &model, "--database", s(&good)],
        dir.path(),
    ));
    assert!(
        text.contains(&format!("{}: the database is locked", good.display())),
        "{text}"
    );
    holder.execute_batch("ROLLBACK").unwrap();
    let geometries: i64 = holder
        .query_row("SELECT count(*) FROM two_view_geometries", [], |r| r.get(0))
        .unwrap();
    assert_eq!(geometries, 0);
}

#[test]
fn bad_folders_and_pair_lists_are_named_and_write_no_database() {
    let dir = tempfile::tempdir().unwrap();
    let model = real_model();
    let images = coke().join("images");
    let db = dir.path().join("out.db");
    let (unknown, empty, lonely) = (
        dir.path().join("unknown.txt"),
        dir.path().join("empty.txt"),
        dir.path().join("lonely"),
    );
    std::fs::write(&unknown, "0001.jpg 0005.jpg\n0001.jpg nope.jpg\n").unwrap();
    std::fs::write(&empty, "# no pairs here\n\n").unwrap();
    std::fs::create_dir(&lonely).unwrap();
    std::fs::copy(images.join("0001.jpg"), lonely.join("0001.jpg")).unwrap();
    let (partial, stranger) = (
        dir.path().join("partial.txt"),
        dir.path().join("stranger.txt"),
    );
    let k = "801.8 799.7 268.5 472.3";
    std::fs::write(&partial, format!("0001.jpg {k}\n0005.jpg {k}\n")).unwrap();
    std::fs::write(&stranger, format!("0001.jpg {k}\nother.jpg {k}\n")).unwrap();
    let existing = dir.path().join("existing.db");
    std::fs::write(&existing, "keep me").unwrap();
    let cases: Vec<(Vec<&str>, String)> = vec![
        (
            vec![
                "--images",
                s(&images),
                "--pairs",
                s(&unknown),
                "--database",
                s(&db),
            ],
            format!(
                "{}:2: image nope.jpg is not in {}",
                unknown.display(),
                images.display()
            ),
        ),
        (
            vec![
                "--images",
                s(&images),
                "--pairs",
                s(&empty),
                "--database",
                s(&db),
            ],
            format!("--pairs {}: no pairs to match", empty.display()),
        ),
        (
            vec!["--images", s(&lonely), "--database", s(&db)],
            format!("--images {}: found 1 photographs", lonely.display()),
        ),
        (
            vec![
                "--images",
                s(&images),
                "--pairs",
                "sequential:0",
                "--database",
                s(&db),
            ],
            "--pairs sequential:0: K must be".into(),
        ),
        (
            vec![
                "--images",
                s(&images),
                "--cameras",
                s(&partial),
                "--database",
                s(&db),
            ],
            format!("{}: no line for image 0009.jpg", partial.display()),
        ),
        (
            vec![
                "--images",
                s(&images),
                "--cameras",
                s(&stranger),
                "--database",
                s(&db),
            ],
            format!(
                "{}:2: image other.jpg is not in the folder",
                stranger.display()
            ),
        ),
        (
            vec!["--images", s(&images), "--database", s(&existing)],
            format!("--database {}: exists", existing.display()),
        ),
    ];
    for (extra, expected) in cases {
        let mut args = vec!["match", model.as_str()];
        args.extend(extra);
        let text = failed(&launch(&args, dir.path()));
        assert!(
            text.contains(&expected),
            "expected {expected:?} in:\n{text}"
        );
        assert!(!db.exists(), "a failed run wrote a database");
        let left: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        assert!(left.iter().all(|n| !n.contains(".tmp")), "{left:?}");
    }
    assert_eq!(std::fs::read_to_string(&existing).unwrap(), "keep me");
}
