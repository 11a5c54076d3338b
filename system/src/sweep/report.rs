//! What a sweep reports (`sweep.json`, `sweep.csv`, `sweep.md`), as data: the CLI prints and
//! plots it, and `cpml sweep --replot DIR` reads it back.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use netem::proxy::Transport;
use netem_node::control::NetemStatus;

use super::metrics::{LatencyMs, PointMetrics};
use super::SweepError;

/// One point of the grid.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Condition {
    /// Profile name.
    pub profile: String,
    /// Transport.
    pub transport: Transport,
    /// Uplink delay override, ms.
    pub delay_ms: Option<f64>,
    /// Uplink loss override.
    pub loss: Option<f64>,
    /// Robots whose link keeps its own profile at this point (robot → profile name); the
    /// others run `profile`.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub pinned: BTreeMap<u32, String>,
    /// Timed link changes during the window (an outage, a handover).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub events: Vec<LinkEvent>,
}

/// One robot's link on another profile for a while (an outage, a handover, a dead zone):
/// from `from_s` to `to_s` after the measurement window starts; before and after, the link
/// runs its point's profile (or its pinned one).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LinkEvent {
    /// The robot.
    pub robot: u32,
    /// The profile during the event (shipped name or file).
    pub profile: String,
    /// Start, s after the window's start.
    pub from_s: f64,
    /// End, s after the window's start.
    pub to_s: f64,
}

impl std::fmt::Display for LinkEvent {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "robot{}={}@{}-{}", self.robot, self.profile, self.from_s, self.to_s)
    }
}

/// What a link event did to its robot.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EventOutcome {
    /// The event.
    pub event: LinkEvent,
    /// The robot's radar frames captured during the event: delivery (none when no frame
    /// arrived after it to count from).
    pub delivery_during: Option<f64>,
    /// From the event's end to the first fused cycle holding a frame the robot captured
    /// after it, ms (none: not within the window).
    pub back_after_ms: Option<f64>,
}

impl Condition {
    /// A short label without the transport, e.g. `wifi6` or `wifi6 d5 l0.01`.
    pub fn label(&self) -> String {
        let mut s = self.profile.clone();
        if let Some(d) = self.delay_ms {
            s += &format!(" d{d}");
        }
        if let Some(l) = self.loss {
            s += &format!(" l{l}");
        }
        if !self.pinned.is_empty() {
            let pins: Vec<String> = self.pinned.iter().map(|(r, p)| format!("robot{r}={p}")).collect();
            s += &format!(" [{}]", pins.join(","));
        }
        if !self.events.is_empty() {
            let events: Vec<String> = self.events.iter().map(LinkEvent::to_string).collect();
            s += &format!(" {{{}}}", events.join(","));
        }
        s
    }
}

/// The link model's own latency for the point's radar frames, simulated.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ModelTail {
    /// Messages simulated.
    pub messages: usize,
    /// One-way latency.
    pub latency: LatencyMs,
    /// Loss ratio (UDP; 0 for TCP, which re-sends).
    pub loss: f64,
}

/// One point's result.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PointResult {
    /// The condition.
    pub condition: Condition,
    /// What the live run measured.
    pub live: PointMetrics,
    /// The link model's tail for this traffic.
    pub model: ModelTail,
    /// The links' own counters at the end, in robot order.
    pub links: Vec<NetemStatus>,
    /// The server's online occupancy F1 over the point's window (the model's per-voxel
    /// predictions against the labeller's geometric ground truth); none without a model.
    pub occupancy_f1: Option<f64>,
    /// Sorted uplink radar latencies, ms, thinned to ≤ 400 points, for CDF plots.
    pub uplink_cdf_ms: Vec<f64>,
    /// What each scheduled link event did.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub events: Vec<EventOutcome>,
    /// How fast the wall clock ran against the monotonic clock during the point, ppm: beyond
    /// [`crate::sweep::metrics::ClockWatch::FLAG_PPM`] the latencies are off by the slew.
    #[serde(default)]
    pub clock_slew_ppm: f64,
    /// A virtual-time point: what it played (none for a live point).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub virtual_time: Option<super::virtual_time::VirtualRun>,
}

