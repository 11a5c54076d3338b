//! Radar detections as `sensor_msgs/PointCloud2`, both ways, in the layout of the
//! `ti_mmwave_rospkg` driver the thesis recorded with: `x`, `y`, `z` in the radar frame
//! (REP 103: x forward along the boresight, y left, z up, metres), `velocity` (radial, m/s,
//! positive moving away), `intensity` (SNR, dB), plus CPML's `noise` (dB).
//!
//! Reading maps fields by name: `x`, `y`, `z` are required and must be FLOAT32 or FLOAT64;
//! `velocity` (or `doppler`), `intensity` (or `snr`) and `noise` are optional and may be any
//! numeric type. A point with a non-finite coordinate is skipped and counted.

use cpml_proto::codec::RadarPoint;

use crate::msgs::{datatype, Header, PointCloud2, PointField};

/// Fields CPML writes, in order, each one FLOAT32.
pub const FIELDS: [&str; 6] = ["x", "y", "z", "velocity", "intensity", "noise"];

/// Why a point cloud cannot be read as radar detections.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CloudError {
    /// A required field is absent.
    #[error("the point cloud has no `{0}` field (it has: {1})")]
    MissingField(&'static str, String),
    /// A field of a type that cannot hold it.
    #[error("field `{name}` is {found}; {wanted}")]
    FieldType {
        /// The field.
        name: String,
        /// Its datatype's name.
        found: &'static str,
        /// What is accepted.
        wanted: &'static str,
    },
    /// A field that does not fit in a point.
    #[error("field `{name}` at byte {offset} does not fit in a {point_step}-byte point")]
    FieldOutside {
        /// The field.
        name: String,
        /// Its offset.
        offset: u32,
        /// Bytes per point.
        point_step: u32,
    },
    /// Big-endian data.
    #[error("big-endian point clouds are not supported")]
    BigEndian,
    /// Fewer bytes than the declared points need.
    #[error("{width} × {height} points of {point_step} bytes need {need} bytes, the cloud holds {have}")]
    ShortData {
        /// Points per row.
        width: u32,
        /// Rows.
        height: u32,
        /// Bytes per point.
        point_step: u32,
        /// Bytes needed.
        need: u64,
        /// Bytes held.
        have: usize,
    },
}

/// `points` as a cloud with `header`.
pub fn to_cloud(header: Header, points: &[RadarPoint]) -> PointCloud2 {
    let fields = FIELDS
        .iter()
        .enumerate()
        .map(|(i, name)| PointField {
            name: (*name).into(),
            offset: 4 * i as u32,
            datatype: datatype::FLOAT32,
            count: 1,
        })
        .collect();
    let mut data = Vec::with_capacity(points.len() * 24);
    for p in points {
        for v in [p.x_m, p.y_m, p.z_m, p.doppler_mps, p.snr_db, p.noise_db] {
            data.extend_from_slice(&v.to_le_bytes());
        }
    }
    PointCloud2 {
        header,
        height: 1,
        width: points.len() as u32,
        fields,
        is_bigendian: false,
        point_step: 24,
        row_step: 24 * points.len() as u32,
        data,
        is_dense: true,
    }
}

#[derive(Debug, Clone, Copy)]
struct Slot {
    offset: usize,
    datatype: u8,
}

impl Slot {
    fn read(&self, point: &[u8]) -> f64 {
        let b = &point[self.offset..];
        let a2 = || [b[0], b[1]];
        let a4 = || [b[0], b[1], b[2], b[3]];
        match self.datatype {
            datatype::INT8 => f64::from(b[0] as i8),
            datatype::UINT8 => f64::from(b[0]),
            datatype::INT16 => f64::from(i16::from_le_bytes(a2())),
            datatype::UINT16 => f64::from(u16::from_le_bytes(a2())),
            datatype::INT32 => f64::from(i32::from_le_bytes(a4())),
            datatype::UINT32 => f64::from(u32::from_le_bytes(a4())),
            datatype::FLOAT32 => f64::from(f32::from_le_bytes(a4())),
            _ => f64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]),
        }
    }
}

/// How a cloud's points map onto radar detections.
#[derive(Debug, Clone)]
pub struct FieldMap {
    xyz: [Slot; 3],
    velocity: Option<Slot>,
    intensity: Option<Slot>,
    noise: Option<Slot>,
}

impl FieldMap {
    /// Finds the fields by name and checks their types and offsets.
    pub fn new(cloud: &PointCloud2) -> Result<FieldMap, CloudError> {
        if cloud.is_bigendian {
            return Err(CloudError::BigEndian);
        }
        let find = |names: &[&str]| cloud.fields.iter().find(|f| names.contains(&f.name.as_str()));
        let slot = |f: &PointField, float_only: bool| {
            let size = datatype::size(f.datatype);
            let float = matches!(f.datatype, datatype::FLOAT32 | datatype::FLOAT64);
            if size.is_none() || (float_only && !float) {
                return Err(CloudError::FieldType {
                    name: f.name.clone(),
                    found: datatype::name(f.datatype),
                    wanted: if float_only { "coordinates must be FLOAT32 or FLOAT64" } else { "a numeric datatype" },
                });
            }
            if f.offset.saturating_add(size.unwrap_or(0)) > cloud.point_step {
                return Err(CloudError::FieldOutside {
                    name: f.name.clone(),
                    offset: f.offset,
                    point_step: cloud.point_step,
                });
            }
            Ok(Slot { offset: f.offset as usize, datatype: f.datatype })
        };
        let names = || cloud.fields.iter().map(|f| f.name.as_str()).collect::<Vec<_>>().join(", ");
        let mut xyz = [Slot { offset: 0, datatype: datatype::FLOAT32 }; 3];
        for (i, axis) in ["x", "y", "z"].into_iter().enumerate() {
            let f = find(&[axis]).ok_or_else(|| CloudError::MissingField(axis, names()))?;
            xyz[i] = slot(f, true)?;
        }
        let optional = |names: &[&str]| find(names).map(|f| slot(f, false)).transpose();
        Ok(FieldMap {
            xyz,
            velocity: optional(&["velocity", "doppler"])?,
            intensity: optional(&["intensity", "snr"])?,
            noise: optional(&["noise"])?,
        })
    }

