#!/usr/bin/env python3
"""Query a running CPML fusion server's occupancy map and subscribe to its occupancy frames,
from Python, with the official ``eclipse-zenoh`` package and protobuf classes generated from the
project's ``.proto`` (proto/schema/cpml/v1/cpml.proto).

    pip install -r examples/python/requirements.txt
    cpml demo --linger 60 &                        # a live system listening on tcp/127.0.0.1:7447
    python3 examples/python/query_map.py --box 0,0,0,2,2,1
    python3 examples/python/query_map.py --point 1.0,0.5,0.3
    python3 examples/python/query_map.py --grid 0.5
    python3 examples/python/query_map.py --frames 10  # subscribe to cpml/occupancy/frame

A map query prints the same JSON document as ``cpml query --format json`` (the CI test compares
them field by field). Selector parameters are documented in docs/map.md. A hall split between
several servers (docs/regions.md) answers with one reply per server: the query asks every
queryable without consolidation and merges the replies as ``cpml query`` does.
"""

import argparse
import json
import pathlib
import sys
import tempfile
import time

import zenoh

ROOT = pathlib.Path(__file__).resolve().parents[2]
SCHEMA_DIR = ROOT / "proto" / "schema"


def load_schema():
    """Generates the protobuf classes into a temporary directory and imports them."""
    from grpc_tools import protoc

    out = pathlib.Path(tempfile.mkdtemp(prefix="cpml-proto-"))
    proto = SCHEMA_DIR / "cpml" / "v1" / "cpml.proto"
    if protoc.main(["protoc", f"-I{SCHEMA_DIR}", f"--python_out={out}", str(proto)]) != 0:
        sys.exit(f"protoc failed on {proto}")
    sys.path.insert(0, str(out))
    from cpml.v1 import cpml_pb2  # noqa: E402 (generated just now)

    return cpml_pb2


def open_session(connect):
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps("client"))
    config.insert_json5("connect/endpoints", json.dumps([connect]))
    config.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(config)


def selector_parameters(args):
    params = []
    if args.point is not None:
        params.append(f"point={args.point}")
    if args.grid is not None:
        params.append(f"grid={args.grid}")
    if args.box is not None:
        params.append(f"box={args.box}")
    if args.min_p is not None:
        params.append(f"min_p={args.min_p}")
    if args.page is not None:
        params.append(f"page={args.page}")
    if args.limit is not None:
        params.append(f"limit={args.limit}")
    return ";".join(params)


def missing_regions(reply):
    """The hall's regions no server answered for: a partial map."""
    return sorted(set(reply.hall_regions) - set(reply.regions))


def reply_json(reply):
    """The reply as the JSON document `cpml query --format json` prints."""
    doc = {
        "map_timestamp_ns": reply.map_timestamp_ns,
        "newest_frame_ns": reply.newest_frame_ns,
        "newest_frame_age_ns": reply.newest_frame_age_ns,
        "voxel_size_m": reply.voxel_size_m,
        "frames": reply.frames,
        "map_voxels": reply.map_voxels,
        "regions": sorted(reply.regions),
        "missing_regions": missing_regions(reply),
    }
    kind = reply.WhichOneof("answer")
    if kind == "voxels":
        v = reply.voxels
        doc["voxels"] = {
            "total": v.total,
            "page": v.page,
            "pages": v.pages,
            "min_probability": v.min_probability,
            "occupied_only": v.occupied_only,
            "voxels": [
                {
                    "ix": x.ix,
                    "iy": x.iy,
                    "iz": x.iz,
                    "probability": x.probability,
                    "robot_ids": list(x.robot_ids),
                    "observed_ns": x.observed_ns,
                }
                for x in v.voxels
            ],
        }
    elif kind == "point":
        p = reply.point
        doc["point"] = {
            "x_m": p.x_m,
            "y_m": p.y_m,
            "z_m": p.z_m,
            "ix": p.ix,
            "iy": p.iy,
            "iz": p.iz,
            "known": p.known,
            "occupied": p.occupied,
            "probability": p.probability,
            "robot_ids": list(p.robot_ids),
            "observed_ns": p.observed_ns,
            "age_ns": p.age_ns,
        }
    elif kind == "grid":
        g = reply.grid
        doc["grid"] = {
            "origin_x_m": g.origin_x_m,
            "origin_y_m": g.origin_y_m,
            "resolution_m": g.resolution_m,
            "width": g.width,
            "height": g.height,
            "z_min_m": g.z_min_m,
            "z_max_m": g.z_max_m,
            # one signed byte per cell: -1 unknown, else the probability in percent
            "cells": [c - 256 if c > 127 else c for c in g.cells],
        }
    else:
        doc["none"] = None
    return doc


def merge(pb, replies):
    """One answer from every server's reply (the rules of occupancy-map's merge.rs)."""
    if len(replies) == 1:
        return replies[0]
    kinds = {r.WhichOneof("answer") for r in replies}
    if len(kinds) != 1 or len({r.voxel_size_m for r in replies}) != 1:
        sys.exit("the servers answered differently")
    out = pb.OccupancyMapReply()
    newest = max(replies, key=lambda r: r.header.source_timestamp_ns)
    out.header.CopyFrom(newest.header)
    out.map_timestamp_ns = max(r.map_timestamp_ns for r in replies)
    out.newest_frame_ns = max(r.newest_frame_ns for r in replies)
    out.newest_frame_age_ns = min([r.newest_frame_age_ns for r in replies if r.frames > 0] or [0])
    out.voxel_size_m = replies[0].voxel_size_m
    out.frames = sum(r.frames for r in replies)
    out.map_voxels = sum(r.map_voxels for r in replies)
    out.regions.extend(sorted({name for r in replies for name in r.regions}))
    out.hall_regions.extend(sorted({name for r in replies for name in r.hall_regions}))
    kind = kinds.pop()
    if kind == "voxels":
        by_key, twice = {}, 0
        for r in replies:
            for v in r.voxels.voxels:
                key = (v.ix, v.iy, v.iz)
                twice += key in by_key
                if key not in by_key or v.observed_ns > by_key[key].observed_ns:
                    by_key[key] = v
        first = replies[0].voxels
        out.voxels.total = sum(r.voxels.total for r in replies) - twice
        out.voxels.page, out.voxels.pages = first.page, max(r.voxels.pages for r in replies)
        out.voxels.min_probability, out.voxels.occupied_only = first.min_probability, first.occupied_only
        out.voxels.voxels.extend(by_key[k] for k in sorted(by_key))
    elif kind == "point":
        out.point.CopyFrom(max((r.point for r in replies), key=lambda p: (p.known, p.observed_ns)))
    elif kind == "grid":
        merge_grids(out.grid, [r.grid for r in replies])
    return out


