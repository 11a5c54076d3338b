//! The sweep engine: the live system (agents → one netem link each → fusion server) under each
//! network condition of a grid, and the report.
//!
//! In process, every point gets a fresh [`System`]: a server session listening on TCP and
//! UDP, one link per robot (started ideal so the sessions connect and the clocks are
//! estimated, then switched to the point's profile over Zenoh, as a deployed system would
//! be), and agents whose clocks are exact, so sensor time is comparable with arrival time
//! without the clock estimator's error. Against a deployed system, one session drives the
//! deployment's links and observes it. Either way an observer on the server's side records
//! every radar frame, pose and cycle summary with its arrival time; [`metrics`] turns that
//! into the figures. Points run one after another.

pub mod metrics;
pub mod report;
pub mod virtual_time;

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Duration;

use cpml_endpoint::unix_now_ns;
use cpml_proto::keys::Keys;
use cpml_world::Scenario;
use fusion_core::graph::FeatureSet;
use fusion_core::pairing::FusionPolicy;
use fusion_server::config::FusionServerConfig;
use netem::profile::Loss;
use netem::profiles::LinkProfile;
use netem::proxy::Transport;
use netem::stream::StreamLink;
use netem_node::control::{self, NetemStatus};
use robot_agent::config::AgentConfig;

use crate::error::SystemError;
use crate::observer::Observer;
use crate::system::{LinkSpec, System, SystemSpec};
use metrics::{measure, model_latency, online_f1, ClockWatch, Observation, RobotDownlink};
use report::{Condition, EventOutcome, LinkEvent, ModelTail, PointResult, SweepReport};

/// Why a sweep could not be planned or run.
#[derive(Debug, thiserror::Error)]
pub enum SweepError {
    /// A setting is out of range (the field is named as the CLI spells it).
    #[error("{field}: {message}")]
    Invalid {
        /// The setting.
        field: &'static str,
        /// What is wrong.
        message: String,
    },
    /// The in-process system failed.
    #[error(transparent)]
    System(#[from] SystemError),
    /// The deployed system did not answer as expected.
    #[error("the deployed system: {0}")]
    Deployed(String),
    /// A report could not be written or read.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// A report could not be encoded or decoded.
    #[error("report: {0}")]
    Report(String),
    /// A point failed.
    #[error("point {label} over {transport}: {source}")]
    Point {
        /// The condition's label.
        label: String,
        /// Its transport.
        transport: Transport,
        /// The cause.
        source: Box<SweepError>,
    },
}

fn invalid(field: &'static str, message: impl Into<String>) -> SweepError {
    SweepError::Invalid { field, message: message.into() }
}

/// A deployed system to drive: one session that reaches its links and server.
pub struct Deployed {
    /// The session.
    pub session: zenoh::Session,
    /// Its key layout.
    pub keys: Keys,
    /// The links to reconfigure (names in the netem service's config).
    pub links: Vec<String>,
    /// How long a query may take.
    pub timeout: Duration,
}

/// What to sweep.
#[derive(Debug, Clone)]
pub struct SweepSpec {
    /// Link profiles (shipped names or files).
    pub profiles: Vec<String>,
    /// Transports (in process; a deployment's links have theirs).
    pub transports: Vec<Transport>,
    /// Grid over the uplink base delay, ms (replaces each profile's); empty: the profiles'.
    pub delay_ms: Vec<f64>,
    /// Grid over uplink Bernoulli loss (replaces each profile's loss model); empty: theirs.
    pub loss: Vec<f64>,
    /// Measured seconds per point.
    pub seconds: f64,
    /// Seconds at each point's start left out of the figures.
    pub warmup_s: f64,
    /// Deadline budgets, ms.
    pub budgets_ms: Vec<f64>,
    /// Layout (shipped name or file).
    pub layout: String,
    /// Scenario.
    pub scenario: Scenario,
    /// Session seed (also the links').
    pub seed: u64,
    /// Robots in process (ids 1..=robots, each behind its own link; a deployed system has
    /// its own fleet).
    pub robots: u32,
    /// Simulated messages per point for the link model's own tail (p99.999).
    pub model_messages: usize,
    /// Robots whose link keeps one profile at every point (robot → shipped name or file),
    /// e.g. one robot on LTE while the others' link is swept.
    pub robot_links: BTreeMap<u32, String>,
    /// Timed link changes at every point: an outage, a handover burst.
    pub schedule: Vec<LinkEvent>,
    /// How the in-process links' delivery threads are scheduled (a deployment's netem
    /// service has its own `[scheduling]`).
    pub link_scheduling: netem::sched::Scheduling,
    /// The server's node features, and so its shipped model (in process and in virtual
    /// time; none: those shipped for the fleet's size — SPEC §5.5's for two robots).
    pub features: Option<FeatureSet>,
    /// The fusion policy's deadline: the longest a cycle waits after its first frame
    /// arrived, ms (none: the server's default, 50 ms). Short deadlines trade pairing for
    /// latency on a slow or lossy link.
    pub fusion_deadline_ms: Option<f64>,
    /// Wait for the other robots' frames of a cycle, or fuse each frame at once with the
    /// others' newest (in process and in virtual time).
    pub fusion_policy: FusionPolicy,
    /// Robots trigger their radars on the server's announced cycle phase (the agents'
    /// default; off: each radar keeps its own phase).
    pub align_phase: bool,
}

/// What a sweep tells its caller while it runs.
pub trait SweepProgress: Sync {
    /// Point `index` of `total` starts.
    fn point_started(&self, index: usize, total: usize, condition: &Condition);
    /// How far point `index` is, 0..=1.
    fn point_fraction(&self, index: usize, fraction: f64);
    /// Point `index` is done.
    fn point_done(&self, index: usize, result: &PointResult);
}

/// The links that do not simply run a point's profile: pinned ones and scheduled changes.
struct LinkPlan {
    /// Robot → the profile its link keeps.
    pinned: BTreeMap<u32, LinkProfile>,
    /// The schedule's events with their profiles.
    schedule: Vec<(LinkEvent, LinkProfile)>,
}

impl LinkPlan {
    /// The profile robot `robot`'s link runs at a point of profile `base` (outside events).
    fn profile_of<'a>(&'a self, robot: u32, base: &'a LinkProfile) -> &'a LinkProfile {
        self.pinned.get(&robot).unwrap_or(base)
    }

