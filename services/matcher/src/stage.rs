//! The matcher stage process: reads the newest cloud in place (zero copy), finds the part the
//! cycle asks for, publishes a `DetectionSet`; on the cycle-stage skeleton of `runtime::stage`
//! with the frame as its input.
//!
//! It never holds up ingest: the cloud subscription keeps one queued frame with safe overflow, so
//! a slow match makes the matcher skip to the newest frame instead of back-pressuring the camera;
//! a frame already older than the budget when the matcher gets to it is shed with a reason.

use crate::{Found, MatchOutput, Matcher, MatcherParams};
use core::time::Duration;
use domain::cloud::CloudView;
use hw::geom::{iso_from_row_major, row_major_from_iso};
use hw::part::PartModel;
use runtime::config::CellConfig;
use runtime::{Cell, CellOpenError, monotonic_ns};
use shared_types::{
    CloudHeader, Detection, DetectionSet, MAX_DETECTIONS, PointXyz, PoseHint, StageStamp,
    catalogue, reason, stage,
};

/// Matcher settings for a cell: its bin bounds the postures, its config the threads.
pub fn params_for(cfg: &CellConfig) -> MatcherParams {
    MatcherParams {
        threads: cfg.matcher.threads as usize,
        floor_z_m: Some(0.0),
        bin_half_extent_m: Some([
            cfg.bin.inner_length_mm * 0.5e-3,
            cfg.bin.inner_width_mm * 0.5e-3,
        ]),
        ..Default::default()
    }
}

/// An empty `DetectionSet` for the cycle of `h`, explained by `reason`.
pub fn no_detection(h: &CloudHeader, start_ns: u64, end_ns: u64, reason: u32) -> DetectionSet {
    DetectionSet {
        stamp: StageStamp {
            cycle_id: h.cycle_id,
            capture_ns: h.capture_ns,
            start_ns,
            end_ns,
        },
        part: h.part,
        reason,
        ..Default::default()
    }
}

/// Builds the `DetectionSet` message for one cycle; `hint`: the person's pose it was refined
/// from (detections that stayed within [`CONFIRMED_M`] / [`CONFIRMED_RAD`] of it are flagged
/// `OPERATOR_CONFIRMED`).
pub fn detection_set(
    h: &CloudHeader,
    start_ns: u64,
    out: &MatchOutput,
    hint: Option<&nalgebra::Isometry3<f64>>,
) -> DetectionSet {
    let mut set = DetectionSet {
        count: out.found.len().min(MAX_DETECTIONS) as u32,
        ..no_detection(h, start_ns, monotonic_ns(), out.reason)
    };
    for (d, f) in set.detections.iter_mut().zip(&out.found) {
        *d = detection(f, out.candidates);
        if let Some(p) = hint
            && (f.base_from_part.translation.vector - p.translation.vector).norm() <= CONFIRMED_M
            && f.base_from_part.rotation.angle_to(&p.rotation) <= CONFIRMED_RAD
        {
            d.flags |= shared_types::detection_flags::OPERATOR_CONFIRMED;
        }
    }
    set
}

/// A refinement that stayed this close to a person's pose is the part the person pointed at
/// (the same radius the journal refit labels such frames by), metres.
pub const CONFIRMED_M: f64 = 0.010;
/// ... and this close in orientation, radians (10°).
pub const CONFIRMED_RAD: f64 = 0.174_532_925_199_432_95;

/// One `Detection` message.
pub fn detection(f: &Found, candidates: u32) -> Detection {
    Detection {
        base_from_part: row_major_from_iso(&f.base_from_part),
        rho_m: f.rho_m,
        filtered_fraction: f.filtered_fraction,
        sigma_position_m: f.sigma_position_m,
        sigma_rotation_rad: f.sigma_rotation_rad,
        candidates_tried: candidates,
        flags: 0,
    }
}

/// Runs [`Matcher::find`] on a cloud sample's contents, or [`Matcher::refine_from`] when a
/// hint (an operator's pose) came for this cycle.
pub fn match_frame(
    m: &Matcher,
    h: &CloudHeader,
    points: &[PointXyz],
    deadline: Option<std::time::Instant>,
    hint: Option<&nalgebra::Isometry3<f64>>,
) -> MatchOutput {
    let pose = iso_from_row_major(&h.base_from_camera, 1e-4)
        .unwrap_or_else(|_| nalgebra::Isometry3::identity());
    let view = CloudView::of_frame(h, points, &pose);
    match hint {
        Some(p) => m.refine_from(view, &pose, h.intrinsics, p, deadline),
        None => m.find_within(view, &pose, h.intrinsics, deadline),
    }
}

/// Errors starting the matcher stage.
#[derive(Debug, thiserror::Error)]
pub enum MatcherStartError {
    /// Shared memory could not be set up.
    #[error(transparent)]
    Cell(#[from] CellOpenError),
}

/// The matcher as a cycle stage: the frame in (zero copy), a `DetectionSet` out, one
/// [`Matcher`] per part type; an operator's pose for the cycle (a `PoseHint`, sent before the
/// capture it is for) comes as the side input and is refined instead of a search.
pub struct MatcherStage<'a> {
    cfg: &'a CellConfig,
    params: MatcherParams,
}

impl<'a> MatcherStage<'a> {
    /// The stage for cell `cfg`.
    pub fn new(cfg: &'a CellConfig) -> Self {
        MatcherStage {
            cfg,
            params: params_for(cfg),
        }
    }
}

