//! The ROS 2 messages CPML exchanges, with their CDR encoding (field order and types as in
//! [`crate::types::DEFINITIONS`]). Nested types that only ever carry one value here (a
//! quaternion, a colour) are plain arrays.

use crate::cdr::{CdrError, CdrReader, CdrWriter};

/// A message with a CDR encoding.
pub trait RosMessage: Sized {
    /// `package/msg/Name`.
    const TYPE: &'static str;
    /// Writes the fields.
    fn write(&self, w: &mut CdrWriter);
    /// Reads the fields.
    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError>;

    /// The CDR payload.
    fn to_cdr(&self) -> Vec<u8> {
        let mut w = CdrWriter::new();
        self.write(&mut w);
        w.finish()
    }

    /// Decodes a whole CDR payload.
    fn from_cdr(bytes: &[u8]) -> Result<Self, CdrError> {
        let mut r = CdrReader::new(bytes)?;
        let m = Self::read(&mut r)?;
        r.finish()?;
        Ok(m)
    }
}

/// `builtin_interfaces/msg/Time` (also `Duration`, which has the same fields).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Time {
    /// Seconds.
    pub sec: i32,
    /// Nanoseconds, 0..1e9.
    pub nanosec: u32,
}

impl Time {
    /// From ns since the Unix epoch (or any epoch); out-of-range seconds saturate.
    pub fn from_ns(ns: i64) -> Time {
        let sec = ns.div_euclid(1_000_000_000);
        Time {
            sec: sec.clamp(i64::from(i32::MIN), i64::from(i32::MAX)) as i32,
            nanosec: ns.rem_euclid(1_000_000_000) as u32,
        }
    }

    /// ns since the epoch.
    pub fn to_ns(self) -> i64 {
        i64::from(self.sec) * 1_000_000_000 + i64::from(self.nanosec)
    }

    fn write(&self, w: &mut CdrWriter) {
        w.i32(self.sec);
        w.u32(self.nanosec);
    }

    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        Ok(Time { sec: r.i32()?, nanosec: r.u32()? })
    }
}

/// `std_msgs/msg/Header`.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Header {
    /// When.
    pub stamp: Time,
    /// The frame the data is in.
    pub frame_id: String,
}

impl Header {
    /// A header at `stamp_ns` in `frame_id`.
    pub fn new(stamp_ns: i64, frame_id: impl Into<String>) -> Header {
        Header { stamp: Time::from_ns(stamp_ns), frame_id: frame_id.into() }
    }

    fn write(&self, w: &mut CdrWriter) {
        self.stamp.write(w);
        w.string(&self.frame_id);
    }

    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        Ok(Header { stamp: Time::read(r)?, frame_id: r.string()? })
    }
}

fn write_f64s(w: &mut CdrWriter, v: &[f64]) {
    v.iter().for_each(|x| w.f64(*x));
}

fn read_f64s<const N: usize>(r: &mut CdrReader<'_>) -> Result<[f64; N], CdrError> {
    let mut out = [0.0; N];
    for x in &mut out {
        *x = r.f64()?;
    }
    Ok(out)
}

/// `geometry_msgs/msg/Pose`: position (x, y, z) and orientation (x, y, z, w).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Pose {
    /// Metres.
    pub position: [f64; 3],
    /// Unit quaternion x, y, z, w.
    pub orientation: [f64; 4],
}

impl Pose {
    fn write(&self, w: &mut CdrWriter) {
        write_f64s(w, &self.position);
        write_f64s(w, &self.orientation);
    }

    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        Ok(Pose { position: read_f64s(r)?, orientation: read_f64s(r)? })
    }
}

/// `geometry_msgs/msg/PoseStamped`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PoseStamped {
    /// Stamp and frame.
    pub header: Header,
    /// The pose.
    pub pose: Pose,
}

impl RosMessage for PoseStamped {
    const TYPE: &'static str = "geometry_msgs/msg/PoseStamped";

    fn write(&self, w: &mut CdrWriter) {
        self.header.write(w);
        self.pose.write(w);
    }

    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        Ok(PoseStamped { header: Header::read(r)?, pose: Pose::read(r)? })
    }
}

