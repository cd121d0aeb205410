//! Part types: a mesh file plus a small settings file under `config/parts/`.
//!
//! Adding a part type needs no code change: drop `NAME.toml` (settings) and its mesh (OBJ) into
//! the parts folder. Meshes must be closed, consistently oriented triangle meshes.

use nalgebra::{Point3, Unit, Vector3};
use serde::Deserialize;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Errors loading a part type.
#[derive(Debug, thiserror::Error)]
pub enum PartLoadError {
    /// The settings file could not be read.
    #[error("cannot read part settings {path}: {source}")]
    ReadSettings {
        /// File.
        path: PathBuf,
        /// Cause.
        source: std::io::Error,
    },
    /// The settings file is not valid TOML for a part, or has unknown keys.
    #[error("invalid part settings {path}: {message}")]
    Settings {
        /// File.
        path: PathBuf,
        /// What is wrong (from the TOML parser, names the key).
        message: String,
    },
    /// The mesh file could not be read or parsed.
    #[error(
        "cannot load mesh {path} (part {part}): {message}; the mesh must be a Wavefront OBJ file"
    )]
    Mesh {
        /// Part name.
        part: String,
        /// Mesh file.
        path: PathBuf,
        /// Cause.
        message: String,
    },
    /// The mesh loaded but is unusable.
    #[error("degenerate mesh {path} (part {part}): {problem}")]
    Degenerate {
        /// Part name.
        part: String,
        /// Mesh file.
        path: PathBuf,
        /// What is wrong and how to fix it.
        problem: String,
    },
    /// No part of that name in the parts folder.
    #[error(
        "unknown part '{name}': known parts are [{known}]; add {dir}/{name}.toml and its mesh to define it"
    )]
    Unknown {
        /// Requested name.
        name: String,
        /// Known names, comma separated.
        known: String,
        /// The parts folder.
        dir: String,
    },
    /// The parts folder could not be listed.
    #[error("cannot list parts folder {path}: {source}")]
    ListDir {
        /// Folder.
        path: PathBuf,
        /// Cause.
        source: std::io::Error,
    },
}

/// Length unit of a mesh file.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum MeshUnit {
    /// Metres.
    M,
    /// Millimetres (the usual CAD export).
    Mm,
}

impl MeshUnit {
    fn metres(self) -> f64 {
        match self {
            MeshUnit::M => 1.0,
            MeshUnit::Mm => 1e-3,
        }
    }
}

/// A rotational symmetry of the part: rotating by 2π/order about `axis` (part frame, through the
/// part origin) maps the part onto itself.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct Symmetry {
    /// Axis in the part frame.
    pub axis: [f64; 3],
    /// Order n ≥ 2 of the rotation (2 = half turn).
    pub order: u32,
}

/// The settings file of a part (`config/parts/NAME.toml`).
#[derive(Debug, Clone, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct PartSettings {
    /// Mesh file, relative to the settings file.
    pub mesh: PathBuf,
    /// Unit of the mesh coordinates.
    #[serde(default = "default_unit")]
    pub mesh_unit: MeshUnit,
    /// What the part is, for people.
    #[serde(default)]
    pub description: String,
    /// Rotational symmetries (generators); errors are reported modulo the group they generate.
    #[serde(default)]
    pub symmetry: Vec<Symmetry>,
    /// Mass, kilograms (for the arm's payload check).
    #[serde(default = "default_mass")]
    pub mass_kg: f64,
}

fn default_unit() -> MeshUnit {
    MeshUnit::Mm
}
fn default_mass() -> f64 {
    0.1
}

/// A closed triangle mesh in metres, in the part frame.
#[derive(Debug, Clone)]
pub struct Mesh {
    /// Vertices, metres.
    pub vertices: Vec<Point3<f64>>,
    /// Triangles, counter-clockwise seen from outside.
    pub triangles: Vec<[u32; 3]>,
}

impl Mesh {
    /// Signed volume (positive for an outward-oriented closed mesh), m³.
    pub fn volume(&self) -> f64 {
        self.triangles
            .iter()
            .map(|t| {
                let [a, b, c] = self.corners(t);
                a.coords.dot(&b.coords.cross(&c.coords)) / 6.0
            })
            .sum()
    }

