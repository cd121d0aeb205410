//! A part's fine-positioning characterisation (§6.2, Figs. 26–27) as data: per strategy and grasp
//! uncertainty, the placement errors and time measured by `pickcell characterize
//! fine-positioning`, and the choice of the cheapest strategy that meets an order's accuracy. The
//! simulated arm makes the table; the supervisor chooses from it.

use serde::{Deserialize, Serialize};
use std::path::{Path as FsPath, PathBuf};

/// The five strategies of §6.2, numbered as in the paper (index 0 unused).
pub const STRATEGY_NAMES: [&str; 6] = [
    "",
    "drop-off, coarse motion",
    "drop-off, coarse + fine motion",
    "coarse + fine, rotational correction",
    "coarse + fine, translational correction",
    "coarse + fine, rotational + translational",
];

/// One row of a characterisation: a strategy at one grasp uncertainty.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct StrategyRow {
    /// Strategy 1–5.
    pub strategy: u32,
    /// Grasp uncertainty of this row: σ along the approach axis, mm, and about the pinch axis,
    /// degrees (the same number; the paper's Figs. 26–27 vary both).
    pub sigma: f64,
    /// Mean translation error, mm.
    pub mean_mm: f64,
    /// 95th-percentile translation error, mm.
    pub p95_mm: f64,
    /// Mean orientation error, degrees.
    pub mean_deg: f64,
    /// 95th-percentile orientation error, degrees.
    pub p95_deg: f64,
    /// Mean execution time (transport from the lift to the retreat), s.
    pub time_s: f64,
}

/// A part's fine-positioning characterisation (`<fine-positioning-dir>/<part>.toml`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct FinePositioningTable {
    /// Part type.
    pub part: String,
    /// Trials per row.
    pub trials: u32,
    /// Seed of the trials.
    pub seed: u64,
    /// Rows, by σ then strategy.
    pub rows: Vec<StrategyRow>,
}

/// Errors reading a characterisation.
#[derive(Debug, thiserror::Error)]
pub enum FinePositioningLoadError {
    /// No file for the part.
    #[error(
        "no fine-positioning characterisation for '{part}' ({path}); make one with `pickcell characterize fine-positioning --part {part}`"
    )]
    Missing {
        /// Part.
        part: String,
        /// Expected file.
        path: PathBuf,
    },
    /// Unreadable or malformed.
    #[error("fine-positioning characterisation {path}: {message}")]
    Bad {
        /// File.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
}

impl FinePositioningTable {
    /// File of `part` in `dir`.
    pub fn path(dir: &FsPath, part: &str) -> PathBuf {
        dir.join(format!("{part}.toml"))
    }

    /// Loads the table of `part` from `dir`.
    pub fn load(
        dir: &FsPath,
        part: &str,
    ) -> Result<FinePositioningTable, FinePositioningLoadError> {
        let path = Self::path(dir, part);
        let text =
            std::fs::read_to_string(&path).map_err(|_| FinePositioningLoadError::Missing {
                part: part.into(),
                path: path.clone(),
            })?;
        let t: FinePositioningTable =
            toml::from_str(&text).map_err(|e| FinePositioningLoadError::Bad {
                path: path.clone(),
                message: e.to_string(),
            })?;
        if t.rows.is_empty() || t.rows.iter().any(|r| !(1..=5).contains(&r.strategy)) {
            return Err(FinePositioningLoadError::Bad {
                path,
                message: "no rows, or a strategy outside 1–5".into(),
            });
        }
        Ok(t)
    }

    /// The strategy for a grasp uncertainty `sigma` (mm and degrees, the larger of the two) and
    /// a required accuracy: the cheapest (shortest time) whose 95th percentiles meet both limits
    /// at the first characterised σ at or above `sigma`. `None` when no strategy meets them (or
    /// σ is beyond the table); the caller then uses the most accurate one and says so.
    pub fn select(&self, sigma: f64, accuracy_mm: f64, accuracy_deg: f64) -> Option<StrategyRow> {
        let level = self
            .rows
            .iter()
            .map(|r| r.sigma)
            .filter(|s| *s >= sigma - 1e-9)
            .fold(f64::INFINITY, f64::min);
        self.rows
            .iter()
            .filter(|r| r.sigma == level && r.p95_mm <= accuracy_mm && r.p95_deg <= accuracy_deg)
            .min_by(|a, b| a.time_s.total_cmp(&b.time_s))
            .copied()
    }
}
