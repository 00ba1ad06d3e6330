//! COLMAP's database, the SQLite file its `feature_extractor` and matchers write and its `mapper`
//! reads: the schema, the blob layouts and the pair ids exactly as COLMAP (3.8, Debian's) has
//! them, so that a database written here needs nothing else before `colmap mapper`, and one
//! written by COLMAP can be read. Every change happens inside one transaction: a failure
//! changes nothing.
//!
//! Pixels are in COLMAP's convention (the top-left pixel's centre at `(0.5, 0.5)`); converting
//! from OpenCV's is the caller's business.

mod database;
mod error;
mod geometry;
mod schema;

pub use database::{CameraRow, Database, ImageRow, NewCamera, PairMatches};
pub use error::{ColmapError, Result};
pub use geometry::{Config, TwoViewGeometry, image_ids, pair_id};