    /// Centre of mass of the solid (uniform density).
    pub fn centroid(&self) -> Point3<f64> {
        let mut acc = Vector3::zeros();
        let mut vol = 0.0;
        for t in &self.triangles {
            let [a, b, c] = self.corners(t);
            let v = a.coords.dot(&b.coords.cross(&c.coords)) / 6.0;
            acc += v * (a.coords + b.coords + c.coords) / 4.0;
            vol += v;
        }
        Point3::from(acc / vol)
    }

    /// The three corners of a triangle.
    pub fn corners(&self, t: &[u32; 3]) -> [Point3<f64>; 3] {
        [
            self.vertices[t[0] as usize],
            self.vertices[t[1] as usize],
            self.vertices[t[2] as usize],
        ]
    }

    /// Total surface area, m².
    pub fn area(&self) -> f64 {
        self.triangles
            .iter()
            .map(|t| {
                let [a, b, c] = self.corners(t);
                (b - a).cross(&(c - a)).norm() / 2.0
            })
            .sum()
    }

    /// Checks that the mesh is usable: finite, enough triangles, closed (every edge shared by
    /// exactly two triangles with opposite orientation), positive volume. Returns what is wrong.
    pub fn check(&self) -> Result<(), String> {
        if self.triangles.len() < 4 {
            return Err(format!(
                "{} triangles; a closed solid needs at least 4",
                self.triangles.len()
            ));
        }
        if let Some(i) = self
            .vertices
            .iter()
            .position(|v| !v.coords.iter().all(|c| c.is_finite()))
        {
            return Err(format!("vertex {i} is not finite"));
        }
        let n = self.vertices.len() as u32;
        if let Some(t) = self.triangles.iter().find(|t| t.iter().any(|&i| i >= n)) {
            return Err(format!("triangle {t:?} indexes past the {n} vertices"));
        }
        let mut edges: HashMap<(u32, u32), i32> = HashMap::new();
        for t in &self.triangles {
            for k in 0..3 {
                let (a, b) = (t[k], t[(k + 1) % 3]);
                if a == b {
                    return Err(format!("triangle {t:?} repeats a vertex"));
                }
                *edges.entry((a.min(b), a.max(b))).or_insert(0) += if a < b { 1 } else { -1 };
            }
        }
        let mut counts: HashMap<(u32, u32), u32> = HashMap::new();
        for t in &self.triangles {
            for k in 0..3 {
                let (a, b) = (t[k], t[(k + 1) % 3]);
                *counts.entry((a.min(b), a.max(b))).or_insert(0) += 1;
            }
        }
        if let Some((e, c)) = counts.iter().find(|(_, c)| **c != 2) {
            return Err(format!(
                "edge {e:?} is shared by {c} triangles; the mesh must be closed and manifold (weld duplicate vertices on export)"
            ));
        }
        if let Some((e, _)) = edges.iter().find(|(_, s)| **s != 0) {
            return Err(format!(
                "triangles around edge {e:?} are inconsistently oriented; make all faces point outwards"
            ));
        }
        let vol = self.volume();
        if vol <= 1e-12 {
            return Err(format!(
                "volume {vol:.3e} m³ is not positive: faces point inwards or the solid is flat"
            ));
        }
        Ok(())
    }
}

/// A loaded part type.
#[derive(Debug, Clone)]
pub struct PartModel {
    /// Part name (the settings file's stem).
    pub name: String,
    /// Mesh in metres, part frame.
    pub mesh: Mesh,
    /// Its settings.
    pub settings: PartSettings,
    /// Mesh file it came from.
    pub mesh_path: PathBuf,
}

