//! The running system: the server's session (the hub), the fusion server on it, one netem link
//! per robot with its Zenoh control, the agents on their own sessions, and an observer —
//! started as one by [`System::start`] and stopped as one by [`RunningSystem::stop`], which
//! drains every part (one [`Shutdown`] for all of them) and checks every join.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Duration;

use tokio::task::JoinHandle;

use cpml_endpoint::{unix_now_ns, wait_connected, EndpointArgs, Shutdown};
use cpml_proto::keys::Keys;
use fusion_server::config::FusionServerConfig;
use fusion_server::shell::{ServerError, ServerReport};
use netem::profiles::LinkProfile;
use netem::proxy::Transport;
use netem::sched::Scheduling;
use netem_node::config::LinkConfig;
use netem_node::control::{self, LinkService, NetemStatus};
use robot_agent::agent::{self, AgentError, AgentReport};

use crate::error::{zenoh_error, SystemError, CONNECT_TIMEOUT};
use robot_agent::config::AgentConfig;

use crate::observer::{Observed, Observer};
use crate::ports::free_loopback_port;

/// Time for new declarations (subscribers, queryables) to reach the other sessions.
const DECLARATIONS_PROPAGATE: Duration = Duration::from_millis(300);

/// One emulated link per robot between its agent and the server.
#[derive(Debug, Clone)]
pub struct LinkSpec {
    /// The robots behind a link (empty: every robot); the others connect directly.
    pub robots: Vec<u32>,
    /// The links' transport (the server also listens on it).
    pub transport: Transport,
    /// The profile every link starts with (change it later over Zenoh, e.g.
    /// [`RunningSystem::set_profile`]).
    pub profile: LinkProfile,
    /// Robot `id`'s link is seeded with `seed · 1000 + id`.
    pub seed: u64,
    /// How the links' delivery threads are scheduled.
    pub scheduling: Scheduling,
}

/// How the sessions reach each other.
#[derive(Debug, Clone)]
pub enum Network {
    /// The server's session (the hub) listens on these endpoints (empty: TCP on a free
    /// loopback port); agents join it as peers, or as clients through their links.
    Hub {
        /// Endpoints the hub listens on.
        listen: Vec<String>,
    },
    /// Every session is a client of a router (a secured deployment): the server's session
    /// and robot `id`'s session are opened from these arguments. No links.
    Router {
        /// The server's session (boxed: the arguments are large beside `Hub`'s).
        server: Box<EndpointArgs>,
        /// Each robot's session.
        robots: BTreeMap<u32, EndpointArgs>,
    },
}

impl Default for Network {
    fn default() -> Self {
        Network::Hub { listen: Vec::new() }
    }
}

/// What to start.
#[derive(Debug, Clone, Default)]
pub struct SystemSpec {
    /// The fusion server's configuration.
    pub server: FusionServerConfig,
    /// One agent per robot. An agent whose `session_epoch_unix_ns` is 0 starts its session
    /// (and its clock's epoch, if 0) when the system starts its agents. Agents with a
    /// `duration_s` end by themselves; the others run until [`RunningSystem::stop`].
    pub agents: Vec<AgentConfig>,
    /// How the sessions connect.
    pub network: Network,
    /// A link per robot (only with [`Network::Hub`]).
    pub links: Option<LinkSpec>,
    /// Record every arrival the observer sees (the sweep's raw data; memory grows with the
    /// run) instead of only counting.
    pub record_arrivals: bool,
    /// More fusion servers, each on a session of its own joined to the hub (a hall split
    /// into regions, docs/regions.md; only with [`Network::Hub`]).
    pub more_servers: Vec<FusionServerConfig>,
}

/// A started system.
pub struct RunningSystem {
    keys: Keys,
    hub: zenoh::Session,
    listen: Vec<String>,
    shutdown: Shutdown,
    server: JoinHandle<Result<ServerReport, ServerError>>,
    more_servers: Vec<(zenoh::Session, JoinHandle<Result<ServerReport, ServerError>>)>,
    links: Vec<Arc<LinkService>>,
    control: Option<(zenoh::Session, JoinHandle<Result<(), control::DeclareError>>)>,
    agent_sessions: BTreeMap<u32, zenoh::Session>,
    agents: Vec<(u32, JoinHandle<Result<AgentReport, AgentError>>)>,
    agent_reports: Vec<AgentReport>,
    observer: Observer,
    epoch_ns: i64,
}

