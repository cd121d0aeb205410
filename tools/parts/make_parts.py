#!/usr/bin/env python3
"""Writes the shipped part meshes (config/parts/*.obj) as extruded polygons, in millimetres.

The meshes are data: the cell reads them like any CAD export. This script only documents how they
were made and lets anyone regenerate them; a new part type needs only an OBJ file and a settings
file, not this script.
"""
import math
import pathlib
import sys


def area2(poly):
    return sum(poly[i][0] * poly[(i + 1) % len(poly)][1] - poly[(i + 1) % len(poly)][0] * poly[i][1]
               for i in range(len(poly)))


def ear_clip(poly):
    """Triangulates a simple counter-clockwise polygon; returns index triples."""
    idx = list(range(len(poly)))
    tris = []

    def inside(p, a, b, c):
        def s(p1, p2, p3):
            return (p1[0] - p3[0]) * (p2[1] - p3[1]) - (p2[0] - p3[0]) * (p1[1] - p3[1])
        d1, d2, d3 = s(p, a, b), s(p, b, c), s(p, c, a)
        return d1 >= 0 and d2 >= 0 and d3 >= 0

    while len(idx) > 3:
        for k in range(len(idx)):
            i0, i1, i2 = idx[k - 1], idx[k], idx[(k + 1) % len(idx)]
            a, b, c = poly[i0], poly[i1], poly[i2]
            if (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]) <= 1e-12:
                continue
            if any(inside(poly[j], a, b, c) for j in idx if j not in (i0, i1, i2)):
                continue
            tris.append((i0, i1, i2))
            idx.pop(k)
            break
        else:
            raise ValueError("polygon is not simple")
    tris.append(tuple(idx))
    return tris


def extrude(poly, z0, z1):
    if area2(poly) < 0:
        poly = poly[::-1]
    n = len(poly)
    verts = [(x, y, z0) for x, y in poly] + [(x, y, z1) for x, y in poly]
    faces = []
    for a, b, c in ear_clip(poly):
        faces.append((a + n, b + n, c + n))  # top, +z
        faces.append((c, b, a))  # bottom, -z
    for i in range(n):
        j = (i + 1) % n
        faces.append((i, j, j + n))
        faces.append((i, j + n, i + n))
    return verts, faces


def write_obj(path, verts, faces, comment):
    with open(path, "w") as f:
        f.write(f"# {comment}\n# units: millimetres\n")
        for v in verts:
            f.write("v %.6f %.6f %.6f\n" % v)
        for a, b, c in faces:
            f.write(f"f {a + 1} {b + 1} {c + 1}\n")


def rect(x0, y0, x1, y1):
    return [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]


PARTS = {
    "calibration-block": (rect(-40, -30, 40, 30), -20, 20, "cuboid calibration block 80 x 60 x 40 mm (paper Fig. 12)"),
    "shaft": ([(-50, -10), (50, -10), (50, -18), (75, -18), (75, 18), (50, 18), (50, 10), (-50, 10)], -8, 8,
              "elongated part with a head at one end: symmetric about its long axis, not about its lateral axis (paper Fig. 8a)"),
    "l-bracket": ([(-20, -20), (40, -20), (40, -14), (-14, -14), (-14, 30), (-20, 30)], -20, 20,
                  "L-bracket, legs 60 and 50 mm, 6 mm plate, 40 mm wide"),
    "hex-prism": ([(23.094 * math.cos(k * math.pi / 3), 23.094 * math.sin(k * math.pi / 3)) for k in range(6)], -10, 10,
                  "hexagonal prism, 40 mm across flats, 20 mm thick"),
    "u-channel": ([(-30, 0), (30, 0), (30, 25), (24, 25), (24, 6), (-24, 6), (-24, 25), (-30, 25)], -40, 40,
                  "U-channel, 60 wide, 25 tall, 6 mm walls, 80 mm long"),
    "wedge": ([(-20, -10), (40, -10), (-20, 20)], -20, 20, "right-angled wedge, legs 60 and 30 mm, 40 mm wide"),
}

if __name__ == "__main__":
    out = pathlib.Path(sys.argv[1] if len(sys.argv) > 1 else "config/parts")
    for name, (poly, z0, z1, comment) in PARTS.items():
        v, f = extrude(poly, z0, z1)
        write_obj(out / f"{name}.obj", v, f, comment)
        print(f"{name}: {len(v)} vertices, {len(f)} triangles")
