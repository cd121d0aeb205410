//! The conformance suites every [`Camera`] and [`Arm`] implementation must pass.
//!
//! Call them from a test with a factory for the implementation under test; they panic with a
//! message on the first violation. `hw/tests/conformance.rs` runs them against every
//! implementation in this crate.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use crate::arm::{Arm, ArmCommandError, TimedPose};
use crate::camera::{Camera, CameraCaptureError, FrameWriter};
use nalgebra::{Isometry3, Translation3, Vector3};
use shared_types::PointXyz;
use std::mem::MaybeUninit;

/// Camera contract: dimensions are announced before each capture and match the frame; a wrong
/// buffer size is an error (never a panic, never a partial frame); every point is finite or
/// all-NaN; `valid_points` counts the finite ones; capture times increase; the pose is rigid.
/// The same holds for [`Camera::capture_into`] (the ingest's uninitialised loan), which must
/// hand back the very buffer it was given, every point written.
pub fn camera_suite<C: Camera>(mut camera: C, frames: usize) {
    let mut last_ns = 0;
    for f in 0..frames {
        let (w, h) = camera.next_frame_dims().unwrap();
        let n = w as usize * h as usize;
        assert!(
            n > 0 && n <= camera.max_points(),
            "frame {f}: {w} × {h} vs max {}",
            camera.max_points()
        );
        // Wrong-size buffers are refused, and the frame is still there afterwards.
        let mut small = vec![PointXyz::NAN; n - 1];
        match camera.capture(&mut small) {
            Err(CameraCaptureError::BufferSize { need, .. }) => assert_eq!(need, n),
            other => panic!("frame {f}: expected BufferSize, got {other:?}"),
        }
        assert_eq!(
            camera.next_frame_dims().unwrap(),
            (w, h),
            "frame {f}: dims changed after a refused capture"
        );
        let mut buf = vec![
            PointXyz {
                x: 7.0,
                y: 7.0,
                z: 7.0
            };
            n
        ];
        let info = camera.capture(&mut buf).unwrap();
        assert_eq!((info.width, info.height), (w, h));
        let valid = buf.iter().filter(|p| p.is_valid()).count();
        assert_eq!(info.valid_points as usize, valid, "frame {f}: valid_points");
        assert!(valid > 0, "frame {f}: no valid point");
        for (i, p) in buf.iter().enumerate() {
            let all_nan = p.x.is_nan() && p.y.is_nan() && p.z.is_nan();
            assert!(p.is_valid() || all_nan, "frame {f}: point {i} is {p:?}");
        }
        assert!(
            !buf.contains(&PointXyz {
                x: 7.0,
                y: 7.0,
                z: 7.0
            }),
            "frame {f}: some points were not written"
        );
        assert!(
            info.capture_ns > last_ns,
            "frame {f}: capture time does not increase"
        );
        last_ns = info.capture_ns;
        let r = info.base_from_camera.rotation.to_rotation_matrix();
        assert!((r.matrix().determinant() - 1.0).abs() < 1e-9);

        // The uninitialised path: a sentinel stands for whatever the loan held.
        let (w, h) = camera.next_frame_dims().unwrap();
        let n = w as usize * h as usize;
        let sentinel = PointXyz {
            x: 7.0,
            y: 7.0,
            z: 7.0,
        };
        let mut raw = vec![MaybeUninit::new(sentinel); n];
        let base = raw.as_ptr().cast::<PointXyz>();
        let (info, frame) = camera.capture_into(FrameWriter::new(&mut raw)).unwrap();
        assert_eq!(frame.points().as_ptr(), base, "frame {f}: another buffer");
        assert_eq!(frame.points().len(), n);
        assert!(
            !frame.points().contains(&sentinel),
            "frame {f}: capture_into left points unwritten"
        );
        let valid = frame.points().iter().filter(|p| p.is_valid()).count();
        assert_eq!(info.valid_points as usize, valid, "frame {f}: valid_points");
        assert!(info.capture_ns > last_ns);
        last_ns = info.capture_ns;
    }
}

/// Arm contract: a valid trajectory is followed to its end with increasing progress; invalid
/// ones (empty, non-finite, non-increasing time, too fast, out of the workspace or gripper
/// range, a jump at t = 0) are refused and leave the arm unchanged; a new trajectory while
/// moving is refused; halt stops motion and holds the pose.
pub fn arm_suite<A: Arm>(mut arm: A) {
    let s0 = arm.state();
    assert!(!s0.moving);
    let p0 = s0.base_from_tool;
    let at = |dx: f64, dz: f64| {
        Isometry3::from_parts(
            Translation3::from(p0.translation.vector + Vector3::new(dx, 0.0, dz)),
            p0.rotation,
        )
    };
    let g = s0.gripper_width_m;
    let good = [
        TimedPose {
            t_s: 0.5,
            base_from_tool: at(0.05, 0.0),
            gripper_width_m: g,
        },
        TimedPose {
            t_s: 1.0,
            base_from_tool: at(0.05, -0.05),
            gripper_width_m: g * 0.5,
        },
    ];
    let bad: Vec<(Vec<TimedPose>, &str)> = vec![
        (vec![], "empty"),
        (
            vec![TimedPose {
                t_s: f64::NAN,
                ..good[0]
            }],
            "NaN time",
        ),
        (vec![good[1], good[0]], "time order"),
        (
            vec![TimedPose {
                t_s: 0.0001,
                ..good[0]
            }],
            "too fast",
        ),
        (
            vec![TimedPose {
                t_s: 0.0,
                ..good[0]
            }],
            "jump at t = 0",
        ),
        (
            vec![TimedPose {
                t_s: 100.0,
                base_from_tool: at(50.0, 0.0),
                gripper_width_m: g,
            }],
            "unreachable",
        ),
        (
            vec![TimedPose {
                gripper_width_m: -0.01,
                ..good[0]
            }],
            "gripper",
        ),
    ];
    for (traj, what) in &bad {
        assert!(arm.load_trajectory(traj).is_err(), "{what}: accepted");
        assert_eq!(arm.state(), s0, "{what}: state changed");
    }
    arm.load_trajectory(&good).unwrap();
    assert_eq!(arm.load_trajectory(&good), Err(ArmCommandError::Busy));
    let mut last = 0.0;
    let mut steps = 0;
    while arm.state().moving {
        let s = arm.advance(0.002);
        assert!(s.progress >= last, "progress went back");
        last = s.progress;
        steps += 1;
        assert!(steps < 10_000, "trajectory never ends");
    }
    let end = arm.state();
    assert!(
        (end.base_from_tool.translation.vector - good[1].base_from_tool.translation.vector).norm()
            < 1e-6
    );
    assert!((end.gripper_width_m - good[1].gripper_width_m).abs() < 1e-9);
    assert!(
        (495..=505).contains(&steps),
        "1 s at 2 ms took {steps} steps"
    );
    // Halt mid-way holds the pose.
    let back = [TimedPose {
        t_s: 1.0,
        base_from_tool: p0,
        gripper_width_m: g,
    }];
    arm.load_trajectory(&back).unwrap();
    for _ in 0..100 {
        arm.advance(0.002);
    }
    arm.halt();
    let held = arm.state();
    assert!(!held.moving && held.halted);
    for _ in 0..100 {
        arm.advance(0.002);
    }
    assert_eq!(arm.state().base_from_tool, held.base_from_tool);
}