impl runtime::stage::CycleStage for MatcherStage<'_> {
    type In = CloudHeader;
    type Out = DetectionSet;
    type Part = Matcher;
    type Side = PoseHint;
    type Kept = ();
    const KIND: u32 = stage::MATCHER;
    const NAME: &'static str = "matcher";
    const FRAME_INPUT: bool = true;

    fn input(&self) -> &'static catalogue::ServiceSpec {
        &catalogue::CLOUD
    }

    fn output(&self) -> &'static catalogue::ServiceSpec {
        &catalogue::DETECTIONS
    }

    fn side(&self) -> Option<&'static catalogue::ServiceSpec> {
        Some(&catalogue::POSE_HINTS)
    }

    fn of_frame(&self, header: &CloudHeader) -> Option<CloudHeader> {
        Some(*header)
    }

    fn budget_ns(&self) -> u64 {
        (self.cfg.matcher.budget_ms * 1e6) as u64
    }

    fn prepare(&mut self, part: &str) -> Result<Matcher, String> {
        PartModel::load(&self.cfg.parts_dir(), part)
            .map_err(|e| e.to_string())
            .and_then(|p| Matcher::new(&p, self.params.clone()).map_err(|e| e.to_string()))
    }

    fn answer(
        &mut self,
        h: &CloudHeader,
        hint: Option<&PoseHint>,
        frame: Option<runtime::stage::Frame<'_, ()>>,
        m: &mut Matcher,
        start_ns: u64,
    ) -> DetectionSet {
        let hint = hint.and_then(|hs| match iso_from_row_major(&hs.base_from_part, 1e-3) {
            Ok(p) => Some(p),
            Err(e) => {
                tracing::warn!(error = %e, "pose hint is not a pose; ignored");
                None
            }
        });
        if !self.cfg.matcher.automatic && hint.is_none() {
            tracing::info!(
                "automatic search off ([matcher] automatic = false): waiting for an operator's pose"
            );
            return no_detection(h, start_ns, monotonic_ns(), reason::NO_MATCH);
        }
        let Some(runtime::stage::Frame::Live(sample)) = frame else {
            // A frame input always comes with its frame; nothing to match otherwise.
            return no_detection(h, start_ns, monotonic_ns(), reason::NO_MATCH);
        };
        // The budget counts from capture: what is left of it bounds the search.
        let left = self
            .budget_ns()
            .saturating_sub(monotonic_ns().saturating_sub(h.capture_ns));
        let deadline = std::time::Instant::now() + Duration::from_nanos(left);
        let out = match_frame(m, h, sample.payload(), Some(deadline), hint.as_ref());
        let t = &out.timings;
        tracing::info!(
            hinted = hint.is_some(),
            found = out.found.len(),
            best_rho_mm = out.found.first().map(|f| f.rho_m * 1e3),
            why = %out.explanation,
            total_ms = t.total_s * 1e3,
            truncated = out.truncated,
            "match"
        );
        detection_set(h, start_ns, &out, hint.as_ref())
    }

    fn refuse(&mut self, h: &CloudHeader, why: Option<&str>, start_ns: u64) -> DetectionSet {
        match why {
            None => no_detection(h, start_ns, start_ns, reason::SHED_STALE),
            Some(_) => no_detection(h, start_ns, monotonic_ns(), reason::UNKNOWN_PART),
        }
    }
}

/// The stage loop (the cycle-stage skeleton of `runtime::stage`, frame input); runs until
/// SIGTERM/SIGINT.
pub fn run(cfg: &CellConfig, cell: &Cell) -> Result<u64, MatcherStartError> {
    let mut st = MatcherStage::new(cfg);
    Ok(runtime::stage::run(
        &mut st,
        cell,
        Duration::from_secs_f64(cfg.cell.heartbeat_ms * 1e-3),
    )?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

    fn found(pose: Isometry3<f64>) -> Found {
        Found {
            base_from_part: pose,
            rho_m: 0.0005,
            filtered_fraction: 0.5,
            sigma_position_m: 0.0005,
            sigma_rotation_rad: 0.01,
            census: Default::default(),
            overhang: 0.0,
            inside: 0.0,
            continuation: Default::default(),
            float_m: 0.0,
        }
    }

    /// Only a refinement that stayed near the person's pose carries their answer to the gate:
    /// 9 mm or 9° away it does, 11 mm or 11° it does not, and without a hint nothing does.
    #[test]
    fn detections_near_the_persons_pose_are_flagged_confirmed() {
        let hint = Isometry3::from_parts(
            Translation3::new(0.05, -0.02, 0.03),
            UnitQuaternion::from_euler_angles(0.1, 0.0, 0.7),
        );
        let turned = |deg: f64| {
            Isometry3::from_parts(
                hint.translation,
                UnitQuaternion::from_axis_angle(&Vector3::z_axis(), deg.to_radians())
                    * hint.rotation,
            )
        };
        let moved = |mm: f64| Isometry3::translation(mm * 1e-3, 0.0, 0.0) * hint;
        let out = MatchOutput {
            found: vec![
                found(moved(9.0)),
                found(moved(11.0)),
                found(turned(9.0)),
                found(turned(11.0)),
            ],
            ..Default::default()
        };
        let h = CloudHeader::default();
        let flags = |hint: Option<&Isometry3<f64>>| -> Vec<bool> {
            let set = detection_set(&h, 0, &out, hint);
            set.detections[..set.count as usize]
                .iter()
                .map(|d| d.flags & shared_types::detection_flags::OPERATOR_CONFIRMED != 0)
                .collect()
        };
        assert_eq!(flags(Some(&hint)), [true, false, true, false]);
        assert_eq!(flags(None), [false; 4]);
    }
}
