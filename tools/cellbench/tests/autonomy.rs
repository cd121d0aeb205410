//! The autonomy benchmark runs end to end from one command in its quick setting: a real cell
//! (every stage process, the simulated arm and operator) delivers a small order, and the bench
//! reads back from the journal what it did.
#![allow(clippy::unwrap_used, clippy::expect_used, missing_docs)]

use std::process::Command;

#[test]
fn the_quick_autonomy_benchmark_runs_a_real_cell_and_reports_from_its_journal() {
    let exe = std::path::Path::new(env!("CARGO_BIN_EXE_cellbench"));
    // `cargo test --workspace` builds pickcell into the same folder (its own tests need it).
    let pickcell = exe.parent().unwrap().join("pickcell");
    assert!(pickcell.exists(), "{} is not built", pickcell.display());
    let keep = tempfile::tempdir().unwrap();
    let out = Command::new(exe)
        .args(["autonomy", "--quick", "--pickcell"])
        .arg(&pickcell)
        .arg("--keep")
        .arg(keep.path())
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stdout}\n{stderr}");
    let row = stdout
        .lines()
        .find(|l| l.starts_with("| oblique | structured-light | shipped |"))
        .unwrap_or_else(|| panic!("no result row:\n{stdout}"));
    let cells: Vec<&str> = row.split('|').map(str::trim).collect();
    // "delivered" is "d/asked (p %)": two parts were asked for, and an order always ends.
    let (delivered, asked) = cells[4].split_once(' ').unwrap().0.split_once('/').unwrap();
    assert_eq!(asked, "2", "{row}");
    let delivered: u32 = delivered.parse().unwrap();
    assert!(delivered <= 2);
    // The simulated world decides what was delivered: never a part of another type.
    assert_eq!(cells[6], "0", "wrong parts delivered: {row}");
    assert!(
        !stdout.contains("did not finish"),
        "a run did not finish:\n{stdout}"
    );
    // Why people were asked and the bin re-piled, read from the journal: the randomizes
    // counted in the row are the ones broken down.
    let why = stdout
        .lines()
        .find(|l| l.trim_start().starts_with("randomizes by why"))
        .unwrap_or_else(|| panic!("no randomize breakdown:\n{stdout}"));
    let per_part: f64 = cells[8].parse().unwrap();
    let listed: u64 = why
        .split(": ")
        .skip(1)
        .filter_map(|c| c.split([',', '}']).next()?.trim().parse::<u64>().ok())
        .sum();
    assert_eq!(
        listed,
        (per_part * asked.parse::<f64>().unwrap()).round() as u64,
        "{why}\n{row}"
    );
    assert!(
        stdout.contains("interventions by part and reason"),
        "{stdout}"
    );
    // The run's own journal is where the figures came from.
    let journals: Vec<_> = walk(keep.path())
        .into_iter()
        .filter(|p| p.to_string_lossy().ends_with("-journal.sqlite"))
        .collect();
    assert_eq!(journals.len(), 1, "{journals:?}");
}

fn walk(d: &std::path::Path) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(d).unwrap().flatten() {
        let p = e.path();
        if p.is_dir() {
            out.extend(walk(&p));
        } else {
            out.push(p);
        }
    }
    out
}
