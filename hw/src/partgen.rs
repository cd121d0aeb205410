//! Part types nobody tuned for: random extrusions of simple polygons, plates with an off-centre
//! hole and stepped blocks, generated from a seed and written as a parts folder (OBJ + settings
//! file), exactly as a user adds a part type.
//!
//! The benchmarks run the matcher, gate and planner on these besides the shipped parts, so a
//! figure cannot come from settings that only suit the six shipped shapes. None of them is
//! shipped; none has a rotational symmetry (holes and steps are off-centre, polygons random), so
//! a pose error needs no symmetry group to be measured.

use crate::part::Mesh;
use nalgebra::Point3;
use rand::{Rng, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;
use std::io::Write;
use std::path::Path;

/// The kind of a generated part.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Family {
    /// A random simple (star-shaped) polygon of 5–8 corners, extruded.
    Extrusion,
    /// A rectangular plate with an off-centre rectangular hole.
    HolePlate,
    /// A block with one or two steps in its profile.
    Stepped,
}

impl Family {
    /// Short name used in part names.
    pub fn name(self) -> &'static str {
        match self {
            Family::Extrusion => "extrusion",
            Family::HolePlate => "hole-plate",
            Family::Stepped => "stepped",
        }
    }
}

/// A generated part type.
#[derive(Debug, Clone)]
pub struct GeneratedPart {
    /// Part name (`gen-<family>-<k>`).
    pub name: String,
    /// Family.
    pub family: Family,
    /// Closed mesh, metres, centred on its bounding box.
    pub mesh: Mesh,
    /// What it is, for people.
    pub description: String,
}

