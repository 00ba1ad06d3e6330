//! The picture of a pruned match set: both images side by side, kept matches in green, a sample
//! of the rejected ones in red, a title band with what a person wants to know first.

use std::path::Path;

use opencv::core::{CV_8UC3, Mat, Point, Rect, Scalar, Size, Vector};
use opencv::imgproc;
use opencv::prelude::*;

use crate::error::{Result, cv};
use crate::features::read;

/// Tallest image side drawn (px); larger photographs are scaled down, both by the same factor.
const MAX_HEIGHT: f64 = 1000.0;
const LINE_HEIGHT: i32 = 26;

/// What to draw.
pub struct MatchPicture<'a> {
    pub image1: &'a Path,
    pub image2: &'a Path,
    /// `[x1, y1, x2, y2]` in pixels of each correspondence.
    pub matches: &'a [[f32; 4]],
    /// The model's decision per correspondence.
    pub kept: &'a [bool],
    /// Most kept and most rejected matches drawn (even samples: all of them would hide the
    /// images).
    pub drawn: (usize, usize),
    /// Title lines, drawn above the images.
    pub title: &'a [String],
}

/// The picture as PNG bytes (the caller writes them, so a failure leaves no file).
pub fn draw_matches(p: &MatchPicture) -> Result<Vec<u8>> {
    let at = || "drawing the matches".to_string();
    let (a, b) = (read(p.image1)?, read(p.image2)?);
    let scale = (MAX_HEIGHT / f64::from(a.rows().max(b.rows()))).min(1.0);
    let (a, b) = (resized(&a, scale)?, resized(&b, scale)?);
    let band = 12 + LINE_HEIGHT * p.title.len() as i32;
    let (width, height) = (a.cols() + b.cols(), band + a.rows().max(b.rows()));
    let mut canvas = Mat::new_rows_cols_with_default(height, width, CV_8UC3, Scalar::all(255.0))
        .map_err(cv(at))?;
    for (image, x) in [(&a, 0), (&b, a.cols())] {
        let mut roi = canvas
            .roi_mut(Rect::new(x, band, image.cols(), image.rows()))
            .map_err(cv(at))?;
        image.copy_to(&mut roi).map_err(cv(at))?;
    }
    let place = |m: &[f32; 4]| {
        let px = |v: f32| (f64::from(v) * scale).round() as i32;
        (
            Point::new(px(m[0]), band + px(m[1])),
            Point::new(a.cols() + px(m[2]), band + px(m[3])),
        )
    };
    let sample = |keep: bool, most: usize| {
        let chosen: Vec<&[f32; 4]> = p
            .matches
            .iter()
            .zip(p.kept)
            .filter(|(_, k)| **k == keep)
            .map(|(m, _)| m)
            .collect();
        let step = chosen.len().div_ceil(most.max(1)).max(1);
        chosen.into_iter().step_by(step).collect::<Vec<_>>()
    };
    let red = Scalar::new(40.0, 40.0, 230.0, 0.0);
    let green = Scalar::new(40.0, 210.0, 40.0, 0.0);
    let lines: Vec<(&[f32; 4], Scalar)> = sample(false, p.drawn.1)
        .into_iter()
        .map(|m| (m, red))
        .chain(sample(true, p.drawn.0).into_iter().map(|m| (m, green)))
        .collect();
    // Lines half transparent over the photographs, end points opaque.
    let mut overlay = canvas.clone();
    for &(m, colour) in &lines {
        let (p1, p2) = place(m);
        imgproc::line(&mut overlay, p1, p2, colour, 1, imgproc::LINE_AA, 0).map_err(cv(at))?;
    }
    let mut blended = Mat::default();
    opencv::core::add_weighted(&overlay, 0.7, &canvas, 0.3, 0.0, &mut blended, -1)
        .map_err(cv(at))?;
    let mut canvas = blended;
    for &(m, colour) in &lines {
        let (p1, p2) = place(m);
        for c in [p1, p2] {
            imgproc::circle(&mut canvas, c, 2, colour, -1, imgproc::LINE_AA, 0).map_err(cv(at))?;
        }
    }
    for (i, line) in p.title.iter().enumerate() {
        let origin = Point::new(10, 4 + LINE_HEIGHT * (i as i32 + 1) - 6);
        imgproc::put_text(
            &mut canvas,
            line,
            origin,
            imgproc::FONT_HERSHEY_SIMPLEX,
            0.55,
            Scalar::all(0.0),
            1,
            imgproc::LINE_AA,
            false,
        )
        .map_err(cv(at))?;
    }
    let mut png = Vector::<u8>::new();
    opencv::imgcodecs::imencode(".png", &canvas, &mut png, &Vector::new()).map_err(cv(at))?;
    Ok(png.to_vec())
}

fn resized(image: &Mat, scale: f64) -> Result<Mat> {
    if scale >= 1.0 {
        return Ok(image.clone());
    }
    let mut out = Mat::default();
    imgproc::resize(
        image,
        &mut out,
        Size::default(),
        scale,
        scale,
        imgproc::INTER_AREA,
    )
    .map_err(cv(|| "scaling an image for the picture".to_string()))?;
    Ok(out)
}
