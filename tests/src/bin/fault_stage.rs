//! A stage process that misbehaves on purpose, for supervisor tests: it joins the cell and sends
//! heartbeats like a real stage, then crashes, hangs, or ignores SIGTERM, as told.
//!
//! `fault_stage (--crash-after-ms N | --hang-after-ms N | --ignore-sigterm) [stage args…]`; the
//! arguments the supervisor appends (`--cell NAME`, `--config FILE`, `--stream HZ`) are read for
//! the cell name and otherwise ignored.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use core::time::Duration;
use iceoryx2::prelude::*;
use runtime::{Cell, Heartbeater};
use shared_types::{Heartbeat, catalogue, stage};

fn arg(args: &[String], name: &str) -> Option<String> {
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1).cloned())
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let cell = Cell::new(&arg(&args, "--cell").expect("--cell")).unwrap();
    let crash = arg(&args, "--crash-after-ms").map(|v| v.parse::<u64>().unwrap());
    let hang = arg(&args, "--hang-after-ms").map(|v| v.parse::<u64>().unwrap());
    let ignore = args.iter().any(|a| a == "--ignore-sigterm");
    if ignore {
        // SAFETY: setting a signal disposition before any thread starts.
        unsafe {
            libc::signal(libc::SIGTERM, libc::SIG_IGN);
        }
    }
    let mode = if ignore {
        SignalHandlingMode::Disabled
    } else {
        SignalHandlingMode::HandleTerminationRequests
    };
    let node = NodeBuilder::new()
        .name(&NodeName::new("fault").unwrap())
        .config(cell.iox_config())
        .signal_handling_mode(mode)
        .create::<ipc::Service>()
        .unwrap();
    let _ = cell
        .pubsub::<Heartbeat>(&node, &catalogue::HEARTBEAT)
        .unwrap();
    let mut hb = Heartbeater::new(
        &cell,
        &node,
        stage::INGEST,
        "fault",
        Duration::from_millis(20),
    )
    .unwrap();
    let start = std::time::Instant::now();
    eprintln!("fault_stage {} started", std::process::id());
    loop {
        let ms = start.elapsed().as_millis() as u64;
        if crash.is_some_and(|c| ms >= c) {
            eprintln!("fault_stage crashing on purpose");
            std::process::exit(3);
        }
        if hang.is_some_and(|h| ms >= h) {
            eprintln!("fault_stage hanging on purpose");
            loop {
                std::thread::sleep(Duration::from_secs(3600));
            }
        }
        hb.tick(0);
        if ignore {
            std::thread::sleep(Duration::from_millis(5));
        } else if node.wait(Duration::from_millis(5)).is_err() {
            break;
        }
    }
}
