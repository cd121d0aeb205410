#!/usr/bin/env python3
"""A minimal planner process in Python: anything that speaks the planner's services can be the
cell's planner (docs/services.md, "A planner process"), swapped in while the cell runs:

    pickcell swap planner --exe tools/py_client/minimal_planner.py

For every verdict it publishes one plan: for an accepted verdict a straight-down approach to the
detection's origin (100 mm above, at it, 100 mm above again), without collision checks or Monte
Carlo (trials = 0: it claims nothing about success); for a refused one "no plan". It sends a
heartbeat every 100 ms and exits on SIGTERM. The supervisor appends `--cell NAME --config FILE
[--set K=V ...] --generation G`; only the cell and the generation are used here.
"""
import argparse
import ctypes
import os
import signal
import sys
import time

import iceoryx2 as iox


def typed(name):
    """A ctypes structure carrying its iceoryx2 type name (as shared_types declares it)."""

    def wrap(cls):
        cls.type_name = staticmethod(lambda: name)
        return cls

    return wrap


@typed("pickcell::StageStamp")
class StageStamp(ctypes.Structure):
    _fields_ = [(n, ctypes.c_uint64) for n in ("cycle_id", "capture_ns", "start_ns", "end_ns")]


@typed("pickcell::Detection")
class Detection(ctypes.Structure):
    _fields_ = [
        ("base_from_part", ctypes.c_double * 16),
        ("rho_m", ctypes.c_double),
        ("filtered_fraction", ctypes.c_double),
        ("sigma_position_m", ctypes.c_double),
        ("sigma_rotation_rad", ctypes.c_double),
        ("candidates_tried", ctypes.c_uint32),
        ("flags", ctypes.c_uint32),
    ]


@typed("pickcell::Verdict")
class Verdict(ctypes.Structure):
    _fields_ = [
        ("stamp", StageStamp),
        ("part", ctypes.c_uint8 * 32),
        ("verdict", ctypes.c_uint32),
        ("reason", ctypes.c_uint32),
        ("detection", Detection),
        ("dissimilarity", ctypes.c_double),
        ("sigma_position_m", ctypes.c_double),
        ("sigma_rotation_rad", ctypes.c_double),
        ("judged", ctypes.c_uint32),
        ("accepted", ctypes.c_uint32),
        ("probability", ctypes.c_double),
        ("accepted_mask", ctypes.c_uint32),
        ("reserved", ctypes.c_uint32),
    ]


@typed("pickcell::Waypoint")
class Waypoint(ctypes.Structure):
    _fields_ = [
        ("base_from_tool", ctypes.c_double * 16),
        ("t_s", ctypes.c_double),
        ("gripper_width_m", ctypes.c_double),
        ("phase", ctypes.c_uint32),
        ("reserved", ctypes.c_uint32),
    ]


@typed("pickcell::Plan")
class Plan(ctypes.Structure):
    _fields_ = [
        ("stamp", StageStamp),
        ("part", ctypes.c_uint8 * 32),
        ("planner_id", ctypes.c_uint32),
        ("reason", ctypes.c_uint32),
        ("generation", ctypes.c_uint64),
        ("p_fail", ctypes.c_double),
        ("trials", ctypes.c_uint32),
        ("plans_evaluated", ctypes.c_uint32),
        ("sigma_position_m", ctypes.c_double),
        ("sigma_rotation_rad", ctypes.c_double),
        ("waypoint_count", ctypes.c_uint32),
        ("detection", ctypes.c_uint32),
        ("waypoints", Waypoint * 64),
        ("base_from_part", ctypes.c_double * 16),
    ]


@typed("pickcell::Heartbeat")
class Heartbeat(ctypes.Structure):
    _fields_ = [
        ("t_ns", ctypes.c_uint64),
        ("seq", ctypes.c_uint64),
        ("last_cycle_id", ctypes.c_uint64),
        ("stage", ctypes.c_uint32),
        ("pid", ctypes.c_uint32),
        ("name", ctypes.c_uint8 * 32),
    ]


# The wire layout of shared_types (docs/services.md); iceoryx2 refuses a mismatch anyway.
for t, size in ((Verdict, 288), (Plan, 9976), (Heartbeat, 64), (Waypoint, 152)):
    assert ctypes.sizeof(t) == size and ctypes.alignment(t) == 8, t

ACCEPT, PLANNER = 1, 4
REASON_NONE, REASON_NO_PLAN = 0, 8
APPROACH, GRASP, EXTRACTION = 1, 2, 3


def plan_for(v: Verdict, generation: int, start_ns: int) -> Plan:
    p = Plan()
    p.stamp.cycle_id, p.stamp.capture_ns, p.stamp.start_ns = v.stamp.cycle_id, v.stamp.capture_ns, start_ns
    p.part = v.part
    p.planner_id = os.getpid()
    p.generation = generation
    p.p_fail = float("nan")
    p.sigma_position_m, p.sigma_rotation_rad = v.sigma_position_m, v.sigma_rotation_rad
    p.base_from_part = v.detection.base_from_part
    if v.verdict != ACCEPT:
        p.reason = REASON_NO_PLAN
    else:
        p.reason = REASON_NONE
        o = v.detection.base_from_part
        for k, (dz, t_s, phase) in enumerate(((0.1, 0.0, APPROACH), (0.0, 1.0, GRASP), (0.1, 2.0, EXTRACTION))):
            w = p.waypoints[k]
            # Tool z pointing down over the part's origin.
            w.base_from_tool = (ctypes.c_double * 16)(1, 0, 0, o[3], 0, -1, 0, o[7], 0, 0, -1, o[11] + dz, 0, 0, 0, 1)
            w.t_s, w.gripper_width_m, w.phase = t_s, 0.085, phase
        p.waypoint_count = 3
    p.stamp.end_ns = time.monotonic_ns()
    return p


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cell", required=True)
    ap.add_argument("--generation", type=int, default=1)
    args, _ = ap.parse_known_args()
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    config = iox.config.default()
    config.global_cfg.prefix = iox.FileName.new(f"iox2_pc_{args.cell}_")
    node = iox.NodeBuilder.new().config(config).create(iox.ServiceType.Ipc)

    def service(name, t):
        return node.service_builder(iox.ServiceName.new(f"pickcell/{args.cell}/{name}")).publish_subscribe(t).open()

    verdicts = service("verdicts", Verdict).subscriber_builder().create()
    plans = service("plans", Plan).publisher_builder().create()
    beats = service("heartbeat", Heartbeat).publisher_builder().create()
    hb = Heartbeat(stage=PLANNER, pid=os.getpid())
    hb.name = (ctypes.c_uint8 * 32)(*b"py-minimal-planner")
    next_beat = 0
    print(f"minimal planner up: cell {args.cell}, generation {args.generation}", file=sys.stderr, flush=True)
    while not stop:
        now = time.monotonic_ns()
        if now >= next_beat:
            hb.t_ns, hb.seq = now, hb.seq + 1
            beats.send_copy(hb)
            next_beat = now + 100_000_000
        sample = verdicts.receive()
        if sample is None:
            try:
                node.wait(iox.Duration.from_millis(2))
            except iox.NodeWaitFailure:
                break
            continue
        start = time.monotonic_ns()
        v = Verdict.from_buffer_copy(sample.payload().contents)
        sample.delete()
        hb.last_cycle_id = v.stamp.cycle_id
        plans.send_copy(plan_for(v, args.generation, start))
    return 0


if __name__ == "__main__":
    sys.exit(main())
