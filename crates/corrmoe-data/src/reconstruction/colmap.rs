//! COLMAP's model files as COLMAP writes them: `cameras`, `images`, `points3D`, binary (`.bin`,
//! preferred when both are present) or text (`.txt`). Layouts: COLMAP's `read_write_model.py`.

use std::collections::{BTreeSet, HashMap};
use std::path::Path;

use nalgebra::Vector3;

use super::{Camera, CameraModel, Reconstruction, View, find, invalid, rotation_from_quaternion};
use crate::error::{DataError, Result};

pub(super) fn read(dir: &Path) -> Result<Reconstruction> {
    let need = |name: &str| {
        find(dir, name, &["bin", "txt"]).ok_or_else(|| {
            invalid(
                dir,
                format!("not a COLMAP model: no {name}.bin or {name}.txt (give the folder holding them, e.g. sparse/0)"),
            )
        })
    };
    let (cameras_file, images_file) = (need("cameras")?, need("images")?);
    let points_file = find(dir, "points3D", &["bin", "txt"]);
    let cameras = if is_bin(&cameras_file) {
        cameras_bin(&cameras_file)?
    } else {
        cameras_txt(&cameras_file)?
    };
    let images = if is_bin(&images_file) {
        images_bin(&images_file)?
    } else {
        images_txt(&images_file)?
    };
    // The tracks of points3D say which images see each point; without the file, the images'
    // own observations do.
    let tracks = match &points_file {
        Some(f) if is_bin(f) => Some(tracks_bin(f)?),
        Some(f) => Some(tracks_txt(f)?),
        None => None,
    };
    let mut views = Vec::with_capacity(images.len());
    for image in images {
        let camera = cameras.get(&image.camera).ok_or_else(|| {
            invalid(
                &images_file,
                format!(
                    "image {} uses camera {}, which cameras does not hold",
                    image.name, image.camera
                ),
            )
        })?;
        let points = match &tracks {
            Some(t) => t
                .get(&image.id)
                .map(|s| s.iter().copied().collect())
                .unwrap_or_default(),
            None => image.points.into_iter().collect(),
        };
        views.push(View {
            name: image.name,
            camera: camera.clone(),
            r: image.r,
            t: image.t,
            points,
        });
    }
    views.sort_by(|a, b| a.name.cmp(&b.name));
    if views.is_empty() {
        return Err(invalid(&images_file, "the model registers no images"));
    }
    let has_points = views.iter().any(|v| !v.points.is_empty());
    let kind = if is_bin(&images_file) {
        "binary"
    } else {
        "text"
    };
    Ok(Reconstruction {
        views,
        source: format!("COLMAP {kind} model {}", dir.display()),
        has_points,
    })
}

fn is_bin(path: &Path) -> bool {
    path.extension().is_some_and(|e| e == "bin")
}

struct Image {
    id: i64,
    camera: i64,
    name: String,
    r: nalgebra::Matrix3<f64>,
    t: Vector3<f64>,
    points: BTreeSet<u64>,
}

/// A little-endian reader over a whole file that names the file when it ends early.
struct Bytes<'a> {
    file: &'a Path,
    data: Vec<u8>,
    at: usize,
}

impl<'a> Bytes<'a> {
    fn open(file: &'a Path) -> Result<Self> {
        let data = std::fs::read(file).map_err(|source| DataError::Io {
            file: file.to_path_buf(),
            source,
        })?;
        Ok(Self { file, data, at: 0 })
    }

    fn take<const N: usize>(&mut self) -> Result<[u8; N]> {
        let end = self.at + N;
        let bytes = self.data.get(self.at..end).ok_or_else(|| {
            invalid(
                self.file,
                format!(
                    "truncated: ends at byte {} inside a record",
                    self.data.len()
                ),
            )
        })?;
        self.at = end;
        Ok(bytes.try_into().expect("N bytes"))
    }

