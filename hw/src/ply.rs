//! Point clouds as PLY files: reading (ASCII or binary, float or double, organised or not, via
//! `ply-rs-bw`) with checks, and writing organised binary clouds.
//!
//! Organisation is recorded in the header as `obj_info width W` and `obj_info height H` (also
//! accepted as `comment width W` / `comment height H`); a cloud without them is unorganised
//! (width = point count, height = 1, the PCL convention).

use ply_rs_bw::parser::Parser;
use ply_rs_bw::ply::{Property, PropertyAccess, PropertyAccessResult};
use shared_types::PointXyz;
use std::io::{BufReader, BufWriter, Write};
use std::path::{Path, PathBuf};

/// Errors reading a cloud file. Each says which file and what to fix; nothing is read partially.
#[derive(Debug, thiserror::Error)]
pub enum CloudReadError {
    /// The file could not be opened.
    #[error("cannot open cloud {path}: {source}")]
    Open {
        /// File.
        path: PathBuf,
        /// Cause.
        source: std::io::Error,
    },
    /// The header or payload is malformed or truncated.
    #[error("malformed PLY cloud {path}: {message}; the file may be truncated or not a PLY file")]
    Malformed {
        /// File.
        path: PathBuf,
        /// Parser message.
        message: String,
    },
    /// No `vertex` element with `x`, `y`, `z` properties.
    #[error(
        "PLY cloud {path} has no vertex element with float x, y, z properties (found: {found})"
    )]
    NoVertices {
        /// File.
        path: PathBuf,
        /// Elements/properties found.
        found: String,
    },
    /// Zero points.
    #[error("PLY cloud {path} is empty (0 vertices)")]
    Empty {
        /// File.
        path: PathBuf,
    },
    /// More points than the caller accepts.
    #[error(
        "PLY cloud {path} has {points} points, more than the {max} allowed for this input; downsample it (a replay camera's limit is camera.max-points)"
    )]
    Oversized {
        /// File.
        path: PathBuf,
        /// Points in the file.
        points: usize,
        /// Maximum.
        max: usize,
    },
    /// The header claims more points than the file's bytes can hold.
    #[error(
        "PLY cloud {path}: the header claims {points} points but the file has only {bytes} bytes: it is truncated (an interrupted copy or recording) or its header is wrong; export it again"
    )]
    Truncated {
        /// File.
        path: PathBuf,
        /// Points the header claims.
        points: usize,
        /// The file's size.
        bytes: u64,
    },
    /// A point with an infinite coordinate, or a mix of NaN and numbers.
    #[error(
        "PLY cloud {path}: point {index} is ({x}, {y}, {z}); every point must be finite, or all-NaN for no return"
    )]
    InvalidPoint {
        /// File.
        path: PathBuf,
        /// Index of the first bad point.
        index: usize,
        /// x.
        x: f64,
        /// y.
        y: f64,
        /// z.
        z: f64,
    },
    /// Recorded width × height disagrees with the point count.
    #[error("PLY cloud {path}: header says {width} × {height} but has {count} points")]
    Dimensions {
        /// File.
        path: PathBuf,
        /// Recorded width.
        width: u64,
        /// Recorded height.
        height: u64,
        /// Points present.
        count: usize,
    },
}

/// A cloud read from a file.
#[derive(Debug, Clone)]
pub struct Cloud {
    /// Points, row-major for an organised cloud.
    pub points: Vec<PointXyz>,
    /// Width (point count if unorganised).
    pub width: u32,
    /// Height (1 if unorganised).
    pub height: u32,
    /// True if the file recorded width and height.
    pub organised: bool,
}

struct Vertex([f64; 3]);

impl PropertyAccess for Vertex {
    fn new() -> Self {
        Vertex([f64::NAN; 3])
    }
    fn set_property(&mut self, key: &str, property: Property) -> PropertyAccessResult {
        let i = match key {
            "x" => 0,
            "y" => 1,
            "z" => 2,
            _ => return PropertyAccessResult::Ignored,
        };
        self.0[i] = match property {
            Property::Float(v) => v as f64,
            Property::Double(v) => v,
            _ => return PropertyAccessResult::Ignored,
        };
        PropertyAccessResult::Set
    }
}

fn organisation(lines: &[String], key: &str) -> Option<u64> {
    lines.iter().find_map(|l| {
        let mut it = l.split_whitespace();
        (it.next() == Some(key))
            .then(|| it.next().and_then(|v| v.parse().ok()))
            .flatten()
    })
}