/// `geometry_msgs/msg/TransformStamped`: `child_frame_id` in `header.frame_id`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct TransformStamped {
    /// Stamp and parent frame.
    pub header: Header,
    /// The child frame.
    pub child_frame_id: String,
    /// Metres.
    pub translation: [f64; 3],
    /// Unit quaternion x, y, z, w.
    pub rotation: [f64; 4],
}

impl RosMessage for TransformStamped {
    const TYPE: &'static str = "geometry_msgs/msg/TransformStamped";

    fn write(&self, w: &mut CdrWriter) {
        self.header.write(w);
        w.string(&self.child_frame_id);
        write_f64s(w, &self.translation);
        write_f64s(w, &self.rotation);
    }

    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        Ok(TransformStamped {
            header: Header::read(r)?,
            child_frame_id: r.string()?,
            translation: read_f64s(r)?,
            rotation: read_f64s(r)?,
        })
    }
}

/// `tf2_msgs/msg/TFMessage`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct TfMessage {
    /// The transforms.
    pub transforms: Vec<TransformStamped>,
}

impl RosMessage for TfMessage {
    const TYPE: &'static str = "tf2_msgs/msg/TFMessage";

    fn write(&self, w: &mut CdrWriter) {
        w.len(self.transforms.len());
        self.transforms.iter().for_each(|t| t.write(w));
    }

    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        // a transform takes at least 8 (stamp) + 4 + 4 (strings) + 56 bytes
        let n = r.len(72)?;
        Ok(TfMessage { transforms: (0..n).map(|_| TransformStamped::read(r)).collect::<Result<_, _>>()? })
    }
}

/// `sensor_msgs/msg/PointField` datatypes.
pub mod datatype {
    /// `INT8`.
    pub const INT8: u8 = 1;
    /// `UINT8`.
    pub const UINT8: u8 = 2;
    /// `INT16`.
    pub const INT16: u8 = 3;
    /// `UINT16`.
    pub const UINT16: u8 = 4;
    /// `INT32`.
    pub const INT32: u8 = 5;
    /// `UINT32`.
    pub const UINT32: u8 = 6;
    /// `FLOAT32`.
    pub const FLOAT32: u8 = 7;
    /// `FLOAT64`.
    pub const FLOAT64: u8 = 8;

    /// Bytes of one value, `None` for an unknown datatype.
    pub fn size(datatype: u8) -> Option<u32> {
        Some(match datatype {
            INT8 | UINT8 => 1,
            INT16 | UINT16 => 2,
            INT32 | UINT32 | FLOAT32 => 4,
            FLOAT64 => 8,
            _ => return None,
        })
    }

    /// The datatype's constant name.
    pub fn name(datatype: u8) -> &'static str {
        ["?", "INT8", "UINT8", "INT16", "UINT16", "INT32", "UINT32", "FLOAT32", "FLOAT64"]
            .get(usize::from(datatype))
            .copied()
            .unwrap_or("?")
    }
}

/// `sensor_msgs/msg/PointField`.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct PointField {
    /// Field name.
    pub name: String,
    /// Byte offset in a point.
    pub offset: u32,
    /// One of [`datatype`].
    pub datatype: u8,
    /// Values.
    pub count: u32,
}

/// `sensor_msgs/msg/PointCloud2`.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct PointCloud2 {
    /// Stamp and frame.
    pub header: Header,
    /// Rows (1 for an unordered cloud).
    pub height: u32,
    /// Points per row.
    pub width: u32,
    /// The layout of a point.
    pub fields: Vec<PointField>,
    /// Byte order of `data`.
    pub is_bigendian: bool,
    /// Bytes per point.
    pub point_step: u32,
    /// Bytes per row.
    pub row_step: u32,
    /// The points.
    pub data: Vec<u8>,
    /// No invalid points.
    pub is_dense: bool,
}

impl RosMessage for PointCloud2 {
    const TYPE: &'static str = "sensor_msgs/msg/PointCloud2";

