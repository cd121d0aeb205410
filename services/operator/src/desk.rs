//! The operator station's desk (§7, a person serving several cells): the open intervention
//! requests of every cell on the host, and the check of a person's answer before it goes to the
//! cell. Pure (no I/O, times passed in), so every refusal is unit-tested; the web server around
//! it is `pickcell operator-station`.

use hw::geom::{iso_from_row_major, row_major_from_iso};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use shared_types::{InterventionAnswer, InterventionRequest, Name32};
use std::collections::BTreeMap;

/// Why an answer is refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DeskAnswerError {
    /// No such request was seen.
    #[error("no request of cell '{cell}' for cycle {cycle}: reload the queue")]
    Unknown {
        /// Cell.
        cell: String,
        /// Cycle.
        cycle: u64,
    },
    /// The request is closed (answered already, or the cell moved on).
    #[error("the request of cell '{cell}' for cycle {cycle} is closed ({why}); nothing was sent")]
    Closed {
        /// Cell.
        cell: String,
        /// Cycle.
        cycle: u64,
        /// Why.
        why: String,
    },
    /// A number is NaN or infinite.
    #[error(
        "{field} is not a finite number; give the part's position in mm and its yaw in degrees"
    )]
    NotFinite {
        /// The field.
        field: &'static str,
    },
    /// The resting face chosen does not exist.
    #[error("resting face {face} does not exist: the part has {faces} (0 to {})", faces.saturating_sub(1))]
    NoFace {
        /// Chosen.
        face: usize,
        /// How many there are.
        faces: usize,
    },
    /// The position is outside the arm's workspace.
    #[error(
        "({x:.0}, {y:.0}, {z:.0}) mm is outside the arm's workspace ({min:?} to {max:?} mm): place the part inside the bin"
    )]
    Outside {
        /// Position, mm.
        x: f64,
        /// mm.
        y: f64,
        /// mm.
        z: f64,
        /// Workspace corner, mm.
        min: [f64; 3],
        /// Workspace corner, mm.
        max: [f64; 3],
    },
}

/// A person's answer as the page sends it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Answer {
    /// The part is in the bin (else: not there, re-pile).
    pub found: bool,
    /// Position of the part's origin, base frame, mm.
    pub position_mm: [f64; 3],
    /// Turn about the vertical, degrees: from the resting face's orientation when `face` is
    /// given, else from the cell's guess.
    pub yaw_deg: f64,
    /// The resting face the part lies on (an index into the part's stable orientations, most
    /// likely first), when the person chose one.
    pub face: Option<usize>,
}

/// What the desk knows of one request.
#[derive(Debug, Clone)]
pub struct Open {
    /// The cell that asked.
    pub cell: String,
    /// The request as sent.
    pub request: InterventionRequest,
    /// When it reached the desk, ns.
    pub seen_ns: u64,
    /// Closed, and why (answered by whom, or the cell moved on).
    pub closed: Option<String>,
    /// The answer sent, if one was.
    pub answer: Option<InterventionAnswer>,
}

/// The requests of every cell, by (cell, cycle).
#[derive(Debug, Default)]
pub struct Desk {
    requests: BTreeMap<(String, u64), Open>,
    /// Workspace corners, mm.
    min_mm: [f64; 3],
    max_mm: [f64; 3],
}

impl Desk {
    /// A desk that accepts positions inside the workspace `min_mm`..`max_mm`.
    pub fn new(min_mm: [f64; 3], max_mm: [f64; 3]) -> Desk {
        Desk {
            requests: BTreeMap::new(),
            min_mm,
            max_mm,
        }
    }

    /// A request arrived (again: ignored).
    pub fn on_request(&mut self, cell: &str, r: InterventionRequest, now_ns: u64) {
        self.requests
            .entry((cell.to_string(), r.cycle_id))
            .or_insert(Open {
                cell: cell.to_string(),
                request: r,
                seen_ns: now_ns,
                closed: None,
                answer: None,
            });
    }

    /// A cycle of `cell` ended: an open request of an earlier cycle was given up by the cell
    /// (it waited long enough and moved on).
    pub fn on_cycle(&mut self, cell: &str, cycle_id: u64) {
        for ((c, id), o) in self.requests.iter_mut() {
            if c == cell && *id < cycle_id && o.closed.is_none() {
                o.closed = Some("the cell moved on without an answer".into());
            }
        }
    }

