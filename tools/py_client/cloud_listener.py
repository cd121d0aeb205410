#!/usr/bin/env python3
"""Attach to a running pickcell cell's cloud service and print every frame.

    python3 tools/py_client/cloud_listener.py --cell default [--frames N] [--timeout-s T]

It declares the same type names, sizes and alignments as shared_types (see docs/services.md), so
iceoryx2 lets it open the service; the points are read in place from shared memory (numpy views
the sample, nothing is copied). For each frame it prints the cycle id, the frame size and the
mean of the valid (non-NaN) points, in metres, base frame.
"""
import argparse
import ctypes
import sys
import time

import iceoryx2 as iox
import numpy as np


class PointXyz(ctypes.Structure):
    _fields_ = [("x", ctypes.c_float), ("y", ctypes.c_float), ("z", ctypes.c_float)]

    @staticmethod
    def type_name() -> str:
        return "pickcell::PointXyz"


class Intrinsics(ctypes.Structure):
    _fields_ = [("fx", ctypes.c_double), ("fy", ctypes.c_double), ("cx", ctypes.c_double), ("cy", ctypes.c_double)]

    @staticmethod
    def type_name() -> str:
        return "pickcell::Intrinsics"


class CloudHeader(ctypes.Structure):
    _fields_ = [
        ("cycle_id", ctypes.c_uint64),
        ("capture_ns", ctypes.c_uint64),
        ("publish_ns", ctypes.c_uint64),
        ("width", ctypes.c_uint32),
        ("height", ctypes.c_uint32),
        ("valid_points", ctypes.c_uint32),
        ("source", ctypes.c_uint32),
        ("intrinsics", Intrinsics),
        ("base_from_camera", ctypes.c_double * 16),
        ("part", ctypes.c_uint8 * 32),
    ]

    @staticmethod
    def type_name() -> str:
        return "pickcell::CloudHeader"


# The wire layout of shared_types; a mismatch would be refused by iceoryx2 anyway, but say why.
assert ctypes.sizeof(PointXyz) == 12 and ctypes.alignment(PointXyz) == 4
assert ctypes.sizeof(CloudHeader) == 232 and ctypes.alignment(CloudHeader) == 8


def open_cloud(cell: str):
    config = iox.config.default()
    config.global_cfg.prefix = iox.FileName.new(f"iox2_pc_{cell}_")
    node = iox.NodeBuilder.new().config(config).create(iox.ServiceType.Ipc)
    service = (
        node.service_builder(iox.ServiceName.new(f"pickcell/{cell}/cloud"))
        .publish_subscribe(iox.Slice[PointXyz])
        .user_header(CloudHeader)
        .open()
    )
    return node, service.subscriber_builder().create()


def frame_line(header: CloudHeader, points: np.ndarray) -> str:
    valid = points[~np.isnan(points).any(axis=1)]
    mean = valid.mean(axis=0) if len(valid) else np.array([np.nan] * 3)
    part = bytes(header.part).rstrip(b"\0").decode("utf-8", "replace") or "-"
    return (
        f"cycle_id={header.cycle_id} part={part} width={header.width} height={header.height} "
        f"points={len(points)} valid={len(valid)} header-valid={header.valid_points} "
        f"mean=({mean[0]:.4f}, {mean[1]:.4f}, {mean[2]:.4f})"
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cell", default="default", help="cell name (cell.name in cell.toml or pickcell run --cell)")
    ap.add_argument("--frames", type=int, default=0, help="stop after N frames (0 = until Ctrl-C)")
    ap.add_argument("--timeout-s", type=float, default=0, help="give up if no frame arrives for this long (0 = never)")
    args = ap.parse_args()
    deadline = time.monotonic() + 30
    while True:
        try:
            node, sub = open_cloud(args.cell)
            break
        except iox.PublishSubscribeOpenError as e:
            # The cell may still be starting.
            if time.monotonic() > deadline:
                print(f"error: cannot open pickcell/{args.cell}/cloud ({e}); is `pickcell run --cell {args.cell}` running?", file=sys.stderr)
                return 1
            time.sleep(0.1)
    seen = 0
    last = time.monotonic()
    while args.frames == 0 or seen < args.frames:
        sample = sub.receive()
        if sample is None:
            if args.timeout_s and time.monotonic() - last > args.timeout_s:
                print(f"error: no frame for {args.timeout_s} s", file=sys.stderr)
                return 1
            try:
                node.wait(iox.Duration.from_millis(2))
            except iox.NodeWaitFailure:
                break
            continue
        # Copy the 200-byte header; the points stay in shared memory.
        header = CloudHeader.from_buffer_copy(sample.user_header().contents)
        payload = sample.payload()
        n = header.width * header.height
        # The binding reports the slice length in bytes for a slice payload.
        if payload.number_of_elements not in (n, n * ctypes.sizeof(PointXyz)):
            print(f"error: frame of {payload.number_of_elements} elements/bytes does not match {header.width} x {header.height}", file=sys.stderr)
            return 1
        raw = (ctypes.c_float * (3 * n)).from_address(payload.data_ptr)
        points = np.frombuffer(raw, dtype=np.float32).reshape(n, 3)
        print(frame_line(header, points), flush=True)
        # Release the sample back to the publisher before the next receive.
        del points, raw, payload
        sample.delete()
        seen += 1
        last = time.monotonic()
    return 0


if __name__ == "__main__":
    sys.exit(main())