    /// The link changes of the schedule, in time order: (ns after the window's start, link,
    /// profile); each event's end puts back the link's profile at a point of `base`.
    fn steps(&self, base: &LinkProfile) -> Vec<(i64, String, LinkProfile)> {
        let mut steps = Vec::new();
        for (e, during) in &self.schedule {
            let link = format!("robot{}", e.robot);
            steps.push(((e.from_s * 1e9) as i64, link.clone(), during.clone()));
            steps.push(((e.to_s * 1e9) as i64, link, self.profile_of(e.robot, base).clone()));
        }
        steps.sort_by_key(|(t, _, _)| *t);
        steps
    }

    /// Fails unless every pinned or scheduled robot has a link among `links`.
    fn check_links(&self, links: &[String]) -> Result<(), SweepError> {
        let missing = |r: u32| !links.contains(&format!("robot{r}"));
        if let Some(r) = self.pinned.keys().copied().find(|r| missing(*r)) {
            return Err(invalid("--link", format!("robot{r}: the deployment has no link robot{r} (--links)")));
        }
        if let Some((e, _)) = self.schedule.iter().find(|(e, _)| missing(e.robot)) {
            return Err(invalid("--schedule", format!("{e}: the deployment has no link robot{} (--links)", e.robot)));
        }
        Ok(())
    }
}

/// A point planned: its condition and the profile it runs.
pub type PlannedPoint = (Condition, LinkProfile);

impl SweepSpec {
    /// Validates the settings into the grid's points. For a deployed system, whose
    /// transport is fixed, one point per distinct condition label.
    pub fn plan(&self, deployed: bool) -> Result<Vec<PlannedPoint>, SweepError> {
        if !(self.seconds.is_finite() && self.seconds > 0.0) {
            return Err(invalid("--seconds", "must be a positive number"));
        }
        if !(self.warmup_s.is_finite() && self.warmup_s >= 0.0) {
            return Err(invalid("--warmup-s", "must be a non-negative number"));
        }
        if self.budgets_ms.is_empty() || !self.budgets_ms.iter().all(|b| b.is_finite() && *b > 0.0) {
            return Err(invalid("--budgets-ms", "must be positive numbers"));
        }
        if self.model_messages < 1000 {
            return Err(invalid("--model-messages", "must be at least 1000"));
        }
        if !(1..=64).contains(&self.robots) {
            return Err(invalid("--robots", "1 to 64 robots"));
        }
        if let Some(d) = self.fusion_deadline_ms {
            if !(d.is_finite() && d > 0.0 && d <= 60_000.0) {
                return Err(invalid("--fusion-deadline-ms", format!("{d} must be in (0, 60000] ms")));
            }
        }
        if self.profiles.is_empty() || self.transports.is_empty() {
            return Err(invalid("--profiles / --transports", "name at least one each"));
        }
        cpml_world::Layout::load(&self.layout).map_err(|e| invalid("--layout", e.to_string()))?;
        let delays: Vec<Option<f64>> =
            if self.delay_ms.is_empty() { vec![None] } else { self.delay_ms.iter().copied().map(Some).collect() };
        let losses: Vec<Option<f64>> =
            if self.loss.is_empty() { vec![None] } else { self.loss.iter().copied().map(Some).collect() };
        let pinned = self.pinned_profiles()?;
        if let Some(r) = pinned.keys().find(|r| !deployed && **r > self.robots) {
            return Err(invalid("--link", format!("robot{r}: the sweep runs robots 1..={}", self.robots)));
        }
        let pinned: BTreeMap<u32, String> = pinned.iter().map(|(r, p)| (*r, p.name.clone())).collect();
        self.check_schedule(deployed)?;
        let transports = if deployed { &self.transports[..1] } else { &self.transports[..] };
        let mut points: Vec<PlannedPoint> = Vec::new();
        for name in &self.profiles {
            let base = LinkProfile::load(name).map_err(|e| invalid("--profiles", e.to_string()))?;
            for &transport in transports {
                for &delay_ms in &delays {
                    for &loss in &losses {
                        let mut p = base.clone();
                        if let Some(d) = delay_ms {
                            p.uplink.delay_ms = d;
                        }
                        if let Some(l) = loss {
                            p.uplink.loss = Loss::Bernoulli { p: l };
                        }
                        p.uplink.validate().map_err(|e| invalid("--delay-ms / --loss", format!("uplink.{e}")))?;
                        let condition = Condition {
                            profile: base.name.clone(),
                            transport,
                            delay_ms,
                            loss,
                            pinned: pinned.clone(),
                            events: self.schedule.clone(),
                        };
                        if !points.iter().any(|(c, _)| *c == condition) {
                            points.push((condition, p));
                        }
                    }
                }
            }
        }
        Ok(points)
    }