impl PartModel {
    /// Loads `dir/name.toml` and its mesh.
    pub fn load(dir: &Path, name: &str) -> Result<PartModel, PartLoadError> {
        let path = dir.join(format!("{name}.toml"));
        if !path.exists() {
            return Err(PartLoadError::Unknown {
                name: name.to_string(),
                known: list_parts(dir).map(|v| v.join(", ")).unwrap_or_default(),
                dir: dir.display().to_string(),
            });
        }
        let text =
            std::fs::read_to_string(&path).map_err(|source| PartLoadError::ReadSettings {
                path: path.clone(),
                source,
            })?;
        let settings: PartSettings =
            toml::from_str(&text).map_err(|e| PartLoadError::Settings {
                path: path.clone(),
                message: e.to_string(),
            })?;
        for (i, s) in settings.symmetry.iter().enumerate() {
            let axis = Vector3::from(s.axis);
            if s.order < 2 || axis.norm().is_nan() || axis.norm() <= 1e-9 {
                return Err(PartLoadError::Settings {
                    path: path.clone(),
                    message: format!(
                        "symmetry[{i}]: order must be ≥ 2 and axis non-zero (got order {} axis {:?})",
                        s.order, s.axis
                    ),
                });
            }
        }
        if !(settings.mass_kg > 0.0 && settings.mass_kg <= 50.0) {
            return Err(PartLoadError::Settings {
                path: path.clone(),
                message: format!("mass-kg = {} is outside (0, 50]", settings.mass_kg),
            });
        }
        let mesh_path = dir.join(&settings.mesh);
        let mesh = load_obj(&mesh_path, settings.mesh_unit.metres()).map_err(|message| {
            PartLoadError::Mesh {
                part: name.to_string(),
                path: mesh_path.clone(),
                message,
            }
        })?;
        mesh.check().map_err(|problem| PartLoadError::Degenerate {
            part: name.to_string(),
            path: mesh_path.clone(),
            problem,
        })?;
        Ok(PartModel {
            name: name.to_string(),
            mesh,
            settings,
            mesh_path,
        })
    }

    /// The same part type with its mesh scaled by `s` about the part origin (a part made too
    /// large or too small: the gate must refuse it as the nominal part).
    pub fn scaled(&self, s: f64) -> PartModel {
        let mut q = self.clone();
        for v in &mut q.mesh.vertices {
            v.coords *= s;
        }
        q
    }

    /// The rotations of the part's symmetry group (including identity), closed under composition.
    pub fn symmetry_rotations(&self) -> Vec<nalgebra::UnitQuaternion<f64>> {
        let gens: Vec<_> = self
            .settings
            .symmetry
            .iter()
            .map(|s| {
                nalgebra::UnitQuaternion::from_axis_angle(
                    &Unit::new_normalize(Vector3::from(s.axis)),
                    std::f64::consts::TAU / s.order as f64,
                )
            })
            .collect();
        let mut group = vec![nalgebra::UnitQuaternion::identity()];
        let mut i = 0;
        while i < group.len() && group.len() < 256 {
            let g = group[i];
            for h in &gens {
                let c = g * h;
                if !group.iter().any(|q| q.angle_to(&c) < 1e-6) {
                    group.push(c);
                }
            }
            i += 1;
        }
        group
    }
}

/// Names of the parts defined in `dir` (settings files), sorted.
pub fn list_parts(dir: &Path) -> Result<Vec<String>, PartLoadError> {
    let rd = std::fs::read_dir(dir).map_err(|source| PartLoadError::ListDir {
        path: dir.to_path_buf(),
        source,
    })?;
    let mut names: Vec<String> = rd
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "toml"))
        .filter(|p| !p.to_string_lossy().ends_with(".calibration.toml"))
        .filter_map(|p| p.file_stem().map(|s| s.to_string_lossy().into_owned()))
        .collect();
    names.sort();
    Ok(names)
}

fn load_obj(path: &Path, scale: f64) -> Result<Mesh, String> {
    let opts = tobj::LoadOptions {
        triangulate: true,
        single_index: true,
        ..Default::default()
    };
    let (models, _) = tobj::load_obj(path, &opts).map_err(|e| e.to_string())?;
    if models.is_empty() {
        return Err("the file has no object".into());
    }
    let mut mesh = Mesh {
        vertices: Vec::new(),
        triangles: Vec::new(),
    };
    for m in &models {
        let base = mesh.vertices.len() as u32;
        let p = &m.mesh.positions;
        if p.len() % 3 != 0 {
            return Err("vertex positions are not triples".into());
        }
        mesh.vertices.extend(p.chunks_exact(3).map(|c| {
            Point3::new(
                c[0] as f64 * scale,
                c[1] as f64 * scale,
                c[2] as f64 * scale,
            )
        }));
        let idx = &m.mesh.indices;
        if idx.len() % 3 != 0 {
            return Err("face indices are not triangles".into());
        }
        mesh.triangles.extend(
            idx.chunks_exact(3)
                .map(|c| [c[0] + base, c[1] + base, c[2] + base]),
        );
    }
    weld(&mut mesh);
    Ok(mesh)
}

