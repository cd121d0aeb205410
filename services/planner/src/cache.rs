//! The grasp cache: a part's synthesised grasps on disk, keyed by everything they depend on (the
//! mesh, the gripper, the synthesis settings), so a planner process starts without synthesising
//! and a changed mesh or gripper rebuilds them.
//!
//! Format (text): a header line `pickcell-grasps 1 <key>` and one line per grasp with the 16
//! numbers of `part_from_tool` (row-major), the two contacts (6 numbers), the width and the
//! quality, then `end <count>`. A file that does not parse, is incomplete or whose key differs is
//! rebuilt, never trusted. Files are written beside and renamed into place.

use crate::grasp::{Grasp, SynthesisParams, synthesize};
use domain::gripper::Gripper;
use domain::model::Model;
use hw::geom::{iso_from_row_major, row_major_from_iso};
use hw::part::PartModel;
use nalgebra::Point3;
use std::hash::{DefaultHasher, Hash, Hasher};
use std::path::{Path, PathBuf};

/// Where the grasps came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Source {
    /// Read from the cache.
    Cache,
    /// Synthesised (and written to the cache if possible).
    Synthesised,
}

/// The key of a part's grasps: a hash of the mesh, the gripper and the settings. (The std
/// hasher may change between Rust releases; then the cache is simply rebuilt.)
pub fn key(part: &PartModel, gripper: &Gripper, prm: &SynthesisParams, spacing_m: f64) -> u64 {
    let mut h = DefaultHasher::new();
    for v in &part.mesh.vertices {
        for c in v.iter() {
            c.to_bits().hash(&mut h);
        }
    }
    part.mesh.triangles.hash(&mut h);
    for x in [
        gripper.max_opening_m,
        gripper.finger_length_m,
        gripper.finger_width_m,
        gripper.finger_thickness_m,
        gripper.pad_length_m,
        gripper.palm_m[0],
        gripper.palm_m[1],
        gripper.palm_m[2],
        prm.friction,
        prm.distinct_m,
        spacing_m,
    ] {
        x.to_bits().hash(&mut h);
    }
    (prm.pad_grid, prm.approaches, prm.keep).hash(&mut h);
    h.finish()
}

/// The cache file of `part`.
pub fn path(dir: &Path, part: &str) -> PathBuf {
    dir.join(format!("{part}.grasps"))
}

fn parse(text: &str, want: u64) -> Option<Vec<Grasp>> {
    let mut lines = text.lines();
    let head: Vec<&str> = lines.next()?.split_whitespace().collect();
    if head.len() != 3 || head[0] != "pickcell-grasps" || head[1] != "1" {
        return None;
    }
    if u64::from_str_radix(head[2], 16).ok()? != want {
        return None;
    }
    let mut out = Vec::new();
    for l in lines {
        // The last line says how many grasps a complete file has.
        if let Some(n) = l.strip_prefix("end ") {
            return (n.trim().parse::<usize>().ok()? == out.len()).then_some(out);
        }
        let v: Vec<f64> = l
            .split_whitespace()
            .map(str::parse)
            .collect::<Result<_, _>>()
            .ok()?;
        if v.len() != 24 || v.iter().any(|x| !x.is_finite()) {
            return None;
        }
        let m: [f64; 16] = v[..16].try_into().ok()?;
        out.push(Grasp {
            part_from_tool: iso_from_row_major(&m, 1e-6).ok()?,
            contacts: [
                Point3::new(v[16], v[17], v[18]),
                Point3::new(v[19], v[20], v[21]),
            ],
            width_m: v[22],
            quality: v[23],
        });
    }
    None // no end line: an incomplete file
}

fn format(grasps: &[Grasp], key: u64) -> String {
    let mut s = format!("pickcell-grasps 1 {key:016x}\n");
    for g in grasps {
        let m = row_major_from_iso(&g.part_from_tool);
        let mut nums: Vec<String> = m.iter().map(|x| format!("{x:e}")).collect();
        for c in &g.contacts {
            nums.extend(c.iter().map(|x| format!("{x:e}")));
        }
        nums.push(format!("{:e}", g.width_m));
        nums.push(format!("{:e}", g.quality));
        s.push_str(&nums.join(" "));
        s.push('\n');
    }
    s.push_str(&format!("end {}\n", grasps.len()));
    s
}

/// The grasps of `part` (its `model` sampled at `spacing_m`): from `dir` if a file with the
/// right key is there, else synthesised and written there. A cache that cannot be written is
/// reported in the log and otherwise ignored (the grasps are still returned).
pub fn grasps_for(
    part: &PartModel,
    model: &Model,
    spacing_m: f64,
    gripper: &Gripper,
    prm: &SynthesisParams,
    dir: &Path,
) -> (Vec<Grasp>, Source) {
    let k = key(part, gripper, prm, spacing_m);
    let file = path(dir, &part.name);
    if let Some(g) = std::fs::read_to_string(&file)
        .ok()
        .and_then(|t| parse(&t, k))
    {
        return (g, Source::Cache);
    }
    let g = synthesize(model, gripper, prm);
    let written = std::fs::create_dir_all(dir).and_then(|_| std::fs::write(&file, format(&g, k)));
    if let Err(e) = written {
        tracing::warn!(file = %file.display(), error = %e, "grasp cache not written; grasps will be synthesised again next start");
    }
    (g, Source::Synthesised)
}
