//! A map's whole state as bytes, so a restarted server resumes with the map it had.
//!
//! The format (`docs/map-snapshot.md`): the 8 bytes `CPMLMAP\0`, the format version as a
//! little-endian `u32`, then the state in postcard — voxel size, the robot registry, the map's
//! time and counters, and every cell with its log-odds, last update, newest observation and
//! robot bits. A snapshot restores exactly: the restored map answers every query as the
//! snapshotted one did and goes on decaying from the same times. Restoring checks everything
//! it reads (voxel size, the number of cells against `max_voxels`, log-odds within the
//! clamping bounds, robot bits within the registry, keys unique) and refuses what does not fit
//! with a [`SnapshotError`]; it never panics on bytes. Writing the file (atomically) is the
//! server's job: this module does no I/O.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::map::{Cell, MapConfig, OccupancyMap, VoxelKey, MAX_ROBOTS};

/// The first bytes of every snapshot.
pub const MAGIC: &[u8; 8] = b"CPMLMAP\0";

/// The snapshot format this build writes and reads.
pub const FORMAT: u32 = 1;

/// Why a snapshot was not restored.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SnapshotError {
    /// Not a snapshot (no magic), or a format this build does not read.
    #[error("not a CPML map snapshot of format {FORMAT}: {0}")]
    Format(String),
    /// The bytes do not decode.
    #[error("the snapshot is corrupt: {0}")]
    Corrupt(String),
    /// The snapshot was taken with settings this map cannot hold.
    #[error("the snapshot does not fit this map: {0}")]
    Mismatch(String),
}

#[derive(Serialize, Deserialize)]
struct SnapshotCell {
    key: VoxelKey,
    log_odds: f32,
    updated_ns: i64,
    observed_ns: i64,
    robots: u64,
}

#[derive(Serialize, Deserialize)]
struct Body {
    voxel_m: f64,
    robots: Vec<u32>,
    /// Map time and newest frame time, ns.
    times_ns: [i64; 2],
    /// Frames integrated, voxels refused, unnamed robot contributions.
    counts: [u64; 3],
    cells: Vec<SnapshotCell>,
}

impl OccupancyMap {
    /// The map's whole state as snapshot bytes.
    pub fn snapshot(&self) -> Vec<u8> {
        let parts = self.parts();
        let body = Body {
            voxel_m: self.voxel_m(),
            robots: parts.robots.to_vec(),
            times_ns: [self.time_ns(), self.newest_frame_ns()],
            counts: [self.frames(), self.refused_voxels(), self.unnamed_robots()],
            cells: parts
                .cells
                .iter()
                .map(|(key, c)| SnapshotCell {
                    key: *key,
                    log_odds: c.log_odds,
                    updated_ns: c.updated_ns,
                    observed_ns: c.observed_ns,
                    robots: c.robots,
                })
                .collect(),
        };
        let mut bytes = MAGIC.to_vec();
        bytes.extend_from_slice(&FORMAT.to_le_bytes());
        // postcard cannot fail on these types (no maps with non-string keys, no unsized data)
        bytes.extend(postcard::to_stdvec(&body).unwrap_or_default());
        bytes
    }

