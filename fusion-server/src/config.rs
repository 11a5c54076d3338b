//! The server's configuration: a TOML file, overridden by `CPML_SERVER_*` / `CPML_*`
//! environment variables, overridden by flags (clap reads a variable only where its flag is
//! absent). Errors name the field.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use cpml_endpoint::EndpointArgs;
use cpml_proto::keys::Keys;
use cpml_world::{Layout, RobotSpec};
use fusion_core::filters::{thesis_filters, Filter};
use fusion_core::graph::GraphConfig;
use fusion_core::labels::LabellerConfig;
use fusion_core::pairing::{FusionPolicy, PairingConfig, UnpairedPolicy};
use fusion_core::server::ServerConfig;
use fusion_core::transform::AxisMap;

/// Everything the fusion server reads from its file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FusionServerConfig {
    /// Robot ids served.
    pub robots: Vec<u32>,
    /// Layout: layout1..3 or a layout TOML file (labelling and the arena origin).
    pub layout: String,
    /// Key expression prefix.
    pub key_prefix: String,
    /// Largest distance of a fused frame from its cycle's middle, ms (δt; thesis 500).
    pub pairing_window_ms: f64,
    /// Longest a fusion cycle waits after its first frame arrived, ms.
    pub fusion_deadline_ms: f64,
    /// `wait` (for the other robots' frames of a cycle, up to the deadline) or `at-once`
    /// (every frame on arrival, with the others' newest frames).
    pub fusion_policy: FusionPolicy,
    /// The robots' radar frame rate, Hz: one fusion cycle per frame period.
    pub frame_rate_hz: f64,
    /// Announce the cycle phase in clock-sync requests, so robots that can trigger their
    /// radars capture each cycle's frames together.
    pub announce_phase: bool,
    /// How far ahead of the server's present a message's timestamp may be, ms; beyond it the
    /// message is rejected as `future_timestamp`.
    pub future_tolerance_ms: f64,
    /// Frames without partner: fuse-alone or drop.
    pub unpaired: UnpairedPolicy,
    /// Clock-sync exchanges per robot, one every this many ms.
    pub clock_sync_interval_ms: f64,
    /// Filters in order (thesis chain by default).
    pub filters: Vec<Filter>,
    /// Labeller margins.
    pub labeller: LabellerConfig,
    /// Graph settings.
    pub graph: GraphConfig,
    /// Robot geometry.
    pub robot: RobotSpec,
    /// Per-robot axis maps of the pose source, keyed by robot id (e.g. `[axis_maps.2]
    /// matrix = [[0, -1, 0], [-1, 0, 0], [0, 0, 1]]` for a source reporting x = −y, y = −x).
    pub axis_maps: BTreeMap<String, AxisMap>,
    /// The occupancy model run on every cycle (the shipped one by default).
    pub model: crate::occupancy::ModelConfig,
    /// The persistent occupancy map and its queries.
    pub map: occupancy_map::MapConfig,
    /// Where the map survives a restart (off unless `file` is set).
    pub map_snapshot: crate::map_service::SnapshotConfig,
    /// Record every message received and published to this file (docs/recording.md); an
    /// existing recording is appended to.
    pub record: Option<std::path::PathBuf>,
    /// ROS 2 topics on rmw_zenoh's key expressions (off by default; docs/ros2.md).
    pub ros2: crate::ros2_bridge::Ros2Config,
    /// The hall split between servers: which regions this one answers for (docs/regions.md;
    /// none by default: the whole arena).
    pub regions: crate::regions::RegionsConfig,
    /// Zenoh endpoint.
    pub zenoh: EndpointArgs,
}

impl Default for FusionServerConfig {
    fn default() -> Self {
        FusionServerConfig {
            robots: vec![1, 2],
            layout: "layout1".into(),
            key_prefix: "cpml".into(),
            pairing_window_ms: 500.0,
            fusion_deadline_ms: 50.0,
            fusion_policy: FusionPolicy::Wait,
            frame_rate_hz: 30.0,
            announce_phase: true,
            future_tolerance_ms: 100.0,
            unpaired: UnpairedPolicy::FuseAlone,
            clock_sync_interval_ms: 100.0,
            filters: thesis_filters(),
            labeller: LabellerConfig::default(),
            graph: GraphConfig::default(),
            robot: RobotSpec::default(),
            axis_maps: BTreeMap::new(),
            model: crate::occupancy::ModelConfig::default(),
            map: occupancy_map::MapConfig::default(),
            map_snapshot: Default::default(),
            record: None,
            ros2: Default::default(),
            regions: Default::default(),
            zenoh: EndpointArgs::default(),
        }
    }
}

pub use cpml_endpoint::ConfigError;