    /// The profiles of the robots whose link is pinned, loaded (in process: robots
    /// 1..=robots).
    pub fn pinned_profiles(&self) -> Result<BTreeMap<u32, LinkProfile>, SweepError> {
        self.robot_links
            .iter()
            .map(|(robot, name)| {
                if *robot == 0 {
                    return Err(invalid("--link", "robot0: robot ids start at 1"));
                }
                let p = LinkProfile::load(name).map_err(|e| invalid("--link", format!("robot{robot}: {e}")))?;
                Ok((*robot, p))
            })
            .collect()
    }

    /// Checks the schedule: known robots and profiles, inside the window, one event at a time
    /// per robot (a deployment's links are checked when it is driven).
    fn check_schedule(&self, deployed: bool) -> Result<(), SweepError> {
        for (i, e) in self.schedule.iter().enumerate() {
            let bad = |m: String| invalid("--schedule", format!("{e}: {m}"));
            if e.robot == 0 || (!deployed && e.robot > self.robots) {
                return Err(bad(format!("the sweep runs robots 1..={}", self.robots)));
            }
            if !(e.from_s.is_finite()
                && e.to_s.is_finite()
                && 0.0 <= e.from_s
                && e.from_s < e.to_s
                && e.to_s <= self.seconds)
            {
                return Err(bad(format!("needs 0 ≤ from < to ≤ --seconds ({})", self.seconds)));
            }
            LinkProfile::load(&e.profile).map_err(|x| bad(x.to_string()))?;
            let overlaps = |o: &LinkEvent| o.robot == e.robot && o.from_s < e.to_s && e.from_s < o.to_s;
            if let Some(o) = self.schedule[..i].iter().find(|o| overlaps(o)) {
                return Err(bad(format!("overlaps {o}")));
            }
        }
        Ok(())
    }

