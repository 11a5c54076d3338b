//! The persistent occupancy map in the live server: one task owns the
//! [`occupancy_map::OccupancyMap`], integrates every published occupancy frame and answers the
//! `<prefix>/occupancy/map` queryable (parameters in `docs/map.md`). Frames and queries reach it
//! through one bounded channel, so a query sees the map after every frame published before it.
//!
//! With `[map_snapshot] file` set, the map is restored from that file at start and written to
//! it every `interval_s` (when it changed) and once more when the server stops, each time to a
//! temporary file that is synced and then renamed over the old one: a crash at any moment
//! leaves the previous snapshot or the new one, never a torn file, and a restart loses at most
//! one interval of frames.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use serde::{Deserialize, Serialize};
use tokio::sync::{mpsc, watch};
use zenoh::Wait;

use cpml_proto::v1;
use cpml_proto::wire;
use occupancy_map::query::{answer, MapQuery};
use occupancy_map::OccupancyMap;

use cpml_endpoint::unix_now_ns;

use fusion_core::region::Ownership;

use crate::ros2_bridge::Ros2Bridge;
use crate::shared::{lock, Shared};

/// Frames and queries waiting for the map task.
pub(crate) const MAP_QUEUE: usize = 256;

/// What reaches the map task.
pub(crate) enum MapInput {
    /// A frame that was just published.
    Frame(v1::OccupancyFrame),
    /// A query on `<prefix>/occupancy/map`.
    Query(zenoh::query::Query),
}

/// What the map task counts (read by stats queries and the final report).
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct MapCounts {
    /// Frames integrated.
    pub frames: u64,
    /// Frames the map refused (logged).
    pub rejected_frames: u64,
    /// Voxels held.
    pub voxels: u64,
    /// New voxels refused because the map was full.
    pub refused_voxels: u64,
    /// Queries answered with a map.
    pub queries: u64,
    /// Queries refused with an error reply.
    pub query_errors: u64,
    /// Frames or queries dropped because the task was behind.
    pub dropped: u64,
    /// Voxels restored from the snapshot at start (0: the map started empty).
    pub restored_voxels: u64,
    /// Snapshots written.
    pub snapshots: u64,
    /// Snapshots that could not be written (logged; the previous one stays).
    pub snapshot_failures: u64,
    /// Snapshot files refused at start (set aside as `<file>.refused`, logged).
    pub snapshot_refused: u64,
}

/// The `[map_snapshot]` table: where the map survives a restart.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SnapshotConfig {
    /// The snapshot file; none: the map lives only in memory.
    pub file: Option<PathBuf>,
    /// Seconds between snapshots (only when the map changed).
    pub interval_s: f64,
}

impl Default for SnapshotConfig {
    fn default() -> Self {
        SnapshotConfig { file: None, interval_s: 5.0 }
    }
}

impl SnapshotConfig {
    /// Checks the interval (0.1 s .. 1 h).
    pub fn validate(&self) -> Result<(), crate::config::ConfigError> {
        match self.interval_s.is_finite() && (0.1..=3600.0).contains(&self.interval_s) {
            true => Ok(()),
            false => Err(crate::config::ConfigError::Invalid {
                field: "map_snapshot.interval_s",
                message: format!("{} must be in [0.1, 3600] s", self.interval_s),
            }),
        }
    }
}

/// Why the map could not start from, or keep, its snapshot file.
#[derive(Debug, thiserror::Error)]
#[error("map_snapshot.file {path}: {message}")]
pub struct SnapshotFileError {
    path: String,
    message: String,
}

/// Writes `bytes` to `path` so that a crash leaves either the old file or the new one.
fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    use std::io::Write;
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    let tmp = PathBuf::from(tmp);
    let mut file = std::fs::File::create(&tmp)?;
    file.write_all(bytes)?;
    file.sync_all()?;
    std::fs::rename(&tmp, path)?;
    // the rename itself is durable once the directory is synced
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::File::open(dir)?.sync_all()?;
    }
    Ok(())
}

