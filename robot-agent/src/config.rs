//! The agent's configuration: a TOML file, overridden by `CPML_AGENT_*` / `CPML_*`
//! environment variables, overridden by flags (clap reads a variable only where its flag is
//! absent). Errors name the field.

use std::path::Path;

use serde::{Deserialize, Serialize};

use cpml_endpoint::EndpointArgs;
use cpml_proto::keys::Keys;
use cpml_proto::v1::PointCodec;
use cpml_sim::{ClockModel, PoseConfig, RadarConfig, SessionSpec};
use cpml_world::{Layout, RobotSpec, Scenario};

/// Point codec names as written in config files and flags.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum CodecName {
    /// Fixed point + Morton order + zig-zag deltas, Golomb-Rice coded (default, smallest).
    QuantDeltaRice,
    /// Fixed point + Morton order + zig-zag varints + LZ4.
    QuantDeltaLz4,
    /// Raw float32 (for comparison).
    RawF32,
}

impl From<CodecName> for PointCodec {
    fn from(c: CodecName) -> Self {
        match c {
            CodecName::QuantDeltaRice => PointCodec::QuantDeltaRice,
            CodecName::QuantDeltaLz4 => PointCodec::QuantDeltaLz4,
            CodecName::RawF32 => PointCodec::RawF32,
        }
    }
}

/// Everything a robot agent needs. Every field has a default; `id` usually comes from `--id`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AgentConfig {
    /// Robot id, 1..=robots.
    pub id: u32,
    /// Layout: `layout1`..`layout3` or a path to a layout TOML file.
    pub layout: String,
    /// Motion scenario.
    pub scenario: Scenario,
    /// Session seed; every agent of a session must use the same one.
    pub seed: u64,
    /// Robots in the session (the agent simulates the others as obstacles it can see).
    pub robots: usize,
    /// Point codec for radar frames.
    pub codec: CodecName,
    /// Key expression prefix.
    pub key_prefix: String,
    /// Wall-clock time (Unix ns) that is session time 0. Agents of one session share it; with
    /// the default 0 any agents started independently agree on where every robot is.
    pub session_epoch_unix_ns: i64,
    /// Stop after this many seconds (unset: run until SIGINT/SIGTERM).
    pub duration_s: Option<f64>,
    /// The agent's clock error.
    pub clock: ClockModel,
    /// Robot geometry.
    pub robot: RobotSpec,
    /// Radar model.
    pub radar: RadarConfig,
    /// Pose stream.
    pub pose: PoseConfig,
    /// Publish this robot's messages from a server recording instead of simulating (see
    /// `replay`); the run ends with the recording unless `duration_s` is shorter.
    pub replay: Option<std::path::PathBuf>,
    /// Subscribe to the occupancy frames and time their arrival (see `downlink`).
    pub downlink: bool,
    /// Voxels within this distance of the robot are the ones it keeps from each frame, m.
    pub downlink_radius_m: f64,
    /// Trigger the radar at the fusion cycles' phase when the server announces one (a real
    /// radar's frame trigger; simulated frames are taken at the shifted instants).
    pub align_phase: bool,
    /// Zenoh endpoint.
    pub zenoh: EndpointArgs,
}

impl Default for AgentConfig {
    fn default() -> Self {
        AgentConfig {
            id: 1,
            layout: "layout1".to_owned(),
            scenario: Scenario::HorizontalDiagonal,
            seed: 1,
            robots: 2,
            codec: CodecName::QuantDeltaRice,
            key_prefix: "cpml".to_owned(),
            session_epoch_unix_ns: 0,
            duration_s: None,
            clock: ClockModel::default(),
            robot: RobotSpec::default(),
            radar: RadarConfig::default(),
            pose: PoseConfig::default(),
            replay: None,
            downlink: true,
            downlink_radius_m: 3.0,
            align_phase: true,
            zenoh: EndpointArgs::default(),
        }
    }
}