    /// The pinned links' and the schedule's profiles, loaded once for the whole sweep.
    fn link_plan(&self) -> Result<LinkPlan, SweepError> {
        let schedule = self
            .schedule
            .iter()
            .map(|e| {
                let p = LinkProfile::load(&e.profile).map_err(|x| invalid("--schedule", format!("{e}: {x}")))?;
                Ok((e.clone(), p))
            })
            .collect::<Result<_, SweepError>>()?;
        Ok(LinkPlan { pinned: self.pinned_profiles()?, schedule })
    }

    /// The node features the server builds for a fleet of `robots`.
    pub fn features_for(&self, robots: usize) -> FeatureSet {
        self.features.unwrap_or_else(|| FeatureSet::shipped_for(robots))
    }

    /// The sweep's fusion policy in a server's configuration.
    pub fn apply_policy(&self, server: &mut FusionServerConfig) {
        if let Some(d) = self.fusion_deadline_ms {
            server.fusion_deadline_ms = d;
        }
        server.fusion_policy = self.fusion_policy;
        server.announce_phase = self.align_phase;
    }

    /// Wall seconds one point takes, about.
    pub fn point_seconds(&self) -> f64 {
        self.seconds + self.warmup_s + 3.0
    }

    /// Runs every point (in process, or against `deployed`) and reports.
    pub async fn run(
        &self,
        deployed: Option<&Deployed>,
        progress: &dyn SweepProgress,
    ) -> Result<SweepReport, SweepError> {
        let points = self.plan(deployed.is_some())?;
        let links = self.link_plan()?;
        if let Some(d) = deployed {
            links.check_links(&d.links)?;
        }
        let deployment = match deployed {
            Some(d) => Some(connect_deployed(d).await?),
            None => None,
        };
        let measured = async {
            let mut results = Vec::new();
            for (i, (condition, profile)) in points.iter().enumerate() {
                let mut condition = condition.clone();
                if let Some((_, transport, _)) = &deployment {
                    condition.transport = *transport;
                }
                progress.point_started(i, points.len(), &condition);
                let tick = |f: f64| progress.point_fraction(i, f);
                let result = match (&deployment, deployed) {
                    (Some((observer, _, _)), Some(d)) => {
                        self.deployed_point(d, observer, &condition, profile, &links, &tick).await
                    }
                    _ => self.in_process_point(&condition, profile, &links, &tick).await,
                };
                let result = result.map_err(|e| SweepError::Point {
                    label: condition.label(),
                    transport: condition.transport,
                    source: Box::new(e),
                })?;
                progress.point_done(i, &result);
                results.push(result);
            }
            Ok::<_, SweepError>(results)
        }
        .await;
        // a deployment's links go back to the profiles they had, whatever happened to the
        // points; one that cannot (a profile known only by a name this service does not ship)
        // is reported, not allowed to throw the measured points away
        if let (Some(d), Some((_, _, originals))) = (deployed, &deployment) {
            if let Err(e) = restore_links(d, originals).await {
                tracing::warn!("{e}");
            }
        }
        let results = measured?;
        Ok(SweepReport {
            unix_time_s: unix_now_ns() / 1_000_000_000,
            seconds: self.seconds,
            budgets_ms: self.budgets_ms.clone(),
            layout: self.layout.clone(),
            scenario: self.scenario.to_string(),
            robots: match deployment {
                Some(_) => results.iter().map(|p| p.live.robots).max().unwrap_or(0) as u32,
                None => self.robots,
            },
            features: deployment.is_none().then(|| self.features_for(self.robots as usize)),
            fusion_deadline_ms: self.fusion_deadline_ms,
            fusion_policy: deployment.is_none().then_some(self.fusion_policy),
            align_phase: deployment.is_none().then_some(self.align_phase),
            points: results,
        })
    }

