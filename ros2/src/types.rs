//! The ROS 2 message definitions CPML writes and reads (as `.msg` text, every type named with
//! its package), and what is derived from them: MCAP's `ros2msg` schema text, the DDS type
//! name rmw_zenoh puts in key expressions, and the RIHS01 type hash (REP-2011: SHA-256 of the
//! type description as JSON, the form `rosidl_generator_type_description` emits).
//!
//! The definitions are Jazzy's. Constants are part of a `.msg` but not of its type
//! description, so they do not change the hash.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use sha2::{Digest, Sha256};

/// One message definition.
#[derive(Debug, Clone, Copy)]
pub struct MsgDef {
    /// `package/msg/Name`.
    pub name: &'static str,
    /// The `.msg` text, nested types named `package/Name`.
    pub text: &'static str,
}

macro_rules! defs {
    ($($name:literal => $text:literal,)*) => { &[$(MsgDef { name: $name, text: $text },)*] };
}

/// Every definition known here.
pub const DEFINITIONS: &[MsgDef] = defs! {
    "builtin_interfaces/msg/Time" => "int32 sec\nuint32 nanosec\n",
    "builtin_interfaces/msg/Duration" => "int32 sec\nuint32 nanosec\n",
    "std_msgs/msg/Header" => "builtin_interfaces/Time stamp\nstring frame_id\n",
    "std_msgs/msg/String" => "string data\n",
    "std_msgs/msg/ColorRGBA" => "float32 r\nfloat32 g\nfloat32 b\nfloat32 a\n",
    "geometry_msgs/msg/Point" => "float64 x\nfloat64 y\nfloat64 z\n",
    "geometry_msgs/msg/Vector3" => "float64 x\nfloat64 y\nfloat64 z\n",
    "geometry_msgs/msg/Quaternion" => "float64 x\nfloat64 y\nfloat64 z\nfloat64 w\n",
    "geometry_msgs/msg/Pose" => "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation\n",
    "geometry_msgs/msg/PoseStamped" => "std_msgs/Header header\ngeometry_msgs/Pose pose\n",
    "geometry_msgs/msg/Transform" => "geometry_msgs/Vector3 translation\ngeometry_msgs/Quaternion rotation\n",
    "geometry_msgs/msg/TransformStamped" =>
        "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/Transform transform\n",
    "tf2_msgs/msg/TFMessage" => "geometry_msgs/TransformStamped[] transforms\n",
    "sensor_msgs/msg/PointField" => "uint8 INT8=1\nuint8 UINT8=2\nuint8 INT16=3\nuint8 UINT16=4\nuint8 INT32=5\n\
        uint8 UINT32=6\nuint8 FLOAT32=7\nuint8 FLOAT64=8\nstring name\nuint32 offset\nuint8 datatype\nuint32 count\n",
    "sensor_msgs/msg/PointCloud2" => "std_msgs/Header header\nuint32 height\nuint32 width\n\
        sensor_msgs/PointField[] fields\nbool is_bigendian\nuint32 point_step\nuint32 row_step\nuint8[] data\n\
        bool is_dense\n",
    "sensor_msgs/msg/CompressedImage" => "std_msgs/Header header\nstring format\nuint8[] data\n",
    "nav_msgs/msg/MapMetaData" => "builtin_interfaces/Time map_load_time\nfloat32 resolution\nuint32 width\n\
        uint32 height\ngeometry_msgs/Pose origin\n",
    "nav_msgs/msg/OccupancyGrid" => "std_msgs/Header header\nnav_msgs/MapMetaData info\nint8[] data\n",
    "visualization_msgs/msg/UVCoordinate" => "float32 u\nfloat32 v\n",
    "visualization_msgs/msg/MeshFile" => "string filename\nuint8[] data\n",
    "visualization_msgs/msg/Marker" => "int32 ARROW=0\nint32 CUBE=1\nint32 SPHERE=2\nint32 CYLINDER=3\n\
        int32 LINE_STRIP=4\nint32 LINE_LIST=5\nint32 CUBE_LIST=6\nint32 SPHERE_LIST=7\nint32 POINTS=8\n\
        int32 TEXT_VIEW_FACING=9\nint32 MESH_RESOURCE=10\nint32 TRIANGLE_LIST=11\nint32 ARROW_STRIP=12\n\
        int32 ADD=0\nint32 MODIFY=0\nint32 DELETE=2\nint32 DELETEALL=3\n\
        std_msgs/Header header\nstring ns\nint32 id\nint32 type\nint32 action\ngeometry_msgs/Pose pose\n\
        geometry_msgs/Vector3 scale\nstd_msgs/ColorRGBA color\nbuiltin_interfaces/Duration lifetime\n\
        bool frame_locked\ngeometry_msgs/Point[] points\nstd_msgs/ColorRGBA[] colors\nstring texture_resource\n\
        sensor_msgs/CompressedImage texture\nvisualization_msgs/UVCoordinate[] uv_coordinates\nstring text\n\
        string mesh_resource\nvisualization_msgs/MeshFile mesh_file\nbool mesh_use_embedded_materials\n",
    "visualization_msgs/msg/MarkerArray" => "visualization_msgs/Marker[] markers\n",
};