    /// The detections of `cloud` (which must have the layout this map was made from) and the
    /// number of points skipped for a non-finite coordinate.
    pub fn points(&self, cloud: &PointCloud2) -> Result<(Vec<RadarPoint>, u64), CloudError> {
        let count = u64::from(cloud.width) * u64::from(cloud.height);
        let step = cloud.point_step as usize;
        let need = count * u64::from(cloud.point_step);
        if (cloud.data.len() as u64) < need || (count > 0 && step == 0) {
            return Err(CloudError::ShortData {
                width: cloud.width,
                height: cloud.height,
                point_step: cloud.point_step,
                need,
                have: cloud.data.len(),
            });
        }
        let row = (cloud.row_step as usize).max(step * cloud.width as usize);
        let mut out = Vec::with_capacity(count as usize);
        let mut skipped = 0;
        for r in 0..cloud.height as usize {
            for c in 0..cloud.width as usize {
                let start = r * row + c * step;
                let Some(point) = cloud.data.get(start..start + step) else {
                    skipped += 1;
                    continue;
                };
                let [x, y, z] = self.xyz.map(|s| s.read(point) as f32);
                if !(x.is_finite() && y.is_finite() && z.is_finite()) {
                    skipped += 1;
                    continue;
                }
                let opt = |s: &Option<Slot>| s.map_or(0.0, |s| s.read(point) as f32);
                out.push(RadarPoint {
                    x_m: x,
                    y_m: y,
                    z_m: z,
                    doppler_mps: opt(&self.velocity),
                    snr_db: opt(&self.intensity),
                    noise_db: opt(&self.noise),
                });
            }
        }
        Ok((out, skipped))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_written_cloud_reads_back_and_foreign_layouts_map_by_name() {
        let points: Vec<RadarPoint> = (0..5)
            .map(|i| RadarPoint {
                x_m: i as f32,
                y_m: -0.5,
                z_m: 0.25,
                doppler_mps: 0.1 * i as f32,
                snr_db: 12.0,
                noise_db: 3.0,
            })
            .collect();
        let cloud = to_cloud(Header::new(5, "robot1/radar"), &points);
        let map = FieldMap::new(&cloud).unwrap();
        assert_eq!(map.points(&cloud).unwrap(), (points, 0));

        // another driver's layout: float64 coordinates in another order, uint16 intensity,
        // padding, and a NaN point
        let field = |name: &str, offset, datatype| PointField { name: name.into(), offset, datatype, count: 1 };
        let mut data = Vec::new();
        for (x, i) in [(1.0f64, 7u16), (f64::NAN, 9)] {
            data.extend_from_slice(&i.to_le_bytes());
            data.extend_from_slice(&[0; 6]);
            for v in [0.5f64, x, 2.0] {
                data.extend_from_slice(&v.to_le_bytes());
            }
        }
        let foreign = PointCloud2 {
            height: 1,
            width: 2,
            fields: vec![
                field("intensity", 0, datatype::UINT16),
                field("z", 8, datatype::FLOAT64),
                field("x", 16, datatype::FLOAT64),
                field("y", 24, datatype::FLOAT64),
            ],
            point_step: 32,
            row_step: 64,
            data,
            ..Default::default()
        };
        let (p, skipped) = FieldMap::new(&foreign).unwrap().points(&foreign).unwrap();
        assert_eq!(skipped, 1);
        assert_eq!((p[0].x_m, p[0].y_m, p[0].z_m, p[0].snr_db, p[0].doppler_mps), (1.0, 2.0, 0.5, 7.0, 0.0));

        let mut no_z = foreign.clone();
        no_z.fields.remove(1);
        let e = FieldMap::new(&no_z).unwrap_err().to_string();
        assert!(e.contains("no `z` field") && e.contains("intensity, x, y"), "{e}");
        let mut int_x = foreign.clone();
        int_x.fields[2].datatype = datatype::INT32;
        assert!(FieldMap::new(&int_x).unwrap_err().to_string().contains("field `x` is INT32"));
        let mut outside = foreign.clone();
        outside.fields[3].offset = 28;
        assert!(matches!(FieldMap::new(&outside), Err(CloudError::FieldOutside { .. })));
        let mut short = foreign.clone();
        short.data.truncate(40);
        assert!(matches!(FieldMap::new(&short).unwrap().points(&short), Err(CloudError::ShortData { .. })));
    }
}