/// Reads a cloud, refusing anything over `max_points`.
pub fn read_cloud(path: &Path, max_points: usize) -> Result<Cloud, CloudReadError> {
    let file = std::fs::File::open(path).map_err(|source| CloudReadError::Open {
        path: path.to_path_buf(),
        source,
    })?;
    let file_len = file.metadata().map(|m| m.len()).unwrap_or(u64::MAX);
    let mut reader = ply_rs_bw::parser::Reader::new(BufReader::new(file));
    let parser = Parser::<Vertex>::new();
    let malformed = |e: &dyn std::fmt::Display| CloudReadError::Malformed {
        path: path.to_path_buf(),
        message: e.to_string(),
    };
    let header = parser.read_header(&mut reader).map_err(|e| malformed(&e))?;
    let found = header
        .elements
        .iter()
        .map(|(k, e)| {
            format!(
                "{k}({})",
                e.properties.keys().cloned().collect::<Vec<_>>().join(",")
            )
        })
        .collect::<Vec<_>>()
        .join(" ");
    let Some(vertex) = header.elements.get("vertex") else {
        return Err(CloudReadError::NoVertices {
            path: path.to_path_buf(),
            found,
        });
    };
    if !["x", "y", "z"]
        .iter()
        .all(|k| vertex.properties.contains_key(*k))
    {
        return Err(CloudReadError::NoVertices {
            path: path.to_path_buf(),
            found,
        });
    }
    let count = vertex.count;
    if count == 0 {
        return Err(CloudReadError::Empty {
            path: path.to_path_buf(),
        });
    }
    // Refuse before allocating: a corrupt header must not make us reserve gigabytes.
    if count as u64 > file_len {
        return Err(CloudReadError::Truncated {
            path: path.to_path_buf(),
            points: count,
            bytes: file_len,
        });
    }
    if count > max_points {
        return Err(CloudReadError::Oversized {
            path: path.to_path_buf(),
            points: count,
            max: max_points,
        });
    }
    let mut points = Vec::with_capacity(count);
    for (name, element) in &header.elements {
        if name == "vertex" {
            let vs = parser
                .read_payload_for_element(&mut reader, element, &header)
                .map_err(|e| malformed(&e))?;
            for (index, v) in vs.iter().enumerate() {
                let [x, y, z] = v.0;
                let all_nan = x.is_nan() && y.is_nan() && z.is_nan();
                let finite = x.is_finite() && y.is_finite() && z.is_finite();
                let fits = finite && x.abs() < 1e6 && y.abs() < 1e6 && z.abs() < 1e6;
                if !(all_nan || fits) {
                    return Err(CloudReadError::InvalidPoint {
                        path: path.to_path_buf(),
                        index,
                        x,
                        y,
                        z,
                    });
                }
                points.push(PointXyz {
                    x: x as f32,
                    y: y as f32,
                    z: z as f32,
                });
            }
        } else {
            // Skip other elements (faces of a mesh export, camera blocks) in order.
            Parser::<ply_rs_bw::ply::DefaultElement>::new()
                .read_payload_for_element(&mut reader, element, &header)
                .map_err(|e| malformed(&e))?;
        }
    }
    if points.len() != count {
        return Err(malformed(&format!(
            "expected {count} vertices, read {}",
            points.len()
        )));
    }
    let lines: Vec<String> = header
        .obj_infos
        .iter()
        .chain(header.comments.iter())
        .cloned()
        .collect();
    let (w, h) = (
        organisation(&lines, "width"),
        organisation(&lines, "height"),
    );
    let (width, height, organised) = match (w, h) {
        (Some(w), Some(h)) => {
            if w.checked_mul(h) != Some(count as u64) || w > u32::MAX as u64 || h > u32::MAX as u64
            {
                return Err(CloudReadError::Dimensions {
                    path: path.to_path_buf(),
                    width: w,
                    height: h,
                    count,
                });
            }
            (w as u32, h as u32, true)
        }
        _ => (count as u32, 1, false),
    };
    Ok(Cloud {
        points,
        width,
        height,
        organised,
    })
}