/// A type name not among [`DEFINITIONS`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("no ROS 2 message definition for {0}")]
pub struct UnknownType(pub String);

/// The definition of `name` (`package/msg/Name`).
pub fn definition(name: &str) -> Result<&'static MsgDef, UnknownType> {
    DEFINITIONS.iter().find(|d| d.name == name).ok_or_else(|| UnknownType(name.to_owned()))
}

/// A field of a parsed definition.
#[derive(Debug, Clone, PartialEq, Eq)]
struct Field {
    name: &'static str,
    /// A primitive (`float64`) or a nested type (`package/msg/Name`).
    base: String,
    nested: bool,
    array: Array,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Array {
    None,
    Fixed(u64),
    Bounded(u64),
    Unbounded,
}

/// `type_description_interfaces/msg/FieldType` ids of the primitives used here.
fn primitive_id(base: &str) -> Option<u8> {
    Some(match base {
        "int8" => 2,
        "uint8" => 3,
        "int16" => 4,
        "uint16" => 5,
        "int32" => 6,
        "uint32" => 7,
        "int64" => 8,
        "uint64" => 9,
        "float32" => 10,
        "float64" => 11,
        "char" => 13,
        "bool" => 15,
        "byte" => 16,
        "string" => 17,
        _ => return None,
    })
}

fn fields(def: &MsgDef) -> Vec<Field> {
    let mut out = Vec::new();
    for line in def.text.lines().map(str::trim).filter(|l| !l.is_empty() && !l.starts_with('#')) {
        let Some((ty, name)) = line.split_once(' ') else { continue };
        if name.contains('=') {
            continue; // a constant
        }
        let (base, array) = match ty.split_once('[') {
            None => (ty, Array::None),
            Some((b, "]")) => (b, Array::Unbounded),
            Some((b, rest)) => {
                let n = rest.trim_end_matches(']');
                match n.strip_prefix("<=") {
                    Some(n) => (b, Array::Bounded(n.parse().unwrap_or(0))),
                    None => (b, Array::Fixed(n.parse().unwrap_or(0))),
                }
            }
        };
        let nested = primitive_id(base).is_none();
        let base = match base.split_once('/') {
            Some((package, n)) if nested => format!("{package}/msg/{n}"),
            _ => base.to_owned(),
        };
        out.push(Field { name: name.trim(), base, nested, array });
    }
    out
}

/// `name` and every type it refers to, directly or not, sorted by name (`name` first).
fn closure(name: &str) -> Result<Vec<&'static MsgDef>, UnknownType> {
    let root = definition(name)?;
    let mut seen = BTreeMap::new();
    let mut todo = vec![root];
    while let Some(d) = todo.pop() {
        for f in fields(d).into_iter().filter(|f| f.nested) {
            if !seen.contains_key(&f.base) {
                let nested = definition(&f.base)?;
                seen.insert(f.base.clone(), nested);
                todo.push(nested);
            }
        }
    }
    seen.remove(name);
    Ok(std::iter::once(root).chain(seen.into_values()).collect())
}

/// The `ros2msg` schema MCAP (and rosbag2) store: the type's text, then each referenced
/// type's after a line of 80 `=` and `MSG: package/Name`.
pub fn ros2msg_schema(name: &str) -> Result<String, UnknownType> {
    let defs = closure(name)?;
    let mut out = defs[0].text.to_owned();
    for d in &defs[1..] {
        let short = d.name.replacen("/msg/", "/", 1);
        let _ = write!(out, "{}\nMSG: {short}\n{}", "=".repeat(80), d.text);
    }
    Ok(out)
}