/// What a stopped system did.
#[derive(Debug)]
pub struct SystemReport {
    /// The server's report.
    pub server: ServerReport,
    /// The reports of [`SystemSpec::more_servers`], in their order.
    pub more_servers: Vec<ServerReport>,
    /// Each agent's report, in robot order.
    pub agents: Vec<AgentReport>,
    /// Each link's status at the stop, in robot order (named `robot<id>`).
    pub links: Vec<NetemStatus>,
    /// What the observer on the hub recorded (since its last `take`) and counted.
    pub observed: Observed,
    /// When the agents' sessions started (Unix ns).
    pub epoch_ns: i64,
}

/// Starts systems.
pub struct System;

impl System {
    /// Opens the sessions, starts the server, the links and their control, connects every
    /// agent's session (each checked), then starts the agents.
    pub async fn start(spec: SystemSpec) -> Result<RunningSystem, SystemError> {
        let keys = spec.server.keys().map_err(|e| SystemError::Config(e.to_string()))?;
        let mut agents = spec.agents;
        agents.sort_by_key(|a| a.id);
        for (i, a) in agents.iter().enumerate() {
            a.session_spec().map_err(|e| SystemError::Config(format!("robot {}: {e}", a.id)))?;
            if agents[..i].iter().any(|b| b.id == a.id) {
                return Err(SystemError::Config(format!("agents: robot {} appears twice", a.id)));
            }
            if !spec.server.robots.contains(&a.id) {
                return Err(SystemError::Config(format!(
                    "agents: robot {} is not one of the server's robots {:?} (server.robots)",
                    a.id, spec.server.robots
                )));
            }
        }
        let (hub, listen, agent_endpoints, links) = match &spec.network {
            Network::Hub { listen } => {
                let listen = hub_endpoints(listen, spec.links.as_ref())?;
                let hub = open_hub(&EndpointArgs::peer(&listen, &[])).await?;
                let links = match &spec.links {
                    Some(l) => {
                        let behind =
                            agents.iter().map(|a| a.id).filter(|id| l.robots.is_empty() || l.robots.contains(id));
                        start_links(l, &listen[0], behind)?
                    }
                    None => BTreeMap::new(),
                };
                let endpoints: BTreeMap<u32, EndpointArgs> = agents
                    .iter()
                    .map(|a| {
                        // behind a link, a client: its traffic cannot go around the link to other peers
                        let args = match (links.get(&a.id), &spec.links) {
                            (Some(l), Some(s)) => {
                                EndpointArgs::client(&[format!("{}/{}", s.transport, l.local_addr())])
                            }
                            _ => EndpointArgs::peer(&[], &listen[..1]),
                        };
                        (a.id, args)
                    })
                    .collect();
                (hub, listen, endpoints, links.into_values().collect::<Vec<_>>())
            }
            Network::Router { server, robots } => {
                if spec.links.is_some() {
                    return Err(SystemError::Config("links: a system behind a router has no emulated links".into()));
                }
                if let Some(id) = agents.iter().map(|a| a.id).find(|id| !robots.contains_key(id)) {
                    return Err(SystemError::Config(format!("network: no endpoint for robot {id}")));
                }
                if server.connect.is_empty() {
                    return Err(SystemError::Config(
                        "network: the server's session names no router to connect to".into(),
                    ));
                }
                let hub = open_hub(server).await?;
                (hub, server.connect.clone(), robots.clone(), Vec::new())
            }
        };
        let shutdown = Shutdown::new();
        let observer = Observer::declare(&hub, &keys, spec.record_arrivals).await?;
        let server = {
            let (hub, config, signal) = (hub.clone(), spec.server.clone(), shutdown.signal());
            tokio::spawn(async move { fusion_server::shell::run(&config, &hub, signal).await })
        };
        let mut system = RunningSystem {
            keys,
            hub,
            listen,
            shutdown,
            server,
            more_servers: Vec::new(),
            links,
            control: None,
            agent_sessions: BTreeMap::new(),
            agents: Vec::new(),
            agent_reports: Vec::new(),
            observer,
            epoch_ns: 0,
        };
        // a part that fails to connect stops what already runs
        let started = match system.start_more_servers(&spec.network, spec.more_servers).await {
            Ok(()) => system.connect(&spec.network, agent_endpoints, agents).await,
            Err(e) => Err(e),
        };
        match started {
            Ok(()) => Ok(system),
            Err(e) => {
                if let Err(stopping) = system.stop().await {
                    tracing::warn!("stopping a system that failed to start: {stopping}");
                }
                Err(e)
            }
        }
    }
}