    fn u64(&mut self) -> Result<u64> {
        self.take().map(u64::from_le_bytes)
    }
    fn i64(&mut self) -> Result<i64> {
        self.take().map(i64::from_le_bytes)
    }
    fn i32(&mut self) -> Result<i32> {
        self.take().map(i32::from_le_bytes)
    }
    fn f64(&mut self) -> Result<f64> {
        self.take().map(f64::from_le_bytes)
    }

    /// A count, bounded by what the rest of the file can hold at `record` bytes each.
    fn count(&mut self, record: usize) -> Result<usize> {
        let n = self.u64()?;
        let left = (self.data.len() - self.at) as u64;
        if n > left / record.max(1) as u64 {
            return Err(invalid(
                self.file,
                format!("truncated: a count of {n} records does not fit the rest of the file"),
            ));
        }
        Ok(n as usize)
    }

    fn string(&mut self) -> Result<String> {
        let rest = &self.data[self.at..];
        let len = rest
            .iter()
            .position(|&b| b == 0)
            .ok_or_else(|| invalid(self.file, "truncated: an image name has no end"))?;
        let name = String::from_utf8_lossy(&rest[..len]).into_owned();
        self.at += len + 1;
        Ok(name)
    }

    fn finish(&self) -> Result<()> {
        if self.at != self.data.len() {
            return Err(invalid(
                self.file,
                format!(
                    "{} bytes left after the last record",
                    self.data.len() - self.at
                ),
            ));
        }
        Ok(())
    }
}

fn cameras_bin(file: &Path) -> Result<HashMap<i64, Camera>> {
    let mut b = Bytes::open(file)?;
    let mut cameras = HashMap::new();
    for _ in 0..b.count(24)? {
        let id = b.i32()?;
        let model = CameraModel::from_id(file, b.i32()?)?;
        let (width, height) = (b.u64()?, b.u64()?);
        let count = model.params();
        let params = (0..count).map(|_| b.f64()).collect::<Result<Vec<_>>>()?;
        cameras.insert(
            i64::from(id),
            Camera::from_colmap(file, model, width, height, params)?,
        );
    }
    b.finish()?;
    Ok(cameras)
}

fn images_bin(file: &Path) -> Result<Vec<Image>> {
    let mut b = Bytes::open(file)?;
    let mut images = Vec::new();
    for _ in 0..b.count(64)? {
        let id = i64::from(b.i32()?);
        let q = [b.f64()?, b.f64()?, b.f64()?, b.f64()?];
        let t = Vector3::new(b.f64()?, b.f64()?, b.f64()?);
        let camera = i64::from(b.i32()?);
        let name = b.string()?;
        let mut points = BTreeSet::new();
        for _ in 0..b.count(24)? {
            let (_x, _y, point) = (b.f64()?, b.f64()?, b.i64()?);
            if let Ok(p) = u64::try_from(point) {
                points.insert(p);
            }
        }
        let r = rotation_from_quaternion(file, q)?;
        images.push(Image {
            id,
            camera,
            name,
            r,
            t,
            points,
        });
    }
    b.finish()?;
    Ok(images)
}

/// Image id to the ids of the points it sees, from `points3D.bin`'s tracks.
fn tracks_bin(file: &Path) -> Result<HashMap<i64, BTreeSet<u64>>> {
    let mut b = Bytes::open(file)?;
    let mut tracks: HashMap<i64, BTreeSet<u64>> = HashMap::new();
    for _ in 0..b.count(43)? {
        let id = b.u64()?;
        let _xyz = [b.f64()?, b.f64()?, b.f64()?];
        let _rgb: [u8; 3] = b.take()?;
        let _error = b.f64()?;
        for _ in 0..b.count(8)? {
            let (image, _point2d) = (b.i32()?, b.i32()?);
            tracks.entry(i64::from(image)).or_default().insert(id);
        }
    }
    b.finish()?;
    Ok(tracks)
}

/// The data lines of a text model file: `#` comments and blank lines dropped, with line numbers.
fn lines(file: &Path) -> Result<Vec<(usize, String)>> {
    let text = std::fs::read_to_string(file).map_err(|source| DataError::Io {
        file: file.to_path_buf(),
        source,
    })?;
    Ok(text
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim().to_owned()))
        .filter(|(_, l)| !l.starts_with('#'))
        .collect())
}

