//! A COLMAP database held open in one write transaction: nothing is visible to others, and
//! nothing changes on disk, until [`Database::commit`]; dropped without it, SQLite rolls back.

use std::path::{Path, PathBuf};
use std::time::Duration;

use rusqlite::{Connection, OpenFlags, OptionalExtension, params};

use crate::error::{ColmapError, Result, sqlite};
use crate::geometry::{TwoViewGeometry, image_ids, pair_id};
use crate::schema;

/// How long to wait for another program's lock before saying the file is locked.
const BUSY_WAIT: Duration = Duration::from_secs(2);

/// A camera to add: COLMAP's model id (`camera_models.h`: PINHOLE 1, SIMPLE_RADIAL 2, ...), the
/// image size, the model's parameters in COLMAP's pixel convention, and whether the focal length
/// is known (COLMAP's `prior_focal_length`) rather than guessed.
#[derive(Debug, Clone, PartialEq)]
pub struct NewCamera {
    pub model: i32,
    pub width: u32,
    pub height: u32,
    pub params: Vec<f64>,
    pub prior_focal_length: bool,
}

/// A camera as the database holds it.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraRow {
    pub id: u32,
    pub camera: NewCamera,
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ImageRow {
    pub id: u32,
    pub name: String,
    pub camera_id: u32,
}

/// The raw matches of a pair, as keypoint indices of `image1` and `image2` (`image1 < image2`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PairMatches {
    pub image1: u32,
    pub image2: u32,
    pub matches: Vec<[u32; 2]>,
}

pub struct Database {
    conn: Connection,
    file: PathBuf,
}

impl Database {
    /// A new, empty database with COLMAP's schema at `file`, which must not hold anything yet
    /// (an empty file is fine: the caller's temporary file).
    pub fn create(file: &Path) -> Result<Self> {
        if std::fs::metadata(file).is_ok_and(|m| m.len() > 0) {
            return Err(ColmapError::Invalid {
                file: file.to_path_buf(),
                reason: "exists and is not empty; a new database is written only to a new file"
                    .into(),
            });
        }
        let db = Self::connect(file, OpenFlags::SQLITE_OPEN_CREATE)?;
        db.conn
            .execute_batch(schema::CREATE)
            .map_err(sqlite(file, || "creating COLMAP's tables".into()))?;
        Ok(db)
    }

    /// An existing COLMAP database, checked for COLMAP's tables, locked for writing at once (so
    /// that a locked file is found before any work is done).
    pub fn open(file: &Path) -> Result<Self> {
        if !file.is_file() {
            return Err(ColmapError::Missing {
                file: file.to_path_buf(),
            });
        }
        let db = Self::connect(file, OpenFlags::empty())?;
        let mut missing = Vec::new();
        for table in schema::REQUIRED {
            let found: Option<String> = db
                .conn
                .query_row(
                    "SELECT name FROM sqlite_master WHERE type = 'table' AND name = ?1",
                    [table],
                    |r| r.get(0),
                )
                .optional()
                .map_err(sqlite(file, || "reading the schema".into()))?;
            if found.is_none() {
                missing.push(table);
            }
        }
        if !missing.is_empty() {
            return Err(ColmapError::NotColmap {
                file: file.to_path_buf(),
                reason: format!("no table {}", missing.join(", ")),
            });
        }
        Ok(db)
    }

    fn connect(file: &Path, extra: OpenFlags) -> Result<Self> {
        let flags = OpenFlags::SQLITE_OPEN_READ_WRITE | OpenFlags::SQLITE_OPEN_NO_MUTEX | extra;
        let conn = Connection::open_with_flags(file, flags)
            .map_err(sqlite(file, || "opening the database".into()))?;
        conn.busy_timeout(BUSY_WAIT)
            .map_err(sqlite(file, || "setting the lock timeout".into()))?;
        conn.execute_batch("BEGIN IMMEDIATE")
            .map_err(sqlite(file, || "starting a transaction".into()))?;
        Ok(Self {
            conn,
            file: file.to_path_buf(),
        })
    }