/// The whole sweep (sweep.json).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SweepReport {
    /// When it ran (Unix s).
    pub unix_time_s: i64,
    /// Measured seconds per point.
    pub seconds: f64,
    /// Budgets, ms.
    pub budgets_ms: Vec<f64>,
    /// Layout.
    pub layout: String,
    /// Scenario.
    pub scenario: String,
    /// Robots in the fleet (reports from before fleets: two).
    #[serde(default = "two")]
    pub robots: u32,
    /// The server's node features, which choose its shipped model (none for a deployed
    /// system, which has its own).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub features: Option<fusion_core::graph::FeatureSet>,
    /// The fusion deadline set for the sweep, ms (none: the server's own).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fusion_deadline_ms: Option<f64>,
    /// The fusion policy (none: a deployed system's own, or a report from before the option).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fusion_policy: Option<fusion_core::pairing::FusionPolicy>,
    /// Whether the robots' radars followed the announced cycle phase (none: a deployed
    /// system's own setting, or a report from before the option).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub align_phase: Option<bool>,
    /// Points.
    pub points: Vec<PointResult>,
}

fn two() -> u32 {
    2
}

/// A unit enum as serde names it (`fleet`, `per-robot`).
fn serde_plain(v: impl Serialize) -> String {
    serde_json::to_value(v).ok().and_then(|v| v.as_str().map(str::to_owned)).unwrap_or_default()
}

fn ms(v: Option<f64>) -> String {
    v.map_or("-".into(), |v| format!("{v:.3}"))
}

impl PointResult {
    /// How the point ran: its transport, or `virtual` for a virtual-time point.
    pub fn transport_label(&self) -> String {
        match self.virtual_time {
            Some(_) => "virtual".to_owned(),
            None => self.condition.transport.to_string(),
        }
    }

    /// One line for the log while a sweep runs.
    pub fn one_line(&self) -> String {
        let m = &self.live;
        format!(
            "{:<24} {:<3} delivery {:.4} paired {:.3} complete sets {:.3} uplink p50/p99 {}/{} ms e2e p99 {} ms{}",
            self.condition.label(),
            self.transport_label(),
            m.radar_delivery.ratio,
            m.pairing_success,
            m.complete_set_share,
            ms(m.uplink_radar.p50),
            ms(m.uplink_radar.p99),
            ms(m.end_to_end.p99),
            self.occupancy_f1.map_or(String::new(), |f| format!(" F1 {f:.4}"))
        ) + &match self.instrument_drops() {
            0 => String::new(),
            n => format!(" — the instrument lost {n} datagrams"),
        } + &self.clock_warning().map_or(String::new(), |w| format!(" — {w}"))
    }

    /// Says so when the wall clock was slewed during the point.
    pub fn clock_warning(&self) -> Option<String> {
        (self.clock_slew_ppm.abs() > crate::sweep::metrics::ClockWatch::FLAG_PPM).then(|| {
            format!(
                "the wall clock ran {:+.0} ppm against the monotonic clock: latencies drift by that much",
                self.clock_slew_ppm
            )
        })
    }

    /// Datagrams the links' instrument itself lost at this point (kernel receive-buffer
    /// overflows, failed sends), both directions of every link: a point with any is measured
    /// with packets its link never saw, and says so.
    pub fn instrument_drops(&self) -> u64 {
        self.links.iter().map(|l| l.stats.uplink.link.instrument_drops + l.stats.downlink.link.instrument_drops).sum()
    }

    /// The point's miss ratio for a budget of `budget_ms` (NaN if it was not a budget).
    pub fn deadline_miss(&self, budget_ms: f64) -> f64 {
        self.live.deadline_miss.get(&format!("{budget_ms}ms")).copied().unwrap_or(f64::NAN)
    }
}

