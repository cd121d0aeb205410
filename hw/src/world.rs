//! The simulated world shared by the simulated camera and the simulated arm.
//!
//! A real cell needs no such thing: the bin is physical, the camera sees what the arm left. In
//! simulation the camera (ingest process) and the arm (arm process) each hold a copy of the
//! scene, so the arm writes every change it makes — a part picked, the bin re-piled — to one
//! file, and the camera reloads that file before a capture when its version moved on. The file
//! also plays the part of the physical bin across a daemon crash: it is replaced atomically
//! (written beside, then renamed), so after a crash it holds either the world before or the
//! world after the last pick, never half of one, and records which cycle delivered which part.

use crate::geom::{iso_from_row_major, row_major_from_iso};
use crate::part::PartModel;
use crate::scene::{BinConfig, PlacedPart, SimScene};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// Errors reading or writing the shared world file.
#[derive(Debug, thiserror::Error)]
pub enum WorldFileError {
    /// The file could not be read or written.
    #[error("simulated world file {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// Cause.
        source: std::io::Error,
    },
    /// The file is not a world file.
    #[error(
        "simulated world file {path} is damaged ({message}); delete it to refill the simulated bin"
    )]
    Parse {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// The file names a part type the cell does not know.
    #[error(
        "simulated world file {path} holds a '{part}', which is not a part type of this cell's scene; delete the file to refill the bin"
    )]
    UnknownPart {
        /// The file.
        path: PathBuf,
        /// Part type.
        part: String,
    },
}

/// One part instance in the world file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WorldPart {
    /// Part type.
    pub part: String,
    /// True pose, row-major 4 × 4, metres.
    pub base_from_part: [f64; 16],
}

/// A part the arm took out of the bin and put down at its destination.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Delivery {
    /// Cycle whose plan picked it.
    pub cycle_id: u64,
    /// Part type.
    pub part: String,
    /// Horizontal placement error at the destination, metres.
    pub placement_error_m: f64,
    /// Placement error about the vertical, radians.
    pub placement_error_rad: f64,
}

/// The contents of the world file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct WorldState {
    /// Incremented by every change.
    pub version: u64,
    /// Parts in the bin.
    pub parts: Vec<WorldPart>,
    /// Parts delivered, in order.
    pub deliveries: Vec<Delivery>,
    /// Randomize-bin actions done.
    pub randomizations: u64,
}

impl WorldState {
    /// The state of `scene` (version 0, nothing delivered yet).
    pub fn of_scene(scene: &SimScene) -> WorldState {
        let mut w = WorldState::default();
        w.set_parts(scene);
        w
    }

    /// Replaces the parts with those of `scene`.
    pub fn set_parts(&mut self, scene: &SimScene) {
        self.parts = scene
            .parts
            .iter()
            .map(|p| WorldPart {
                part: scene.models[p.model].name.clone(),
                base_from_part: row_major_from_iso(&p.base_from_part),
            })
            .collect();
    }

    /// The scene these parts make with `models` (part types by name) in `bin`.
    pub fn scene(
        &self,
        bin: &BinConfig,
        models: Vec<Arc<PartModel>>,
        path: &Path,
    ) -> Result<SimScene, WorldFileError> {
        let mut parts = Vec::with_capacity(self.parts.len());
        for p in &self.parts {
            let model = models
                .iter()
                .position(|m| m.name == p.part)
                .ok_or_else(|| WorldFileError::UnknownPart {
                    path: path.to_path_buf(),
                    part: p.part.clone(),
                })?;
            let base_from_part =
                iso_from_row_major(&p.base_from_part, 1e-6).map_err(|message| {
                    WorldFileError::Parse {
                        path: path.to_path_buf(),
                        message: format!("pose of a '{}': {message}", p.part),
                    }
                })?;
            parts.push(PlacedPart {
                model,
                base_from_part,
            });
        }
        SimScene::from_parts(bin, models, parts).map_err(|e| WorldFileError::Parse {
            path: path.to_path_buf(),
            message: e.to_string(),
        })
    }
}

/// The world file of one cell.
#[derive(Debug, Clone)]
pub struct SharedWorld {
    path: PathBuf,
}

impl SharedWorld {
    /// The world kept in `path`.
    pub fn new(path: impl Into<PathBuf>) -> SharedWorld {
        SharedWorld { path: path.into() }
    }