    pub fn file(&self) -> &Path {
        &self.file
    }

    /// Makes every change of this session durable at once.
    pub fn commit(self) -> Result<()> {
        self.conn
            .execute_batch("COMMIT")
            .map_err(sqlite(&self.file, || "committing the transaction".into()))
    }

    fn invalid(&self, reason: String) -> ColmapError {
        ColmapError::Invalid {
            file: self.file.clone(),
            reason,
        }
    }

    pub fn add_camera(&self, c: &NewCamera) -> Result<u32> {
        self.conn
            .execute(
                "INSERT INTO cameras (model, width, height, params, prior_focal_length) \
                 VALUES (?1, ?2, ?3, ?4, ?5)",
                params![
                    c.model,
                    c.width,
                    c.height,
                    le_bytes(&c.params),
                    i64::from(c.prior_focal_length)
                ],
            )
            .map_err(sqlite(&self.file, || "adding a camera".into()))?;
        self.last_id()
    }

    pub fn add_image(&self, name: &str, camera_id: u32) -> Result<u32> {
        self.conn
            .execute(
                "INSERT INTO images (name, camera_id) VALUES (?1, ?2)",
                params![name, camera_id],
            )
            .map_err(sqlite(&self.file, || format!("adding image {name}")))?;
        self.last_id()
    }

    fn last_id(&self) -> Result<u32> {
        u32::try_from(self.conn.last_insert_rowid())
            .map_err(|_| self.invalid("row id out of COLMAP's range".into()))
    }

    /// Keypoint positions, two columns (`x, y`), the least COLMAP reads.
    pub fn write_keypoints(&self, image_id: u32, points: &[[f32; 2]]) -> Result<()> {
        let flat: Vec<f32> = points.iter().flatten().copied().collect();
        self.write_rows("keypoints", image_id, points.len(), 2, &le_bytes(&flat))
    }

    /// Descriptors, one row of `cols` bytes per keypoint.
    pub fn write_descriptors(&self, image_id: u32, data: &[u8], cols: usize) -> Result<()> {
        self.write_rows("descriptors", image_id, data.len() / cols, cols, data)
    }

    fn write_rows(
        &self,
        table: &str,
        image_id: u32,
        rows: usize,
        cols: usize,
        blob: &[u8],
    ) -> Result<()> {
        self.conn
            .execute(
                &format!(
                    "INSERT OR REPLACE INTO {table} (image_id, rows, cols, data) VALUES (?1, ?2, ?3, ?4)"
                ),
                params![image_id, rows as i64, cols as i64, blob],
            )
            .map_err(sqlite(&self.file, || format!("writing {table} of image {image_id}")))?;
        Ok(())
    }

    /// The raw matches of images `a` and `b` (keypoint indices `[in a, in b]`), stored as COLMAP
    /// stores them: under `pair_id(a, b)`, the columns swapped where `a > b`.
    pub fn write_matches(&self, a: u32, b: u32, matches: &[[u32; 2]]) -> Result<()> {
        let ordered: Vec<u32> = matches
            .iter()
            .flat_map(|&[i, j]| if a <= b { [i, j] } else { [j, i] })
            .collect();
        self.conn
            .execute(
                "INSERT OR REPLACE INTO matches (pair_id, rows, cols, data) VALUES (?1, ?2, 2, ?3)",
                params![
                    pair_id(a, b) as i64,
                    matches.len() as i64,
                    le_bytes(&ordered)
                ],
            )
            .map_err(sqlite(&self.file, || {
                format!("writing the matches of images {a} and {b}")
            }))?;
        Ok(())
    }

