//! The occupancy worker: runs the model on each cycle in order (on tokio's blocking pool, so
//! the core task keeps taking radar frames and pairing them while a graph is being
//! classified), publishes the `OccupancyFrame` (and, when enabled, its ROS 2 form) and hands
//! it to the map.

use std::sync::Arc;

use tokio::sync::mpsc;

use cpml_endpoint::unix_now_ns;
use cpml_proto::wire;
use cpml_recording::{Direction, RecordingSink};
use cpml_stats::Confusion;
use fusion_core::server::Cycle;

use crate::map_service::{offer, MapCounts, MapInput};
use crate::occupancy::{frame_message, score, FrameTiming, OccupancyModel};
use crate::ros2_bridge::Ros2Bridge;
use crate::shared::{lock, record, Latencies, Shared};

/// Cycles waiting for the model; beyond this the core does not wait, it drops (counted). A
/// second of cycles: when a robot's first clock estimate releases the frames held for it,
/// the sets come in a burst (8 dropped two cycles of a ten-robot start-up at 500 nodes).
pub(crate) const INFERENCE_QUEUE: usize = 32;

/// What the occupancy worker counts (read by stats queries and the final report).
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct OccupancyCounts {
    pub(crate) published: u64,
    /// Published frames without a voxel (nothing seen, or nothing in this server's regions).
    pub(crate) empty: u64,
    pub(crate) failures: u64,
    pub(crate) dropped: u64,
    pub(crate) online: Confusion,
}

/// What the occupancy worker needs.
pub(crate) struct WorkerContext {
    pub(crate) model: Arc<OccupancyModel>,
    /// Robot ids in slot order (sorted), as the graph's per-robot features.
    pub(crate) robots: Vec<u32>,
    pub(crate) voxel_m: f64,
    pub(crate) latency: Shared<Latencies>,
    pub(crate) counts: Shared<OccupancyCounts>,
    /// Where published frames go next: the map task (none when the map is off).
    pub(crate) map: Option<(mpsc::Sender<MapInput>, Shared<MapCounts>)>,
    pub(crate) recorder: Option<RecordingSink>,
    /// The occupancy frame key (for the recording).
    pub(crate) key: String,
    /// ROS 2 publication of each frame's occupied voxels (when enabled).
    pub(crate) ros2: Option<Arc<Ros2Bridge>>,
}

/// Classifies and publishes every cycle it is given; ends when the sender is dropped and
/// the queue is empty (the drain: every accepted cycle is published).
pub(crate) async fn occupancy_worker(
    cx: WorkerContext,
    mut cycles: mpsc::Receiver<(Cycle, i64)>,
    publisher: zenoh::pubsub::Publisher<'static>,
) {
    while let Some((cycle, preprocessing_ns)) = cycles.recv().await {
        let model = cx.model.clone();
        let ran = tokio::task::spawn_blocking(move || {
            let started = std::time::Instant::now();
            let probabilities = model.probabilities(&cycle);
            (cycle, probabilities, started.elapsed().as_nanos() as i64)
        })
        .await;
        let Ok((cycle, probabilities, inference_ns)) = ran else {
            lock(&cx.counts).failures += 1;
            continue;
        };
        let probabilities = match probabilities {
            Ok(p) => p,
            Err(e) => {
                lock(&cx.counts).failures += 1;
                tracing::warn!(cycle = cycle.index, "occupancy model failed: {e}");
                continue;
            }
        };
        let timing = FrameTiming { preprocessing_ns, inference_ns, published_ns: unix_now_ns() };
        let frame = frame_message(&cycle, &probabilities, &cx.robots, cx.voxel_m, &cx.model, &timing);
        let bytes = wire::encode(&frame);
        if let Some(r) = &cx.recorder {
            r.record(Direction::Published, timing.published_ns, &cx.key, &bytes);
        }
        let sent = publisher.put(bytes).await;
        let published = unix_now_ns();
        {
            let mut latency = lock(&cx.latency);
            // an empty frame ran no model: its microseconds would flatter the model's figures
            if !probabilities.is_empty() {
                record(&mut latency, "inference", published, inference_ns);
            }
            if let Some(newest) = cycle.sources.iter().map(|s| s.server_timestamp_ns).max() {
                record(&mut latency, "end_to_end", published, published - newest);
            }
        }
        {
            let mut counts = lock(&cx.counts);
            score(&mut counts.online, &cycle, &probabilities, cx.model.threshold());
            match sent {
                Ok(()) => {
                    counts.published += 1;
                    counts.empty += u64::from(frame.voxels.is_empty());
                }
                Err(e) => tracing::warn!("publishing an occupancy frame failed: {e}"),
            }
        }
        if let Some(ros2) = &cx.ros2 {
            ros2.publish_voxels(&frame).await;
        }
        if let Some((tx, map_counts)) = &cx.map {
            offer(tx, MapInput::Frame(frame), map_counts);
        }
    }
}