/// The DDS name of a type, as rmw_zenoh puts it in key expressions:
/// `sensor_msgs/msg/PointCloud2` → `sensor_msgs::msg::dds_::PointCloud2_`.
pub fn dds_type_name(name: &str) -> String {
    match name.rsplit_once('/') {
        Some((scope, n)) => format!("{}::dds_::{n}_", scope.replace('/', "::")),
        None => format!("{name}_"),
    }
}

fn json_string(s: &str) -> String {
    // names here are ASCII identifiers and paths: nothing to escape
    format!("\"{s}\"")
}

fn description_json(d: &MsgDef) -> String {
    let fields: Vec<String> = fields(d)
        .iter()
        .map(|f| {
            let base_id = if f.nested { 1 } else { primitive_id(&f.base).unwrap_or(0) };
            let (offset, capacity) = match f.array {
                Array::None => (0, 0),
                Array::Fixed(n) => (48, n),
                Array::Bounded(n) => (96, n),
                Array::Unbounded => (144, 0),
            };
            let nested = if f.nested { f.base.as_str() } else { "" };
            format!(
                "{{\"name\": {}, \"type\": {{\"type_id\": {}, \"capacity\": {capacity}, \"string_capacity\": 0, \
                 \"nested_type_name\": {}}}}}",
                json_string(f.name),
                u32::from(base_id) + offset,
                json_string(nested)
            )
        })
        .collect();
    format!("{{\"type_name\": {}, \"fields\": [{}]}}", json_string(d.name), fields.join(", "))
}

/// The RIHS01 hash of a type (`RIHS01_` and 64 hex digits), as in rmw_zenoh's key expressions
/// and rosbag2's metadata.
pub fn rihs01(name: &str) -> Result<String, UnknownType> {
    let defs = closure(name)?;
    let referenced: Vec<String> = defs[1..].iter().map(|d| description_json(d)).collect();
    let json = format!(
        "{{\"type_description\": {}, \"referenced_type_descriptions\": [{}]}}",
        description_json(defs[0]),
        referenced.join(", ")
    );
    let digest = Sha256::digest(json.as_bytes());
    let mut out = String::from("RIHS01_");
    for b in digest {
        let _ = write!(out, "{b:02x}");
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn type_hashes_match_the_published_ones() {
        // rmw_zenoh's design document quotes std_msgs/msg/String's key expression
        assert_eq!(
            rihs01("std_msgs/msg/String").unwrap(),
            "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
        );
        // the others as rosbags (PyPI) computes them from its Jazzy definitions; the Python
        // interop test checks every type against it again
        for (name, hash) in [
            ("nav_msgs/msg/OccupancyGrid", "8d348150c12913a31ee0ec170fbf25089e4745d17035792a1ba94d6f0bc0cfc7"),
            ("sensor_msgs/msg/PointCloud2", "9198cabf7da3796ae6fe19c4cb3bdd3525492988c70522628af5daa124bae2b5"),
            ("geometry_msgs/msg/PoseStamped", "10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8"),
        ] {
            assert_eq!(rihs01(name).unwrap(), format!("RIHS01_{hash}"), "{name}");
        }
    }

    #[test]
    fn schemas_name_every_referenced_type_once() {
        let s = ros2msg_schema("visualization_msgs/msg/MarkerArray").unwrap();
        assert!(s.starts_with("visualization_msgs/Marker[] markers\n"));
        for t in
            ["visualization_msgs/Marker", "std_msgs/Header", "builtin_interfaces/Time", "sensor_msgs/CompressedImage"]
        {
            assert_eq!(s.matches(&format!("MSG: {t}\n")).count(), 1, "{t} in\n{s}");
        }
        assert_eq!(dds_type_name("nav_msgs/msg/OccupancyGrid"), "nav_msgs::msg::dds_::OccupancyGrid_");
        assert!(matches!(rihs01("foo_msgs/msg/Bar"), Err(UnknownType(_))));
        // every definition's references resolve
        for d in DEFINITIONS {
            rihs01(d.name).unwrap();
        }
    }
}
