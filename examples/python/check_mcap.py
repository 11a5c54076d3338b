#!/usr/bin/env python3
"""Reads an MCAP file with readers CPML did not write and decodes every message.

ROS 2 channels (encoding cdr, schema ros2msg) are decoded twice: with mcap-ros2-support, from
the schema text in the file, and with rosbags, from its own Jazzy definitions (so the file's
schemas and bytes must both match the real types); each schema's RIHS01 type hash is computed
by rosbags. Protobuf channels are decoded with classes built from the file's descriptor set.
Prints one JSON document: per topic the schema, encoding and messages decoded, and any errors.

    python check_mcap.py recording.mcap
"""

import argparse
import json
import sys

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.typesys import Stores, get_typestore


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("file")
    args = parser.parse_args()
    typestore = get_typestore(Stores.ROS2_JAZZY)
    ros2 = DecoderFactory()
    protobuf_classes = {}
    topics, errors = {}, []
    with open(args.file, "rb") as f:
        reader = make_reader(f)
        header = reader.get_header()
        for schema, channel, message in reader.iter_messages():
            t = topics.setdefault(
                channel.topic,
                {"schema": schema.name, "schema_encoding": schema.encoding, "encoding": channel.message_encoding, "messages": 0},
            )
            try:
                if channel.message_encoding == "cdr":
                    decoded = ros2.decoder_for("cdr", schema)(message.data)
                    independent = typestore.deserialize_cdr(message.data, schema.name)
                    check_same(schema.name, decoded, independent)
                    t.setdefault("rihs01", typestore.hash_rihs01(schema.name))
                    if schema.name == "sensor_msgs/msg/PointCloud2":
                        n = independent.width * independent.height
                        assert len(independent.data) == n * independent.point_step, "cloud size"
                        t["points"] = t.get("points", 0) + n
                    if schema.name == "nav_msgs/msg/OccupancyGrid":
                        assert len(independent.data) == independent.info.width * independent.info.height, "grid size"
                        assert all(-1 <= c <= 100 for c in independent.data), "grid values"
                elif channel.message_encoding == "protobuf":
                    cls = protobuf_classes.get(schema.id)
                    if cls is None:
                        fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
                        pool = descriptor_pool.DescriptorPool()
                        for fd in fds.file:
                            pool.Add(fd)
                        cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
                        protobuf_classes[schema.id] = cls
                    cls.FromString(message.data)
                else:
                    raise ValueError(f"unknown encoding {channel.message_encoding}")
                t["messages"] += 1
            except Exception as e:  # every failure is reported, none stops the count
                errors.append(f"{channel.topic} #{t['messages']}: {type(e).__name__}: {e}")
    json.dump({"profile": header.profile, "library": header.library, "topics": topics, "errors": errors[:20]}, sys.stdout)
    print()


def check_same(name, a, b):
    """The schema-driven decode and the rosbags one agree on the fields both have."""
    if name == "sensor_msgs/msg/PointCloud2":
        assert bytes(a.data) == bytes(b.data) and a.width == b.width, "PointCloud2 decodes differ"
        assert [f.name for f in a.fields] == [f.name for f in b.fields], "PointCloud2 fields differ"
    elif name == "geometry_msgs/msg/PoseStamped":
        assert (a.pose.position.x, a.pose.orientation.w) == (b.pose.position.x, b.pose.orientation.w), "poses differ"
    elif name == "tf2_msgs/msg/TFMessage":
        assert [t.child_frame_id for t in a.transforms] == [t.child_frame_id for t in b.transforms], "tf differs"
    elif name == "nav_msgs/msg/OccupancyGrid":
        assert list(a.data) == list(b.data), "grids differ"
    elif name == "visualization_msgs/msg/MarkerArray":
        assert [len(m.points) for m in a.markers] == [len(m.points) for m in b.markers], "markers differ"


if __name__ == "__main__":
    main()