def merge_grids(out, grids):
    """Each cell the highest of the servers' cells over it, placed by cell centres."""
    first = grids[0]
    same = all((g.origin_x_m, g.origin_y_m, g.width, g.height) == (first.origin_x_m, first.origin_y_m, first.width, first.height) for g in grids)
    if not same:
        grids = [g for g in grids if g.width * g.height > 0] or [first]
    r = first.resolution_m
    x0, y0 = min(g.origin_x_m for g in grids), min(g.origin_y_m for g in grids)
    if same:
        width, height = first.width, first.height
    else:
        width = round((max(g.origin_x_m + g.width * r for g in grids) - x0) / r)
        height = round((max(g.origin_y_m + g.height * r for g in grids) - y0) / r)
    cells = [-1] * (width * height)
    for g in grids:
        for i, c in enumerate(g.cells):
            c = c - 256 if c > 127 else c
            if c < 0:
                continue
            col = int((g.origin_x_m + (i % g.width + 0.5) * r - x0) // r)
            row = int((g.origin_y_m + (i // g.width + 0.5) * r - y0) // r)
            if 0 <= col < width and 0 <= row < height:
                cells[row * width + col] = max(cells[row * width + col], c)
    out.origin_x_m, out.origin_y_m, out.resolution_m = x0, y0, r
    out.width, out.height = width, height
    out.cells = bytes(c & 0xFF for c in cells)
    out.z_min_m, out.z_max_m = min(g.z_min_m for g in grids), max(g.z_max_m for g in grids)


def query_map(session, pb, prefix, params, timeout_s):
    selector = f"{prefix}/occupancy/map" + (f"?{params}" if params else "")
    replies = []
    # every server of a split hall answers for its own regions: ask them all, keep every reply
    for reply in session.get(selector, timeout=timeout_s, target=zenoh.QueryTarget.ALL,
                             consolidation=zenoh.ConsolidationMode.NONE):
        if reply.ok is None:
            sys.exit(f"the map refused {selector}: {reply.err.payload.to_string()}")
        msg = pb.OccupancyMapReply()
        msg.ParseFromString(reply.ok.payload.to_bytes())
        replies.append(msg)
    if not replies:
        sys.exit(f"nobody answered on {selector} within {timeout_s} s")
    return merge(pb, replies)


def subscribe_frames(session, pb, prefix, count, timeout_s):
    """Receives `count` occupancy frames and prints one JSON line per frame."""
    sub = session.declare_subscriber(f"{prefix}/occupancy/frame")
    deadline = time.monotonic() + timeout_s
    received = 0
    while received < count and time.monotonic() < deadline:
        sample = sub.try_recv()
        if sample is None:
            time.sleep(0.005)
            continue
        frame = pb.OccupancyFrame()
        frame.ParseFromString(sample.payload.to_bytes())
        arrival_ns = time.time_ns()
        occupied = sum(1 for v in frame.voxels if v.probability > frame.decision_threshold)
        print(json.dumps({
            "fusion_cycle": frame.fusion_cycle,
            "voxels": len(frame.voxels),
            "occupied": occupied,
            "robots": sorted({s.robot_id for s in frame.sources}),
            "model": frame.model,
            "inference_ms": frame.latency.inference_ns / 1e6,
            "sensor_to_here_ms": (arrival_ns - frame.latency.sensor_timestamp_ns) / 1e6,
        }))
        received += 1
    sub.undeclare()
    if received < count:
        sys.exit(f"received {received} of {count} occupancy frames within {timeout_s} s")


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--connect", default="tcp/127.0.0.1:7447", help="Zenoh endpoint of the system")
    parser.add_argument("--prefix", default="cpml", help="key expression prefix")
    parser.add_argument("--box", help="X0,Y0,Z0,X1,Y1,Z1 in metres, lower corner first")
    parser.add_argument("--point", help="X,Y,Z in metres")
    parser.add_argument("--grid", help="2-D grid cell side, metres")
    parser.add_argument("--min-p", help="voxel lists: minimum probability")
    parser.add_argument("--page", help="voxel lists: page, from 0")
    parser.add_argument("--limit", help="voxel lists: voxels per page")
    parser.add_argument("--frames", type=int, help="instead: subscribe and print this many occupancy frames")
    parser.add_argument("--timeout", type=float, default=5.0, help="seconds")
    args = parser.parse_args()

    zenoh.init_log_from_env_or("error")
    pb = load_schema()
    with open_session(args.connect) as session:
        if args.frames:
            subscribe_frames(session, pb, args.prefix, args.frames, args.timeout)
        else:
            reply = query_map(session, pb, args.prefix, selector_parameters(args), args.timeout)
            print(json.dumps(reply_json(reply), indent=2, sort_keys=True))


if __name__ == "__main__":
    main()
