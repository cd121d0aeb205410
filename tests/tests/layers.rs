//! The crate layers of ARCHITECTURE.md hold: no stage crate depends on another, and the domain
//! crate below the stages knows neither processes nor shared memory.

#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};

const STAGES: [&str; 7] = [
    "ingest",
    "matcher",
    "gate",
    "planner",
    "arm",
    "operator",
    "supervisor",
];

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The crates `manifest` depends on (normal dependencies; tests may use more).
fn dependencies(manifest: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(manifest).unwrap();
    let doc: toml::Table = toml::from_str(&text).unwrap();
    doc.get("dependencies")
        .and_then(|d| d.as_table())
        .map(|t| t.keys().cloned().collect())
        .unwrap_or_default()
}

#[test]
fn no_stage_crate_depends_on_another() {
    for stage in STAGES {
        let deps = dependencies(&root().join("services").join(stage).join("Cargo.toml"));
        let others: Vec<&String> = deps
            .iter()
            .filter(|d| STAGES.contains(&d.as_str()) && d.as_str() != stage)
            .collect();
        assert!(
            others.is_empty(),
            "stage crate '{stage}' depends on stage crate(s) {others:?}: move what they share into `domain`"
        );
    }
}

#[test]
fn the_domain_has_no_processes_or_shared_memory() {
    let deps = dependencies(&root().join("domain").join("Cargo.toml"));
    for forbidden in ["iceoryx2", "runtime", "libc", "crossbeam"]
        .into_iter()
        .chain(STAGES)
    {
        assert!(
            !deps.iter().any(|d| d == forbidden),
            "domain depends on {forbidden}: {deps:?}"
        );
    }
}
