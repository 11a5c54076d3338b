//! Regions in the live server (`docs/regions.md`): the `[regions]` table and the task that
//! keeps this server's claims as Zenoh liveliness tokens and decides, from every server's
//! tokens, which regions it owns ([`fusion_core::region::Failover`]). Ownership changes reach
//! the core task and the map task through a watch channel, which never drops a change.

use std::time::Duration;

use serde::{Deserialize, Serialize};
use tokio::sync::watch;
use zenoh::liveliness::LivelinessToken;
use zenoh::sample::SampleKind;

use cpml_endpoint::{unix_now_ns, ConfigError, Shutdown};
use cpml_proto::keys::Keys;
use cpml_world::Arena;
use fusion_core::region::{Failover, Ownership, Region, RegionPlan, Role};

/// The `[regions]` table: how the hall is split and which parts this server answers for.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RegionsConfig {
    /// The hall's regions, tiling the arena (the same list in every server's file). None:
    /// this server owns the whole arena.
    pub area: Vec<Region>,
    /// Robots this close to an owned region are fused here too, metres: near a boundary
    /// both servers fuse a robot, so it is never without a server while it crosses.
    pub handover_margin_m: f64,
    /// Regions this server owns whenever it runs.
    pub primary: Vec<String>,
    /// Regions it takes while no primary server of theirs is alive.
    pub standby: Vec<String>,
    /// How long a standby region must be without a live primary before it is taken, ms
    /// (also what a primary has to announce itself after this server starts).
    pub takeover_after_ms: f64,
}

impl Default for RegionsConfig {
    fn default() -> Self {
        RegionsConfig {
            area: Vec::new(),
            handover_margin_m: 1.0,
            primary: Vec::new(),
            standby: Vec::new(),
            takeover_after_ms: 1000.0,
        }
    }
}

impl RegionsConfig {
    /// Checks the table against `arena`; the starting ownership (None: no regions).
    pub fn ownership(&self, arena: &Arena) -> Result<Option<Ownership>, ConfigError> {
        let invalid = |field: &'static str, message: String| ConfigError::Invalid { field, message };
        if self.area.is_empty() {
            return match (self.primary.is_empty(), self.standby.is_empty()) {
                (true, true) => Ok(None),
                (false, _) => Err(invalid("regions.primary", "names regions, but no regions.area defines them".into())),
                (_, false) => Err(invalid("regions.standby", "names regions, but no regions.area defines them".into())),
            };
        }
        let at = |e: fusion_core::region::RegionError| ConfigError::InvalidAt { field: e.field, message: e.message };
        let plan = RegionPlan::new(self.area.clone(), self.handover_margin_m, arena).map_err(at)?;
        plan.check_names(&self.primary, "regions.primary").map_err(at)?;
        plan.check_names(&self.standby, "regions.standby").map_err(at)?;
        if let Some(r) = self.standby.iter().find(|r| self.primary.contains(r)) {
            return Err(invalid("regions.standby", format!("{r:?} is already a primary region of this server")));
        }
        if self.primary.is_empty() && self.standby.is_empty() {
            return Err(invalid(
                "regions.primary",
                "a server of a split hall needs at least one primary or standby region".into(),
            ));
        }
        if !(self.takeover_after_ms.is_finite() && (0.0..=60_000.0).contains(&self.takeover_after_ms)) {
            return Err(invalid(
                "regions.takeover_after_ms",
                format!("{} must be in [0, 60000] ms", self.takeover_after_ms),
            ));
        }
        Ok(Some(Ownership::new(plan, &self.primary)))
    }
}

/// The region task's handle: the owned regions as they change, and what ends the task.
pub(crate) struct RegionTask {
    pub(crate) owned: watch::Receiver<Vec<String>>,
    task: tokio::task::JoinHandle<()>,
}

impl RegionTask {
    /// Declares this server's tokens (`server` is its unique id) and starts following every
    /// server's, until `shutdown`.
    pub(crate) async fn start(
        zenoh: &zenoh::Session,
        keys: &Keys,
        config: &RegionsConfig,
        server: String,
        shutdown: Shutdown,
    ) -> Result<RegionTask, crate::shell::ServerError> {
        let mut tokens: Vec<LivelinessToken> = Vec::new();
        for (names, role) in [(&config.primary, Role::Primary), (&config.standby, Role::Standby)] {
            for name in names {
                let key = keys.region_token(name, role.as_str(), &server);
                tokens.push(zenoh.liveliness().declare_token(key).await.map_err(crate::shell::zenoh_error)?);
            }
        }
        let takeover_ns = (config.takeover_after_ms * 1e6) as i64;
        let mut failover =
            Failover::new(server, config.primary.clone(), config.standby.clone(), takeover_ns, unix_now_ns());
        let (changes_tx, mut changes) = tokio::sync::mpsc::unbounded_channel();
        let subscriber = {
            let keys = keys.clone();
            zenoh
                .liveliness()
                .declare_subscriber(keys.region_tokens())
                .history(true)
                .callback(move |s| {
                    let parsed = keys.region_token_of(s.key_expr().as_str()).and_then(|(region, role, server)| {
                        Some((region.to_owned(), Role::parse(role)?, server.to_owned()))
                    });
                    if let Some((region, role, server)) = parsed {
                        // unbounded, but one entry per token change of a handful of servers
                        let _ = changes_tx.send((region, role, server, s.kind() == SampleKind::Put));
                    }
                })
                .await
                .map_err(crate::shell::zenoh_error)?
        };
        let (owned_tx, owned) = watch::channel(failover.owned(unix_now_ns()));
        let task = tokio::spawn(async move {
            let _keep = (tokens, subscriber);
            let mut stop = std::pin::pin!(shutdown.signal());
            loop {
                let now = unix_now_ns();
                let wait = failover.poll_timeout(now).map(|t| Duration::from_nanos((t - now).max(0) as u64));
                tokio::select! {
                    change = changes.recv() => match change {
                        Some((region, role, server, alive)) => {
                            failover.handle_token(unix_now_ns(), &region, role, &server, alive);
                        }
                        None => break,
                    },
                    _ = async { match wait { Some(w) => tokio::time::sleep(w).await, None => std::future::pending().await } } => {}
                    _ = &mut stop => break,
                }
                let next = failover.owned(unix_now_ns());
                if *owned_tx.borrow() != next {
                    tracing::info!(owned = ?next, "the regions this server answers for changed");
                    owned_tx.send_replace(next);
                }
            }
        });
        Ok(RegionTask { owned, task })
    }

    /// Ends with the shutdown signal given at the start; undeclares the tokens.
    pub(crate) async fn join(self) {
        if let Err(e) = self.task.await {
            tracing::warn!("the region task failed: {e}");
        }
    }
}