    /// The verified geometry of images `a` and `b` (given in the `a`-to-`b` direction), inverted
    /// to COLMAP's smaller-id-first direction where `a > b`.
    pub fn write_two_view_geometry(&self, a: u32, b: u32, g: &TwoViewGeometry) -> Result<()> {
        let g = if a <= b { g.clone() } else { g.inverted() };
        let data: Vec<u32> = g.matches.iter().flatten().copied().collect();
        self.conn
            .execute(
                "INSERT OR REPLACE INTO two_view_geometries \
                 (pair_id, rows, cols, data, config, F, E, H, qvec, tvec) \
                 VALUES (?1, ?2, 2, ?3, ?4, ?5, ?6, ?7, ?8, ?9)",
                params![
                    pair_id(a, b) as i64,
                    g.matches.len() as i64,
                    le_bytes(&data),
                    g.config as i64,
                    le_bytes(&g.f),
                    le_bytes(&g.e),
                    le_bytes(&g.h),
                    le_bytes(&g.qvec),
                    le_bytes(&g.tvec),
                ],
            )
            .map_err(sqlite(&self.file, || {
                format!("writing the two-view geometry of images {a} and {b}")
            }))?;
        Ok(())
    }

    /// Removes every two-view geometry (before writing new ones in place of COLMAP's).
    pub fn clear_two_view_geometries(&self) -> Result<()> {
        self.conn
            .execute("DELETE FROM two_view_geometries", [])
            .map_err(sqlite(&self.file, || "clearing two_view_geometries".into()))?;
        Ok(())
    }

    pub fn cameras(&self) -> Result<Vec<CameraRow>> {
        let mut stmt = self
            .conn
            .prepare(
                "SELECT camera_id, model, width, height, params, prior_focal_length FROM cameras",
            )
            .map_err(sqlite(&self.file, || "reading cameras".into()))?;
        let rows = stmt
            .query_map([], |r| {
                Ok((
                    r.get::<_, u32>(0)?,
                    r.get::<_, i32>(1)?,
                    r.get::<_, u32>(2)?,
                    r.get::<_, u32>(3)?,
                    r.get::<_, Option<Vec<u8>>>(4)?,
                    r.get::<_, i64>(5)?,
                ))
            })
            .and_then(|rows| rows.collect::<rusqlite::Result<Vec<_>>>())
            .map_err(sqlite(&self.file, || "reading cameras".into()))?;
        rows.into_iter()
            .map(|(id, model, width, height, params, prior)| {
                let blob = params.unwrap_or_default();
                let params = f64s(&blob).ok_or_else(|| {
                    self.invalid(format!(
                        "camera {id}: params blob of {} bytes is not a list of doubles",
                        blob.len()
                    ))
                })?;
                Ok(CameraRow {
                    id,
                    camera: NewCamera {
                        model,
                        width,
                        height,
                        params,
                        prior_focal_length: prior != 0,
                    },
                })
            })
            .collect()
    }

    pub fn images(&self) -> Result<Vec<ImageRow>> {
        let mut stmt = self
            .conn
            .prepare("SELECT image_id, name, camera_id FROM images ORDER BY image_id")
            .map_err(sqlite(&self.file, || "reading images".into()))?;
        stmt.query_map([], |r| {
            Ok(ImageRow {
                id: r.get(0)?,
                name: r.get(1)?,
                camera_id: r.get(2)?,
            })
        })
        .and_then(|rows| rows.collect())
        .map_err(sqlite(&self.file, || "reading images".into()))
    }