    /// A map with `config` and `voxel_m` holding the state `bytes` describe.
    pub fn restore(config: MapConfig, voxel_m: f64, bytes: &[u8]) -> Result<OccupancyMap, SnapshotError> {
        let mut map = OccupancyMap::new(config, voxel_m).map_err(|e| SnapshotError::Mismatch(e.to_string()))?;
        let rest = bytes.strip_prefix(MAGIC.as_slice()).ok_or_else(|| SnapshotError::Format("no magic".into()))?;
        let (version, rest) = rest.split_at_checked(4).ok_or_else(|| SnapshotError::Format("no version".into()))?;
        let version = u32::from_le_bytes([version[0], version[1], version[2], version[3]]);
        if version != FORMAT {
            return Err(SnapshotError::Format(format!("format {version}")));
        }
        let (body, trailing): (Body, _) =
            postcard::take_from_bytes(rest).map_err(|e| SnapshotError::Corrupt(e.to_string()))?;
        if !trailing.is_empty() {
            return Err(SnapshotError::Corrupt(format!("{} bytes after the end", trailing.len())));
        }
        let mismatch = |m: String| Err(SnapshotError::Mismatch(m));
        if (body.voxel_m - voxel_m).abs() > 1e-9 {
            return mismatch(format!("voxels of {} m, this map's are {voxel_m} m", body.voxel_m));
        }
        if body.cells.len() > config.max_voxels {
            return mismatch(format!("{} voxels, map.max_voxels is {}", body.cells.len(), config.max_voxels));
        }
        let mut registry = body.robots.clone();
        registry.sort_unstable();
        registry.dedup();
        if body.robots.len() > MAX_ROBOTS || registry.len() != body.robots.len() {
            return Err(SnapshotError::Corrupt("the robot registry is too long or repeats a robot".into()));
        }
        let known_bits = if body.robots.len() == MAX_ROBOTS { u64::MAX } else { (1u64 << body.robots.len()) - 1 };
        let (l_min, l_max) = map.clamp_bounds();
        let mut cells = BTreeMap::new();
        for c in body.cells {
            if !(c.log_odds.is_finite() && (l_min..=l_max).contains(&c.log_odds)) {
                return Err(SnapshotError::Mismatch(format!(
                    "voxel {:?} holds log-odds {} outside this map's clamping [{l_min}, {l_max}]",
                    c.key, c.log_odds
                )));
            }
            if c.robots & !known_bits != 0 {
                return Err(SnapshotError::Corrupt(format!("voxel {:?} names robots outside the registry", c.key)));
            }
            let cell =
                Cell { log_odds: c.log_odds, updated_ns: c.updated_ns, observed_ns: c.observed_ns, robots: c.robots };
            if cells.insert(c.key, cell).is_some() {
                return Err(SnapshotError::Corrupt(format!("voxel {:?} appears twice", c.key)));
            }
        }
        map.restore_parts(cells, body.robots, body.times_ns, body.counts);
        Ok(map)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::map::testing::frame;
    use crate::query::{answer, MapQuery};

    fn busy_map() -> OccupancyMap {
        let mut map = OccupancyMap::new(MapConfig::default(), 0.1).unwrap();
        for k in 0..40 {
            let t = 1.0 + f64::from(k) * 0.05;
            let voxels: Vec<(VoxelKey, f32, &[u32])> = (0..k)
                .map(|i| {
                    ([i, -i, i % 3], if i % 4 == 0 { 0.2 } else { 0.9 }, if i % 2 == 0 { &[1][..] } else { &[2, 7] })
                })
                .collect();
            map.integrate(&frame(t, &voxels)).unwrap();
        }
        map
    }

    fn whole(map: &OccupancyMap) -> Vec<u8> {
        let query = MapQuery::parse([], map).unwrap();
        prost::Message::encode_to_vec(&answer(map, &query, 0).unwrap())
    }

    #[test]
    fn a_restored_map_answers_and_decays_exactly_as_the_snapshotted_one() {
        let mut map = busy_map();
        let bytes = map.snapshot();
        let mut restored = OccupancyMap::restore(MapConfig::default(), 0.1, &bytes).unwrap();
        assert_eq!(whole(&restored), whole(&map));
        assert_eq!((restored.frames(), restored.time_ns(), restored.len()), (map.frames(), map.time_ns(), map.len()));
        // both go on from the same state: one more frame, a second later, decays both alike
        let next = frame(4.0, &[([1, -1, 1], 0.9, &[9])]);
        map.integrate(&next).unwrap();
        restored.integrate(&next).unwrap();
        assert_eq!(whole(&restored), whole(&map));
        assert_eq!(restored.snapshot(), map.snapshot());
    }

    #[test]
    fn snapshots_that_do_not_fit_are_refused_by_kind_and_never_panic() {
        let bytes = busy_map().snapshot();
        let restore = |b: &[u8]| OccupancyMap::restore(MapConfig::default(), 0.1, b);
        assert!(matches!(restore(b"not a snapshot"), Err(SnapshotError::Format(_))));
        let mut newer = bytes.clone();
        newer[8] = 2;
        assert!(matches!(restore(&newer), Err(SnapshotError::Format(_))));
        assert!(matches!(OccupancyMap::restore(MapConfig::default(), 0.2, &bytes), Err(SnapshotError::Mismatch(_))));
        let small = MapConfig { max_voxels: 3, ..Default::default() };
        assert!(matches!(OccupancyMap::restore(small, 0.1, &bytes), Err(SnapshotError::Mismatch(_))));
        let mut longer = bytes.clone();
        longer.push(0);
        assert!(matches!(restore(&longer), Err(SnapshotError::Corrupt(_))));
        // every truncation and a flipped byte in every position: an error or a valid map, never a panic
        for n in 0..bytes.len() {
            assert!(restore(&bytes[..n]).is_err(), "{n} bytes restored");
            let mut flipped = bytes.clone();
            flipped[n] ^= 0x5a;
            if let Ok(m) = restore(&flipped) {
                assert!(m.len() <= MapConfig::default().max_voxels);
            }
        }
    }
}