/// The longest the server waits for a robot's clock-sync answer, ms. A robot behind a slow
/// link (a round trip above the exchange interval) still gets its clock estimated: the
/// estimator weighs exchanges by their round trip, so a slow answer is a usable one.
pub const CLOCK_ANSWER_TIMEOUT_MS: f64 = 1000.0;

/// How long each clock-sync exchange waits for its answer, ms, with exchanges every
/// `interval_ms`: [`CLOCK_ANSWER_TIMEOUT_MS`], or the interval if that is longer. Exchanges
/// start on the interval whether or not the last was answered (NTP's way), so a robot whose
/// round trip exceeds the interval has several in flight and is estimated from its first
/// answer, and a lost request on a fast link costs one interval, not the wait.
pub fn clock_answer_timeout_ms(interval_ms: f64) -> f64 {
    interval_ms.max(CLOCK_ANSWER_TIMEOUT_MS)
}

impl FusionServerConfig {
    /// Reads a TOML file.
    pub fn from_file(path: &Path) -> Result<Self, ConfigError> {
        cpml_endpoint::config_from_file(path)
    }

    /// The keys.
    pub fn keys(&self) -> Result<Keys, ConfigError> {
        Keys::new(&self.key_prefix).map_err(|e| ConfigError::Invalid { field: "key_prefix", message: e.to_string() })
    }

    /// Validates and builds the core's configuration.
    pub fn core_config(&self) -> Result<ServerConfig, ConfigError> {
        let invalid = |field, message: String| ConfigError::Invalid { field, message };
        if self.robots.is_empty() || self.robots.contains(&0) {
            return Err(invalid("robots", "need at least one robot id, none of them 0".into()));
        }
        self.keys()?;
        for (field, v) in [
            ("pairing_window_ms", self.pairing_window_ms),
            ("fusion_deadline_ms", self.fusion_deadline_ms),
            ("clock_sync_interval_ms", self.clock_sync_interval_ms),
            ("future_tolerance_ms", self.future_tolerance_ms),
        ] {
            if !(v.is_finite() && v > 0.0 && v <= 60_000.0) {
                return Err(invalid(field, format!("{v} must be in (0, 60000] ms")));
            }
        }
        if !(self.frame_rate_hz.is_finite() && (0.1..=1000.0).contains(&self.frame_rate_hz)) {
            return Err(invalid("frame_rate_hz", format!("{} must be in [0.1, 1000] Hz", self.frame_rate_hz)));
        }
        let layout = Layout::load(&self.layout).map_err(|e| invalid("layout", e.to_string()))?;
        let mut robots = self.robots.clone();
        robots.sort_unstable();
        robots.dedup();
        let regions = self.regions.ownership(&layout.arena)?;
        let mut core = ServerConfig::new(layout, robots);
        core.regions = regions;
        core.robot = self.robot;
        core.pairing = PairingConfig {
            window_ns: (self.pairing_window_ms * 1e6) as i64,
            deadline_ns: (self.fusion_deadline_ms * 1e6) as i64,
            unpaired: self.unpaired,
            period_ns: (1e9 / self.frame_rate_hz).round() as i64,
            policy: self.fusion_policy,
        };
        core.future_tolerance_ns = (self.future_tolerance_ms * 1e6) as i64;
        core.filters = self.filters.clone();
        core.labeller = self.labeller;
        core.graph = self.graph;
        self.map.validate().map_err(|e| invalid(e.field, e.message))?;
        self.map_snapshot.validate()?;
        self.ros2.validate()?;
        for f in &core.filters {
            f.validate().map_err(|e| invalid("filters", e.to_string()))?;
        }
        for (id, map) in &self.axis_maps {
            let robot: u32 = id.parse().map_err(|_| invalid("axis_maps", format!("key {id:?} is not a robot id")))?;
            if !core.robots.contains(&robot) {
                return Err(invalid("axis_maps", format!("robot {robot} is not in robots")));
            }
            if !map.is_signed_permutation() {
                return Err(invalid("axis_maps", format!("robot {robot}: the matrix must be a signed permutation")));
            }
            core.axis_maps.insert(robot, *map);
        }
        Ok(core)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn filters_and_policies_parse_from_toml() {
        let c: FusionServerConfig = toml::from_str(
            "robots = [1, 2, 3]\nunpaired = 'drop'\n[[filters]]\nkind = 'snr'\nmin_db = 6.0\n[[filters]]\nkind = 'outlier'\nneighbours = 10\nstd_ratio = 2.0\n",
        )
        .unwrap();
        let core = c.core_config().unwrap();
        assert_eq!(core.robots, vec![1, 2, 3]);
        assert_eq!(core.pairing.unpaired, UnpairedPolicy::Drop);
        assert_eq!(core.filters, vec![Filter::Snr { min_db: 6.0 }, Filter::Outlier { neighbours: 10, std_ratio: 2.0 }]);
    }

    #[test]
    fn the_example_config_is_valid() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("server.example.toml");
        let c = FusionServerConfig::from_file(&path).unwrap();
        let core = c.core_config().unwrap();
        assert!(c.model.load(&core.graph, core.robots.len()).unwrap().is_some());
    }

