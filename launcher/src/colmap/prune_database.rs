//! `prune-database`: the keypoints and raw matches of a database COLMAP's `feature_extractor` and
//! a matcher wrote, pruned by the model, its verdict written as the `two_view_geometries` (the
//! matches kept). The database is locked from the start and changed in one transaction.

use std::collections::{BTreeSet, HashMap};
use std::path::Path;

use anyhow::{Context, bail, ensure};
use corrmoe_colmap::{CameraRow, Database, ImageRow};
use corrmoe_config::DeviceSpec;
use corrmoe_data::reconstruction::{Camera, CameraModel};
use corrmoe_train::device::device;
use corrmoe_train::export::load_trained;
use corrmoe_vision::{Distortion, undistort_points};
use nalgebra::Matrix3;
use rayon::prelude::*;

use super::PruneDatabaseArgs;
use super::verify::{self, Pair, View, colmap_k};

pub fn run(args: &PruneDatabaseArgs) -> anyhow::Result<()> {
    let file = &args.database;
    let db = Database::open(file)?;
    let images = db.images()?;
    let cameras: HashMap<u32, CameraRow> = db.cameras()?.into_iter().map(|c| (c.id, c)).collect();
    if let Some(dir) = &args.images {
        for image in &images {
            ensure!(
                dir.join(&image.name).is_file(),
                "{}: image {} is not in {}; nothing was changed",
                file.display(),
                image.name,
                dir.display()
            );
        }
    }
    let by_id: HashMap<u32, usize> = images
        .iter()
        .enumerate()
        .map(|(i, im)| (im.id, i))
        .collect();
    let matched: Vec<_> = db
        .matches()?
        .into_iter()
        .filter(|m| !m.matches.is_empty())
        .collect();
    ensure!(
        !matched.is_empty(),
        "{}: the database holds no matches; run one of COLMAP's matchers first (e.g. `colmap exhaustive_matcher`)",
        file.display()
    );
    // The images some pair matches, each once; a pair refers to them by position here.
    let used: Vec<usize> = matched
        .iter()
        .flat_map(|m| [m.image1, m.image2])
        .map(|id| {
            by_id.get(&id).copied().with_context(|| {
                format!(
                    "{}: matches name image id {id}, which images does not hold",
                    file.display()
                )
            })
        })
        .collect::<anyhow::Result<BTreeSet<usize>>>()?
        .into_iter()
        .collect();
    let position: HashMap<usize, usize> = used.iter().enumerate().map(|(p, &i)| (i, p)).collect();
    let keypoints: Vec<Vec<[f32; 2]>> = used
        .iter()
        .map(|&i| {
            db.keypoints(&images[i])?.with_context(|| {
                format!(
                    "{}: image {} has no keypoints; run `colmap feature_extractor` first",
                    file.display(),
                    images[i].name
                )
            })
        })
        .collect::<anyhow::Result<_>>()?;
    let dev = device(&args.device.parse::<DeviceSpec>()?)?;
    let trained = load_trained(&args.model, args.best, &dev)?;

    let progress = verify::bar(used.len(), "undistorting keypoints");
    let views: Vec<View> = used
        .par_iter()
        .zip(&keypoints)
        .map(|(&i, points)| {
            let view = view(file, &images[i], &cameras, points);
            progress.inc(1);
            view
        })
        .collect::<anyhow::Result<_>>()?;
    progress.finish_and_clear();

    let pairs: Vec<Pair> = matched
        .into_iter()
        .map(|m| {
            let (a, b) = (position[&by_id[&m.image1]], position[&by_id[&m.image2]]);
            let name = format!("{} {}", images[used[a]].name, images[used[b]].name);
            let (na, nb) = (views[a].normalised.len(), views[b].normalised.len());
            if let Some(bad) = m
                .matches
                .iter()
                .find(|&&[i, j]| i as usize >= na || j as usize >= nb)
            {
                bail!(
                    "{}: pair {name}: match {bad:?} points past the keypoints ({na} and {nb})",
                    file.display()
                );
            }
            Ok(Pair {
                a,
                b,
                matches: m.matches,
                name,
            })
        })
        .collect::<anyhow::Result<_>>()?;
    let verified = verify::verify(&trained, &dev, &views, &pairs, args.ransac, &args.verify)?;
    db.clear_two_view_geometries()?;
    for (pair, g) in pairs.iter().zip(&verified.geometries) {
        db.write_two_view_geometry(images[used[pair.a]].id, images[used[pair.b]].id, g)?;
    }
    db.commit()?;
    eprintln!(
        "{}; wrote the two-view geometries of {}",
        verify::summary(&pairs, &verified),
        file.display()
    );
    Ok(())
}

/// An image's camera and keypoints (COLMAP's pixels) as verification reads them: undistorted
/// and normalised in OpenCV's convention.
fn view(
    file: &Path,
    image: &ImageRow,
    cameras: &HashMap<u32, CameraRow>,
    points: &[[f32; 2]],
) -> anyhow::Result<View> {
    let row = cameras.get(&image.camera_id).with_context(|| {
        format!(
            "{}: image {} uses camera {}, which cameras does not hold",
            file.display(),
            image.name,
            image.camera_id
        )
    })?;
    let c = &row.camera;
    let at = || {
        format!(
            "{}: camera {} (of image {})",
            file.display(),
            row.id,
            image.name
        )
    };
    let model = CameraModel::from_id(file, c.model).with_context(at)?;
    let camera = Camera::from_colmap(
        file,
        model,
        u64::from(c.width),
        u64::from(c.height),
        c.params.clone(),
    )
    .with_context(at)?;
    let [k1, k2, p1, p2] = camera.distortion();
    let pixels: Vec<[f64; 2]> = points
        .iter()
        .map(|p| [f64::from(p[0]) - 0.5, f64::from(p[1]) - 0.5])
        .collect();
    let normalised =
        undistort_points(&pixels, &camera.k(), &Distortion { k1, k2, p1, p2 }).with_context(at)?;
    Ok(View {
        k: colmap_k(&Matrix3::from_row_slice(&camera.k().concat())),
        calibrated: c.prior_focal_length,
        normalised,
    })
}