    /// Its path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The current state, or `None` if there is no file yet.
    pub fn read(&self) -> Result<Option<WorldState>, WorldFileError> {
        let text = match std::fs::read_to_string(&self.path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(source) => {
                return Err(WorldFileError::Io {
                    path: self.path.clone(),
                    source,
                });
            }
        };
        serde_json::from_str(&text)
            .map(Some)
            .map_err(|e| WorldFileError::Parse {
                path: self.path.clone(),
                message: e.to_string(),
            })
    }

    /// Replaces the file with `state` atomically (written beside it, then renamed).
    pub fn write(&self, state: &WorldState) -> Result<(), WorldFileError> {
        let io = |source| WorldFileError::Io {
            path: self.path.clone(),
            source,
        };
        if let Some(dir) = self.path.parent() {
            std::fs::create_dir_all(dir).map_err(io)?;
        }
        let text = serde_json::to_string_pretty(state).map_err(|e| WorldFileError::Parse {
            path: self.path.clone(),
            message: e.to_string(),
        })?;
        let tmp = self
            .path
            .with_extension(format!("tmp{}", std::process::id()));
        std::fs::write(&tmp, text).map_err(io)?;
        std::fs::rename(&tmp, &self.path).map_err(io)
    }

    /// Deletes the file (the next reader regenerates the bin from the config: a refill).
    pub fn remove(&self) -> Result<(), WorldFileError> {
        match std::fs::remove_file(&self.path) {
            Ok(()) => Ok(()),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
            Err(source) => Err(WorldFileError::Io {
                path: self.path.clone(),
                source,
            }),
        }
    }

    /// The stored world, or — with no file yet — `fresh()` written as version 1.
    pub fn load_or_create(
        &self,
        fresh: impl FnOnce() -> Result<SimScene, WorldFileError>,
        bin: &BinConfig,
        models: Vec<Arc<PartModel>>,
    ) -> Result<(WorldState, SimScene), WorldFileError> {
        if let Some(w) = self.read()? {
            let scene = w.scene(bin, models, &self.path)?;
            return Ok((w, scene));
        }
        let scene = fresh()?;
        let mut w = WorldState::of_scene(&scene);
        w.version = 1;
        self.write(&w)?;
        Ok((w, scene))
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use crate::scene::Layout;

    fn models() -> Vec<Arc<PartModel>> {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/parts");
        ["calibration-block", "shaft"]
            .iter()
            .map(|n| Arc::new(PartModel::load(&dir, n).unwrap()))
            .collect()
    }

    #[test]
    fn round_trip_keeps_every_pose_and_a_damaged_file_is_an_error() {
        let d = tempfile::tempdir().unwrap();
        let world = SharedWorld::new(d.path().join("w.json"));
        assert!(world.read().unwrap().is_none());
        let bin = BinConfig::default();
        let scene = SimScene::generate(&bin, models(), &[2, 2], Layout::Piled, 3).unwrap();
        let (w, loaded) = world
            .load_or_create(|| Ok(scene.clone()), &bin, models())
            .unwrap();
        assert_eq!(w.version, 1);
        assert_eq!(loaded.parts.len(), 4);
        for (a, b) in scene.parts.iter().zip(&loaded.parts) {
            assert_eq!(a.model, b.model);
            assert!(
                (a.base_from_part.translation.vector - b.base_from_part.translation.vector).norm()
                    < 1e-12
            );
        }
        // A second load reads the file instead of generating.
        let (w2, _) = world
            .load_or_create(|| panic!("must not regenerate"), &bin, models())
            .unwrap();
        assert_eq!(w2, w);
        std::fs::write(world.path(), "{ not json").unwrap();
        let e = world.read().unwrap_err();
        assert!(e.to_string().contains("delete it"), "{e}");
        let mut odd = w.clone();
        odd.parts[0].part = "anvil".into();
        world.write(&odd).unwrap();
        let e = world
            .read()
            .unwrap()
            .unwrap()
            .scene(&bin, models(), world.path());
        assert!(matches!(e, Err(WorldFileError::UnknownPart { .. })));
        world.remove().unwrap();
        assert!(world.read().unwrap().is_none());
    }
}