    fn write(&self, w: &mut CdrWriter) {
        self.header.write(w);
        w.u32(self.height);
        w.u32(self.width);
        w.len(self.fields.len());
        for f in &self.fields {
            w.string(&f.name);
            w.u32(f.offset);
            w.u8(f.datatype);
            w.u32(f.count);
        }
        w.bool(self.is_bigendian);
        w.u32(self.point_step);
        w.u32(self.row_step);
        w.bytes(&self.data);
        w.bool(self.is_dense);
    }

    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        let header = Header::read(r)?;
        let (height, width) = (r.u32()?, r.u32()?);
        let n = r.len(13)?;
        let fields = (0..n)
            .map(|_| Ok(PointField { name: r.string()?, offset: r.u32()?, datatype: r.u8()?, count: r.u32()? }))
            .collect::<Result<_, CdrError>>()?;
        Ok(PointCloud2 {
            header,
            height,
            width,
            fields,
            is_bigendian: r.bool()?,
            point_step: r.u32()?,
            row_step: r.u32()?,
            data: r.bytes()?.to_vec(),
            is_dense: r.bool()?,
        })
    }
}

/// `nav_msgs/msg/OccupancyGrid` (nav2's convention: 0..100 occupied probability, −1 unknown).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct OccupancyGrid {
    /// Stamp and frame.
    pub header: Header,
    /// When the map was made.
    pub map_load_time: Time,
    /// Metres per cell.
    pub resolution_m: f32,
    /// Columns (x).
    pub width: u32,
    /// Rows (y).
    pub height: u32,
    /// The corner of cell (0, 0).
    pub origin: Pose,
    /// Row-major cells.
    pub data: Vec<i8>,
}

impl RosMessage for OccupancyGrid {
    const TYPE: &'static str = "nav_msgs/msg/OccupancyGrid";

    fn write(&self, w: &mut CdrWriter) {
        self.header.write(w);
        self.map_load_time.write(w);
        w.f32(self.resolution_m);
        w.u32(self.width);
        w.u32(self.height);
        self.origin.write(w);
        w.len(self.data.len());
        self.data.iter().for_each(|c| w.i8(*c));
    }

    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        Ok(OccupancyGrid {
            header: Header::read(r)?,
            map_load_time: Time::read(r)?,
            resolution_m: r.f32()?,
            width: r.u32()?,
            height: r.u32()?,
            origin: Pose::read(r)?,
            data: r.bytes()?.iter().map(|b| *b as i8).collect(),
        })
    }
}

/// `visualization_msgs/msg/Marker`, with the fields CPML sets (texture, UV coordinates, text
/// and meshes are empty).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Marker {
    /// Stamp and frame.
    pub header: Header,
    /// Namespace.
    pub ns: String,
    /// Id within the namespace.
    pub id: i32,
    /// `type` (e.g. [`Marker::CUBE_LIST`]).
    pub kind: i32,
    /// `action` (e.g. [`Marker::ADD`]).
    pub action: i32,
    /// Where.
    pub pose: Pose,
    /// Size, metres.
    pub scale: [f64; 3],
    /// Colour r, g, b, a.
    pub color: [f32; 4],
    /// How long it shows (zero: until replaced).
    pub lifetime: Time,
    /// Points (list types).
    pub points: Vec<[f64; 3]>,
    /// A colour per point.
    pub colors: Vec<[f32; 4]>,
}

impl Marker {
    /// `CUBE_LIST`.
    pub const CUBE_LIST: i32 = 6;
    /// `ADD`.
    pub const ADD: i32 = 0;
    /// `DELETEALL`.
    pub const DELETEALL: i32 = 3;
}

fn write_color(w: &mut CdrWriter, c: &[f32; 4]) {
    c.iter().for_each(|x| w.f32(*x));
}

fn read_color(r: &mut CdrReader<'_>) -> Result<[f32; 4], CdrError> {
    Ok([r.f32()?, r.f32()?, r.f32()?, r.f32()?])
}

impl RosMessage for Marker {
    const TYPE: &'static str = "visualization_msgs/msg/Marker";