    /// Every request, oldest first.
    pub fn all(&self) -> impl Iterator<Item = &Open> {
        let mut v: Vec<&Open> = self.requests.values().collect();
        v.sort_by_key(|o| o.seen_ns);
        v.into_iter()
    }

    /// One request.
    pub fn get(&self, cell: &str, cycle: u64) -> Option<&Open> {
        self.requests.get(&(cell.to_string(), cycle))
    }

    /// Checks `a` for the open request (`cell`, `cycle`) without closing it: the pose it
    /// would send (`None` for "not in the bin"). The page's preview and [`Desk::answer`] both
    /// go through here, so what is shown is what is sent and refused alike.
    pub fn check(
        &self,
        cell: &str,
        cycle: u64,
        a: &Answer,
        faces: &[UnitQuaternion<f64>],
    ) -> Result<Option<[f64; 16]>, DeskAnswerError> {
        let (min, max) = (self.min_mm, self.max_mm);
        let Some(o) = self.requests.get(&(cell.to_string(), cycle)) else {
            return Err(DeskAnswerError::Unknown {
                cell: cell.into(),
                cycle,
            });
        };
        if let Some(why) = &o.closed {
            return Err(DeskAnswerError::Closed {
                cell: cell.into(),
                cycle,
                why: why.clone(),
            });
        }
        if !a.found {
            return Ok(None);
        }
        for (field, v) in [
            ("x", a.position_mm[0]),
            ("y", a.position_mm[1]),
            ("z", a.position_mm[2]),
            ("yaw", a.yaw_deg),
        ] {
            if !v.is_finite() {
                return Err(DeskAnswerError::NotFinite { field });
            }
        }
        let p = a.position_mm;
        if (0..3).any(|k| p[k] < min[k] || p[k] > max[k]) {
            return Err(DeskAnswerError::Outside {
                x: p[0],
                y: p[1],
                z: p[2],
                min,
                max,
            });
        }
        if let Some(k) = a.face
            && k >= faces.len()
        {
            return Err(DeskAnswerError::NoFace {
                face: k,
                faces: faces.len(),
            });
        }
        Ok(Some(pose(&o.request.base_from_part_guess, a, faces)))
    }

    /// Checks `a` for the request (`cell`, `cycle`) ([`Desk::check`]) and closes it: the
    /// message to send. `who` goes into the answer (and the journal).
    pub fn answer(
        &mut self,
        cell: &str,
        cycle: u64,
        a: &Answer,
        faces: &[UnitQuaternion<f64>],
        who: &str,
    ) -> Result<InterventionAnswer, DeskAnswerError> {
        let pose = self.check(cell, cycle, a, faces)?;
        let mut msg = InterventionAnswer {
            cycle_id: cycle,
            found: a.found as u32,
            operator: Name32::new(who),
            ..Default::default()
        };
        if let Some(p) = pose {
            msg.base_from_part = p;
        }
        if let Some(o) = self.requests.get_mut(&(cell.to_string(), cycle)) {
            o.closed = Some(format!("answered by {who}"));
            o.answer = Some(msg);
        }
        Ok(msg)
    }
}

/// The answered pose: the chosen resting face (else the guess's orientation) turned by
/// `yaw_deg` about the vertical, at the position.
pub fn pose(guess: &[f64; 16], a: &Answer, faces: &[UnitQuaternion<f64>]) -> [f64; 16] {
    let rot = match a.face.and_then(|k| faces.get(k)) {
        Some(f) => *f,
        None => iso_from_row_major(guess, 1e-3)
            .map(|g| g.rotation)
            .unwrap_or_else(|_| UnitQuaternion::identity()),
    };
    let yaw = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), a.yaw_deg.to_radians());
    let t = Translation3::new(
        a.position_mm[0] * 1e-3,
        a.position_mm[1] * 1e-3,
        a.position_mm[2] * 1e-3,
    );
    row_major_from_iso(&Isometry3::from_parts(t, yaw * rot))
}

