#!/usr/bin/env python3
"""The peer pose estimator: Open3D's global registration pipeline, as a user would set it up.

FPFH features + RANSAC on feature correspondences + point-to-plane ICP (Open3D's "global
registration" tutorial), with the floor plane removed and the scene cropped to the bin first, which
a bin-picking user would add. It reads a manifest (JSON list of {id, cloud, mesh, mesh_scale}) and
prints one JSON line per frame: {"id", "pose": 16 numbers row-major base_from_part or null,
"time_s", "fitness"}. Time covers everything after the files are read (the model's features are
computed once per mesh and not timed, like pickcell's per-part model preparation).

    python3 tools/peer/fpfh_ransac_icp.py manifest.json
"""
import json
import sys
import time

import numpy as np
import open3d as o3d

VOXEL = 0.003  # m: the downsampling, FPFH and RANSAC scale
BIN_HALF = (0.25, 0.20)  # the bin's inner floor, m


def features(pcd):
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.5 * VOXEL, max_nn=30))
    f = o3d.pipelines.registration.compute_fpfh_feature(
        pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * VOXEL, max_nn=100))
    return f


def model_cloud(path, scale):
    mesh = o3d.io.read_triangle_mesh(path)
    mesh.scale(scale, center=(0.0, 0.0, 0.0))
    mesh.compute_triangle_normals()
    pcd = mesh.sample_points_uniformly(number_of_points=6000, use_triangle_normal=True)
    down = pcd.voxel_down_sample(VOXEL)
    return down, features(down)


def scene_cloud(path):
    pcd = o3d.io.read_point_cloud(path, remove_nan_points=True, remove_infinite_points=True)
    pts = np.asarray(pcd.points)
    keep = (np.abs(pts[:, 0]) < BIN_HALF[0]) & (np.abs(pts[:, 1]) < BIN_HALF[1]) & (pts[:, 2] > 0.002)
    pcd = pcd.select_by_index(np.nonzero(keep)[0])
    return pcd


def register(model, model_f, scene):
    down = scene.voxel_down_sample(VOXEL)
    down_f = features(down)
    reg = o3d.pipelines.registration
    ransac = reg.registration_ransac_based_on_feature_matching(
        model, down, model_f, down_f, True, 1.5 * VOXEL,
        reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
         reg.CorrespondenceCheckerBasedOnDistance(1.5 * VOXEL)],
        reg.RANSACConvergenceCriteria(100000, 0.999))
    fine = scene.voxel_down_sample(0.001)
    fine.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.004, max_nn=30))
    icp = reg.registration_icp(model, fine, 0.4 * VOXEL * 2, ransac.transformation,
                               reg.TransformationEstimationPointToPlane())
    return icp


def main():
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    frames = json.load(open(sys.argv[1]))
    models = {}
    for f in frames:
        key = (f["mesh"], f["mesh_scale"])
        if key not in models:
            models[key] = model_cloud(f["mesh"], f["mesh_scale"])
        model, model_f = models[key]
        scene = scene_cloud(f["cloud"])
        t0 = time.perf_counter()
        if len(scene.points) < 50:
            print(json.dumps({"id": f["id"], "pose": None, "time_s": time.perf_counter() - t0}))
            continue
        r = register(model, model_f, scene)
        dt = time.perf_counter() - t0
        pose = r.transformation.reshape(-1).tolist() if r.fitness > 0 else None
        print(json.dumps({"id": f["id"], "pose": pose, "time_s": dt, "fitness": r.fitness}), flush=True)


if __name__ == "__main__":
    main()
