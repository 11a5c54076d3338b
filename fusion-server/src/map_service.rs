//! The persistent occupancy map in the live server: one task owns the
//! [`occupancy_map::OccupancyMap`], integrates every published occupancy frame and answers the
//! `<prefix>/occupancy/map` queryable (parameters in `docs/map.md`). Frames and queries reach it
//! through one bounded channel, so a query sees the map after every frame published before it.

use tokio::sync::mpsc;
use zenoh::Wait;

use cpml_proto::v1;
use cpml_proto::wire;
use occupancy_map::query::{answer, MapQuery};
use occupancy_map::OccupancyMap;

use cpml_endpoint::unix_now_ns;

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

/// Owns the map until every sender is gone.
pub(crate) async fn map_task(mut map: OccupancyMap, mut inputs: mpsc::Receiver<MapInput>, counts: Shared<MapCounts>) {
    while let Some(input) = inputs.recv().await {
        match input {
            MapInput::Frame(frame) => {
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
                    Ok(reply) => {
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
}
