//! `cell.toml`: the cell's configuration, validated on load.
//!
//! Every key is kebab-case, documented in `config/cell.toml`, and defaulted; unknown keys and
//! out-of-range values are errors naming the file, the key and the allowed range.

use hw::arm::SimArmConfig;
use hw::part::{PartLoadError, PartModel, list_parts};
use hw::scene::{BinConfig, Layout};
use hw::sim_camera::SimCameraConfig;
use serde::Deserialize;
use std::path::{Path, PathBuf};
use std::sync::Arc;

mod arm;
mod camera;
mod cell;
mod gate;
mod gripper;
mod matcher;
mod operator;
mod order;
mod planner;
mod scene;
mod stages;

pub use arm::*;
pub use camera::*;
pub use cell::*;
pub use gate::*;
pub use gripper::*;
pub use matcher::*;
pub use operator::*;
pub use order::*;
pub use planner::*;
pub use scene::*;
pub use stages::*;

// Defaults shared by several sections.
fn d_true() -> bool {
    true
}
fn d_budget() -> f64 {
    1000.0
}
fn d_threads() -> u32 {
    2
}

/// The default configuration, compiled into the binary.
pub const EMBEDDED_CELL_TOML: &str = include_str!("../../../../config/cell.toml");
/// Where the embedded default's relative paths (parts) resolve: the source tree's `config/`.
pub const EMBEDDED_CONFIG_DIR: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../config");

/// Errors loading the cell configuration.
#[derive(Debug, thiserror::Error)]
pub enum ConfigLoadError {
    /// The file could not be read.
    #[error("cannot read config {path}: {source}")]
    Read {
        /// File.
        path: PathBuf,
        /// Cause.
        source: std::io::Error,
    },
    /// Not valid TOML, an unknown key, or a value of the wrong type.
    #[error("invalid config {path}: {message}")]
    Parse {
        /// File.
        path: PathBuf,
        /// Parser message (names the key and line).
        message: String,
    },
    /// A value out of its range.
    #[error("invalid config {path}: {source}")]
    Range {
        /// File.
        path: PathBuf,
        /// Key, value and allowed range.
        source: hw::ParamError,
    },
    /// A `--set KEY=VALUE` setting is malformed or names no key of the file's form.
    #[error("setting '{setting}': {message}")]
    Setting {
        /// The setting as given.
        setting: String,
        /// What is wrong and how to write it.
        message: String,
    },
    /// A part named in the config cannot be loaded.
    #[error("config {path}: {source}")]
    Part {
        /// File.
        path: PathBuf,
        /// Cause.
        source: PartLoadError,
    },
}

