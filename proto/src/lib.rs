//! CPML's wire contract: the protobuf messages, the radar point codec and the key expressions.
//!
//! Everything here is pure: bytes in, values out, no I/O and no clock. The schema lives in
//! `proto/schema/cpml/v1/cpml.proto`; prost generates [`v1`] from it at build time (via protox,
//! so no system `protoc` is needed). Clients in other languages compile the same file.
//!
//! ```
//! use cpml_proto::{codec::{self, RadarPoint}, v1, wire};
//! let points = vec![RadarPoint { x_m: 2.0, y_m: 0.5, z_m: 0.3, doppler_mps: -0.4, snr_db: 18.2, noise_db: 52.0 }];
//! let header = wire::header(7, 0, 1_000_000);
//! let frame = wire::radar_frame(header, None, 0, &points, v1::PointCodec::QuantDeltaRice).unwrap();
//! let bytes = wire::encode(&frame);
//! let (decoded, pts) = wire::decode_radar_frame(&bytes).unwrap();
//! assert_eq!(decoded.header.unwrap().robot_id, 7);
//! assert!((pts[0].x_m - 2.0).abs() <= 0.0005);
//! ```
#![deny(missing_docs)]

pub mod codec;
pub mod keys;
pub mod wire;

/// The schema as a binary `FileDescriptorSet` (what MCAP's protobuf profile stores as a
/// channel's schema, and what any protobuf runtime builds message classes from).
pub const FILE_DESCRIPTOR_SET: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/cpml.fds"));

/// Generated protobuf types (package `cpml.v1`).
#[allow(missing_docs, clippy::all)]
pub mod v1 {
    include!(concat!(env!("OUT_DIR"), "/cpml.v1.rs"));
}

/// The schema version this build speaks; carried in every message header.
pub const SCHEMA_VERSION: u32 = 1;

/// The radar's hard cap on detected objects per frame (IWR6843 object limit).
pub const MAX_POINTS: usize = 500;