/// The map to start with: `empty`, or the snapshot file's map when there is one that fits
/// `empty`'s settings (one that does not is set aside as `<file>.refused`); checked writable
/// by writing it back at once, so a bad path fails the start, not the first snapshot.
pub(crate) fn initial_map(
    config: &SnapshotConfig,
    empty: OccupancyMap,
    counts: &mut MapCounts,
) -> Result<OccupancyMap, SnapshotFileError> {
    let Some(path) = &config.file else { return Ok(empty) };
    let failed = |message: String| SnapshotFileError { path: path.display().to_string(), message };
    let map = match std::fs::read(path) {
        Ok(bytes) => match OccupancyMap::restore(*empty.config(), empty.voxel_m(), &bytes) {
            Ok(map) => {
                (counts.restored_voxels, counts.voxels) = (map.len() as u64, map.len() as u64);
                tracing::info!(file = %path.display(), voxels = map.len(), frames = map.frames(), "map restored");
                map
            }
            Err(e) => {
                let mut aside = path.as_os_str().to_owned();
                aside.push(".refused");
                std::fs::rename(path, &aside).map_err(|io| failed(format!("{e}; setting it aside failed: {io}")))?;
                counts.snapshot_refused += 1;
                tracing::error!(file = %path.display(), "map snapshot refused, kept as {}: {e}; starting empty", PathBuf::from(&aside).display());
                empty
            }
        },
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => empty,
        Err(e) => return Err(failed(format!("cannot read it: {e}"))),
    };
    write_atomic(path, &map.snapshot()).map_err(|e| failed(format!("cannot write it: {e}")))?;
    Ok(map)
}

/// Hands an input to the map task without waiting; a query that does not fit gets an error
/// reply at once (the client learns the server is busy instead of timing out).
pub(crate) fn offer(tx: &mpsc::Sender<MapInput>, input: MapInput, counts: &Shared<MapCounts>) {
    if let Err(e) = tx.try_send(input) {
        lock(counts).dropped += 1;
        if let mpsc::error::TrySendError::Full(MapInput::Query(q)) = e {
            let _ = q.reply_err("the occupancy map is busy: try again").wait();
        }
    }
}

/// Writes a snapshot of `map` to `path` on the blocking pool; counts the outcome.
async fn write_snapshot(map: &OccupancyMap, path: &Path, counts: &Shared<MapCounts>) {
    let (bytes, target) = (map.snapshot(), path.to_owned());
    let written = tokio::task::spawn_blocking(move || write_atomic(&target, &bytes)).await;
    let mut c = lock(counts);
    match written {
        Ok(Ok(())) => c.snapshots += 1,
        Ok(Err(e)) => {
            c.snapshot_failures += 1;
            tracing::warn!(file = %path.display(), "map snapshot not written (the previous one stays): {e}");
        }
        Err(e) => {
            c.snapshot_failures += 1;
            tracing::warn!("the map snapshot writer failed: {e}");
        }
    }
}