impl SweepReport {
    /// The CSV, one row per point.
    pub fn to_csv(&self) -> String {
        let mut header: Vec<String> = [
            "profile",
            "transport",
            "uplink_delay_ms_override",
            "uplink_loss_override",
            "radar_sent",
            "radar_received",
            "delivery_ratio",
            "pose_delivery_ratio",
            "pairing_success",
            "robots",
            "complete_set_share",
            "uplink_p50_ms",
            "uplink_p99_ms",
            "uplink_p99_9_ms",
            "uplink_max_ms",
            "pose_uplink_p99_ms",
            "pose_uplink_p99_9_ms",
            "e2e_p50_ms",
            "e2e_p99_ms",
            "e2e_p99_9_ms",
            "e2e_max_ms",
            "e2e_newest_p50_ms",
            "e2e_newest_p99_ms",
            "occupancy_e2e_p50_ms",
            "occupancy_e2e_p99_ms",
            "occupancy_e2e_newest_p50_ms",
            "occupancy_e2e_newest_p99_ms",
            "aoi_mean_ms",
            "aoi_p99_ms",
            "model_uplink_p99_ms",
            "model_uplink_p99_999_ms",
            "model_loss",
            "occupancy_f1",
            "instrument_drops",
            "clock_slew_ppm",
            "pinned_links",
        ]
        .into_iter()
        .map(String::from)
        .collect();
        header.extend(self.budgets_ms.iter().map(|b| format!("deadline_miss_{b}ms")));
        let mut out = header.join(",") + "\n";
        let o = |v: Option<f64>| v.map_or(String::new(), |v| format!("{v}"));
        for p in &self.points {
            let m = &p.live;
            let mut row = vec![
                p.condition.profile.clone(),
                p.transport_label(),
                o(p.condition.delay_ms),
                o(p.condition.loss),
                m.radar_delivery.sent.to_string(),
                m.radar_delivery.received.to_string(),
                format!("{}", m.radar_delivery.ratio),
                format!("{}", m.pose_delivery.ratio),
                format!("{}", m.pairing_success),
                m.robots.to_string(),
                format!("{}", m.complete_set_share),
                o(m.uplink_radar.p50),
                o(m.uplink_radar.p99),
                o(m.uplink_radar.p99_9),
                o(m.uplink_radar.max),
                o(m.uplink_pose.p99),
                o(m.uplink_pose.p99_9),
                o(m.end_to_end.p50),
                o(m.end_to_end.p99),
                o(m.end_to_end.p99_9),
                o(m.end_to_end.max),
                o(m.end_to_end_newest.p50),
                o(m.end_to_end_newest.p99),
                o(m.occupancy_e2e.p50),
                o(m.occupancy_e2e.p99),
                o(m.occupancy_e2e_newest.p50),
                o(m.occupancy_e2e_newest.p99),
                o(m.aoi_mean_ms),
                o(m.aoi_p99_ms),
                o(p.model.latency.p99),
                o(p.model.latency.p99_999),
                format!("{}", p.model.loss),
                o(p.occupancy_f1),
                p.instrument_drops().to_string(),
                format!("{:.1}", p.clock_slew_ppm),
                p.condition.pinned.iter().map(|(r, n)| format!("robot{r}={n}")).collect::<Vec<_>>().join(";"),
            ];
            row.extend(self.budgets_ms.iter().map(|b| format!("{}", p.deadline_miss(*b))));
            out += &(row.join(",") + "\n");
        }
        out
    }

    /// How the links' delivery threads were scheduled (timing under load depends on it), and
    /// why a real-time request was refused, if it was.
    fn link_classes(&self) -> String {
        let links: Vec<&NetemStatus> = self.points.iter().flat_map(|p| &p.links).collect();
        if links.is_empty() {
            return String::new();
        }
        let realtime = links.iter().filter(|l| l.scheduling.realtime).count();
        let mut refused: Vec<&str> =
            links.iter().flat_map(|l| l.scheduling.refused.iter().map(String::as_str)).collect();
        refused.sort_unstable();
        refused.dedup();
        let mut s = match (realtime, links.len()) {
            (0, _) => "\nLinks' delivery threads: all in the normal class.\n".to_owned(),
            (r, n) if r == n => "\nLinks' delivery threads: all in the real-time class (`SCHED_FIFO`).\n".to_owned(),
            (r, n) => format!(
                "\nLinks' delivery threads: {r} of {n} in the real-time class (`SCHED_FIFO`), the others in the normal class.\n"
            ),
        };
        for why in refused {
            s += &format!("Not granted: {why}.\n");
        }
        s
    }

