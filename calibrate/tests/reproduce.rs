//! A calibration is reproducible from its inputs.

#[test]
fn a_calibration_reproduces_from_its_seed() {
    let cfg = runtime::CellConfig::embedded().unwrap();
    // Re-running a calibration with its seed (a few samples, to stay quick) gives the same
    // numbers as running it again: nothing depends on timing or threads.
    let opts = calibrate::CalibrateOptions {
        samples: 4,
        ideal_frames: 2,
        width: Some(640),
        ..Default::default()
    };
    let a = calibrate::calibrate(&cfg, "calibration-block", &opts, &mut |_, _| {});
    let b = calibrate::calibrate(&cfg, "calibration-block", &opts, &mut |_, _| {});
    match (a, b) {
        (Ok(a), Ok(b)) => assert_eq!(a, b),
        (Err(a), Err(b)) => assert_eq!(a.to_string(), b.to_string()),
        (a, b) => panic!("two runs disagree: {a:?} vs {b:?}"),
    }
}