    #[test]
    fn bad_values_name_the_field() {
        let e = toml::from_str::<FusionServerConfig>("[[filters]]\nkind = 'sharpen'\n").unwrap_err();
        assert!(e.to_string().contains("sharpen"), "{e}");
        let e = toml::from_str::<FusionServerConfig>("fusion_policy = 'hurry'\n").unwrap_err();
        assert!(e.to_string().contains("fusion_policy") && e.to_string().contains("at-once"), "{e}");
        let c = FusionServerConfig { fusion_deadline_ms: -1.0, ..Default::default() };
        assert!(c.core_config().unwrap_err().to_string().starts_with("fusion_deadline_ms"));
        let c = FusionServerConfig { filters: vec![Filter::Height { min_m: 3.0, max_m: 1.0 }], ..Default::default() };
        let e = c.core_config().unwrap_err().to_string();
        assert!(e.starts_with("filters") && e.contains("min_m"), "{e}");
        let c: FusionServerConfig =
            toml::from_str("[axis_maps.2]\nmatrix = [[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]\n").unwrap();
        assert_eq!(c.core_config().unwrap().axis_maps[&2], AxisMap::swap_negate_xy());
        let c: FusionServerConfig =
            toml::from_str("[axis_maps.7]\nmatrix = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]\n").unwrap();
        assert!(c.core_config().unwrap_err().to_string().contains("robot 7"));
        for (table, field) in [
            ("[ros2]\ndomain_id = 300\n", "ros2.domain_id"),
            ("[ros2]\nnode = 'fusion-server'\n", "ros2.node"),
            ("[ros2]\nnamespace = 'warehouse'\n", "ros2.namespace"),
            ("[ros2]\ngrid_interval_s = 0.0\n", "ros2.grid_interval_s"),
        ] {
            let c: FusionServerConfig = toml::from_str(table).unwrap();
            assert!(c.core_config().unwrap_err().to_string().starts_with(field), "{table}");
        }
        let c: FusionServerConfig = toml::from_str("[ros2]\nenabled = true\nnamespace = '/hall_a'\n").unwrap();
        c.core_config().unwrap();
        assert_eq!(c.ros2.topic("map"), "/hall_a/map");
        let c = FusionServerConfig { robots: vec![], ..Default::default() };
        assert!(c.core_config().unwrap_err().to_string().starts_with("robots"));
    }

    const HALVES: &str = "[[regions.area]]\nname = 'west'\nx_min_m = -100.0\nx_max_m = 0.0\ny_min_m = -100.0\ny_max_m = 100.0\n[[regions.area]]\nname = 'east'\nx_min_m = 0.0\nx_max_m = 100.0\ny_min_m = -100.0\ny_max_m = 100.0\n";

    #[test]
    fn regions_parse_and_bad_ones_name_the_field() {
        let c: FusionServerConfig =
            toml::from_str(&format!("[regions]\nprimary = ['west']\nstandby = ['east']\n{HALVES}")).unwrap();
        let core = c.core_config().unwrap();
        assert_eq!(core.regions.unwrap().owned_names(), vec!["west".to_owned()]);
        assert!(FusionServerConfig::default().core_config().unwrap().regions.is_none(), "no regions: the whole arena");
        for (table, field) in [
            ("[regions]\nprimary = ['west']\n", "regions.primary"),
            (&format!("[regions]\nprimary = ['north']\n{HALVES}"), "regions.primary"),
            (&format!("[regions]\nprimary = ['west']\nstandby = ['west']\n{HALVES}"), "regions.standby"),
            (&format!("[regions]\n{HALVES}"), "regions.primary"),
            (
                &format!("[regions]\nprimary = ['west']\ntakeover_after_ms = -1.0\n{HALVES}"),
                "regions.takeover_after_ms",
            ),
            (
                &format!("[regions]\nprimary = ['west']\n{}", HALVES.replace("x_max_m = 0.0", "x_max_m = -1.0")),
                "regions.area",
            ),
            (
                &format!("[regions]\nprimary = ['west']\n{}", HALVES.replace("x_max_m = 100.0", "x_max_m = -200.0")),
                "regions.area[1].x_max_m",
            ),
        ] {
            let c: FusionServerConfig = toml::from_str(table).unwrap();
            let e = c.core_config().unwrap_err().to_string();
            assert!(e.starts_with(field), "{table}: {e}");
        }
    }
}
