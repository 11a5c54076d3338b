//! The persistent occupancy map of SPEC §7 and its queries.
//!
//! [`OccupancyMap`] fuses the per-voxel probabilities of successive occupancy frames in
//! log-odds, with OctoMap's sensor model (hit 0.7, miss 0.4, clamping 0.12–0.97) and a linear
//! decay toward "unknown" so that voxels nobody observes any more (a robot or a box that moved)
//! clear. [`query`] turns Zenoh selector parameters into a [`query::MapQuery`] and answers it
//! as an `OccupancyMapReply`; [`merge`] makes one answer of several servers' replies. [`snapshot`] turns a map into bytes and back, so a restarted
//! server resumes with its map. Everything here is pure: time is the frames' own timestamps, so a
//! map rebuilt from a recording answers exactly as the live one did.

pub mod map;
pub mod merge;
pub mod query;
pub mod snapshot;

pub use map::{MapConfig, MapConfigError, MapError, OccupancyMap, VoxelKey, VoxelState};
pub use query::{MapQuery, QueryError};
pub use snapshot::SnapshotError;