/// Merges vertices that coincide (OBJ exporters often split them per face), so closedness can be
/// checked on shared edges.
fn weld(mesh: &mut Mesh) {
    let key = |p: &Point3<f64>| {
        (
            (p.x * 1e7).round() as i64,
            (p.y * 1e7).round() as i64,
            (p.z * 1e7).round() as i64,
        )
    };
    let mut map: HashMap<(i64, i64, i64), u32> = HashMap::new();
    let mut remap = Vec::with_capacity(mesh.vertices.len());
    let mut verts = Vec::new();
    for v in &mesh.vertices {
        let id = *map.entry(key(v)).or_insert_with(|| {
            verts.push(*v);
            (verts.len() - 1) as u32
        });
        remap.push(id);
    }
    for t in &mut mesh.triangles {
        for i in t.iter_mut() {
            *i = remap.get(*i as usize).copied().unwrap_or(*i);
        }
    }
    mesh.vertices = verts;
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parts_dir() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/parts")
    }

    #[test]
    fn every_shipped_part_loads_and_is_closed() {
        let names = list_parts(&parts_dir()).unwrap();
        assert!(names.len() >= 5, "{names:?}");
        for n in names {
            let p = PartModel::load(&parts_dir(), &n).unwrap();
            assert!(p.mesh.volume() > 0.0, "{n}");
        }
    }

    #[test]
    fn block_volume_matches_dimensions() {
        let p = PartModel::load(&parts_dir(), "calibration-block").unwrap();
        assert!((p.mesh.volume() - 0.08 * 0.06 * 0.04).abs() < 1e-9);
        assert_eq!(p.symmetry_rotations().len(), 4);
    }

    #[test]
    fn unknown_part_lists_known_ones() {
        let e = PartModel::load(&parts_dir(), "no-such-part").unwrap_err();
        let msg = e.to_string();
        assert!(
            msg.contains("unknown part 'no-such-part'") && msg.contains("l-bracket"),
            "{msg}"
        );
    }

    fn write(dir: &Path, name: &str, text: &str) {
        std::fs::write(dir.join(name), text).unwrap();
    }

    #[test]
    fn missing_open_and_inverted_meshes_are_refused() {
        let d = tempfile::tempdir().unwrap();
        write(d.path(), "a.toml", "mesh = \"missing.obj\"\n");
        let e = PartModel::load(d.path(), "a").unwrap_err();
        assert!(matches!(e, PartLoadError::Mesh { .. }), "{e}");

        // An open box (one face missing).
        write(
            d.path(),
            "open.obj",
            "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 0 0 1\nv 1 0 1\nv 1 1 1\nv 0 1 1\n\
             f 1 3 2\nf 1 4 3\nf 1 2 6\nf 1 6 5\nf 2 3 7\nf 2 7 6\nf 3 4 8\nf 3 8 7\nf 4 1 5\nf 4 5 8\n",
        );
        write(d.path(), "b.toml", "mesh = \"open.obj\"\n");
        let e = PartModel::load(d.path(), "b").unwrap_err().to_string();
        assert!(e.contains("closed"), "{e}");

        // A tetrahedron with all faces inverted.
        write(
            d.path(),
            "inv.obj",
            "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 4 2\nf 1 3 4\nf 2 4 3\n",
        );
        write(d.path(), "c.toml", "mesh = \"inv.obj\"\n");
        let e = PartModel::load(d.path(), "c").unwrap_err().to_string();
        assert!(e.contains("not positive"), "{e}");

        write(d.path(), "empty.obj", "# nothing\n");
        write(d.path(), "d.toml", "mesh = \"empty.obj\"\n");
        assert!(PartModel::load(d.path(), "d").is_err());
    }

    #[test]
    fn bad_settings_name_the_key() {
        let d = tempfile::tempdir().unwrap();
        write(d.path(), "a.toml", "mesh = \"x.obj\"\ncolour = 3\n");
        let e = PartModel::load(d.path(), "a").unwrap_err().to_string();
        assert!(e.contains("colour"), "{e}");
        write(
            d.path(),
            "b.toml",
            "mesh = \"x.obj\"\n[[symmetry]]\naxis = [0,0,0]\norder = 2\n",
        );
        let e = PartModel::load(d.path(), "b").unwrap_err().to_string();
        assert!(e.contains("symmetry[0]"), "{e}");
    }
}