fn parse<T: std::str::FromStr>(file: &Path, line: usize, what: &str, s: &str) -> Result<T> {
    s.parse()
        .map_err(|_| invalid(file, format!("line {line}: {what} {s:?} is not a number")))
}

fn cameras_txt(file: &Path) -> Result<HashMap<i64, Camera>> {
    let mut cameras = HashMap::new();
    for (n, line) in lines(file)?.into_iter().filter(|(_, l)| !l.is_empty()) {
        let f: Vec<&str> = line.split_whitespace().collect();
        if f.len() < 4 {
            return Err(invalid(
                file,
                format!("line {n}: expected `CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]`"),
            ));
        }
        let model = CameraModel::from_name(file, f[1])?;
        let params = f[4..]
            .iter()
            .map(|s| parse(file, n, "parameter", s))
            .collect::<Result<Vec<f64>>>()?;
        let camera = Camera::from_colmap(
            file,
            model,
            parse(file, n, "width", f[2])?,
            parse(file, n, "height", f[3])?,
            params,
        )
        .map_err(|e| invalid(file, format!("line {n}: {e}")))?;
        cameras.insert(parse(file, n, "camera id", f[0])?, camera);
    }
    Ok(cameras)
}

fn images_txt(file: &Path) -> Result<Vec<Image>> {
    // Two lines an image; the second (its 2D points) may be empty, so blank lines count here.
    let lines = lines(file)?;
    let mut lines = lines.into_iter().skip_while(|(_, l)| l.is_empty());
    let mut images = Vec::new();
    while let Some((n, line)) = lines.next() {
        if line.is_empty() {
            continue;
        }
        let f: Vec<&str> = line.split_whitespace().collect();
        if f.len() < 10 {
            return Err(invalid(
                file,
                format!("line {n}: expected `IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME`"),
            ));
        }
        let v = |i: usize, what: &str| parse::<f64>(file, n, what, f[i]);
        let q = [v(1, "qw")?, v(2, "qx")?, v(3, "qy")?, v(4, "qz")?];
        let t = Vector3::new(v(5, "tx")?, v(6, "ty")?, v(7, "tz")?);
        let mut points = BTreeSet::new();
        if let Some((m, obs)) = lines.next() {
            let o: Vec<&str> = obs.split_whitespace().collect();
            if o.len() % 3 != 0 {
                return Err(invalid(
                    file,
                    format!("line {m}: expected triples `X Y POINT3D_ID`"),
                ));
            }
            for id in o.chunks(3).map(|c| c[2]) {
                if let Ok(p) = parse::<i64>(file, m, "POINT3D_ID", id).map(u64::try_from)? {
                    points.insert(p);
                }
            }
        }
        images.push(Image {
            id: parse(file, n, "image id", f[0])?,
            camera: parse(file, n, "camera id", f[8])?,
            // A name may hold spaces: everything after the camera id.
            name: f[9..].join(" "),
            r: rotation_from_quaternion(file, q)?,
            t,
            points,
        });
    }
    Ok(images)
}

fn tracks_txt(file: &Path) -> Result<HashMap<i64, BTreeSet<u64>>> {
    let mut tracks: HashMap<i64, BTreeSet<u64>> = HashMap::new();
    for (n, line) in lines(file)?.into_iter().filter(|(_, l)| !l.is_empty()) {
        let f: Vec<&str> = line.split_whitespace().collect();
        if f.len() < 8 || (f.len() - 8) % 2 != 0 {
            return Err(invalid(
                file,
                format!("line {n}: expected `POINT3D_ID X Y Z R G B ERROR TRACK[]`"),
            ));
        }
        let id: u64 = parse(file, n, "POINT3D_ID", f[0])?;
        for pair in f[8..].chunks(2) {
            tracks
                .entry(parse(file, n, "IMAGE_ID", pair[0])?)
                .or_default()
                .insert(id);
        }
    }
    Ok(tracks)
}
