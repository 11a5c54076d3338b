//! CPML's messages as ROS 2 messages: what the MCAP export and the live rmw_zenoh
//! publication both send, so a bag and a live topic look the same.

use cpml_proto::v1;
use occupancy_map::{MapQuery, OccupancyMap};

use crate::msgs::{
    datatype, Header, Marker, MarkerArray, OccupancyGrid, PointCloud2, PointField, Pose, PoseStamped, Time,
    TransformStamped,
};

/// The world frame every pose and map is in (REP 105's fixed frame).
pub const WORLD_FRAME: &str = "world";

/// `robot<N>` and `robot<N>/radar`.
pub fn robot_frames(robot: u32) -> (String, String) {
    (format!("robot{robot}"), format!("robot{robot}/radar"))
}

/// A quaternion (x, y, z, w) for a rotation of `yaw_rad` about z.
pub fn yaw_quaternion(yaw_rad: f64) -> [f64; 4] {
    let h = yaw_rad / 2.0;
    [0.0, 0.0, h.sin(), h.cos()]
}

/// A robot's pose in the world frame at `stamp_ns`.
pub fn pose_stamped(p: &v1::Pose, stamp_ns: i64) -> PoseStamped {
    PoseStamped {
        header: Header::new(stamp_ns, WORLD_FRAME),
        pose: Pose { position: [p.x_m, p.y_m, p.z_m], orientation: [p.qx, p.qy, p.qz, p.qw] },
    }
}

/// The transform world → `robot<N>` of a pose.
pub fn pose_transform(robot: u32, p: &PoseStamped) -> TransformStamped {
    TransformStamped {
        header: p.header.clone(),
        child_frame_id: robot_frames(robot).0,
        translation: p.pose.position,
        rotation: p.pose.orientation,
    }
}

/// The transform `robot<N>` → `robot<N>/radar` of a mount.
pub fn mount_transform(robot: u32, m: &v1::RadarMount, stamp_ns: i64) -> TransformStamped {
    let (robot_frame, radar_frame) = robot_frames(robot);
    TransformStamped {
        header: Header::new(stamp_ns, robot_frame),
        child_frame_id: radar_frame,
        translation: [m.x_m.into(), m.y_m.into(), m.z_m.into()],
        rotation: yaw_quaternion(m.yaw_rad.into()),
    }
}

fn voxel_centres(frame: &v1::OccupancyFrame) -> impl Iterator<Item = ([f64; 3], f32)> + '_ {
    let v = f64::from(frame.voxel_size_m);
    let centre = move |i: i32| (f64::from(i) + 0.5) * v;
    frame.voxels.iter().map(move |x| ([centre(x.ix), centre(x.iy), centre(x.iz)], x.probability))
}

/// Red for certain, yellow for barely occupied.
fn probability_colour(p: f32) -> [f32; 4] {
    let t = ((p - 0.5) * 2.0).clamp(0.0, 1.0);
    [1.0, 1.0 - t, 0.0, 0.8]
}

/// A frame's occupied voxels as cubes coloured by probability (after a marker that clears
/// the previous frame's).
pub fn voxel_markers(frame: &v1::OccupancyFrame, stamp_ns: i64) -> MarkerArray {
    let v = f64::from(frame.voxel_size_m);
    let header = Header::new(stamp_ns, WORLD_FRAME);
    let (points, colors) = voxel_centres(frame).map(|(c, p)| (c, probability_colour(p))).unzip();
    let cubes = Marker {
        header: header.clone(),
        ns: "occupancy".into(),
        kind: Marker::CUBE_LIST,
        action: Marker::ADD,
        pose: Pose { orientation: [0.0, 0.0, 0.0, 1.0], ..Default::default() },
        scale: [v; 3],
        color: [1.0, 0.0, 0.0, 0.8],
        points,
        colors,
        ..Default::default()
    };
    let clear = Marker { header, ns: "occupancy".into(), action: Marker::DELETEALL, ..Default::default() };
    MarkerArray { markers: vec![clear, cubes] }
}

/// A frame's occupied voxels as a point cloud in the world frame: voxel centres (`x`, `y`,
/// `z`, FLOAT32) and their `probability` (FLOAT32).
pub fn voxel_cloud(frame: &v1::OccupancyFrame, stamp_ns: i64) -> PointCloud2 {
    let fields = ["x", "y", "z", "probability"]
        .iter()
        .enumerate()
        .map(|(i, n)| PointField { name: (*n).into(), offset: 4 * i as u32, datatype: datatype::FLOAT32, count: 1 })
        .collect();
    let mut data = Vec::with_capacity(16 * frame.voxels.len());
    for ([x, y, z], p) in voxel_centres(frame) {
        for v in [x as f32, y as f32, z as f32, p] {
            data.extend_from_slice(&v.to_le_bytes());
        }
    }
    let n = frame.voxels.len() as u32;
    PointCloud2 {
        header: Header::new(stamp_ns, WORLD_FRAME),
        height: 1,
        width: n,
        fields,
        is_bigendian: false,
        point_step: 16,
        row_step: 16 * n,
        data,
        is_dense: true,
    }
}

/// The map's 2-D grid (voxel-sized cells over its extent; each cell the most occupied voxel
/// of its column, nav2's 0..100 and −1 unknown), `None` for an empty map.
pub fn occupancy_grid(map: &OccupancyMap, stamp_ns: i64) -> Option<OccupancyGrid> {
    map.bounds()?;
    let query = MapQuery::Grid { region: None, resolution_m: map.voxel_m() };
    let reply = occupancy_map::query::answer(map, &query, stamp_ns).ok()?;
    let Some(v1::occupancy_map_reply::Answer::Grid(g)) = reply.answer else { return None };
    Some(OccupancyGrid {
        header: Header::new(stamp_ns, WORLD_FRAME),
        map_load_time: Time::from_ns(stamp_ns),
        resolution_m: g.resolution_m,
        width: g.width,
        height: g.height,
        origin: Pose { position: [g.origin_x_m, g.origin_y_m, 0.0], orientation: [0.0, 0.0, 0.0, 1.0] },
        data: g.cells.iter().map(|c| *c as i8).collect(),
    })
}
