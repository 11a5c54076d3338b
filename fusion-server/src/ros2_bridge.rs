//! ROS 2 topics straight from the server, without a bridge process (off unless `[ros2]
//! enabled`): rmw_zenoh's key expressions, CDR payloads, attachments and liveliness tokens
//! (`cpml_ros2::rmw_zenoh`), so a ROS 2 node on rmw_zenoh subscribes to
//!
//! - `<namespace>/map`: `nav_msgs/msg/OccupancyGrid` of the persistent map, every
//!   `grid_interval_s` while it changes;
//! - `<namespace>/cpml/occupied_voxels`: `sensor_msgs/msg/PointCloud2` of each occupancy
//!   frame's occupied voxels (centres and probability);
//! - `<namespace>/robot<N>/pose`: `geometry_msgs/msg/PoseStamped` of every accepted pose.
//!
//! Everything is in the `world` frame and stamped in the server's clock (robots' stamps
//! corrected by their clock estimate), so the topics line up in ROS 2.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicI64, AtomicU64, Ordering};
use std::time::Duration;

use serde::{Deserialize, Serialize};
use zenoh::liveliness::LivelinessToken;
use zenoh::pubsub::Publisher;

use cpml_proto::v1;
use cpml_ros2::msgs::{OccupancyGrid, PointCloud2, PoseStamped, RosMessage};
use cpml_ros2::rmw_zenoh;

use crate::config::ConfigError;
use crate::shell::{zenoh_error, ServerError};

/// The `[ros2]` table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Ros2Config {
    /// Publish the ROS 2 topics.
    pub enabled: bool,
    /// `ROS_DOMAIN_ID` of the subscribers (0..=232).
    pub domain_id: u32,
    /// Namespace of the node and its topics (`/` for none).
    pub namespace: String,
    /// The node's name in the ROS graph.
    pub node: String,
    /// Seconds between occupancy grids (while the map changes).
    pub grid_interval_s: f64,
}

impl Default for Ros2Config {
    fn default() -> Self {
        Ros2Config {
            enabled: false,
            domain_id: 0,
            namespace: "/".into(),
            node: "cpml_fusion_server".into(),
            grid_interval_s: 1.0,
        }
    }
}

impl Ros2Config {
    /// Checks every field (also when disabled, so a bad table fails at once).
    pub fn validate(&self) -> Result<(), ConfigError> {
        let invalid = |field, message: String| ConfigError::Invalid { field, message };
        if self.domain_id > 232 {
            return Err(invalid("ros2.domain_id", format!("{} is not a ROS domain id (0..=232)", self.domain_id)));
        }
        if !(self.grid_interval_s.is_finite() && (0.1..=3600.0).contains(&self.grid_interval_s)) {
            return Err(invalid("ros2.grid_interval_s", format!("{} must be in [0.1, 3600] s", self.grid_interval_s)));
        }
        if !rmw_zenoh::is_name_segment(&self.node) {
            return Err(invalid(
                "ros2.node",
                format!("{:?} is not a ROS node name ([A-Za-z_][A-Za-z0-9_]*)", self.node),
            ));
        }
        if self.namespace != "/" {
            rmw_zenoh::check_topic_name(&self.namespace).map_err(|e| invalid("ros2.namespace", e.to_string()))?;
        }
        Ok(())
    }

    fn node(&self, zid: String) -> rmw_zenoh::Node {
        rmw_zenoh::Node {
            domain_id: self.domain_id,
            zid,
            node_id: 0,
            namespace: self.namespace.clone(),
            name: self.node.clone(),
        }
    }

    /// A topic's fully qualified name.
    pub fn topic(&self, name: &str) -> String {
        match self.namespace.as_str() {
            "/" => format!("/{name}"),
            ns => format!("{ns}/{name}"),
        }
    }
}

/// One ROS 2 publisher: its Zenoh publisher, token and sequence numbers.
struct RosPublisher {
    spec: rmw_zenoh::Publisher,
    publisher: Publisher<'static>,
    _token: LivelinessToken,
    seq: AtomicI64,
}