    fn write(&self, w: &mut CdrWriter) {
        self.header.write(w);
        w.string(&self.ns);
        w.i32(self.id);
        w.i32(self.kind);
        w.i32(self.action);
        self.pose.write(w);
        write_f64s(w, &self.scale);
        write_color(w, &self.color);
        self.lifetime.write(w);
        w.bool(false); // frame_locked
        w.len(self.points.len());
        self.points.iter().for_each(|p| write_f64s(w, p));
        w.len(self.colors.len());
        self.colors.iter().for_each(|c| write_color(w, c));
        w.string(""); // texture_resource
        Header::default().write(w); // texture: header, format, data
        w.string("");
        w.bytes(&[]);
        w.len(0); // uv_coordinates
        w.string(""); // text
        w.string(""); // mesh_resource
        w.string(""); // mesh_file: filename, data
        w.bytes(&[]);
        w.bool(false); // mesh_use_embedded_materials
    }

    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        let header = Header::read(r)?;
        let ns = r.string()?;
        let (id, kind, action) = (r.i32()?, r.i32()?, r.i32()?);
        let pose = Pose::read(r)?;
        let scale = read_f64s(r)?;
        let color = read_color(r)?;
        let lifetime = Time::read(r)?;
        r.bool()?;
        let n = r.len(24)?;
        let points = (0..n).map(|_| read_f64s(r)).collect::<Result<_, _>>()?;
        let n = r.len(16)?;
        let colors = (0..n).map(|_| read_color(r)).collect::<Result<_, _>>()?;
        r.string()?;
        Header::read(r)?;
        r.string()?;
        r.bytes()?;
        let n = r.len(8)?;
        for _ in 0..n {
            r.f32()?;
            r.f32()?;
        }
        r.string()?;
        r.string()?;
        r.string()?;
        r.bytes()?;
        r.bool()?;
        Ok(Marker { header, ns, id, kind, action, pose, scale, color, lifetime, points, colors })
    }
}

/// `visualization_msgs/msg/MarkerArray`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct MarkerArray {
    /// The markers.
    pub markers: Vec<Marker>,
}

impl RosMessage for MarkerArray {
    const TYPE: &'static str = "visualization_msgs/msg/MarkerArray";

    fn write(&self, w: &mut CdrWriter) {
        w.len(self.markers.len());
        self.markers.iter().for_each(|m| m.write(w));
    }

    fn read(r: &mut CdrReader<'_>) -> Result<Self, CdrError> {
        let n = r.len(100)?;
        Ok(MarkerArray { markers: (0..n).map(|_| Marker::read(r)).collect::<Result<_, _>>()? })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn round_trip<M: RosMessage + PartialEq + std::fmt::Debug>(m: M) {
        let bytes = m.to_cdr();
        assert_eq!(M::from_cdr(&bytes).unwrap(), m, "{}", M::TYPE);
        // every cut is an error, never a panic or a wrong message
        for cut in 0..bytes.len().saturating_sub(3) {
            assert!(M::from_cdr(&bytes[..cut]).is_err(), "{} cut at {cut}", M::TYPE);
        }
        crate::types::definition(M::TYPE).unwrap();
    }

    #[test]
    fn every_message_round_trips_and_every_truncation_is_refused() {
        let header = Header::new(1_700_000_000_123_456_789, "robot1/radar");
        let pose = Pose { position: [1.0, -2.5, 0.1], orientation: [0.0, 0.0, 0.6, 0.8] };
        round_trip(PoseStamped { header: header.clone(), pose });
        let t = TransformStamped {
            header: header.clone(),
            child_frame_id: "robot1".into(),
            translation: [1.0, 2.0, 3.0],
            rotation: [0.0, 0.0, 0.0, 1.0],
        };
        round_trip(TfMessage { transforms: vec![t.clone(), t] });
        round_trip(PointCloud2 {
            header: header.clone(),
            height: 1,
            width: 2,
            fields: vec![PointField { name: "x".into(), offset: 0, datatype: datatype::FLOAT32, count: 1 }],
            point_step: 4,
            row_step: 8,
            data: vec![1, 2, 3, 4, 5, 6, 7, 8],
            is_dense: true,
            ..Default::default()
        });
        round_trip(OccupancyGrid {
            header: header.clone(),
            resolution_m: 0.1,
            width: 2,
            height: 1,
            origin: pose,
            data: vec![-1, 100],
            ..Default::default()
        });
        let m = Marker {
            header,
            ns: "voxels".into(),
            points: vec![[1.0; 3]],
            colors: vec![[0.5; 4]],
            ..Default::default()
        };
        round_trip(MarkerArray { markers: vec![m.clone(), m] });
        assert_eq!(Time::from_ns(-1), Time { sec: -1, nanosec: 999_999_999 });
        assert_eq!(Time::from_ns(-1).to_ns(), -1);
    }
}
