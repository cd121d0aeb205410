//! The Python example client (tools/py_client) attaches to a running cell's cloud service and
//! reads the very samples the cell publishes.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::process::Command;
use std::time::Duration;
use tests::*;

#[test]
fn python_client_reads_frames_of_a_running_cell() {
    let have = Command::new("python3")
        .args(["-c", "import iceoryx2, numpy"])
        .status()
        .map(|s| s.success())
        .unwrap_or(false);
    assert!(
        have,
        "python3 with iceoryx2 and numpy is needed: pip install -r tools/py_client/requirements.txt"
    );
    let d = tempfile::tempdir().unwrap();
    let cfg = small_config(d.path(), &[], "");
    let cell = unique_cell("py");
    let daemon = spawn_pickcell(&[
        "run",
        "--config",
        cfg.to_str().unwrap(),
        "--cell",
        &cell,
        "--stream",
        "20",
    ]);
    let out = Command::new("python3")
        .args([
            "tools/py_client/cloud_listener.py",
            "--cell",
            &cell,
            "--frames",
            "3",
            "--timeout-s",
            "20",
        ])
        .current_dir(repo())
        .output()
        .unwrap();
    signal(daemon.id(), libc::SIGTERM);
    let (status, _, err) = wait_output(daemon, Duration::from_secs(20));
    assert!(status.success(), "{err}");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "client failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let lines: Vec<&str> = stdout.lines().collect();
    assert_eq!(lines.len(), 3, "{stdout}");
    let field = |l: &str, k: &str| -> String {
        l.split_whitespace()
            .find_map(|w| w.strip_prefix(&format!("{k}=")))
            .unwrap()
            .to_string()
    };
    let mut last_id = 0;
    for l in &lines {
        let id: u64 = field(l, "cycle_id").parse().unwrap();
        assert!(id > last_id, "{stdout}");
        last_id = id;
        assert_eq!(field(l, "width"), "160");
        assert_eq!(field(l, "points"), "20480");
        // The client counted the NaN-free points itself; they match what ingest published.
        assert_eq!(field(l, "valid"), field(l, "header-valid"), "{l}");
        let z: f64 = l
            .split("mean=(")
            .nth(1)
            .unwrap()
            .trim_end_matches(')')
            .split(", ")
            .nth(2)
            .unwrap()
            .parse()
            .unwrap();
        assert!((0.0..0.15).contains(&z), "mean z {z} outside the bin: {l}");
    }
    assert!(leftovers(&cell).is_empty(), "{:?}", leftovers(&cell));
}