/// The whole `cell.toml`.
#[derive(Debug, Clone, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct CellConfig {
    /// `[cell]`.
    pub cell: CellSection,
    /// `[camera]`.
    pub camera: CameraSection,
    /// `[bin]`.
    #[serde(default)]
    pub bin: BinConfig,
    /// `[scene]`.
    pub scene: SceneSection,
    /// `[arm]`.
    pub arm: ArmSection,
    /// `[ingest]`.
    #[serde(default = "d_ingest")]
    pub ingest: IngestSection,
    /// `[order]`.
    #[serde(default)]
    pub order: OrderSection,
    /// `[matcher]`.
    #[serde(default)]
    pub matcher: MatcherSection,
    /// `[gate]`.
    #[serde(default)]
    pub gate: GateSection,
    /// `[gripper]`.
    #[serde(default)]
    pub gripper: GripperSection,
    /// `[planner]`.
    #[serde(default)]
    pub planner: PlannerSection,
    /// `[motion]`.
    #[serde(default)]
    pub motion: MotionSection,
    /// `[operator]`.
    #[serde(default)]
    pub operator: OperatorSection,
    /// `[stages]`.
    #[serde(default)]
    pub stages: StagesSection,
    /// Folder the config file is in (relative paths resolve against it).
    #[serde(skip)]
    pub dir: PathBuf,
    /// The file it was read from (`<embedded>` for the built-in default).
    #[serde(skip)]
    pub path: PathBuf,
}
/// `text` with each `section.key=value` of `settings` set (tables created as needed).
pub fn apply_settings(
    text: &str,
    path: &Path,
    settings: &[String],
) -> Result<String, ConfigLoadError> {
    let mut doc: toml::Table = toml::from_str(text).map_err(|e| ConfigLoadError::Parse {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    for setting in settings {
        let bad = |message: String| ConfigLoadError::Setting {
            setting: setting.clone(),
            message,
        };
        let Some((key, value)) = setting.split_once('=') else {
            return Err(bad(
                "expected KEY=VALUE, e.g. planner.trials=50 or camera.noise-model=active-stereo"
                    .into(),
            ));
        };
        let keys: Vec<&str> = key.trim().split('.').map(str::trim).collect();
        if keys.iter().any(|k| k.is_empty()) {
            return Err(bad(format!(
                "'{key}' is not a key path; write section.key, e.g. planner.trials"
            )));
        }
        let value = value.trim();
        // A TOML value if it parses as one, else the text itself (camera.noise-model=active-stereo).
        let parsed: toml::Value = match toml::from_str::<toml::Table>(&format!("v = {value}")) {
            Ok(mut t) => t.remove("v").unwrap_or(toml::Value::String(value.into())),
            Err(_) => toml::Value::String(value.into()),
        };
        let (last, parents) = keys.split_last().ok_or_else(|| bad("empty key".into()))?;
        let mut table = &mut doc;
        for k in parents {
            let entry = table
                .entry(k.to_string())
                .or_insert_with(|| toml::Value::Table(toml::Table::new()));
            table = entry.as_table_mut().ok_or_else(|| {
                bad(format!(
                    "'{k}' is a value in the config, not a section; it has no key '{last}'"
                ))
            })?;
        }
        table.insert(last.to_string(), parsed);
    }
    toml::to_string(&doc).map_err(|e| ConfigLoadError::Parse {
        path: path.to_path_buf(),
        message: format!("the config with the settings applied cannot be written back: {e}"),
    })
}

fn d_ingest() -> IngestSection {
    IngestSection { stream_hz: 0.0 }
}

impl CellConfig {
    /// Loads and validates `path`.
    pub fn load(path: &Path) -> Result<CellConfig, ConfigLoadError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigLoadError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        let dir = path.parent().map(Path::to_path_buf).unwrap_or_default();
        Self::from_str(&text, path, &dir)
    }

    /// Loads `path` (or, for `None`, [`CellConfig::default_location`]) with `settings`
    /// (`section.key=value`, a TOML value; a bare word is a string) applied over the file, then
    /// validates the result as a whole: the settings meet the same checks as the file.
    pub fn load_with(
        path: Option<&Path>,
        settings: &[String],
    ) -> Result<CellConfig, ConfigLoadError> {
        if settings.is_empty() {
            return match path {
                Some(p) => Self::load(p),
                None => Self::default_location(),
            };
        }
        let local = Path::new("config/cell.toml");
        let (text, path, dir) = match path {
            Some(p) => (
                std::fs::read_to_string(p).map_err(|source| ConfigLoadError::Read {
                    path: p.to_path_buf(),
                    source,
                })?,
                p.to_path_buf(),
                p.parent().map(Path::to_path_buf).unwrap_or_default(),
            ),
            None if local.exists() => (
                std::fs::read_to_string(local).map_err(|source| ConfigLoadError::Read {
                    path: local.to_path_buf(),
                    source,
                })?,
                local.to_path_buf(),
                PathBuf::from("config"),
            ),
            None => (
                EMBEDDED_CELL_TOML.to_string(),
                PathBuf::from("<embedded config/cell.toml>"),
                PathBuf::from(EMBEDDED_CONFIG_DIR),
            ),
        };
        let text = apply_settings(&text, &path, settings)?;
        Self::from_str(&text, &path, &dir)
    }

    /// The built-in default (`config/cell.toml` as compiled in).
    pub fn embedded() -> Result<CellConfig, ConfigLoadError> {
        Self::from_str(
            EMBEDDED_CELL_TOML,
            Path::new("<embedded config/cell.toml>"),
            Path::new(EMBEDDED_CONFIG_DIR),
        )
    }

    /// The angle of the planner's mixed-pixel filter (`planner.mixed-pixel-deg`) for the
    /// configured camera ([`PlannerSection::mixed_pixel_deg_for`]; a recording, whose sensor
    /// is not known, as a stereo camera).
    pub fn planner_mixed_pixel_deg(&self) -> f64 {
        let model = match &self.camera {
            CameraSection::Sim(s) => Some(s.noise_model),
            CameraSection::Replay(_) => None,
        };
        self.planner.mixed_pixel_deg_for(model)
    }

    /// `config/cell.toml` of the working directory if there is one, else the embedded default.
    pub fn default_location() -> Result<CellConfig, ConfigLoadError> {
        let local = Path::new("config/cell.toml");
        if local.exists() {
            Self::load(local)
        } else {
            Self::embedded()
        }
    }

    /// Parses and validates `text`, as if read from `path` in folder `dir`.
    pub fn from_str(text: &str, path: &Path, dir: &Path) -> Result<CellConfig, ConfigLoadError> {
        let mut cfg: CellConfig = toml::from_str(text).map_err(|e| ConfigLoadError::Parse {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        cfg.dir = dir.to_path_buf();
        cfg.path = path.to_path_buf();
        cfg.validate().map_err(|source| ConfigLoadError::Range {
            path: path.to_path_buf(),
            source,
        })?;
        // Every part named must exist and load, so a typo fails now, not mid-order.
        for name in cfg
            .scene
            .parts
            .iter()
            .map(|p| &p.name)
            .chain(cfg.order.items.iter().map(|i| &i.part))
        {
            PartModel::load(&cfg.parts_dir(), name).map_err(|source| ConfigLoadError::Part {
                path: path.to_path_buf(),
                source,
            })?;
        }
        Ok(cfg)
    }

    fn validate(&self) -> Result<(), hw::ParamError> {
        use hw::check_range as r;
        let c = &self.cell;
        if crate::cell_name_problem(&c.name).is_some() {
            return Err(hw::ParamError {
                key: "cell.name".into(),
                value: format!("{:?}", c.name),
                allowed: "1 to 32 characters of a-z, A-Z, 0-9 and '-' (no '_': it separates the cell prefix in /dev/shm)".into(),
            });
        }
        r(
            "cell.cycle-deadline-ms",
            c.cycle_deadline_ms,
            1.0,
            600_000.0,
        )?;
        r("cell.heartbeat-ms", c.heartbeat_ms, 1.0, 10_000.0)?;
        r(
            "cell.heartbeat-timeout-ms",
            c.heartbeat_timeout_ms,
            2.0 * c.heartbeat_ms,
            600_000.0,
        )?;
        r("cell.shutdown-grace-ms", c.shutdown_grace_ms, 0.0, 60_000.0)?;
        r("cell.max-restarts", c.max_restarts as f64, 0.0, 100.0)?;
        r("cell.restart-window-s", c.restart_window_s, 1.0, 86_400.0)?;
        r(
            "cell.restart-backoff-ms",
            c.restart_backoff_ms,
            0.0,
            600_000.0,
        )?;
        match &self.camera {
            CameraSection::Sim(s) => s.validate()?,
            CameraSection::Replay(rp) => r("camera.max-points", rp.max_points as f64, 1.0, 64e6)?,
        }
        self.bin.validate()?;
        match &self.arm {
            ArmSection::Sim(a) => a.validate()?,
        }
        r("ingest.stream-hz", self.ingest.stream_hz, 0.0, 1000.0)?;
        r("matcher.budget-ms", self.matcher.budget_ms, 1.0, 600_000.0)?;
        r("matcher.threads", self.matcher.threads as f64, 1.0, 64.0)?;
        r(
            "gate.accept-probability",
            self.gate.accept_probability,
            0.0,
            1.0,
        )?;
        r("gate.operator-prior", self.gate.operator_prior, 0.0, 0.999)?;
        r("gate.max-filtered", self.gate.max_filtered, 0.0, 1.0)?;
        r("gate.budget-ms", self.gate.budget_ms, 1.0, 600_000.0)?;
        r(
            "gate.keep-examples-mb",
            self.gate.keep_examples_mb,
            0.0,
            10_000_000.0,
        )?;
        let g = &self.gripper;
        let arm_open = match &self.arm {
            ArmSection::Sim(a) => a.max_opening_mm,
        };
        r("gripper.max-opening-mm", g.max_opening_mm, 1.0, arm_open)?;
        r("gripper.finger-length-mm", g.finger_length_mm, 1.0, 500.0)?;
        r("gripper.finger-width-mm", g.finger_width_mm, 1.0, 200.0)?;
        r(
            "gripper.finger-thickness-mm",
            g.finger_thickness_mm,
            0.5,
            100.0,
        )?;
        r(
            "gripper.pad-length-mm",
            g.pad_length_mm,
            1.0,
            g.finger_length_mm,
        )?;
        for (i, v) in g.palm_mm.iter().enumerate() {
            r(&format!("gripper.palm-mm[{i}]"), *v, 1.0, 1000.0)?;
        }
        r("gripper.friction", g.friction, 0.0, 5.0)?;
        if !matches!(g.approach.as_str(), "wide" | "tight") {
            return Err(hw::ParamError {
                key: "gripper.approach".into(),
                value: format!("{:?}", g.approach),
                allowed: "\"wide\" (fully open) or \"tight\" (grasp width + 10 mm a side)".into(),
            });
        }
        let p = &self.planner;
        r("planner.trials", p.trials as f64, 1.0, 1e6)?;
        r("planner.success-threshold", p.success_threshold, 0.0, 1.0)?;
        r("planner.clearance-mm", p.clearance_mm, 0.0, 100.0)?;
        r("planner.safe-height-mm", p.safe_height_mm, 1.0, 2000.0)?;
        r("planner.candidates", p.candidates as f64, 1.0, 10_000.0)?;
        r("planner.max-tilt-deg", p.max_tilt_deg, 0.0, 89.0)?;
        if let Some(d) = p.mixed_pixel_deg {
            r("planner.mixed-pixel-deg", d, 0.0, 30.0)?;
        }
        r(
            "planner.screened-grasps",
            p.screened_grasps as f64,
            1.0,
            100_000.0,
        )?;
        r("planner.max-seen-through", p.max_seen_through, 0.0, 1.0)?;
        r(
            "planner.max-estimate-seen-through",
            p.max_estimate_seen_through,
            0.0,
            1.0,
        )?;
        r("planner.threads", p.threads as f64, 1.0, 64.0)?;
        r("planner.budget-ms", p.budget_ms, 1.0, 600_000.0)?;
        r("planner.low-sigma-mm", p.low_sigma_mm, 0.0, 1000.0)?;
        r(
            "planner.swap-shadow-cycles",
            p.swap_shadow_cycles as f64,
            1.0,
            10_000.0,
        )?;
        r("planner.swap-timeout-s", p.swap_timeout_s, 1.0, 86_400.0)?;
        r("planner.swap-truth-min", p.swap_truth_min, 0.0, 1.0)?;
        for (i, p) in self.scene.parts.iter().enumerate() {
            r(
                &format!("scene.parts[{i}].count"),
                p.count as f64,
                1.0,
                200.0,
            )?;
        }
        for (i, it) in self.order.items.iter().enumerate() {
            r(
                &format!("order.items[{i}].count"),
                it.count as f64,
                1.0,
                1000.0,
            )?;
            r(
                &format!("order.items[{i}].accuracy-mm"),
                it.accuracy_mm,
                0.01,
                100.0,
            )?;
            r(
                &format!("order.items[{i}].accuracy-deg"),
                it.accuracy_deg,
                0.01,
                180.0,
            )?;
        }
        let o = &self.order;
        r("order.max-attempts", o.max_attempts as f64, 1.0, 1000.0)?;
        r(
            "order.repile-before-asking",
            o.repile_before_asking as f64,
            0.0,
            100.0,
        )?;
        r(
            "order.retakes-before-repile",
            o.retakes_before_repile as f64,
            0.0,
            100.0,
        )?;
        r(
            "order.destination-yaw-deg",
            o.destination_yaw_deg,
            -360.0,
            360.0,
        )?;
        let ArmSection::Sim(arm) = &self.arm;
        for i in 0..3 {
            r(
                "order.destination-mm",
                o.destination_mm[i],
                arm.workspace_min_mm[i],
                arm.workspace_max_mm[i],
            )?;
            r(
                "order.destination-pitch-mm",
                o.destination_pitch_mm[i],
                -1000.0,
                1000.0,
            )?;
        }
        let m = &self.motion;
        r("motion.control-hz", m.control_hz, 1.0, 10_000.0)?;
        r("motion.status-hz", m.status_hz, 0.1, m.control_hz)?;
        r(
            "motion.coarse-speed-mm-s",
            m.coarse_speed_mm_s,
            1.0,
            arm.max_speed_mm_s,
        )?;
        r(
            "motion.fine-speed-mm-s",
            m.fine_speed_mm_s,
            0.1,
            m.coarse_speed_mm_s,
        )?;
        r("motion.fine-distance-mm", m.fine_distance_mm, 0.0, 500.0)?;
        r("motion.time-scale", m.time_scale, 0.1, 1000.0)?;
        r(
            "motion.gripper-speed-mm-s",
            m.gripper_speed_mm_s,
            1.0,
            10_000.0,
        )?;
        r(
            "motion.command-timeout-ms",
            m.command_timeout_ms,
            100.0,
            86_400_000.0,
        )?;
        r(
            "motion.realtime-priority",
            m.realtime_priority as f64,
            0.0,
            99.0,
        )?;
        let op = &self.operator;
        if op.kind != "sim" && op.kind != "none" {
            return Err(hw::ParamError {
                key: "operator.kind".into(),
                value: format!("{:?}", op.kind),
                allowed:
                    "\"sim\" (simulated operator) or \"none\" (an external operator client answers)"
                        .into(),
            });
        }
        r("operator.delay-ms", op.delay_ms, 0.0, 3_600_000.0)?;
        r("operator.noise-mm", op.noise_mm, 0.0, 100.0)?;
        r("operator.noise-deg", op.noise_deg, 0.0, 90.0)?;
        r("operator.timeout-ms", op.timeout_ms, 1.0, 86_400_000.0)?;
        // Stage budgets against the cycle: a stage allowed more than the whole cycle would only
        // ever answer late, and a matcher searching longer than the heartbeat timeout would be
        // killed as hung mid-search.
        let deadline = c.cycle_deadline_ms;
        for (key, v) in [
            ("matcher.budget-ms", self.matcher.budget_ms),
            ("gate.budget-ms", self.gate.budget_ms),
            ("planner.budget-ms", self.planner.budget_ms),
        ] {
            if v > deadline {
                return Err(hw::ParamError {
                    key: key.into(),
                    value: v.to_string(),
                    allowed: format!(
                        "at most cell.cycle-deadline-ms ({deadline}): lower it or raise the deadline"
                    ),
                });
            }
        }
        if self.matcher.budget_ms >= c.heartbeat_timeout_ms {
            return Err(hw::ParamError {
                key: "matcher.budget-ms".into(),
                value: self.matcher.budget_ms.to_string(),
                allowed: format!(
                    "below cell.heartbeat-timeout-ms ({}): a longer search would be taken for a hang",
                    c.heartbeat_timeout_ms
                ),
            });
        }
        Ok(())
    }

    /// The cell's durable-state folder (journal, simulated world).
    pub fn state_dir(&self) -> PathBuf {
        self.dir.join(&self.cell.state_dir)
    }

    /// The labelled frames cell `cell` kept for `pickcell calibrate --from-journal`.
    pub fn examples_dir(&self, cell: &str) -> PathBuf {
        self.state_dir().join(format!("{cell}-examples"))
    }

    /// The journal of cell `cell` (SQLite).
    pub fn journal_path(&self, cell: &str) -> PathBuf {
        self.state_dir().join(format!("{cell}-journal.sqlite"))
    }

    /// The simulated world file of cell `cell`.
    pub fn world_path(&self, cell: &str) -> PathBuf {
        self.state_dir().join(format!("{cell}-world.json"))
    }

    /// Folder of the per-part fine-positioning characterisations.
    pub fn fine_positioning_dir(&self) -> PathBuf {
        self.dir.join(&self.motion.fine_positioning_dir)
    }

    /// Destination of the `k`-th part delivered (0-based), base frame, metres, with the
    /// destination yaw.
    pub fn destination(&self, k: u32) -> ([f64; 3], f64) {
        let o = &self.order;
        let mut p = [0.0; 3];
        for (i, v) in p.iter_mut().enumerate() {
            *v = (o.destination_mm[i] + o.destination_pitch_mm[i] * k as f64) * 1e-3;
        }
        (p, o.destination_yaw_deg.to_radians())
    }

    /// The parts folder.
    pub fn parts_dir(&self) -> PathBuf {
        self.dir.join(&self.cell.parts_dir)
    }

    /// Folder of the planner's grasp cache.
    pub fn grasp_cache_dir(&self) -> PathBuf {
        if self.planner.grasp_cache_dir.is_empty() {
            std::env::temp_dir().join("pickcell-grasps")
        } else {
            self.dir.join(&self.planner.grasp_cache_dir)
        }
    }

    /// Folder of the per-part gate calibrations.
    pub fn calibration_dir(&self) -> PathBuf {
        self.dir.join(&self.gate.calibration_dir)
    }

    /// Resolves a path of the config against its folder.
    pub fn resolve(&self, p: &Path) -> PathBuf {
        self.dir.join(p)
    }

    /// Largest frame the camera may deliver, points (sizes the cloud service).
    pub fn max_frame_points(&self) -> usize {
        match &self.camera {
            CameraSection::Sim(s) => s.width as usize * s.height as usize,
            CameraSection::Replay(r) => r.max_points as usize,
        }
    }

    /// Loads the part types of the simulated bin, with their counts.
    pub fn scene_models(&self) -> Result<(Vec<Arc<PartModel>>, Vec<u32>), PartLoadError> {
        let mut models = Vec::new();
        let mut counts = Vec::new();
        for p in &self.scene.parts {
            models.push(Arc::new(PartModel::load(&self.parts_dir(), &p.name)?));
            counts.push(p.count);
        }
        Ok((models, counts))
    }

    /// Every part type in the parts folder.
    pub fn all_part_names(&self) -> Result<Vec<String>, PartLoadError> {
        list_parts(&self.parts_dir())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn load(text: &str) -> Result<CellConfig, ConfigLoadError> {
        CellConfig::from_str(text, Path::new("test.toml"), Path::new(EMBEDDED_CONFIG_DIR))
    }

    #[test]
    fn the_order_names_each_part_type_once_in_its_order() {
        let text = apply_settings(
            EMBEDDED_CELL_TOML,
            Path::new("cell.toml"),
            &[r#"order.items=[{ part = "l-bracket", count = 1 }, { part = "shaft", count = 2 }, { part = "l-bracket", count = 3 }]"#.to_string()],
        )
        .unwrap();
        let c = load(&text).unwrap();
        assert_eq!(c.order.part_types(), ["l-bracket", "shaft"]);
        assert_eq!(c.order.first_part(), "l-bracket");
    }

    #[test]
    fn settings_override_the_file_and_meet_its_checks() {
        let with = |settings: &[&str]| {
            let s: Vec<String> = settings.iter().map(|s| s.to_string()).collect();
            let text = apply_settings(EMBEDDED_CELL_TOML, Path::new("cell.toml"), &s)?;
            load(&text)
        };
        let c = with(&["planner.trials=37", "camera.noise-model=active-stereo"]).unwrap();
        assert_eq!(c.planner.trials, 37);
        let base = with(&[]).unwrap();
        assert_eq!(
            base.planner.trials,
            CellConfig::embedded().unwrap().planner.trials
        );
        // A key the section does not have, a value out of range, a value under a value.
        let e = with(&["planner.trialz=5"]).unwrap_err().to_string();
        assert!(e.contains("trialz"), "{e}");
        let e = with(&["planner.success-threshold=1.5"])
            .unwrap_err()
            .to_string();
        assert!(e.contains("success-threshold"), "{e}");
        let e = with(&["planner.max-seen-through=-0.1"])
            .unwrap_err()
            .to_string();
        assert!(e.contains("max-seen-through"), "{e}");
        let c = with(&["planner.max-seen-through=0.08"]).unwrap();
        assert_eq!(c.planner.max_seen_through, 0.08);
        let e = with(&["planner.trials.x=1"]).unwrap_err().to_string();
        assert!(e.contains("not a section"), "{e}");
        let e = with(&["planner.trials"]).unwrap_err().to_string();
        assert!(e.contains("KEY=VALUE"), "{e}");
    }

    #[test]
    fn embedded_default_is_valid() {
        let c = CellConfig::embedded().unwrap();
        assert!(matches!(c.camera, CameraSection::Sim(_)));
        assert!(c.scene.parts.len() >= 3);
        assert_eq!(c.max_frame_points(), 1280 * 1024);
    }

    #[test]
    fn unknown_keys_are_named() {
        let text = EMBEDDED_CELL_TOML.replace("[bin]", "[bin]\ncolour = \"red\"");
        let e = load(&text).unwrap_err().to_string();
        assert!(e.contains("test.toml") && e.contains("colour"), "{e}");
        let text = EMBEDDED_CELL_TOML.replace("[camera]", "[camera]\nexposure-ms = 3");
        let e = load(&text).unwrap_err().to_string();
        assert!(e.contains("exposure-ms"), "{e}");
    }

    #[test]
    fn out_of_range_values_name_key_and_range() {
        let text = EMBEDDED_CELL_TOML.replace("width = 1280", "width = 3");
        let e = load(&text).unwrap_err().to_string();
        assert!(
            e.contains("camera.width = 3") && e.contains("8 to 8192") && e.contains("test.toml"),
            "{e}"
        );
        let text = EMBEDDED_CELL_TOML.replace("cycle-deadline-ms = 2000", "cycle-deadline-ms = -1");
        assert!(
            load(&text)
                .unwrap_err()
                .to_string()
                .contains("cell.cycle-deadline-ms")
        );
        let text = EMBEDDED_CELL_TOML.replace("name = \"default\"", "name = \"bad name!\"");
        assert!(load(&text).unwrap_err().to_string().contains("cell.name"));
    }

    #[test]
    fn stage_budgets_are_checked_against_the_cycle() {
        let text =
            EMBEDDED_CELL_TOML.replace("cycle-deadline-ms = 2000", "cycle-deadline-ms = 500");
        let e = load(&text).unwrap_err().to_string();
        assert!(
            e.contains("matcher.budget-ms = 1000")
                && e.contains("at most cell.cycle-deadline-ms (500)"),
            "{e}"
        );
        let text =
            EMBEDDED_CELL_TOML.replace("heartbeat-timeout-ms = 3000", "heartbeat-timeout-ms = 900");
        let e = load(&text).unwrap_err().to_string();
        assert!(
            e.contains("matcher.budget-ms") && e.contains("below cell.heartbeat-timeout-ms (900)"),
            "{e}"
        );
    }

    #[test]
    fn order_mode_settings_are_range_checked() {
        let text =
            EMBEDDED_CELL_TOML.replace("kind = \"sim\"\ndelay-ms", "kind = \"human\"\ndelay-ms");
        let e = load(&text).unwrap_err().to_string();
        assert!(e.contains("operator.kind") && e.contains("\"none\""), "{e}");
        let text =
            EMBEDDED_CELL_TOML.replace("coarse-speed-mm-s = 800", "coarse-speed-mm-s = 5000");
        let e = load(&text).unwrap_err().to_string();
        assert!(
            e.contains("motion.coarse-speed-mm-s") && e.contains("1 to 1000"),
            "{e}"
        );
        let text = EMBEDDED_CELL_TOML.replace(
            "destination-mm = [450, -300, 0]",
            "destination-mm = [2000, 0, 0]",
        );
        let e = load(&text).unwrap_err().to_string();
        assert!(e.contains("order.destination-mm"), "{e}");
        let text = EMBEDDED_CELL_TOML.replace("max-attempts = 16", "max-attempts = 0");
        assert!(
            load(&text)
                .unwrap_err()
                .to_string()
                .contains("order.max-attempts")
        );
    }

    #[test]
    fn the_stereo_sensor_model_is_chosen_and_checked() {
        let text = EMBEDDED_CELL_TOML
            .replace(
                "noise-model = \"structured-light\"",
                "noise-model = \"active-stereo\"",
            )
            .replace(
                "\n\n[bin]",
                "\n[camera.stereo]\ndepth-noise-mm-at-1m = 0.5\n\n[bin]",
            );
        let c = load(&text).unwrap();
        let CameraSection::Sim(s) = &c.camera else {
            panic!("not sim")
        };
        assert_eq!(s.noise_model, hw::sim_camera::NoiseModel::ActiveStereo);
        assert_eq!(s.stereo.depth_noise_mm_at_1m, 0.5);
        assert_eq!(s.stereo.window_half_px, 1);
        let bad = text.replace("depth-noise-mm-at-1m = 0.5", "depth-noise-mm-at-1m = -1");
        let e = load(&bad).unwrap_err().to_string();
        assert!(e.contains("camera.stereo.depth-noise-mm-at-1m"), "{e}");
        let bad = text.replace("depth-noise-mm-at-1m = 0.5", "glare = 1");
        let e = load(&bad).unwrap_err().to_string();
        assert!(e.contains("glare"), "{e}");
        let bad = text.replace("mixed-pixel-filter-deg = 0", "mixed-pixel-filter-deg = 45");
        let e = load(&bad).unwrap_err().to_string();
        assert!(e.contains("camera.mixed-pixel-filter-deg"), "{e}");
        let bad = text.replace("# mixed-pixel-deg = 10", "mixed-pixel-deg = -1");
        let e = load(&bad).unwrap_err().to_string();
        assert!(e.contains("planner.mixed-pixel-deg"), "{e}");
        // Unset, the planner's mixed-pixel filter follows the sensor; set, it is as set.
        assert_eq!(c.planner_mixed_pixel_deg(), 10.0);
        let sl = load(&text.replace("\"active-stereo\"", "\"structured-light\"")).unwrap();
        assert_eq!(sl.planner_mixed_pixel_deg(), 0.0);
        let set = load(&text.replace("# mixed-pixel-deg = 10", "mixed-pixel-deg = 4")).unwrap();
        assert_eq!(set.planner_mixed_pixel_deg(), 4.0);
        let bad = text.replace("\"active-stereo\"", "\"lidar\"");
        let e = load(&bad).unwrap_err().to_string();
        assert!(e.contains("lidar") && e.contains("active-stereo"), "{e}");
    }

    #[test]
    fn unknown_part_fails_at_load() {
        let text = EMBEDDED_CELL_TOML.replacen("name = \"shaft\"", "name = \"sprocket\"", 1);
        let e = load(&text).unwrap_err().to_string();
        assert!(e.contains("unknown part 'sprocket'"), "{e}");
    }

    #[test]
    fn wrong_types_are_named() {
        let text = EMBEDDED_CELL_TOML.replace("seed = 7", "seed = \"seven\"");
        let e = load(&text).unwrap_err().to_string();
        assert!(e.contains("seed"), "{e}");
    }
}