/// The server's ROS 2 publishers.
pub(crate) struct Ros2Bridge {
    _node: LivelinessToken,
    grid: RosPublisher,
    voxels: RosPublisher,
    poses: BTreeMap<u32, RosPublisher>,
    /// Between grids.
    pub(crate) grid_interval: Duration,
    /// Messages published.
    pub(crate) published: AtomicU64,
    /// Messages Zenoh refused (logged at debug).
    pub(crate) failures: AtomicU64,
}

impl Ros2Bridge {
    /// Declares the node and its publishers on `zenoh` (none when disabled).
    pub(crate) async fn declare(
        zenoh: &zenoh::Session,
        config: &Ros2Config,
        robots: &[u32],
    ) -> Result<Option<Ros2Bridge>, ServerError> {
        if !config.enabled {
            return Ok(None);
        }
        let node = config.node(zenoh.zid().to_string());
        let bad_topic =
            |e: rmw_zenoh::TopicError| ConfigError::Invalid { field: "ros2.namespace", message: e.to_string() };
        let mut entity = 0;
        let mut declare = async |topic: String, type_name: &str| -> Result<RosPublisher, ServerError> {
            entity += 1;
            let spec = rmw_zenoh::Publisher::new(&node, entity, &topic, type_name).map_err(bad_topic)?;
            let publisher = zenoh.declare_publisher(spec.key_expr.clone()).await.map_err(zenoh_error)?;
            let token = zenoh.liveliness().declare_token(spec.token.clone()).await.map_err(zenoh_error)?;
            tracing::info!(topic, key = %spec.key_expr, "ROS 2 publisher");
            Ok(RosPublisher { spec, publisher, _token: token, seq: AtomicI64::new(0) })
        };
        let grid = declare(config.topic("map"), OccupancyGrid::TYPE).await?;
        let voxels = declare(config.topic("cpml/occupied_voxels"), PointCloud2::TYPE).await?;
        let mut poses = BTreeMap::new();
        for r in robots {
            poses.insert(*r, declare(config.topic(&format!("robot{r}/pose")), PoseStamped::TYPE).await?);
        }
        let node_token = zenoh.liveliness().declare_token(node.token()).await.map_err(zenoh_error)?;
        Ok(Some(Ros2Bridge {
            _node: node_token,
            grid,
            voxels,
            poses,
            grid_interval: Duration::from_secs_f64(config.grid_interval_s),
            published: AtomicU64::new(0),
            failures: AtomicU64::new(0),
        }))
    }

    async fn put(&self, p: &RosPublisher, message: &impl RosMessage) {
        let seq = p.seq.fetch_add(1, Ordering::Relaxed) + 1;
        let attachment = p.spec.attachment(seq, cpml_endpoint::unix_now_ns());
        match p.publisher.put(message.to_cdr()).attachment(attachment.to_vec()).await {
            Ok(()) => _ = self.published.fetch_add(1, Ordering::Relaxed),
            Err(e) => {
                self.failures.fetch_add(1, Ordering::Relaxed);
                tracing::debug!(key = %p.spec.key_expr, "ROS 2 publication failed: {e}");
            }
        }
    }

    /// A robot's accepted pose, stamped `stamp_ns` (server clock).
    pub(crate) async fn publish_pose(&self, robot: u32, pose: &v1::Pose, stamp_ns: i64) {
        if let Some(p) = self.poses.get(&robot) {
            self.put(p, &cpml_ros2::convert::pose_stamped(pose, stamp_ns)).await;
        }
    }

    /// An occupancy frame's occupied voxels.
    pub(crate) async fn publish_voxels(&self, frame: &v1::OccupancyFrame) {
        let stamp = frame.header.as_ref().map_or_else(cpml_endpoint::unix_now_ns, |h| h.source_timestamp_ns);
        self.put(&self.voxels, &cpml_ros2::convert::voxel_cloud(frame, stamp)).await;
    }

    /// The map's grid.
    pub(crate) async fn publish_grid(&self, grid: &OccupancyGrid) {
        self.put(&self.grid, grid).await;
    }
}