/// The hub's endpoints: the given ones (or TCP on a free loopback port) and, with links, the
/// links' transport at the first endpoint's address.
fn hub_endpoints(listen: &[String], links: Option<&LinkSpec>) -> Result<Vec<String>, SystemError> {
    let mut listen = listen.to_vec();
    if listen.is_empty() {
        let port =
            free_loopback_port().map_err(|source| SystemError::Io { what: "finding a free port".into(), source })?;
        listen.push(format!("tcp/127.0.0.1:{port}"));
    }
    if let Some(l) = links {
        let address = upstream_of(&listen[0])?;
        let endpoint = format!("{}/{address}", l.transport);
        if !listen.contains(&endpoint) {
            listen.push(endpoint);
        }
    }
    Ok(listen)
}

/// `tcp/127.0.0.1:7447` → `127.0.0.1:7447`.
fn upstream_of(endpoint: &str) -> Result<String, SystemError> {
    endpoint
        .split_once('/')
        .map(|(_, address)| address.to_owned())
        .ok_or_else(|| SystemError::Config(format!("listen: {endpoint:?} is not PROTOCOL/HOST:PORT")))
}

/// A link per robot of `robots`, by robot.
fn start_links(
    spec: &LinkSpec,
    hub_endpoint: &str,
    robots: impl Iterator<Item = u32>,
) -> Result<BTreeMap<u32, Arc<LinkService>>, SystemError> {
    let upstream = upstream_of(hub_endpoint)?;
    robots
        .map(|id| {
            let config = LinkConfig {
                name: format!("robot{id}"),
                transport: spec.transport,
                listen: "127.0.0.1:0".into(),
                upstream: upstream.clone(),
                profile: "ideal".into(),
                seed: spec.seed.wrapping_mul(1000).wrapping_add(u64::from(id)),
            };
            let mut resolved = config.resolve(0).map_err(|e| SystemError::Config(e.to_string()))?;
            resolved.profile = spec.profile.clone();
            resolved.options.scheduling = spec.scheduling;
            let service = LinkService::start(resolved)
                .map_err(|source| SystemError::Io { what: format!("starting link robot{id}"), source })?;
            Ok((id, Arc::new(service)))
        })
        .collect()
}

async fn open(what: &'static str, args: &EndpointArgs) -> Result<zenoh::Session, SystemError> {
    let config = args.to_zenoh_config().map_err(|e| SystemError::Config(e.to_string()))?;
    zenoh::open(config).await.map_err(zenoh_error(what))
}

/// The server's session: it receives from robots, so it reassembles no message larger than
/// [`cpml_endpoint::MAX_MESSAGE_BYTES`].
async fn open_hub(args: &EndpointArgs) -> Result<zenoh::Session, SystemError> {
    let config = args.to_receiving_zenoh_config().map_err(|e| SystemError::Config(e.to_string()))?;
    zenoh::open(config).await.map_err(zenoh_error("the server's session"))
}

async fn connected(
    session: &zenoh::Session,
    hub: &zenoh::Session,
    what: &str,
    endpoint: &str,
) -> Result<(), SystemError> {
    match wait_connected(session, hub.zid(), CONNECT_TIMEOUT).await {
        true => Ok(()),
        false => Err(SystemError::NotConnected { session: what.to_owned(), endpoint: endpoint.to_owned() }),
    }
}