    /// The keypoint positions of an image (the first two of COLMAP's 2, 4 or 6 columns), `None`
    /// where the database holds no keypoints for it.
    pub fn keypoints(&self, image: &ImageRow) -> Result<Option<Vec<[f32; 2]>>> {
        let row: Option<(i64, i64, Option<Vec<u8>>)> = self
            .conn
            .query_row(
                "SELECT rows, cols, data FROM keypoints WHERE image_id = ?1",
                [image.id],
                |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?)),
            )
            .optional()
            .map_err(sqlite(&self.file, || {
                format!("reading the keypoints of image {}", image.name)
            }))?;
        let Some((rows, cols, data)) = row else {
            return Ok(None);
        };
        let data = data.unwrap_or_default();
        let values = f32s(&data).filter(|v| {
            matches!(cols, 2 | 4 | 6) && rows >= 0 && v.len() == (rows * cols) as usize
        });
        let Some(values) = values else {
            return Err(self.invalid(format!(
                "the keypoints of image {} ({rows} x {cols}, {} bytes) are not COLMAP's layout \
                 (rows x 2, 4 or 6 floats)",
                image.name,
                data.len()
            )));
        };
        Ok(Some(
            values
                .chunks_exact(cols as usize)
                .map(|k| [k[0], k[1]])
                .collect(),
        ))
    }

    /// Every pair's raw matches, in pair id order.
    pub fn matches(&self) -> Result<Vec<PairMatches>> {
        let mut stmt = self
            .conn
            .prepare("SELECT pair_id, rows, cols, data FROM matches ORDER BY pair_id")
            .map_err(sqlite(&self.file, || "reading matches".into()))?;
        let rows = stmt
            .query_map([], |r| {
                Ok((
                    r.get::<_, i64>(0)?,
                    r.get::<_, i64>(1)?,
                    r.get::<_, i64>(2)?,
                    r.get::<_, Option<Vec<u8>>>(3)?,
                ))
            })
            .and_then(|rows| rows.collect::<rusqlite::Result<Vec<_>>>())
            .map_err(sqlite(&self.file, || "reading matches".into()))?;
        rows.into_iter()
            .map(|(id, rows, cols, data)| {
                let (image1, image2) = image_ids(id as u64);
                let data = data.unwrap_or_default();
                let values = u32s(&data)
                    .filter(|v| (rows == 0 || cols == 2) && v.len() == 2 * rows.max(0) as usize)
                    .ok_or_else(|| {
                        self.invalid(format!(
                            "the matches of images {image1} and {image2} ({rows} x {cols}, {} \
                             bytes) are not COLMAP's layout (rows x 2 indices)",
                            data.len()
                        ))
                    })?;
                Ok(PairMatches {
                    image1,
                    image2,
                    matches: values.chunks_exact(2).map(|m| [m[0], m[1]]).collect(),
                })
            })
            .collect()
    }
}

/// Native (little-endian) bytes of numbers, as COLMAP writes its Eigen blobs.
trait LeBytes: Copy {
    fn put(self, out: &mut Vec<u8>);
}

macro_rules! le_bytes_impl {
    ($($t:ty),*) => {$(
        impl LeBytes for $t {
            fn put(self, out: &mut Vec<u8>) {
                out.extend_from_slice(&self.to_le_bytes());
            }
        }
    )*};
}
le_bytes_impl!(f32, f64, u32);

fn le_bytes<T: LeBytes>(values: &[T]) -> Vec<u8> {
    let mut out = Vec::with_capacity(values.len() * std::mem::size_of::<T>());
    for &v in values {
        v.put(&mut out);
    }
    out
}

fn f64s(blob: &[u8]) -> Option<Vec<f64>> {
    (blob.len() % 8 == 0).then(|| {
        blob.chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")))
            .collect()
    })
}

fn f32s(blob: &[u8]) -> Option<Vec<f32>> {
    (blob.len() % 4 == 0).then(|| {
        blob.chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
            .collect()
    })
}