    /// What the virtual-time points played, if there are any.
    fn virtual_runs(&self) -> String {
        let runs: Vec<(&PointResult, &super::virtual_time::VirtualRun)> =
            self.points.iter().filter_map(|p| p.virtual_time.as_ref().map(|v| (p, v))).collect();
        let Some((_, first)) = runs.first() else { return String::new() };
        let mut s = format!(
            "\nVirtual time: every point played {} sessions ({:.0} s of session time) through seeded links, both directions; the server's compute {} ms per cycle.\n\n",
            first.sessions, first.session_seconds, first.compute_ms,
        );
        s +=
            "| profile | radar frames | uplink lost | downlink lost | model runs | model s | TP | FP | FN | wall s |\n";
        s += &format!("|{}\n", " --- |".repeat(10));
        for (p, v) in runs {
            let lost = |up: bool| -> u64 {
                v.links
                    .values()
                    .map(|(u, d)| {
                        let l = if up { u } else { d };
                        l.lost + l.queue_drops + l.outage_drops + l.harq_losses
                    })
                    .sum()
            };
            s += &format!(
                "| {} | {} | {} | {} | {} | {:.1} | {} | {} | {} | {:.1} |\n",
                p.condition.label(),
                v.radar_frames,
                lost(true),
                lost(false),
                v.model_runs,
                v.model_s,
                v.confusion.tp,
                v.confusion.fp,
                v.confusion.fn_,
                v.wall_s
            );
        }
        s
    }