    /// One point in process: a fresh server, links and agents.
    async fn in_process_point(
        &self,
        condition: &Condition,
        profile: &LinkProfile,
        links: &LinkPlan,
        tick: &(dyn Fn(f64) + Sync),
    ) -> Result<PointResult, SweepError> {
        let run_s = self.warmup_s + self.seconds;
        let agent = |id: u32| AgentConfig {
            id,
            layout: self.layout.clone(),
            scenario: self.scenario,
            seed: self.seed,
            robots: self.robots as usize,
            duration_s: Some(run_s),
            align_phase: self.align_phase,
            ..AgentConfig::default()
        };
        let ideal = LinkProfile::shipped("ideal").ok_or_else(|| invalid("--profiles", "no shipped ideal profile"))?;
        let mut server = FusionServerConfig {
            layout: self.layout.clone(),
            robots: (1..=self.robots).collect(),
            ..Default::default()
        };
        server.graph.features = self.features_for(self.robots as usize);
        self.apply_policy(&mut server);
        let spec = SystemSpec {
            server,
            agents: (1..=self.robots).map(agent).collect(),
            links: Some(LinkSpec {
                robots: Vec::new(),
                transport: condition.transport,
                profile: ideal,
                seed: self.seed,
                scheduling: self.link_scheduling,
            }),
            record_arrivals: true,
            ..Default::default()
        };
        let mut system = System::start(spec).await?;
        let clocks = ClockWatch::start();
        let epoch = system.epoch_ns();
        let keys = system.keys().clone();
        let measured = async {
            // the server holds a robot's messages until it knows its clock: switch the links
            // once both clocks are estimated (over the ideal links), within the warm-up
            system.wait_for_clocks(Duration::from_secs(5)).await?;
            system.set_profile(profile).await?;
            for (robot, pinned) in &links.pinned {
                system.set_link_profile(&format!("robot{robot}"), pinned).await?;
            }
            let switched = unix_now_ns();
            let window_start = (epoch + (self.warmup_s * 1e9) as i64).max(switched + 100_000_000);
            let window_end = epoch + (run_s * 1e9) as i64;
            if window_end <= window_start {
                return Err(invalid("--seconds / --warmup-s", "no measurement window left: raise either"));
            }
            let client = system.join().await?;
            tokio::time::sleep(Duration::from_nanos((window_start - unix_now_ns()).max(0) as u64)).await;
            let before = server_stats(&client, &keys, IN_PROCESS_QUERY_TIMEOUT).await?;
            let steps = links.steps(profile);
            let (waited, played) = tokio::join!(system.wait_agents(), play(&client, &keys, window_start, &steps));
            waited?;
            played?;
            tokio::time::sleep(Duration::from_millis(500)).await; // the last frames' deadlines
            let f1 = online_f1(&before, &server_stats(&client, &keys, IN_PROCESS_QUERY_TIMEOUT).await?);
            client.close().await.map_err(|e| SweepError::Deployed(format!("closing a session: {e}")))?;
            Ok(((window_start, window_end), f1))
        };
        let window = tokio::select! {
            w = measured => w,
            _ = ticker(epoch, run_s, tick) => unreachable!("the ticker never ends"),
        };
        let (window, f1) = match window {
            Ok(w) => w,
            Err(e) => {
                let _ = system.stop().await;
                return Err(e);
            }
        };
        let slew_ppm = clocks.slew_ppm();
        let report = system.stop().await?;
        let downlinks: BTreeMap<u32, RobotDownlink> =
            report.agents.iter().map(|a| (a.robot_id, RobotDownlink::of(&a.downlink))).collect();
        let o = report.observed;
        // the agents' clocks are exact: no offsets
        let obs = Observation {
            window_ns: window,
            robots: self.robots as usize,
            clock_offset_ns: BTreeMap::new(),
            radar: o.radar,
            poses: o.poses,
            cycles: o.cycles,
            occupancy: o.occupancy,
        };
        let result = self.point_result(condition, profile, &obs, report.links, f1, downlinks)?;
        Ok(PointResult { clock_slew_ppm: slew_ppm, ..result })
    }