fn u32s(blob: &[u8]) -> Option<Vec<u32>> {
    (blob.len() % 4 == 0).then(|| {
        blob.chunks_exact(4)
            .map(|c| u32::from_le_bytes(c.try_into().expect("4 bytes")))
            .collect()
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Config;

    fn camera() -> NewCamera {
        NewCamera {
            model: 1,
            width: 640,
            height: 480,
            params: vec![500.0, 510.0, 320.5, 240.5],
            prior_focal_length: true,
        }
    }

    #[test]
    fn what_is_written_reads_back_in_colmaps_layout() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("db.db");
        let db = Database::create(&file).unwrap();
        let cam = db.add_camera(&camera()).unwrap();
        let (a, b) = (
            db.add_image("a.png", cam).unwrap(),
            db.add_image("b.png", cam).unwrap(),
        );
        assert_eq!((a, b), (1, 2));
        db.write_keypoints(a, &[[1.5, 2.5], [3.0, 4.0]]).unwrap();
        db.write_descriptors(a, &[7; 256], 128).unwrap();
        // Stored the other way round: columns swapped, geometry inverted.
        db.write_matches(b, a, &[[0, 1], [5, 0]]).unwrap();
        let mut g = TwoViewGeometry::degenerate();
        g.config = Config::Calibrated;
        g.matches = vec![[5, 0]];
        g.f[1] = 2.0;
        db.write_two_view_geometry(b, a, &g).unwrap();
        db.commit().unwrap();

        let db = Database::open(&file).unwrap();
        assert_eq!(
            db.cameras().unwrap(),
            vec![CameraRow {
                id: 1,
                camera: camera()
            }]
        );
        let images = db.images().unwrap();
        assert_eq!(images[1].name, "b.png");
        assert_eq!(
            db.keypoints(&images[0]).unwrap(),
            Some(vec![[1.5, 2.5], [3.0, 4.0]])
        );
        assert_eq!(db.keypoints(&images[1]).unwrap(), None);
        let m = db.matches().unwrap();
        assert_eq!((m[0].image1, m[0].image2), (1, 2));
        assert_eq!(m[0].matches, vec![[1, 0], [0, 5]]);
        let (rows, data, config, f): (i64, Vec<u8>, i64, Vec<u8>) = db
            .conn
            .query_row(
                "SELECT rows, data, config, F FROM two_view_geometries WHERE pair_id = ?1",
                [pair_id(1, 2) as i64],
                |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?, r.get(3)?)),
            )
            .unwrap();
        assert_eq!((rows, config), (1, 2));
        assert_eq!(u32s(&data).unwrap(), vec![0, 5]);
        // F transposed: row-major entry (1, 0) holds what (0, 1) held.
        assert_eq!(f64s(&f).unwrap()[3], 2.0);
    }

    #[test]
    fn other_files_are_refused_by_name() {
        let dir = tempfile::tempdir().unwrap();
        let missing = dir.path().join("none.db");
        let err = Database::open(&missing).err().unwrap().to_string();
        assert!(err.contains("none.db: no such file"), "{err}");

        let text = dir.path().join("notes.db");
        std::fs::write(
            &text,
            "these are notes, not a database, but long enough to look like one",
        )
        .unwrap();
        let err = Database::open(&text).err().unwrap().to_string();
        assert!(err.contains("notes.db: not an SQLite database"), "{err}");
        let err = Database::create(&text).err().unwrap().to_string();
        assert!(err.contains("notes.db: exists"), "{err}");

        let other = dir.path().join("other.db");
        Connection::open(&other)
            .unwrap()
            .execute_batch("CREATE TABLE cameras (x INTEGER); CREATE TABLE images (y INTEGER);")
            .unwrap();
        let err = Database::open(&other).err().unwrap().to_string();
        assert!(
            err.contains(
                "other.db: not a COLMAP database: no table keypoints, matches, two_view_geometries"
            ),
            "{err}"
        );
    }

    #[test]
    fn a_locked_database_is_named_and_left_alone() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("db.db");
        Database::create(&file).unwrap().commit().unwrap();
        let holder = Connection::open(&file).unwrap();
        holder.execute_batch("BEGIN EXCLUSIVE").unwrap();
        let err = Database::open(&file).err().unwrap().to_string();
        assert!(err.contains("db.db: the database is locked"), "{err}");
    }

    #[test]
    fn without_commit_nothing_is_written() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("db.db");
        Database::create(&file).unwrap().commit().unwrap();
        {
            let db = Database::open(&file).unwrap();
            db.add_camera(&camera()).unwrap();
        }
        assert!(Database::open(&file).unwrap().cameras().unwrap().is_empty());
    }
}