    /// The headline table as Markdown (sweep.md), for docs and reports.
    pub fn to_markdown(&self) -> String {
        let f = |v: Option<f64>, digits: usize| v.map_or("–".to_owned(), |v| format!("{v:.digits$}"));
        let mut s = String::from(
            "| profile | transport | delivery | paired | complete sets | occupancy F1 | uplink p50 ms | uplink p99 ms | e2e newest p99 ms | e2e per frame p99 ms | occupancy newest p99 ms | occupancy per frame p99 ms | AoI mean ms | AoI p99 ms | model uplink p99.999 ms | model loss |",
        );
        for b in &self.budgets_ms {
            s += &format!(" miss {b} ms |");
        }
        s += "\n|";
        s += &" --- |".repeat(16 + self.budgets_ms.len());
        s += "\n";
        for p in &self.points {
            let m = &p.live;
            s += &format!(
                "| {} | {} | {:.4} | {:.3} | {:.3} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {:.1e} |",
                p.condition.label()
                    + &match p.instrument_drops() {
                        0 => String::new(),
                        n => format!(" (instrument lost {n})"),
                    }
                    + &match p.clock_warning() {
                        None => String::new(),
                        Some(_) => format!(" (wall clock slewed {:+.0} ppm)", p.clock_slew_ppm),
                    },
                p.transport_label(),
                m.radar_delivery.ratio,
                m.pairing_success,
                m.complete_set_share,
                f(p.occupancy_f1, 3),
                f(m.uplink_radar.p50, 2),
                f(m.uplink_radar.p99, 2),
                f(m.end_to_end_newest.p99, 2),
                f(m.end_to_end.p99, 2),
                f(m.occupancy_e2e_newest.p99, 2),
                f(m.occupancy_e2e.p99, 2),
                f(m.aoi_mean_ms, 1),
                f(m.aoi_p99_ms, 1),
                f(p.model.latency.p99_999, 2),
                p.model.loss
            );
            for b in &self.budgets_ms {
                s += &format!(" {:.3} |", p.deadline_miss(*b));
            }
            s += "\n";
        }
        s += &self.link_classes();
        if let Some(f) = self.features {
            s += &format!(
                "\nServer: {} node features and the model shipped for them; {}; radars {}.\n",
                serde_plain(f),
                match self.fusion_policy {
                    Some(fusion_core::pairing::FusionPolicy::AtOnce) =>
                        "every frame fused at once with the others' newest".to_owned(),
                    _ => format!(
                        "fusion deadline {}",
                        self.fusion_deadline_ms.map_or("the server's (50 ms)".to_owned(), |d| format!("{d} ms"))
                    ),
                },
                match self.align_phase {
                    Some(false) => "on their own phases",
                    _ => "on the announced cycle phase",
                }
            );
        }
        s += &self.virtual_runs();
        let events: Vec<&EventOutcome> = self.points.iter().flat_map(|p| &p.events).collect();
        if !events.is_empty() {
            s += "\nLink events (delivery of the robot's frames captured during the event; back = event end → first fused cycle with a frame it captured after):\n\n";
            s += "| profile | transport | event | delivery during | back after ms |\n| --- | --- | --- | --- | --- |\n";
            for p in &self.points {
                for e in &p.events {
                    s += &format!(
                        "| {} | {} | {} | {} | {} |\n",
                        p.condition.label(),
                        p.transport_label(),
                        e.event,
                        f(e.delivery_during, 3),
                        f(e.back_after_ms, 1)
                    );
                }
            }
        }
        s += "\nPer robot (a robot on a worse link shows in its own row):\n\n";
        s += "| profile | transport | robot | delivery | paired | uplink p50 ms | uplink p99 ms | e2e per frame p99 ms | back at the robot p50 ms | back at the robot p99 ms | held age p50 ms | held age p99 ms | held precision now | held precision at capture | held robots now |\n";
        s += &format!("|{}\n", " --- |".repeat(15));
        for p in &self.points {
            for (robot, r) in &p.live.per_robot {
                s += &format!(
                    "| {} | {} | {robot} | {:.4} | {:.3} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
                    p.condition.label(),
                    p.transport_label(),
                    r.radar_delivery.ratio,
                    r.pairing_success,
                    f(r.uplink_radar.p50, 2),
                    f(r.uplink_radar.p99, 2),
                    f(r.end_to_end.p99, 2),
                    f(r.downlink.as_ref().and_then(|d| d.p50_ms), 2),
                    f(r.downlink.as_ref().and_then(|d| d.p99_ms), 2),
                    f(r.downlink.as_ref().and_then(|d| d.age_p50_ms), 1),
                    f(r.downlink.as_ref().and_then(|d| d.age_p99_ms), 1),
                    f(r.downlink.as_ref().and_then(|d| d.held_precision_now), 3),
                    f(r.downlink.as_ref().and_then(|d| d.held_precision_at_capture), 3),
                    f(r.downlink.as_ref().and_then(|d| d.held_robot_precision_now), 3)
                );
            }
        }
        s
    }

    /// Writes `sweep.json`, `sweep.csv` and `sweep.md` into `dir`; their paths.
    pub fn write(&self, dir: &Path) -> Result<Vec<PathBuf>, SweepError> {
        let json = serde_json::to_string_pretty(self).map_err(|e| SweepError::Report(e.to_string()))?;
        let files = [("sweep.json", json), ("sweep.csv", self.to_csv()), ("sweep.md", self.to_markdown())];
        files
            .into_iter()
            .map(|(name, text)| {
                let path = dir.join(name);
                std::fs::write(&path, text).map_err(|source| SweepError::Io { path: path.clone(), source })?;
                Ok(path)
            })
            .collect()
    }

    /// Reads `dir/sweep.json` back.
    pub fn read(dir: &Path) -> Result<SweepReport, SweepError> {
        let path = dir.join("sweep.json");
        let text = std::fs::read_to_string(&path).map_err(|source| SweepError::Io { path: path.clone(), source })?;
        serde_json::from_str(&text).map_err(|e| SweepError::Report(format!("{}: {e}", path.display())))
    }
}