    /// One point against a deployed system, over Zenoh alone: set the links' profile, wait the
    /// warm-up, observe, read the links' status. The clock offsets come from the server's stats.
    async fn deployed_point(
        &self,
        d: &Deployed,
        observer: &Observer,
        condition: &Condition,
        profile: &LinkProfile,
        links: &LinkPlan,
        tick: &(dyn Fn(f64) + Sync),
    ) -> Result<PointResult, SweepError> {
        for l in &d.links {
            let robot = l.strip_prefix("robot").and_then(|r| r.parse().ok());
            let chosen = robot.map_or(profile, |r| links.profile_of(r, profile));
            set_link(&d.session, &d.keys, l, chosen).await.map_err(|e| SweepError::Deployed(format!("setting {e}")))?;
        }
        let started = unix_now_ns();
        let steps = links.steps(profile);
        let observe = async {
            tokio::time::sleep(Duration::from_secs_f64(self.warmup_s)).await;
            observer.clear();
            let before = server_stats(&d.session, &d.keys, d.timeout).await;
            let clocks = ClockWatch::start();
            let t0 = unix_now_ns();
            let window = tokio::time::sleep(Duration::from_secs_f64(self.seconds));
            let (_, played) = tokio::join!(window, play(&d.session, &d.keys, t0, &steps));
            let t1 = unix_now_ns();
            let slew_ppm = clocks.slew_ppm();
            tokio::time::sleep(Duration::from_millis(500)).await; // in-window frames still on their way
            (before, (t0, t1), played, slew_ppm)
        };
        let (before, window, played, slew_ppm) = tokio::select! {
            w = observe => w,
            _ = ticker(started, self.warmup_s + self.seconds + 0.5, tick) => unreachable!("the ticker never ends"),
        };
        played?;
        let stats = server_stats(&d.session, &d.keys, d.timeout).await?;
        let f1 = online_f1(&before?, &stats);
        let offsets: BTreeMap<u32, i64> =
            stats.clocks.iter().map(|c| (c.robot_id, c.offset_ns.round() as i64)).collect();
        let mut links = Vec::new();
        for l in &d.links {
            links.push(link_status(d, l, d.timeout).await?);
        }
        let o = observer.take();
        // window in server time: what the robots stamped between t0 and t1
        // the deployment's fleet: the robots whose clocks the server estimates
        let obs = Observation {
            window_ns: window,
            robots: offsets.len(),
            clock_offset_ns: offsets,
            radar: o.radar,
            poses: o.poses,
            cycles: o.cycles,
            occupancy: o.occupancy,
        };
        let result = self.point_result(condition, profile, &obs, links, f1, BTreeMap::new())?;
        Ok(PointResult { clock_slew_ppm: slew_ppm, ..result })
    }