pub use cpml_endpoint::ConfigError;

impl AgentConfig {
    /// Reads a TOML file (missing fields take their defaults).
    pub fn from_file(path: &Path) -> Result<Self, ConfigError> {
        cpml_endpoint::config_from_file(path)
    }

    /// Parses TOML text; `origin` names it in errors.
    pub fn from_toml(text: &str, origin: &str) -> Result<Self, ConfigError> {
        cpml_endpoint::config_from_toml(text, origin)
    }

    /// Checks everything and builds the session spec.
    pub fn session_spec(&self) -> Result<SessionSpec, ConfigError> {
        let invalid = |field, message: String| ConfigError::Invalid { field, message };
        if self.robots == 0 || self.robots > 64 {
            return Err(invalid("robots", format!("{} is not in 1..=64", self.robots)));
        }
        if self.id == 0 || self.id as usize > self.robots {
            // an agent simulates the whole fleet, so it must be told the fleet's size
            return Err(invalid(
                "id",
                format!(
                    "{} is not in 1..={} (robots): give every agent of a fleet of N robots --robots N, \
                     as the server's robot list has",
                    self.id, self.robots
                ),
            ));
        }
        Keys::new(&self.key_prefix).map_err(|e| invalid("key_prefix", e.to_string()))?;
        if let Some(d) = self.duration_s {
            if !(d.is_finite() && d > 0.0) {
                return Err(invalid("duration_s", format!("{d} must be a positive number of seconds")));
            }
        }
        if !(self.downlink_radius_m.is_finite() && self.downlink_radius_m > 0.0) {
            return Err(invalid(
                "downlink_radius_m",
                format!("{} must be a positive distance", self.downlink_radius_m),
            ));
        }
        self.clock.validate().map_err(|e| invalid("clock", e.to_string()))?;
        self.radar.validate().map_err(|e| invalid("radar", e.to_string()))?;
        self.pose.validate().map_err(|e| invalid("pose", e.to_string()))?;
        let layout = Layout::load(&self.layout).map_err(|e| invalid("layout", e.to_string()))?;
        Ok(SessionSpec {
            layout,
            scenario: self.scenario,
            seed: self.seed,
            robots: self.robots,
            robot: self.robot,
            radar: self.radar.clone(),
            pose: self.pose,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_partial_file_takes_defaults() {
        let c = AgentConfig::from_toml("id = 2\nscenario = 'random'\n[clock]\noffset_ns = 250000000\n", "t").unwrap();
        assert_eq!(c.id, 2);
        assert_eq!(c.scenario, Scenario::Random);
        assert_eq!(c.clock.offset_ns, 250_000_000);
        assert_eq!(c.radar, RadarConfig::default());
        c.session_spec().unwrap();
    }

    #[test]
    fn bad_values_name_their_field() {
        let e = AgentConfig::from_toml("idd = 2\n", "agent.toml").unwrap_err();
        assert!(e.to_string().contains("idd"), "{e}");
        let e = AgentConfig::from_toml("scenario = 'sideways'\n", "agent.toml").unwrap_err();
        assert!(e.to_string().contains("scenario"), "{e}");
        let e = AgentConfig { id: 3, ..Default::default() }.session_spec().unwrap_err();
        assert!(e.to_string().starts_with("id:") && e.to_string().contains("--robots N"), "{e}");
        let mut c = AgentConfig::default();
        c.radar.frame_rate_hz = -1.0;
        assert!(c.session_spec().unwrap_err().to_string().contains("radar.frame_rate_hz"));
        let c = AgentConfig { layout: "nowhere.toml".into(), ..Default::default() };
        assert!(c.session_spec().unwrap_err().to_string().starts_with("layout:"));
        let mut c = AgentConfig::default();
        c.clock.drift_ppm = 500.0;
        assert!(c.session_spec().unwrap_err().to_string().contains("clock.drift_ppm"));
    }
}
