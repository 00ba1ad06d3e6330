//! `corrmoe-launch compare-poses`: a reconstruction's relative poses against known ones, as the
//! field scores two-view pose (the larger of the rotation and translation-direction errors per
//! pair, its median and AUC@5/10/20, `eval`'s code). Every pair of reference images counts; a
//! pair with an image the reconstruction did not register is a failure.

use std::collections::HashMap;
use std::path::PathBuf;

use clap::Args;
use corrmoe_data::reconstruction::Reconstruction;
use corrmoe_geometry::{Pose, THRESHOLDS_DEG, pose_auc, pose_error};

#[derive(Args)]
pub struct ComparePosesArgs {
    /// The reconstruction: a COLMAP model folder (e.g. `sparse/0`) or a list of posed images.
    pub model: PathBuf,
    /// The true poses: a COLMAP model folder or a list of posed images (`dump --poses`' format,
    /// which Middlebury's `_par.txt` files follow), images named as in the reconstruction.
    #[arg(long)]
    pub reference: PathBuf,
}

pub fn run(args: &ComparePosesArgs) -> anyhow::Result<()> {
    let model = Reconstruction::read(&args.model)?;
    let reference = Reconstruction::read(&args.reference)?;
    let c = compare(&model, &reference);
    let auc = pose_auc(&c.errors, &THRESHOLDS_DEG);
    println!(
        "registered {} of {} reference images; {} pairs: median pose error {}, AUC@5/10/20 {:.1} / {:.1} / {:.1}",
        c.registered,
        reference.views.len(),
        c.errors.len(),
        median(&c.errors).map_or("none (no pairs)".into(), |m| format!("{m:.2} deg")),
        100.0 * auc[0],
        100.0 * auc[1],
        100.0 * auc[2],
    );
    Ok(())
}

/// The reference images the reconstruction registered, and the pose error (degrees; infinite
/// where an image is missing) of every pair of reference images.
pub struct Comparison {
    pub registered: usize,
    pub errors: Vec<f64>,
}

pub fn compare(model: &Reconstruction, reference: &Reconstruction) -> Comparison {
    let found: HashMap<&str, usize> = model
        .views
        .iter()
        .enumerate()
        .map(|(i, v)| (v.name.as_str(), i))
        .collect();
    let n = reference.views.len();
    let at: Vec<Option<usize>> = reference
        .views
        .iter()
        .map(|v| found.get(v.name.as_str()).copied())
        .collect();
    let pose = |rec: &Reconstruction, i, j| {
        let (r, t) = rec.relative_pose(i, j);
        Pose { r, t }
    };
    let mut errors = Vec::with_capacity(n * n.saturating_sub(1) / 2);
    for i in 0..n {
        for j in i + 1..n {
            errors.push(match (at[i], at[j]) {
                (Some(a), Some(b)) => pose_error(&pose(model, a, b), &pose(reference, i, j)).max(),
                _ => f64::INFINITY,
            });
        }
    }
    Comparison {
        registered: at.iter().flatten().count(),
        errors,
    }
}

fn median(errors: &[f64]) -> Option<f64> {
    let mut e = errors.to_vec();
    e.sort_by(f64::total_cmp);
    e.get(e.len() / 2).copied()
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Rotation3, Vector3};
    use std::path::Path;

    #[test]
    fn a_moved_scaled_copy_has_no_error_and_a_missing_image_fails_its_pairs() {
        let coke = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/coke/text");
        let reference = Reconstruction::read(&coke).unwrap();
        // The same cameras in another world frame: X' = s Q X + c.
        let (s, q, c) = (
            3.0,
            Rotation3::from_euler_angles(0.3, -0.2, 1.1).into_inner(),
            Vector3::new(1.0, -2.0, 0.5),
        );
        let mut moved = reference.clone();
        for v in &mut moved.views {
            v.r *= q.transpose();
            v.t = s * v.t - v.r * c;
        }
        let same = compare(&moved, &reference);
        assert_eq!((same.registered, same.errors.len()), (3, 3));
        assert!(same.errors.iter().all(|&e| e < 1e-6), "{:?}", same.errors);

        moved.views.remove(0);
        moved.views[0].r =
            Rotation3::from_euler_angles(0.0, 0.1, 0.0).into_inner() * moved.views[0].r;
        let missing = compare(&moved, &reference);
        assert_eq!(missing.registered, 2);
        assert_eq!(missing.errors.iter().filter(|e| e.is_infinite()).count(), 2);
        let turned = missing.errors.iter().find(|e| e.is_finite()).unwrap();
        assert!(*turned > 1.0, "a turned camera has a pose error: {turned}");
    }
}
