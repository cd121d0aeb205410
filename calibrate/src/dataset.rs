//! How the gate does on any labelled frames (`pickcell evaluate gate --dataset DIR…`): every
//! detection the matcher returns in each recording is judged with the cell's calibrations and
//! labelled by the recording's truth, so a user sees the confusion table and the accept-level
//! sweep (false accepts against false rejects) on their own camera's frames, not only on the
//! simulator's.

use crate::recording_frame;
use gate::Gate;
use hw::recording::Recording;
use matcher::Matcher;
use nalgebra::Isometry3;
use std::path::{Path, PathBuf};

/// Why a dataset could not be evaluated.
#[derive(Debug, thiserror::Error)]
pub enum DatasetEvaluateError {
    /// No folder given, or none holds a recording.
    #[error(
        "no recordings found in {0}: pass scene-export folders (cloud.ply + truth.toml) or folders of them"
    )]
    NoRecordings(String),
    /// A folder could not be listed.
    #[error("cannot list {dir}")]
    List {
        /// The folder.
        dir: String,
        /// What the system said.
        source: std::io::Error,
    },
    /// A recording is malformed.
    #[error(transparent)]
    Recording(#[from] hw::recording::RecordingReadError),
    /// A recording's camera is unusable.
    #[error(transparent)]
    Frame(#[from] crate::CalibrateError),
    /// A part type's gate cannot be prepared (no calibration, unknown part).
    #[error(transparent)]
    Gate(#[from] gate::GatePrepareError),
    /// A part type's model cannot be prepared for matching.
    #[error(transparent)]
    Model(#[from] domain::model::ModelPrepareError),
    /// A part type could not be loaded.
    #[error(transparent)]
    Part(#[from] hw::part::PartLoadError),
}

/// One judged detection.
#[derive(Debug, Clone)]
pub struct Judged {
    /// The recording it came from.
    pub recording: PathBuf,
    /// Part type searched for.
    pub part: String,
    /// The gate's probability that it is right.
    pub probability: f64,
    /// The gate accepted it at the configured level (and the filtered limit).
    pub accepted: bool,
    /// Refused for occlusion whatever the probability.
    pub occluded: bool,
    /// The truth: the right part within 2 mm and 2° of a true instance.
    pub right: bool,
    /// Position (m) and rotation (rad) error to the nearest true instance of the part (up to
    /// its symmetry), if the frame holds one.
    pub error: Option<(f64, f64)>,
    /// The gate's features ([`gate::FEATURES`]) for the detection.
    pub features: Vec<f64>,
    /// The detection's pose.
    pub base_from_part: Isometry3<f64>,
}

/// The folders holding a recording: each argument itself if it has `cloud.ply`, else its
/// subfolders that do (sorted).
pub fn recording_dirs(args: &[PathBuf]) -> Result<Vec<PathBuf>, DatasetEvaluateError> {
    let mut out = Vec::new();
    for a in args {
        if a.join("cloud.ply").is_file() {
            out.push(a.clone());
            continue;
        }
        let rd = std::fs::read_dir(a).map_err(|source| DatasetEvaluateError::List {
            dir: a.display().to_string(),
            source,
        })?;
        let mut subs: Vec<PathBuf> = rd
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.join("cloud.ply").is_file())
            .collect();
        subs.sort();
        out.extend(subs);
    }
    if out.is_empty() {
        return Err(DatasetEvaluateError::NoRecordings(
            args.iter()
                .map(|a| a.display().to_string())
                .collect::<Vec<_>>()
                .join(", "),
        ));
    }
    Ok(out)
}

/// Judges every detection of every part in `parts` in every recording of `dirs`. A part absent
/// from a recording makes every detection of it wrong (the absent-part case); in a recording with
/// partial labels (a frame the cell kept) only detections at a listed instance are judged.
pub fn evaluate(
    cfg: &runtime::config::CellConfig,
    dirs: &[PathBuf],
    parts: &[String],
    progress: &mut dyn FnMut(usize, usize),
) -> Result<Vec<Judged>, DatasetEvaluateError> {
    let mut tools = Vec::new();
    for p in parts {
        let model = hw::part::PartModel::load(&cfg.parts_dir(), p)?;
        let gate = Gate::for_part(cfg, p)?;
        let m = Matcher::new(&model, matcher::stage::params_for(cfg))?;
        tools.push((p.clone(), m, gate));
    }
    let max_points = cfg.max_frame_points().max(1 << 22);
    let mut out = Vec::new();
    for (k, d) in dirs.iter().enumerate() {
        let r = Recording::read(d, max_points)?;
        out.extend(judge_recording(&r, &tools, d)?);
        progress(k + 1, dirs.len());
    }
    Ok(out)
}

fn judge_recording(
    r: &Recording,
    tools: &[(String, Matcher, Gate)],
    dir: &Path,
) -> Result<Vec<Judged>, DatasetEvaluateError> {
    let frame = recording_frame(r)?;
    let mut out = Vec::new();
    for (part, m, gate) in tools {
        let truths = r.truths(part);
        let found = crate::detections_of(m, &frame, &truths, r.partial);
        for f in &found {
            let error = matcher::nearest_pose_error(&f.base_from_part, &truths, &m.model.symmetry);
            let right = error.is_some_and(crate::right_error);
            // A partial label says nothing about the rest of the frame.
            if !right
                && r.partial
                && !crate::near_a_label(&f.base_from_part, &truths, m.model.radius)
            {
                continue;
            }
            let j = gate.judge(
                frame.view,
                &frame.base_from_camera,
                frame.intrinsics,
                &f.base_from_part,
                f.sigma_position_m,
                f.sigma_rotation_rad,
            );
            out.push(Judged {
                recording: dir.to_path_buf(),
                part: part.clone(),
                probability: j.probability,
                accepted: j.accept,
                occluded: j.reason == shared_types::reason::OCCLUDED,
                right,
                error,
                features: j.evidence.features(),
                base_from_part: f.base_from_part,
            });
        }
    }
    Ok(out)
}

/// The confusion table of judged detections.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Confusion {
    /// Right and accepted.
    pub right_accepted: usize,
    /// Right and refused.
    pub right_refused: usize,
    /// Wrong and accepted (false accepts).
    pub wrong_accepted: usize,
    /// Wrong and refused.
    pub wrong_refused: usize,
}

impl Confusion {
    /// Counts `judged` with `accept` deciding each.
    pub fn of(judged: &[Judged], accept: impl Fn(&Judged) -> bool) -> Confusion {
        let mut c = Confusion::default();
        for j in judged {
            match (j.right, accept(j)) {
                (true, true) => c.right_accepted += 1,
                (true, false) => c.right_refused += 1,
                (false, true) => c.wrong_accepted += 1,
                (false, false) => c.wrong_refused += 1,
            }
        }
        c
    }

    /// False accepts per detection judged (the share of all detections that were wrong and
    /// let through), as in `cellbench gate`.
    pub fn false_accept_rate(&self) -> f64 {
        let n = self.right_accepted + self.right_refused + self.wrong_accepted + self.wrong_refused;
        self.wrong_accepted as f64 / n.max(1) as f64
    }

    /// Right detections refused, per right detection.
    pub fn false_reject_rate(&self) -> f64 {
        self.right_refused as f64 / (self.right_accepted + self.right_refused).max(1) as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn j(p: f64, right: bool) -> Judged {
        Judged {
            recording: PathBuf::new(),
            part: "x".into(),
            probability: p,
            accepted: p >= 0.7,
            occluded: false,
            right,
            error: None,
            features: Vec::new(),
            base_from_part: Isometry3::identity(),
        }
    }

    #[test]
    fn confusion_counts_and_rates() {
        let v = vec![j(0.9, true), j(0.2, true), j(0.8, false), j(0.1, false)];
        let c = Confusion::of(&v, |x| x.accepted);
        assert_eq!(
            c,
            Confusion {
                right_accepted: 1,
                right_refused: 1,
                wrong_accepted: 1,
                wrong_refused: 1
            }
        );
        assert!((c.false_accept_rate() - 0.25).abs() < 1e-12);
        assert!((c.false_reject_rate() - 0.5).abs() < 1e-12);
        let strict = Confusion::of(&v, |x| x.probability >= 0.85);
        assert_eq!(strict.wrong_accepted, 0);
        assert_eq!(strict.right_accepted, 1);
    }

    #[test]
    fn no_recordings_is_a_clear_error() {
        let d = std::env::temp_dir().join(format!("pickcell-empty-dataset-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        let e = recording_dirs(std::slice::from_ref(&d)).unwrap_err();
        assert!(e.to_string().contains("no recordings found"), "{e}");
        let missing = d.join("nope");
        let e = recording_dirs(&[missing]).unwrap_err();
        assert!(e.to_string().contains("cannot list"), "{e}");
        std::fs::remove_dir_all(&d).unwrap();
    }
}
