#!/usr/bin/env python3
"""Writes a ROS 2 bag (rosbag2, MCAP storage) as two mmWave robots would record it, with
rosbags: per robot a sensor_msgs/PointCloud2 at 30 Hz (fields x, y, z, intensity, velocity in
the radar frame, as ti_mmwave_rospkg publishes) and a geometry_msgs/PoseStamped at 200 Hz
(mocap, world frame), and /tf_static with each radar's mount. The robots drive towards each
other along y = 2.5 m; each radar sees a few points of a box 1.5 m ahead of it.

    python make_synthetic_bag.py OUT_DIR --seconds 10
    cpml import OUT_DIR --out bag.cpmlrec \
        --robot 1=/robot1/radar/points,/robot1/pose --robot 2=/robot2/radar/points,/robot2/pose
"""

import argparse
import math

import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out")
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--start-ns", type=int, default=1_700_000_000_000_000_000)
    args = parser.parse_args()
    ts = get_typestore(Stores.ROS2_JAZZY)
    T = ts.types
    Time, Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]
    PointField, PointCloud2 = T["sensor_msgs/msg/PointField"], T["sensor_msgs/msg/PointCloud2"]
    Point, Quaternion, Pose = T["geometry_msgs/msg/Point"], T["geometry_msgs/msg/Quaternion"], T["geometry_msgs/msg/Pose"]
    PoseStamped, Vector3 = T["geometry_msgs/msg/PoseStamped"], T["geometry_msgs/msg/Vector3"]
    Transform, TransformStamped = T["geometry_msgs/msg/Transform"], T["geometry_msgs/msg/TransformStamped"]
    TFMessage = T["tf2_msgs/msg/TFMessage"]

    def stamp(ns):
        return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)

    # robot 1 from x = 1 heading +x, robot 2 from x = 5 heading −x, 0.3 m/s
    robots = {1: (1.0, 0.0, 0.3), 2: (5.0, math.pi, -0.3)}

    def where(robot, t_s):
        x0, yaw, v = robots[robot]
        return x0 + v * t_s, 2.5, yaw

    fields = [PointField(name=n, offset=4 * i, datatype=7, count=1) for i, n in enumerate(["x", "y", "z", "intensity", "velocity"])]
    rng = np.random.default_rng(7)
    with Writer(args.out, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        tf_static = w.add_connection("/tf_static", TFMessage.__msgtype__, typestore=ts)
        clouds = {r: w.add_connection(f"/robot{r}/radar/points", PointCloud2.__msgtype__, typestore=ts) for r in robots}
        poses = {r: w.add_connection(f"/robot{r}/pose", PoseStamped.__msgtype__, typestore=ts) for r in robots}
        mounts = [
            TransformStamped(
                header=Header(stamp=stamp(args.start_ns), frame_id=f"robot{r}"),
                child_frame_id=f"robot{r}/radar",
                transform=Transform(translation=Vector3(x=0.2, y=0.0, z=0.3), rotation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)),
            )
            for r in robots
        ]
        w.write(tf_static, args.start_ns, ts.serialize_cdr(TFMessage(transforms=mounts), TFMessage.__msgtype__))
        events = []
        for r in robots:
            events += [(k * 1_000_000_000 // 30 + 1_000_000 * r, "radar", r) for k in range(int(args.seconds * 30))]
            events += [(k * 5_000_000, "pose", r) for k in range(int(args.seconds * 200))]
        for offset_ns, kind, r in sorted(events):
            t_ns = args.start_ns + offset_ns
            x, y, yaw = where(r, offset_ns / 1e9)
            header = Header(stamp=stamp(t_ns), frame_id=f"robot{r}/radar" if kind == "radar" else "world")
            if kind == "pose":
                q = Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))
                msg = PoseStamped(header=header, pose=Pose(position=Point(x=x, y=y, z=0.0), orientation=q))
                w.write(poses[r], t_ns, ts.serialize_cdr(msg, PoseStamped.__msgtype__))
                continue
            n = int(rng.integers(8, 20))
            pts = np.zeros((n, 5), dtype=np.float32)
            pts[:, 0] = 1.5 + rng.normal(0, 0.05, n)  # the box face ahead, in the radar frame
            pts[:, 1] = rng.uniform(-0.3, 0.3, n)
            pts[:, 2] = rng.uniform(-0.2, 0.3, n)
            pts[:, 3] = rng.uniform(12, 30, n)
            pts[:, 4] = rng.normal(0, 0.05, n)
            msg = PointCloud2(
                header=header, height=1, width=n, fields=fields, is_bigendian=False, point_step=20,
                row_step=20 * n, data=pts.view(np.uint8).reshape(-1), is_dense=True,
            )
            w.write(clouds[r], t_ns, ts.serialize_cdr(msg, PointCloud2.__msgtype__))


if __name__ == "__main__":
    main()