    /// The figures of one point from what the observer saw (and, in process, what came back
    /// to each agent).
    fn point_result(
        &self,
        condition: &Condition,
        profile: &LinkProfile,
        obs: &Observation,
        links: Vec<NetemStatus>,
        occupancy_f1: Option<f64>,
        downlinks: BTreeMap<u32, RobotDownlink>,
    ) -> Result<PointResult, SweepError> {
        let mut live = measure(obs, &self.budgets_ms);
        for (robot, d) in downlinks {
            live.per_robot.entry(robot).or_default().downlink = Some(d);
        }
        let events = condition
            .events
            .iter()
            .map(|e| {
                let at = |t_s: f64| obs.window_ns.0 + (t_s * 1e9) as i64;
                let (delivery_during, back_after_ms) = metrics::event_outcome(obs, e.robot, at(e.from_s), at(e.to_s));
                EventOutcome { event: e.clone(), delivery_during, back_after_ms }
            })
            .collect();
        let mut uplink: Vec<f64> = obs.uplink_ns(&obs.radar).into_iter().map(|ns| ns as f64 / 1e6).collect();
        uplink.sort_by(f64::total_cmp);
        let tcp_rto = (condition.transport == Transport::Tcp).then(|| {
            profile
                .retransmit_ms
                .unwrap_or_else(|| StreamLink::default_retransmit_ms(&profile.uplink, &profile.downlink))
        });
        let bytes = live.radar_bytes_mean.round().max(1.0) as usize;
        let (latency, loss) =
            model_latency(&profile.uplink, tcp_rto, bytes, 33_333_333, self.model_messages, self.seed)
                .map_err(|e| invalid("--profiles", format!("uplink.{e}")))?;
        Ok(PointResult {
            condition: condition.clone(),
            live,
            model: ModelTail { messages: self.model_messages, latency, loss },
            links,
            occupancy_f1,
            uplink_cdf_ms: thin(&uplink, 400),
            events,
            clock_slew_ppm: 0.0,
            virtual_time: None,
        })
    }
}

/// Sets each link back to the profile it had before the sweep (by name: a shipped profile, or
/// one the netem service has under that name).
async fn restore_links(d: &Deployed, originals: &[(String, String)]) -> Result<(), SweepError> {
    for (link, profile) in originals {
        control::set_profile(&d.session, &d.keys, link, profile, d.timeout)
            .await
            .map_err(|e| SweepError::Deployed(format!("restoring link {link}'s profile {profile:?}: {e}")))?;
    }
    Ok(())
}

/// How long a query to the sweep's own in-process system may take (a deployed system's take
/// the user's `Deployed::timeout`: over a slow link or a loaded host 2 s was seen to be short).
const IN_PROCESS_QUERY_TIMEOUT: Duration = Duration::from_secs(2);

/// The server's stats answer (counters, clocks).
async fn server_stats(
    session: &zenoh::Session,
    keys: &Keys,
    timeout: Duration,
) -> Result<cpml_proto::v1::ServerStats, SweepError> {
    fusion_server::client::query_stats(session, keys, timeout)
        .await
        .map_err(|e| SweepError::Deployed(format!("the server's stats: {e}")))
}

async fn link_status(d: &Deployed, link: &str, timeout: Duration) -> Result<NetemStatus, SweepError> {
    control::status(&d.session, &d.keys, link, timeout)
        .await
        .map_err(|e| SweepError::Deployed(format!("link {link}: {e}")))
}

/// A deployment as the sweep found it: its observer, its links' transport, and each link's
/// profile before the sweep (link name, profile name), to put back at the end.
type Connected = (Observer, Transport, Vec<(String, String)>);

/// Waits until the deployment's links and server answer (a new session learns the system's
/// queryables a moment after it connects), then declares the observer.
async fn connect_deployed(d: &Deployed) -> Result<Connected, SweepError> {
    let deadline = tokio::time::Instant::now() + d.timeout;
    let retry = Duration::from_millis(250);
    let mut transport = None;
    let mut profiles = Vec::new();
    for l in &d.links {
        let status = loop {
            match link_status(d, l, retry).await {
                Ok(s) => break s,
                Err(_) if tokio::time::Instant::now() < deadline => {}
                Err(e) => return Err(e),
            }
        };
        transport = Some(status.transport);
        profiles.push((l.clone(), status.profile));
    }
    while let Err(e) = fusion_server::client::query_stats(&d.session, &d.keys, retry).await {
        if tokio::time::Instant::now() >= deadline {
            return Err(SweepError::Deployed(format!("the server: {e}")));
        }
    }
    let observer = Observer::declare(&d.session, &d.keys, true).await?;
    Ok((observer, transport.ok_or_else(|| invalid("--links", "name at least one link"))?, profiles))
}

/// Reports a point's progress until cancelled.
async fn ticker(start_ns: i64, total_s: f64, tick: &(dyn Fn(f64) + Sync)) {
    loop {
        tokio::time::sleep(Duration::from_millis(250)).await;
        tick(((unix_now_ns() - start_ns) as f64 / (total_s * 1e9)).clamp(0.0, 1.0));
    }
}

fn thin(sorted: &[f64], max: usize) -> Vec<f64> {
    if sorted.len() <= max {
        return sorted.to_vec();
    }
    (0..max).map(|i| sorted[i * (sorted.len() - 1) / (max - 1)]).collect()
}

/// Plays schedule `steps` (ns after `window_start_ns`) on the links over `session`.
async fn play(
    session: &zenoh::Session,
    keys: &Keys,
    window_start_ns: i64,
    steps: &[(i64, String, LinkProfile)],
) -> Result<(), SweepError> {
    for (after_ns, link, profile) in steps {
        let wait_ns = (window_start_ns + after_ns - unix_now_ns()).max(0);
        tokio::time::sleep(Duration::from_nanos(wait_ns as u64)).await;
        set_link(session, keys, link, profile)
            .await
            .map_err(|e| SweepError::Deployed(format!("scheduled change of {e}")))?;
    }
    Ok(())
}

/// Sets `profile` on `link` over its Zenoh control; the error starts with the link's name.
async fn set_link(session: &zenoh::Session, keys: &Keys, link: &str, profile: &LinkProfile) -> Result<(), String> {
    let message = toml::to_string(profile).map_err(|e| format!("link {link}: serialising the profile: {e}"))?;
    control::set_profile(session, keys, link, &message, Duration::from_secs(2))
        .await
        .map(drop)
        .map_err(|e| format!("link {link}'s profile: {e}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec() -> SweepSpec {
        SweepSpec {
            profiles: vec!["ideal".into(), "lte".into()],
            transports: vec![Transport::Udp, Transport::Tcp],
            delay_ms: vec![],
            loss: vec![0.1, 0.2],
            seconds: 1.0,
            warmup_s: 0.5,
            budgets_ms: vec![10.0],
            layout: "layout1".into(),
            scenario: Scenario::HorizontalDiagonal,
            seed: 1,
            robots: 2,
            model_messages: 1000,
            robot_links: BTreeMap::new(),
            schedule: Vec::new(),
            link_scheduling: netem::sched::Scheduling::default(),
            features: None,
            fusion_deadline_ms: None,
            fusion_policy: FusionPolicy::Wait,
            align_phase: true,
        }
    }

    #[test]
    fn the_plan_is_the_grid_and_a_deployment_gets_each_condition_once() {
        let s = spec();
        assert_eq!(s.plan(false).unwrap().len(), 2 * 2 * 2);
        let deployed = s.plan(true).unwrap();
        let labels: Vec<String> = deployed.iter().map(|(c, _)| c.label()).collect();
        assert_eq!(labels, ["ideal l0.1", "ideal l0.2", "lte l0.1", "lte l0.2"]);
        let twice = SweepSpec { profiles: vec!["lte".into(), "ideal".into(), "lte".into()], loss: vec![], ..s };
        assert_eq!(twice.plan(true).unwrap().len(), 2, "a profile named twice is one point");
    }

    #[test]
    fn bad_settings_name_the_flag() {
        let bad = |s: SweepSpec| s.plan(false).unwrap_err().to_string();
        assert!(bad(SweepSpec { seconds: -1.0, ..spec() }).starts_with("--seconds"));
        assert!(bad(SweepSpec { warmup_s: f64::NAN, ..spec() }).starts_with("--warmup-s"));
        assert!(bad(SweepSpec { budgets_ms: vec![0.0], ..spec() }).starts_with("--budgets-ms"));
        assert!(bad(SweepSpec { model_messages: 10, ..spec() }).starts_with("--model-messages"));
        assert!(bad(SweepSpec { profiles: vec!["7g".into()], ..spec() }).starts_with("--profiles"));
        assert!(bad(SweepSpec { loss: vec![1.5], ..spec() }).contains("uplink.loss"));
        assert!(bad(SweepSpec { layout: "no-such-layout".into(), ..spec() }).starts_with("--layout"));
        assert!(bad(SweepSpec { robots: 0, ..spec() }).starts_with("--robots"));
        assert!(bad(SweepSpec { fusion_deadline_ms: Some(0.0), ..spec() }).starts_with("--fusion-deadline-ms"));
        let pin = |r: u32, p: &str| SweepSpec { robot_links: [(r, p.to_owned())].into(), ..spec() };
        assert!(bad(pin(3, "lte")).starts_with("--link: robot3"), "only robots 1..=2 run");
        assert!(bad(pin(1, "7g")).starts_with("--link: robot1"));
        assert!(bad(pin(0, "lte")).starts_with("--link"));
        // a pinned robot shows in every point's condition; a deployment may pin any link
        let planned = pin(1, "lte").plan(false).unwrap();
        assert!(planned.iter().all(|(c, _)| c.label().ends_with("[robot1=lte]")), "{:?}", planned[0].0);
        pin(5, "lte").plan(true).unwrap();
        let event = |robot, from_s, to_s| LinkEvent { robot, profile: "outage".into(), from_s, to_s };
        let scheduled = |events: Vec<LinkEvent>| SweepSpec { schedule: events, seconds: 10.0, ..spec() };
        assert!(bad(scheduled(vec![event(3, 1.0, 2.0)])).contains("robots 1..=2"));
        assert!(bad(scheduled(vec![event(1, 2.0, 1.0)])).contains("0 ≤ from < to"));
        assert!(bad(scheduled(vec![event(1, 1.0, 11.0)])).contains("--seconds"));
        assert!(bad(scheduled(vec![event(1, 1.0, 3.0), event(1, 2.0, 4.0)])).contains("overlaps robot1=outage@1-3"));
        let ok = scheduled(vec![event(1, 1.0, 2.0), event(2, 1.5, 3.0)]);
        assert!(ok.plan(false).unwrap()[0].0.label().ends_with("{robot1=outage@1-2,robot2=outage@1.5-3}"));
        ok.plan(true).unwrap();
    }
}