/// Owns the map until every sender is gone, snapshotting it as `snapshot` says (and once
/// more at the end) and, with `ros2`, publishing its grid at the bridge's interval while it
/// changes.
pub(crate) async fn map_task(
    mut map: OccupancyMap,
    mut inputs: mpsc::Receiver<MapInput>,
    counts: Shared<MapCounts>,
    snapshot: SnapshotConfig,
    ros2: Option<Arc<Ros2Bridge>>,
    mut regions: Option<(Ownership, watch::Receiver<Vec<String>>)>,
) {
    let mut watching = regions.is_some();
    if let Some((ownership, _)) = &regions {
        // a snapshot written while this server also held a standby region holds voxels that
        // region's primary answers for now
        let v = map.voxel_m();
        let dropped = map.retain(|[ix, iy, _]| ownership.owns_voxel(ix, iy, v));
        if dropped > 0 {
            tracing::info!(dropped, owned = ?ownership.owned_names(), "map: restored voxels outside the owned regions dropped");
            lock(&counts).voxels = map.len() as u64;
        }
    }
    let mut grid_tick = tokio::time::interval(ros2.as_ref().map_or(Duration::from_secs(3600), |r| r.grid_interval));
    grid_tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut grid_frames = None;
    let mut tick = tokio::time::interval(Duration::from_secs_f64(snapshot.interval_s));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    tick.reset(); // the start already wrote one
    let mut snapshotted_frames = map.frames();
    loop {
        let input = tokio::select! {
            input = inputs.recv() => input,
            changed = async { match regions.as_mut() { Some((_, rx)) => rx.changed().await.is_ok(), None => std::future::pending().await } }, if watching => {
                match (changed, regions.as_mut()) {
                    (true, Some((ownership, rx))) => {
                        let names = rx.borrow_and_update().clone();
                        if ownership.set_owned(&names) {
                            // the regions' new owner is the only one answering for them now
                            let v = map.voxel_m();
                            let released = map.retain(|[ix, iy, _]| ownership.owns_voxel(ix, iy, v));
                            tracing::info!(owned = ?names, released, "map: regions changed");
                            lock(&counts).voxels = map.len() as u64;
                        }
                    }
                    _ => watching = false, // the region task ended
                }
                continue;
            }
            _ = tick.tick(), if snapshot.file.is_some() => {
                if let Some(path) = snapshot.file.as_deref().filter(|_| map.frames() != snapshotted_frames) {
                    write_snapshot(&map, path, &counts).await;
                    snapshotted_frames = map.frames();
                }
                continue;
            }
            _ = grid_tick.tick(), if ros2.is_some() => {
                if let Some(bridge) = ros2.as_ref().filter(|_| grid_frames != Some(map.frames())) {
                    // the grid is built here, where the map is; the bridge only sends it
                    if let Some(grid) = cpml_ros2::convert::occupancy_grid(&map, unix_now_ns()) {
                        bridge.publish_grid(&grid).await;
                        grid_frames = Some(map.frames());
                    }
                }
                continue;
            }
        };
        let Some(input) = input else { break };
        match input {
            MapInput::Frame(mut frame) => {
                // a frame classified before a release still holds the released region's voxels
                let stale =
                    regions.as_ref().map(|(o, _)| o).filter(|o| !frame.regions.iter().all(|r| o.owns_region(r)));
                if let Some(ownership) = stale {
                    let v = f64::from(frame.voxel_size_m);
                    frame.voxels.retain(|x| ownership.owns_voxel(x.ix, x.iy, v));
                }
                let result = map.integrate(&frame);
                let mut c = lock(&counts);
                match result {
                    Ok(_) => c.frames += 1,
                    Err(e) => {
                        c.rejected_frames += 1;
                        tracing::warn!(cycle = frame.fusion_cycle, "occupancy frame not integrated: {e}");
                    }
                }
                c.voxels = map.len() as u64;
                c.refused_voxels = map.refused_voxels();
            }
            MapInput::Query(q) => {
                let reply =
                    MapQuery::parse(q.parameters().iter(), &map).and_then(|mq| answer(&map, &mq, unix_now_ns()));
                let sent = match reply {
                    Ok(mut reply) => {
                        reply.regions = regions.as_ref().map(|(o, _)| o.owned_names()).unwrap_or_default();
                        reply.hall_regions = regions
                            .as_ref()
                            .map(|(o, _)| o.plan().areas().iter().map(|a| a.name.clone()).collect())
                            .unwrap_or_default();
                        lock(&counts).queries += 1;
                        q.reply(q.key_expr().clone(), wire::encode(&reply)).await
                    }
                    Err(e) => {
                        lock(&counts).query_errors += 1;
                        tracing::debug!(selector = %q.selector(), kind = e.kind(), "map query refused: {e}");
                        q.reply_err(e.to_string()).await
                    }
                };
                if let Err(e) = sent {
                    tracing::debug!("map reply failed: {e}");
                }
            }
        }
    }
    if let Some(path) = &snapshot.file {
        write_snapshot(&map, path, &counts).await;
    }
}
