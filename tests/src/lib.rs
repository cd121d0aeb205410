//! Support for pickcell's end-to-end tests (`tests/tests/`): locating the built binaries, writing
//! small cell configs, unique cell names, and checking that a cell left nothing behind.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// The repository root.
pub fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("..")
        .canonicalize()
        .unwrap()
}

/// The `pickcell` binary of the same build profile as the running test. `cargo test --workspace`
/// builds it (the pickcell package has integration tests); building it from here instead would
/// wait on the build-directory lock that the running `cargo test` holds.
pub fn pickcell_bin() -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    let dir = exe.parent().unwrap().parent().unwrap();
    let bin = dir.join("pickcell");
    assert!(
        bin.exists(),
        "{} is not built: run `cargo test --workspace` (or `cargo build -p pickcell` first)",
        bin.display()
    );
    bin
}

/// A cell name no other test (or test run) uses.
pub fn unique_cell(tag: &str) -> String {
    use std::sync::atomic::{AtomicU32, Ordering};
    static N: AtomicU32 = AtomicU32::new(0);
    format!(
        "t-{tag}-{}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    )
}

/// Writes a small-frame cell config into `dir` (160 × 128 camera, fast liveness settings), with
/// `replace` applied as (from, to) line substitutions and `extra` appended. Returns its path.
pub fn small_config(dir: &Path, replace: &[(&str, &str)], extra: &str) -> PathBuf {
    let base = std::fs::read_to_string(repo().join("config/cell.toml")).unwrap();
    let parts = repo().join("config/parts");
    let mut text = base
        .replace("width = 1280", "width = 160")
        .replace("height = 1024", "height = 128")
        .replace("focal-length-px = 1400", "focal-length-px = 175")
        .replace(
            "parts-dir = \"parts\"",
            &format!("parts-dir = \"{}\"", parts.display()),
        )
        // The shipped gate calibrations are for the full-size camera: tests that want the
        // gate switch it on and calibrate for their frame size.
        .replace(
            "enabled = true\naccept-probability",
            "enabled = false\naccept-probability",
        )
        .replace("state-dir = \"../state\"", "state-dir = \"state\"")
        .replace(
            "fine-positioning-dir = \"fine-positioning\"",
            &format!(
                "fine-positioning-dir = \"{}\"",
                repo().join("config/fine-positioning").display()
            ),
        )
        .replace(
            "calibration-dir = \"calibration\"",
            &format!(
                "calibration-dir = \"{}\"",
                repo().join("config/calibration").display()
            ),
        );
    for (from, to) in replace {
        assert!(text.contains(from), "config has no line {from:?}");
        text = text.replace(from, to);
    }
    text.push_str(extra);
    let p = dir.join("cell.toml");
    std::fs::write(&p, text).unwrap();
    p
}

/// Starts `pickcell ARGS` with stdout and stderr captured.
pub fn spawn_pickcell(args: &[&str]) -> Child {
    Command::new(pickcell_bin())
        .args(args)
        .current_dir(repo())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

/// Waits for `child` to exit within `limit`; kills it and fails the test otherwise. Returns the
/// exit status with stdout and stderr.
pub fn wait_output(child: Child, limit: Duration) -> (std::process::ExitStatus, String, String) {
    let pid = child.id();
    let done = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let d2 = done.clone();
    let watchdog = std::thread::spawn(move || {
        let t0 = Instant::now();
        while t0.elapsed() < limit {
            if d2.load(std::sync::atomic::Ordering::Relaxed) {
                return false;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        // SAFETY: pid is our child, not yet reaped (wait_with_output below reaps it).
        unsafe { libc::kill(pid as i32, libc::SIGKILL) };
        true
    });
    let out = child.wait_with_output().unwrap();
    done.store(true, std::sync::atomic::Ordering::Relaxed);
    let killed = watchdog.join().unwrap();
    let (so, se) = (
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    );
    assert!(
        !killed,
        "pickcell did not exit within {limit:?}\nstdout:\n{so}\nstderr:\n{se}"
    );
    (out.status, so, se)
}

/// Direct children of process `pid`.
pub fn children_of(pid: u32) -> Vec<u32> {
    let mut out = Vec::new();
    if let Ok(tasks) = std::fs::read_dir(format!("/proc/{pid}/task")) {
        for t in tasks.flatten() {
            if let Ok(s) = std::fs::read_to_string(t.path().join("children")) {
                out.extend(s.split_whitespace().filter_map(|v| v.parse::<u32>().ok()));
            }
        }
    }
    out
}

/// True if process `pid` exists (and is not a zombie).
pub fn alive(pid: u32) -> bool {
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        Ok(s) => !s
            .rsplit(')')
            .next()
            .unwrap_or("")
            .trim_start()
            .starts_with('Z'),
        Err(_) => false,
    }
}

/// Polls `f` every 10 ms until it is true or `limit` passes.
pub fn wait_until(limit: Duration, mut f: impl FnMut() -> bool) -> bool {
    let t0 = Instant::now();
    while t0.elapsed() < limit {
        if f() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    f()
}

/// Shared-memory files and iceoryx2 node entries of cell `name` that are still present.
pub fn leftovers(name: &str) -> Vec<String> {
    let prefix = runtime::cell_prefix(name);
    let mut v: Vec<String> = std::fs::read_dir("/dev/shm")
        .map(|rd| {
            rd.flatten()
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|f| f.starts_with(&prefix))
                .collect()
        })
        .unwrap_or_default();
    let node_dirs: Vec<String> = std::fs::read_dir("/tmp/iceoryx2/nodes")
        .map(|rd| {
            rd.flatten()
                .filter(|e| e.path().is_dir())
                .map(|e| e.path().display().to_string())
                .collect()
        })
        .unwrap_or_default();
    for sub in [
        "/tmp/iceoryx2/nodes",
        "/tmp/iceoryx2/services",
        "/tmp/iceoryx2",
    ]
    .iter()
    .map(|s| s.to_string())
    .chain(node_dirs)
    {
        if let Ok(rd) = std::fs::read_dir(sub) {
            v.extend(
                rd.flatten()
                    .map(|e| e.file_name().to_string_lossy().into_owned())
                    .filter(|f| f.starts_with(&prefix)),
            );
        }
    }
    v
}

/// Starts `pickcell run ARGS` for `cell` and waits until a stage process runs and the cell has at
/// least `min_files` shared-memory files (its services exist).
pub fn start_cell(cell: &str, args: &[&str], min_files: usize) -> Child {
    let mut all = vec!["run", "--cell", cell];
    all.extend_from_slice(args);
    let child = spawn_pickcell(&all);
    let pid = child.id();
    // Up = its stages are children, their shared memory exists, and iceoryx2 lists a live node
    // of the cell (what `pickcell probe` and `status` look for; the files come a little before).
    let up = wait_until(Duration::from_secs(20), || {
        !children_of(pid).is_empty()
            && leftovers(cell).len() >= min_files
            && runtime::Cell::new(cell).is_ok_and(|c| c.alive_nodes() > 0)
    });
    assert!(up, "cell {cell} did not come up");
    child
}

/// Sends `sig` to process `pid` (a child of the test).
pub fn signal(pid: u32, sig: i32) {
    // SAFETY: kill(2) on a process this test started and has not reaped.
    unsafe { libc::kill(pid as i32, sig) };
}

/// Reads `child`'s stderr on a thread until it closes, so a long-running process that logs a lot
/// never blocks on a full pipe; join the handle for the text.
pub fn drain_stderr(child: &mut Child) -> std::thread::JoinHandle<String> {
    let mut err = child.stderr.take().expect("stderr is piped");
    std::thread::spawn(move || {
        let mut s = String::new();
        let _ = std::io::Read::read_to_string(&mut err, &mut s);
        s
    })
}

/// One HTTP/1.1 request to `url` (`http://host:port/path?query`): (status code, body). The body
/// is read up to its Content-Length (a server may keep the connection open).
pub fn http(method: &str, url: &str, body: &str) -> (u16, String) {
    use std::io::{BufRead, Read, Write};
    let rest = url.strip_prefix("http://").expect("an http:// address");
    let (host, path) = rest
        .split_once('/')
        .map_or((rest, "/".to_string()), |(h, p)| (h, format!("/{p}")));
    let mut s = std::net::TcpStream::connect(host).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(120))).unwrap();
    write!(
        s,
        "{method} {path} HTTP/1.1\r\nHost: {host}\r\nConnection: close\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n{body}",
        body.len()
    )
    .unwrap();
    let mut r = std::io::BufReader::new(s);
    let mut status = String::new();
    r.read_line(&mut status).unwrap();
    let code = status
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or(0);
    let mut len: Option<usize> = None;
    loop {
        let mut h = String::new();
        if r.read_line(&mut h).unwrap_or(0) == 0 || h == "\r\n" {
            break;
        }
        if let Some((k, v)) = h.split_once(':')
            && k.eq_ignore_ascii_case("content-length")
        {
            len = v.trim().parse().ok();
        }
    }
    let mut raw = Vec::new();
    match len {
        Some(n) => {
            raw.resize(n, 0);
            let _ = r.read_exact(&mut raw);
        }
        None => {
            let _ = r.read_to_end(&mut raw);
        }
    }
    (code, String::from_utf8_lossy(&raw).into_owned())
}
