#!/usr/bin/env python3
"""Subscribes to a ROS 2 topic the way a node running rmw_zenoh would, with nothing from CPML:
the key expression is built from rmw_zenoh's rule (<domain>/<topic>/<DDS type>/<RIHS01 hash>,
the hash computed by rosbags), payloads are decoded by rosbags' CDR deserializer, the
attachment (sequence number, source timestamp, publisher GID) is parsed as rmw_zenoh's design
document specifies, and the publisher's liveliness token is looked up in the ROS graph.
Prints one JSON line per message.

    python ros2_subscribe.py --connect tcp/127.0.0.1:7447 --topic /map \
        --type nav_msgs/msg/OccupancyGrid --count 3
"""

import argparse
import json
import struct
import sys
import time

import zenoh
from rosbags.typesys import Stores, get_typestore


def dds_name(msgtype):
    package, kind, name = msgtype.split("/")
    return f"{package}::{kind}::dds_::{name}_"


def summary(msgtype, m):
    if msgtype == "nav_msgs/msg/OccupancyGrid":
        cells = [int(c) for c in m.data]
        return {
            "width": int(m.info.width),
            "height": int(m.info.height),
            "resolution": float(m.info.resolution),
            "frame_id": m.header.frame_id,
            "known": sum(c >= 0 for c in cells),
            "occupied": sum(c >= 50 for c in cells),
            "valid": len(cells) == m.info.width * m.info.height and all(-1 <= c <= 100 for c in cells),
        }
    if msgtype == "geometry_msgs/msg/PoseStamped":
        p = m.pose.position
        return {"x": float(p.x), "y": float(p.y), "frame_id": m.header.frame_id}
    if msgtype == "sensor_msgs/msg/PointCloud2":
        return {"points": int(m.width * m.height), "fields": [f.name for f in m.fields], "frame_id": m.header.frame_id}
    return {}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--connect", required=True)
    parser.add_argument("--topic", required=True)
    parser.add_argument("--type", required=True, dest="msgtype")
    parser.add_argument("--domain", type=int, default=0)
    parser.add_argument("--count", type=int, default=1)
    parser.add_argument("--timeout", type=float, default=30.0)
    args = parser.parse_args()
    typestore = get_typestore(Stores.ROS2_JAZZY)
    type_hash = typestore.hash_rihs01(args.msgtype)
    key = f"{args.domain}/{args.topic.strip('/')}/{dds_name(args.msgtype)}/{type_hash}"
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([args.connect]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    with zenoh.open(conf) as session:
        # the publisher in the ROS graph: an MP token naming this topic, type and hash
        mangled = args.topic.replace("/", "%")
        tokens = [
            str(r.ok.key_expr)
            for r in session.liveliness().get(f"@ros2_lv/{args.domain}/**", timeout=5.0)
            if r.ok is not None
        ]
        publishers = [t for t in tokens if f"/MP/" in t and f"/{mangled}/{dds_name(args.msgtype)}/{type_hash}/" in t]
        nodes = [t for t in tokens if "/NN/" in t]
        subscriber = session.declare_subscriber(key)
        deadline = time.monotonic() + args.timeout
        got = 0
        while got < args.count:
            left = deadline - time.monotonic()
            if left <= 0:
                sys.exit(f"timed out after {got} of {args.count} messages on {key}")
            sample = subscriber.try_recv()
            if sample is None:
                time.sleep(0.01)
                continue
            payload = bytes(sample.payload.to_bytes())
            message = typestore.deserialize_cdr(payload, args.msgtype)
            attachment = bytes(sample.attachment.to_bytes()) if sample.attachment is not None else b""
            if len(attachment) != 33 or attachment[16] != 16:
                sys.exit(f"attachment of {len(attachment)} bytes is not rmw_zenoh's (seq, timestamp, 16-byte GID)")
            seq, source_ns = struct.unpack_from("<qq", attachment)
            out = {
                "key": str(sample.key_expr),
                "seq": seq,
                "source_timestamp_ns": source_ns,
                "gid": attachment[17:].hex(),
                "stamp_ns": int(message.header.stamp.sec) * 1_000_000_000 + int(message.header.stamp.nanosec),
                "publisher_tokens": publishers,
                "node_tokens": nodes,
            }
            out.update(summary(args.msgtype, message))
            print(json.dumps(out), flush=True)
            got += 1


if __name__ == "__main__":
    main()