/// Writes an organised cloud as binary little-endian PLY with width/height recorded.
pub fn write_cloud(
    path: &Path,
    points: &[PointXyz],
    width: u32,
    height: u32,
) -> std::io::Result<()> {
    if points.len() != width as usize * height as usize {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            format!("{} points is not {width} × {height}", points.len()),
        ));
    }
    let mut w = BufWriter::new(std::fs::File::create(path)?);
    write!(
        w,
        "ply\nformat binary_little_endian 1.0\ncomment pickcell cloud: base frame, metres, NaN = no return, row-major v * width + u\nobj_info width {width}\nobj_info height {height}\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nend_header\n",
        points.len()
    )?;
    for p in points {
        w.write_all(&p.x.to_le_bytes())?;
        w.write_all(&p.y.to_le_bytes())?;
        w.write_all(&p.z.to_le_bytes())?;
    }
    w.flush()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pts(n: usize) -> Vec<PointXyz> {
        (0..n)
            .map(|i| {
                if i % 5 == 0 {
                    PointXyz::NAN
                } else {
                    PointXyz {
                        x: i as f32 * 0.001,
                        y: -0.5,
                        z: 0.25,
                    }
                }
            })
            .collect()
    }

    #[test]
    fn organised_round_trip_keeps_nan_and_dimensions() {
        let d = tempfile::tempdir().unwrap();
        let f = d.path().join("c.ply");
        write_cloud(&f, &pts(12), 4, 3).unwrap();
        let c = read_cloud(&f, 100).unwrap();
        assert!(c.organised);
        assert_eq!((c.width, c.height), (4, 3));
        assert!(!c.points[0].is_valid() && c.points[1].is_valid());
        assert_eq!(c.points[7].x, 0.007);
    }

    #[test]
    fn ascii_unorganised_double_cloud_reads() {
        let d = tempfile::tempdir().unwrap();
        let f = d.path().join("a.ply");
        std::fs::write(&f, "ply\nformat ascii 1.0\nelement vertex 2\nproperty double x\nproperty double y\nproperty double z\nproperty uchar red\nend_header\n0 0 0 255\n1 2 3 0\n").unwrap();
        let c = read_cloud(&f, 100).unwrap();
        assert!(!c.organised);
        assert_eq!((c.width, c.height), (2, 1));
        assert_eq!(c.points[1].z, 3.0);
    }

    #[test]
    fn malformed_inputs_give_clear_errors() {
        let d = tempfile::tempdir().unwrap();
        let f = d.path().join("t.ply");
        write_cloud(&f, &pts(100), 10, 10).unwrap();
        let bytes = std::fs::read(&f).unwrap();
        // Truncated payload.
        std::fs::write(&f, &bytes[..bytes.len() - 50]).unwrap();
        let e = read_cloud(&f, 1000).unwrap_err();
        assert!(matches!(e, CloudReadError::Malformed { .. }), "{e}");
        // A header that claims far more points than the file holds: truncated, not oversized.
        let text = String::from_utf8_lossy(&bytes).into_owned();
        let big = text.replacen("element vertex 100", "element vertex 1300000", 1);
        std::fs::write(&f, big.as_bytes()).unwrap();
        let e = read_cloud(&f, 64 << 20).unwrap_err();
        assert!(
            matches!(
                e,
                CloudReadError::Truncated {
                    points: 1_300_000,
                    ..
                }
            ) && e.to_string().contains("truncated"),
            "{e}"
        );
        // Truncated header.
        std::fs::write(&f, &bytes[..30]).unwrap();
        assert!(matches!(
            read_cloud(&f, 1000).unwrap_err(),
            CloudReadError::Malformed { .. }
        ));
        // Not a PLY at all.
        std::fs::write(&f, b"hello world\n").unwrap();
        assert!(matches!(
            read_cloud(&f, 1000).unwrap_err(),
            CloudReadError::Malformed { .. }
        ));
        // Empty.
        std::fs::write(&f, "ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\nend_header\n").unwrap();
        assert!(matches!(
            read_cloud(&f, 1000).unwrap_err(),
            CloudReadError::Empty { .. }
        ));
        // No xyz.
        std::fs::write(&f, "ply\nformat ascii 1.0\nelement face 1\nproperty list uchar int vertex_index\nend_header\n3 0 1 2\n").unwrap();
        assert!(matches!(
            read_cloud(&f, 1000).unwrap_err(),
            CloudReadError::NoVertices { .. }
        ));
        // Infinite and half-NaN points (binary: the ASCII grammar has no inf/nan tokens, so
        // those files are refused as malformed).
        let p = |x: f32, y: f32, z: f32| PointXyz { x, y, z };
        write_cloud(&f, &[p(0.0, 0.0, 0.0), p(f32::INFINITY, 0.0, 0.0)], 2, 1).unwrap();
        let e = read_cloud(&f, 1000).unwrap_err();
        assert!(
            matches!(e, CloudReadError::InvalidPoint { index: 1, .. }),
            "{e}"
        );
        write_cloud(&f, &[p(f32::NAN, 0.0, 0.0)], 1, 1).unwrap();
        assert!(matches!(
            read_cloud(&f, 1000).unwrap_err(),
            CloudReadError::InvalidPoint { index: 0, .. }
        ));
        std::fs::write(&f, "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\ninf 0 0\n").unwrap();
        assert!(matches!(
            read_cloud(&f, 1000).unwrap_err(),
            CloudReadError::Malformed { .. }
        ));
        // Oversized, and a lying header that claims billions of points.
        write_cloud(&f, &pts(100), 10, 10).unwrap();
        assert!(matches!(
            read_cloud(&f, 99).unwrap_err(),
            CloudReadError::Oversized { .. }
        ));
        std::fs::write(&f, "ply\nformat binary_little_endian 1.0\nelement vertex 4000000000\nproperty float x\nproperty float y\nproperty float z\nend_header\n").unwrap();
        assert!(matches!(
            read_cloud(&f, usize::MAX).unwrap_err(),
            CloudReadError::Truncated { .. }
        ));
        // Dimensions that do not match.
        std::fs::write(&f, "ply\nformat ascii 1.0\nobj_info width 3\nobj_info height 3\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\n1 1 1\n").unwrap();
        assert!(matches!(
            read_cloud(&f, 1000).unwrap_err(),
            CloudReadError::Dimensions { .. }
        ));
        // Missing file.
        assert!(matches!(
            read_cloud(&d.path().join("nope.ply"), 10).unwrap_err(),
            CloudReadError::Open { .. }
        ));
    }
}