/// The resting face and yaw that come closest to orientation `rot` (for showing a pose as the
/// page's controls, and for tests that answer with a known pose): (face, yaw in degrees,
/// remaining tilt in degrees).
pub fn face_and_yaw(
    rot: &UnitQuaternion<f64>,
    faces: &[UnitQuaternion<f64>],
) -> Option<(usize, f64, f64)> {
    faces
        .iter()
        .enumerate()
        .map(|(k, f)| {
            // rot = Rz(yaw) · f · tilt: the yaw from where f's x axis ends up.
            let r = rot * f.inverse();
            let x = r * Vector3::x();
            let yaw = x.y.atan2(x.x);
            let rest = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), -yaw) * r;
            (k, yaw.to_degrees(), rest.angle().to_degrees())
        })
        .min_by(|a, b| a.2.total_cmp(&b.2))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn request(cycle: u64) -> InterventionRequest {
        InterventionRequest {
            cycle_id: cycle,
            base_from_part_guess: shared_types::IDENTITY_4X4,
            ..Default::default()
        }
    }

    fn desk() -> Desk {
        let mut d = Desk::new([-800.0, -800.0, -20.0], [800.0, 800.0, 900.0]);
        d.on_request("a", request(5), 1);
        d.on_request("b", request(5), 2);
        d
    }

    const AT: Answer = Answer {
        found: true,
        position_mm: [100.0, -50.0, 10.0],
        yaw_deg: 90.0,
        face: None,
    };

    #[test]
    fn an_answer_becomes_the_pose_sent_and_closes_the_request() {
        let mut d = desk();
        let m = d.answer("a", 5, &AT, &[], "web:alice").unwrap();
        assert_eq!(m.cycle_id, 5);
        assert_eq!(m.found, 1);
        assert_eq!(m.operator.as_str(), "web:alice");
        let p = iso_from_row_major(&m.base_from_part, 1e-6).unwrap();
        assert!((p.translation.vector - Vector3::new(0.1, -0.05, 0.01)).norm() < 1e-9);
        assert!((p.rotation.angle() - 90f64.to_radians()).abs() < 1e-9);
        // The same request again: stale, refused with the reason.
        let e = d.answer("a", 5, &AT, &[], "web:bob").unwrap_err();
        assert!(
            e.to_string().contains("closed (answered by web:alice)"),
            "{e}"
        );
        // Cell b's request of the same cycle is another request.
        assert!(d.answer("b", 5, &AT, &[], "web:bob").is_ok());
    }

    #[test]
    fn bad_answers_are_refused_with_what_to_do() {
        let mut d = desk();
        let nan = Answer {
            yaw_deg: f64::NAN,
            ..AT
        };
        assert_eq!(
            d.answer("a", 5, &nan, &[], "w").unwrap_err(),
            DeskAnswerError::NotFinite { field: "yaw" }
        );
        let far = Answer {
            position_mm: [2000.0, 0.0, 0.0],
            ..AT
        };
        let e = d.answer("a", 5, &far, &[], "w").unwrap_err();
        assert!(e.to_string().contains("outside the arm's workspace"), "{e}");
        assert!(matches!(
            d.answer("a", 6, &AT, &[], "w").unwrap_err(),
            DeskAnswerError::Unknown { cycle: 6, .. }
        ));
        // Refusals leave the request open.
        assert!(d.get("a", 5).unwrap().closed.is_none());
        // "Not in the bin" needs no position.
        let gone = Answer {
            found: false,
            position_mm: [f64::NAN; 3],
            yaw_deg: f64::NAN,
            face: None,
        };
        assert_eq!(d.answer("a", 5, &gone, &[], "w").unwrap().found, 0);
    }

    #[test]
    fn a_resting_face_and_a_yaw_give_the_orientation_and_back() {
        let faces = [
            UnitQuaternion::identity(),
            UnitQuaternion::from_axis_angle(&Vector3::x_axis(), 90f64.to_radians()),
        ];
        let a = Answer {
            face: Some(1),
            yaw_deg: 30.0,
            ..AT
        };
        let m = pose(&shared_types::IDENTITY_4X4, &a, &faces);
        let r = iso_from_row_major(&m, 1e-6).unwrap().rotation;
        let (k, yaw, rest) = face_and_yaw(&r, &faces).unwrap();
        assert_eq!(k, 1);
        assert!((yaw - 30.0).abs() < 1e-6 && rest < 1e-6, "{yaw} {rest}");
        let mut d = desk();
        let bad = Answer {
            face: Some(2),
            ..AT
        };
        let e = d.answer("a", 5, &bad, &faces, "w").unwrap_err();
        assert!(e.to_string().contains("has 2 (0 to 1)"), "{e}");
    }

    #[test]
    fn a_request_the_cell_gave_up_is_closed() {
        let mut d = desk();
        d.on_cycle("a", 6);
        let e = d.answer("a", 5, &AT, &[], "w").unwrap_err();
        assert!(e.to_string().contains("moved on"), "{e}");
        assert!(d.get("b", 5).unwrap().closed.is_none());
    }
}