async fn connected_to_router(session: &zenoh::Session, what: &str, args: &EndpointArgs) -> Result<(), SystemError> {
    let deadline = tokio::time::Instant::now() + CONNECT_TIMEOUT;
    while session.info().routers_zid().await.next().is_none() {
        if tokio::time::Instant::now() >= deadline {
            return Err(SystemError::NotConnected { session: what.to_owned(), endpoint: args.connect.join(",") });
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    Ok(())
}

impl RunningSystem {
    /// Starts the links' control and connects every agent's session (each checked), then
    /// starts the agents.
    async fn connect(
        &mut self,
        network: &Network,
        mut endpoints: BTreeMap<u32, EndpointArgs>,
        agents: Vec<AgentConfig>,
    ) -> Result<(), SystemError> {
        let join_at = self.listen[..1].to_vec();
        if !self.links.is_empty() {
            // the links' control on a session of its own, as the netem service would be
            let session = open("the link control session", &EndpointArgs::peer(&[], &join_at)).await?;
            connected(&session, &self.hub, "the link control session", &join_at[0]).await?;
            let (s, links, keys, signal) =
                (session.clone(), self.links.clone(), self.keys.clone(), self.shutdown.signal());
            self.control =
                Some((session, tokio::spawn(async move { control::serve(&s, &keys, &links, signal).await })));
        }
        for a in &agents {
            let args = endpoints.remove(&a.id).unwrap_or_else(|| EndpointArgs::peer(&[], &join_at));
            let what = format!("robot {}'s session", a.id);
            let session = open("an agent's session", &args).await?;
            let ready = match network {
                Network::Hub { .. } => connected(&session, &self.hub, &what, &join_at[0]).await,
                Network::Router { .. } => connected_to_router(&session, &what, &args).await,
            };
            self.agent_sessions.insert(a.id, session);
            ready?;
        }
        tokio::time::sleep(DECLARATIONS_PROPAGATE).await;
        self.epoch_ns = unix_now_ns();
        for mut c in agents {
            if c.session_epoch_unix_ns == 0 {
                c.session_epoch_unix_ns = self.epoch_ns;
            }
            if c.clock.epoch_ns == 0 {
                c.clock.epoch_ns = self.epoch_ns;
            }
            let (session, signal) = (self.agent_sessions[&c.id].clone(), self.shutdown.signal());
            self.agents.push((c.id, tokio::spawn(async move { agent::run(&c, &session, signal).await })));
        }
        Ok(())
    }

    /// The key layout.
    pub fn keys(&self) -> &Keys {
        &self.keys
    }

    /// Starts each of `configs` on a session of its own joined to the hub.
    async fn start_more_servers(
        &mut self,
        network: &Network,
        configs: Vec<FusionServerConfig>,
    ) -> Result<(), SystemError> {
        if !configs.is_empty() && !matches!(network, Network::Hub { .. }) {
            return Err(SystemError::Config("more_servers: only on a hub network".into()));
        }
        for config in configs {
            let session = open_hub(&EndpointArgs::peer(&[], &[self.listen[0].clone()])).await?;
            connected(&session, &self.hub, "another server's session", &self.listen[0]).await?;
            let (s, signal) = (session.clone(), self.shutdown.signal());
            let task = tokio::spawn(async move { fusion_server::shell::run(&config, &s, signal).await });
            self.more_servers.push((session, task));
        }
        Ok(())
    }

    /// The server's session.
    pub fn hub(&self) -> &zenoh::Session {
        &self.hub
    }

    /// Where other sessions join the system (the hub's first endpoint).
    pub fn endpoint(&self) -> &str {
        &self.listen[0]
    }

    /// Every endpoint the hub listens on.
    pub fn listen(&self) -> &[String] {
        &self.listen
    }

    /// The links, in robot order (empty without links).
    pub fn links(&self) -> &[Arc<LinkService>] {
        &self.links
    }

    /// Robot `id`'s session.
    pub fn agent_session(&self, id: u32) -> Option<&zenoh::Session> {
        self.agent_sessions.get(&id)
    }

    /// The observer on the hub.
    pub fn observer(&self) -> &Observer {
        &self.observer
    }

    /// When the agents started (Unix ns).
    pub fn epoch_ns(&self) -> i64 {
        self.epoch_ns
    }

    /// The signal that stops every part; trigger it to stop early (e.g. on Ctrl-C).
    pub fn shutdown(&self) -> &Shutdown {
        &self.shutdown
    }

    /// A new peer session joined to the hub (connection checked); the caller closes it. (Behind
    /// a secured router, open sessions with the role's credentials instead.)
    pub async fn join(&self) -> Result<zenoh::Session, SystemError> {
        let session = open("a joining session", &EndpointArgs::peer(&[], &self.listen[..1])).await?;
        connected(&session, &self.hub, "a joining session", &self.listen[0]).await?;
        Ok(session)
    }

    /// Sets `profile` on every link over Zenoh, as any client of the link service would.
    pub async fn set_profile(&self, profile: &LinkProfile) -> Result<(), SystemError> {
        for l in &self.links {
            self.set_link_profile(l.name(), profile).await?;
        }
        Ok(())
    }

    /// Switches one link (`robot<id>`) to `profile`, over Zenoh.
    pub async fn set_link_profile(&self, link: &str, profile: &LinkProfile) -> Result<(), SystemError> {
        let message = toml::to_string(profile).map_err(|e| SystemError::Control(format!("serialising: {e}")))?;
        control::set_profile(&self.hub, &self.keys, link, &message, Duration::from_secs(2))
            .await
            .map(drop)
            .map_err(|e| SystemError::Control(format!("setting link {link}'s profile: {e}")))
    }

    /// Waits until the server has estimated every robot's clock (it holds a robot's messages
    /// until then).
    pub async fn wait_for_clocks(&self, timeout: Duration) -> Result<(), SystemError> {
        let robots = self.agent_sessions.len();
        let deadline = tokio::time::Instant::now() + timeout;
        loop {
            let known = fusion_server::client::query_stats(&self.hub, &self.keys, Duration::from_millis(500))
                .await
                .map_or(0, |s| s.clocks.len());
            if known >= robots {
                return Ok(());
            }
            if tokio::time::Instant::now() >= deadline {
                return Err(SystemError::Timeout(format!(
                    "the server estimated {known} of {robots} clocks in {timeout:?}"
                )));
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }

    /// Waits for every agent to end (at its `duration_s`, or at the shutdown signal).
    pub async fn wait_agents(&mut self) -> Result<&[AgentReport], SystemError> {
        for (robot, task) in std::mem::take(&mut self.agents) {
            let report = task.await.map_err(|e| SystemError::Task("agent", e))?;
            self.agent_reports.push(report.map_err(|source| SystemError::Agent { robot, source })?);
        }
        Ok(&self.agent_reports)
    }

    /// Stops every part and drains it: the agents, then the server (which publishes every
    /// cycle it accepted), the link control; closes the sessions and the links.
    pub async fn stop(mut self) -> Result<SystemReport, SystemError> {
        self.shutdown.trigger();
        let agents = self.wait_agents().await.map(<[_]>::to_vec);
        let links = self.links.iter().map(|l| l.status()).collect();
        let server = self.server.await.map_err(|e| SystemError::Task("server", e))?;
        let mut more_servers = Vec::new();
        for (session, task) in std::mem::take(&mut self.more_servers) {
            more_servers.push(task.await.map_err(|e| SystemError::Task("another server", e))?);
            session.close().await.map_err(zenoh_error("closing another server's session"))?;
        }
        let control = match self.control.take() {
            Some((session, task)) => {
                let served = task.await.map_err(|e| SystemError::Task("link control", e))?;
                session.close().await.map_err(zenoh_error("closing the link control session"))?;
                served.map_err(|e| SystemError::Control(e.to_string()))
            }
            None => Ok(()),
        };
        let observed = self.observer.take();
        drop(self.observer);
        for (_, s) in std::mem::take(&mut self.agent_sessions) {
            s.close().await.map_err(zenoh_error("closing an agent's session"))?;
        }
        self.hub.close().await.map_err(zenoh_error("closing the server's session"))?;
        drop(self.links); // stops the proxies
        let (server, agents) = (server?, agents?);
        let more_servers = more_servers.into_iter().collect::<Result<Vec<_>, _>>()?;
        control?;
        Ok(SystemReport { server, more_servers, agents, links, observed, epoch_ns: self.epoch_ns })
    }
}