/// Triangulates a simple counter-clockwise polygon by ear clipping; indices into `poly`.
pub fn ear_clip(poly: &[[f64; 2]]) -> Option<Vec<[u32; 3]>> {
    let cross = |a: [f64; 2], b: [f64; 2], c: [f64; 2]| {
        (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
    };
    let mut idx: Vec<usize> = (0..poly.len()).collect();
    let mut out = Vec::new();
    while idx.len() > 3 {
        let n = idx.len();
        let ear = (0..n).find(|&k| {
            let (i0, i1, i2) = (idx[(k + n - 1) % n], idx[k], idx[(k + 1) % n]);
            let (a, b, c) = (poly[i0], poly[i1], poly[i2]);
            cross(a, b, c) > 1e-12
                && !idx.iter().any(|&j| {
                    j != i0
                        && j != i1
                        && j != i2
                        && cross(a, b, poly[j]) >= 0.0
                        && cross(b, c, poly[j]) >= 0.0
                        && cross(c, a, poly[j]) >= 0.0
                })
        })?;
        let (i0, i1, i2) = (idx[(ear + n - 1) % n], idx[ear], idx[(ear + 1) % n]);
        out.push([i0 as u32, i1 as u32, i2 as u32]);
        idx.remove(ear);
    }
    out.push([idx[0] as u32, idx[1] as u32, idx[2] as u32]);
    Some(out)
}

/// Twice the signed area of a polygon (positive if counter-clockwise).
fn area2(poly: &[[f64; 2]]) -> f64 {
    (0..poly.len())
        .map(|i| {
            let (a, b) = (poly[i], poly[(i + 1) % poly.len()]);
            a[0] * b[1] - b[0] * a[1]
        })
        .sum()
}

/// The prism of a simple polygon (mm) from z = 0 to `height_mm`, in metres.
pub fn extrude(poly: &[[f64; 2]], height_mm: f64) -> Option<Mesh> {
    let mut poly = poly.to_vec();
    if area2(&poly) < 0.0 {
        poly.reverse();
    }
    let n = poly.len() as u32;
    let mut vertices: Vec<Point3<f64>> =
        poly.iter().map(|p| Point3::new(p[0], p[1], 0.0)).collect();
    vertices.extend(poly.iter().map(|p| Point3::new(p[0], p[1], height_mm)));
    let mut triangles = Vec::new();
    for [a, b, c] in ear_clip(&poly)? {
        triangles.push([a + n, b + n, c + n]);
        triangles.push([c, b, a]);
    }
    for i in 0..n {
        let j = (i + 1) % n;
        triangles.push([i, j, j + n]);
        triangles.push([i, j + n, i + n]);
    }
    Some(finish(vertices, triangles))
}

/// A plate `length × width × thickness` (mm) with a rectangular through hole of
/// `hole` = (length, width) centred at `hole_centre` (mm, from the plate's centre).
pub fn hole_plate(
    length: f64,
    width: f64,
    thickness: f64,
    hole: [f64; 2],
    hole_centre: [f64; 2],
) -> Mesh {
    let (hl, hw) = (length / 2.0, width / 2.0);
    let outer = [[-hl, -hw], [hl, -hw], [hl, hw], [-hl, hw]];
    let (cx, cy, ql, qw) = (hole_centre[0], hole_centre[1], hole[0] / 2.0, hole[1] / 2.0);
    let inner = [
        [cx - ql, cy - qw],
        [cx + ql, cy - qw],
        [cx + ql, cy + qw],
        [cx - ql, cy + qw],
    ];
    // Vertices: outer bottom 0–3, outer top 4–7, inner bottom 8–11, inner top 12–15.
    let mut vertices = Vec::new();
    for (ring, z) in [
        (&outer, 0.0),
        (&outer, thickness),
        (&inner, 0.0),
        (&inner, thickness),
    ] {
        vertices.extend(ring.iter().map(|p| Point3::new(p[0], p[1], z)));
    }
    let (ob, ot, ib, it) = (0u32, 4u32, 8u32, 12u32);
    let mut triangles = Vec::new();
    for k in 0..4u32 {
        let j = (k + 1) % 4;
        // The ring between the outlines: a trapezoid per side, top facing +z, bottom −z.
        triangles.push([ot + k, ot + j, it + j]);
        triangles.push([ot + k, it + j, it + k]);
        triangles.push([ob + j, ob + k, ib + k]);
        triangles.push([ob + j, ib + k, ib + j]);
        // Outer wall facing out, inner wall facing into the hole.
        triangles.push([ob + k, ob + j, ot + j]);
        triangles.push([ob + k, ot + j, ot + k]);
        triangles.push([ib + j, ib + k, it + k]);
        triangles.push([ib + j, it + k, it + j]);
    }
    finish(vertices, triangles)
}

/// Centres the mesh on its bounding box and converts mm to metres.
fn finish(mut vertices: Vec<Point3<f64>>, triangles: Vec<[u32; 3]>) -> Mesh {
    let mut lo = Point3::new(f64::MAX, f64::MAX, f64::MAX);
    let mut hi = Point3::new(f64::MIN, f64::MIN, f64::MIN);
    for v in &vertices {
        for k in 0..3 {
            lo[k] = lo[k].min(v[k]);
            hi[k] = hi[k].max(v[k]);
        }
    }
    let c = (lo.coords + hi.coords) / 2.0;
    for v in &mut vertices {
        *v = Point3::from((v.coords - c) * 1e-3);
    }
    Mesh {
        vertices,
        triangles,
    }
}

/// A random star-shaped polygon of 5–8 corners, 15–38 mm from its centre, no corner sharper
/// than the angle spacing allows.
fn random_polygon(rng: &mut impl Rng) -> Vec<[f64; 2]> {
    let k = rng.random_range(5..=8usize);
    let gaps: Vec<f64> = (0..k).map(|_| rng.random_range(0.6..1.4)).collect();
    let total: f64 = gaps.iter().sum();
    let mut a = rng.random_range(0.0..std::f64::consts::TAU);
    gaps.iter()
        .map(|g| {
            a += g / total * std::f64::consts::TAU;
            let r = rng.random_range(15.0..38.0);
            [r * a.cos(), r * a.sin()]
        })
        .collect()
}

/// Part `k` of the generated set for `seed`: families in turn, shapes from the seed.
pub fn generate(seed: u64, k: usize) -> GeneratedPart {
    let family = [Family::Extrusion, Family::HolePlate, Family::Stepped][k % 3];
    let mut rng =
        Xoshiro256PlusPlus::seed_from_u64(seed.wrapping_mul(1_000_003).wrapping_add(k as u64));
    let (mesh, description) = match family {
        Family::Extrusion => loop {
            let poly = random_polygon(&mut rng);
            let h = rng.random_range(10.0..30.0);
            if let Some(m) = extrude(&poly, h) {
                break (
                    m,
                    format!(
                        "generated: {}-corner polygon extruded {h:.0} mm",
                        poly.len()
                    ),
                );
            }
        },
        Family::HolePlate => {
            let l = rng.random_range(60.0..90.0);
            let w = rng.random_range(45.0..60.0);
            let t = rng.random_range(6.0..12.0);
            let hole = [
                rng.random_range(15.0..0.4 * l),
                rng.random_range(12.0..0.35 * w),
            ];
            // Off-centre by at least 6 mm in both directions, walls at least 8 mm (the ranges
            // above leave at least 6.6 mm of room).
            let room = [(l - hole[0]) / 2.0 - 8.0, (w - hole[1]) / 2.0 - 8.0];
            let off = |rng: &mut Xoshiro256PlusPlus, room: f64| {
                let m = rng.random_range(6.0..room.max(6.01));
                if rng.random_bool(0.5) { m } else { -m }
            };
            let centre = [off(&mut rng, room[0]), off(&mut rng, room[1])];
            (
                hole_plate(l, w, t, hole, centre),
                format!(
                    "generated: plate {l:.0} × {w:.0} × {t:.0} mm, hole {:.0} × {:.0} mm off centre",
                    hole[0], hole[1]
                ),
            )
        }
        Family::Stepped => {
            let l = rng.random_range(50.0..80.0);
            let depth = rng.random_range(30.0..50.0);
            let h1 = rng.random_range(12.0..25.0);
            let h2 = h1 + rng.random_range(10.0..20.0);
            let a = rng.random_range(0.3..0.55) * l;
            let poly = if rng.random_bool(0.5) {
                vec![[0.0, 0.0], [l, 0.0], [l, h2], [a, h2], [a, h1], [0.0, h1]]
            } else {
                let h3 = h2 + rng.random_range(8.0..15.0);
                let b = a + rng.random_range(0.2..0.3) * l;
                vec![
                    [0.0, 0.0],
                    [l, 0.0],
                    [l, h3],
                    [b, h3],
                    [b, h2],
                    [a, h2],
                    [a, h1],
                    [0.0, h1],
                ]
            };
            let steps = poly.len() / 2 - 2;
            // The profile lies in x–z; extrude along y.
            let mut m = extrude(&poly, depth)
                .unwrap_or_else(|| unreachable!("a staircase profile is a simple polygon"));
            for v in &mut m.vertices {
                *v = Point3::new(v.x, v.z, v.y);
            }
            // Swapping two axes mirrors the solid: flip every triangle back outwards.
            for t in &mut m.triangles {
                t.swap(1, 2);
            }
            (
                m,
                format!("generated: block {l:.0} mm long, {depth:.0} mm deep, {steps} step(s)"),
            )
        }
    };
    GeneratedPart {
        name: format!("gen-{}-{k}", family.name()),
        family,
        mesh,
        description,
    }
}

/// Writes `part` into the parts folder `dir` as `NAME.obj` (mm) and `NAME.toml`.
pub fn write(dir: &Path, part: &GeneratedPart) -> std::io::Result<()> {
    std::fs::create_dir_all(dir)?;
    let mut obj = std::io::BufWriter::new(std::fs::File::create(
        dir.join(format!("{}.obj", part.name)),
    )?);
    writeln!(obj, "# {}", part.description)?;
    for v in &part.mesh.vertices {
        writeln!(obj, "v {:.6} {:.6} {:.6}", v.x * 1e3, v.y * 1e3, v.z * 1e3)?;
    }
    for t in &part.mesh.triangles {
        writeln!(obj, "f {} {} {}", t[0] + 1, t[1] + 1, t[2] + 1)?;
    }
    obj.flush()?;
    let volume = part.mesh.volume();
    // Steel, so the arm's payload check sees a plausible mass.
    std::fs::write(
        dir.join(format!("{}.toml", part.name)),
        format!(
            "description = \"{}\"\nmesh = \"{}.obj\"\nmesh-unit = \"mm\"\nmass-kg = {:.4}\n",
            part.description,
            part.name,
            (volume * 7850.0).clamp(0.001, 50.0)
        ),
    )
}

/// Writes `count` generated parts for `seed` into `dir`; returns their names.
pub fn write_set(dir: &Path, seed: u64, count: usize) -> std::io::Result<Vec<String>> {
    (0..count)
        .map(|k| {
            let p = generate(seed, k);
            write(dir, &p).map(|_| p.name)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::part::PartModel;

    #[test]
    fn every_generated_part_is_a_closed_solid_that_loads_like_a_users_part() {
        let dir = tempfile::tempdir().unwrap();
        let names = write_set(dir.path(), 17, 12).unwrap();
        for (k, n) in names.iter().enumerate() {
            let p = PartModel::load(dir.path(), n).unwrap();
            let g = generate(17, k);
            p.mesh.check().unwrap();
            assert!((p.mesh.volume() - g.mesh.volume()).abs() < 1e-9);
            // Sizes of hand-sized parts a 85 mm gripper could take somewhere.
            let ext: Vec<f64> = (0..3)
                .map(|a| {
                    let (lo, hi) = p
                        .mesh
                        .vertices
                        .iter()
                        .fold((f64::MAX, f64::MIN), |(l, h), v| (l.min(v[a]), h.max(v[a])));
                    hi - lo
                })
                .collect();
            assert!(ext.iter().all(|&e| e > 0.005 && e < 0.1), "{n}: {ext:?}");
        }
        // The same seed gives the same parts, another seed others.
        assert_eq!(generate(17, 4).mesh.vertices, generate(17, 4).mesh.vertices);
        assert_ne!(generate(17, 4).mesh.vertices, generate(18, 4).mesh.vertices);
    }

    #[test]
    fn a_hole_plate_has_the_volume_of_plate_minus_hole() {
        let m = hole_plate(80.0, 50.0, 8.0, [20.0, 15.0], [10.0, -8.0]);
        m.check().unwrap();
        let expect = (80.0 * 50.0 - 20.0 * 15.0) * 8.0 * 1e-9;
        assert!((m.volume() - expect).abs() < 1e-12, "{}", m.volume());
    }

    #[test]
    fn ear_clipping_covers_a_concave_polygon() {
        let l = [
            [0.0, 0.0],
            [4.0, 0.0],
            [4.0, 1.0],
            [1.0, 1.0],
            [1.0, 3.0],
            [0.0, 3.0],
        ];
        let t = ear_clip(&l).unwrap();
        assert_eq!(t.len(), 4);
        let area: f64 = t
            .iter()
            .map(|t| {
                let (a, b, c) = (l[t[0] as usize], l[t[1] as usize], l[t[2] as usize]);
                ((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])) / 2.0
            })
            .sum();
        assert!((area - 6.0).abs() < 1e-12);
    }
}
