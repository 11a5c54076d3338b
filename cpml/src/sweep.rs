//! `cpml sweep`: flags into a [`SweepSpec`], progress bars, the table, the files and plots.
//! The engine is `cpml_system::sweep`.

use std::path::{Path, PathBuf};

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};

use cpml_system::sweep::report::{Condition, LinkEvent, PointResult, SweepReport};
use cpml_system::sweep::virtual_time::{VirtualSession, VirtualSpec};
use cpml_system::sweep::{Deployed, SweepProgress, SweepSpec};
use dataset::protocol::Protocol;
use netem::proxy::Transport;
use netem::sched::Scheduling;

/// Arguments of `cpml sweep`.
#[derive(Debug, clap::Args)]
pub struct SweepArgs {
    /// Link profiles (shipped names or files), comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "ideal,6g-hrllc,5g-urllc,5g-embb,wifi6,wifi6-congested,lte")]
    profiles: Vec<String>,
    /// Transports, comma-separated (default udp,tcp; with --virtual udp, the only one it models).
    #[arg(long, value_delimiter = ',')]
    transports: Vec<Transport>,
    /// Grid over the uplink base delay, ms (replaces each profile's), comma-separated.
    #[arg(long, value_delimiter = ',')]
    delay_ms: Vec<f64>,
    /// Grid over uplink Bernoulli loss (replaces each profile's loss model), comma-separated.
    #[arg(long, value_delimiter = ',')]
    loss: Vec<f64>,
    /// Measured seconds per point.
    #[arg(long, default_value_t = 10.0)]
    seconds: f64,
    /// Seconds at each point's start left out of the figures.
    #[arg(long, default_value_t = 1.0)]
    warmup_s: f64,
    /// Robots whose link keeps one profile at every point while the others' is swept:
    /// `robot1=lte` (comma-separated, repeatable). With --deployed the link must be among
    /// --links.
    #[arg(long = "link", value_name = "robotN=PROFILE", value_delimiter = ',', value_parser = parse_pin)]
    links_pinned: Vec<(u32, String)>,
    /// Timed link changes at every point, s after the window starts: `robot1=outage@2-4`
    /// (robot 1's link on the `outage` profile from 2 s to 4 s; comma-separated, repeatable;
    /// with --deployed the link must be among --links).
    #[arg(long, value_name = "robotN=PROFILE@FROM-TO", value_delimiter = ',', value_parser = parse_event)]
    schedule: Vec<LinkEvent>,
    /// How the in-process links' delivery threads are scheduled: `normal`, or `realtime`
    /// (SCHED_FIFO where permitted, so a busy machine cannot delay a due delivery; the report
    /// says if it was refused). Real time is for a measurement that has the machine to itself:
    /// its spinning threads take CPU from everything else running beside it.
    #[arg(long, value_enum, default_value_t = LinkClass::Normal)]
    link_class: LinkClass,
    /// The server's node features, and with them its shipped model: `per-robot` (SPEC §5.5,
    /// the complete-graph two-robot model) or `fleet` (the kNN-16 fleet model, any number of
    /// robots); default: the ones shipped for --robots. Not with --deployed (the deployed
    /// server has its own).
    #[arg(long, conflicts_with = "deployed")]
    features: Option<fusion_core::graph::FeatureSet>,
    /// The fusion policy's deadline: the longest a cycle waits for the other robots' frames
    /// after its first frame arrived, ms (default: the server's, 50). Not with --deployed.
    #[arg(long, conflicts_with = "deployed")]
    fusion_deadline_ms: Option<f64>,
    /// The fusion policy: `wait` (for the other robots' frames of each cycle, up to the
    /// deadline; the server's default) or `at-once` (every frame on arrival, with the other
    /// robots' newest frames). Not with --deployed.
    #[arg(long, conflicts_with = "deployed", default_value = "wait", value_parser = clap::builder::ValueParser::new(|s: &str| s.parse::<fusion_core::pairing::FusionPolicy>()))]
    fusion_policy: fusion_core::pairing::FusionPolicy,
    /// The robots keep their radars' own phases instead of the one the server announces
    /// (in process and --virtual; a deployed system's agents have their own setting).
    #[arg(long, conflicts_with = "deployed")]
    no_align_phase: bool,
    /// Deadline budgets, ms, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1,10,25,50")]
    budgets_ms: Vec<f64>,
    /// Layout, scenario and seed (also the links' seed).
    #[command(flatten)]
    session: crate::session_args::SessionArgs,
    /// Simulated messages per point for the link model's own tail (p99.999).
    #[arg(long, default_value_t = 1_000_000)]
    model_messages: usize,
    /// Output directory (sweep.csv, sweep.json, sweep.md, PNG plots).
    #[arg(long, default_value = "sweep-results")]
    out: PathBuf,
    /// Run nothing: redraw the plots (and rewrite the CSV and Markdown) of the sweep whose
    /// sweep.json is in this directory.
    #[arg(long, value_name = "DIR", conflicts_with = "deployed")]
    replot: Option<PathBuf>,
    /// Drive a deployed system (netem links, server, agents already running) over Zenoh
    /// instead of starting one per point: set each link's profile, observe, read the stats.
    #[arg(long)]
    deployed: bool,
    /// With --deployed: the links to reconfigure (names in the netem service's config).
    #[arg(long, value_delimiter = ',', default_value = "robot1,robot2")]
    links: Vec<String>,
    /// With --deployed: how to reach the system.
    #[command(flatten)]
    client: crate::client_args::ClientArgs,
    /// Run in virtual time instead of live: every message through seeded link models, the
    /// fusion core, the model and each robot's held picture, without sleeping
    /// (docs/link-study.md). Deterministic; as fast as the machine goes.
    #[arg(long = "virtual", conflicts_with = "deployed")]
    virtual_time: bool,
    /// With --virtual: the sessions to play at every point — a dataset protocol (`thesis`,
    /// `layout-out`, `fleet` or a protocol file) — instead of the one session of --layout,
    /// --scenario, --seed, --robots and --seconds.
    #[arg(long, requires = "virtual_time")]
    protocol: Option<String>,
    /// With --virtual: times the sessions are played at every point, each with other link seeds.
    #[arg(long, default_value_t = 1, requires = "virtual_time")]
    repeats: u32,
    /// With --virtual: the server's time per cycle from fusion to the occupancy frame going
    /// out (its preprocessing and inference), ms; the live server's own is in `cpml stats`.
    #[arg(long, default_value_t = 0.0, requires = "virtual_time")]
    compute_ms: f64,
    /// With --virtual: points run side by side on this many threads (default: one per core).
    #[arg(long, requires = "virtual_time")]
    threads: Option<usize>,
}

impl SweepArgs {
    fn spec(&self) -> SweepSpec {
        let transports = match (&self.transports[..], self.virtual_time) {
            ([], true) => vec![Transport::Udp],
            ([], false) => vec![Transport::Udp, Transport::Tcp],
            (t, _) => t.to_vec(),
        };
        SweepSpec {
            profiles: self.profiles.clone(),
            transports,
            delay_ms: self.delay_ms.clone(),
            loss: self.loss.clone(),
            seconds: self.seconds,
            warmup_s: self.warmup_s,
            budgets_ms: self.budgets_ms.clone(),
            layout: self.session.layout.clone(),
            scenario: self.session.scenario,
            seed: self.session.seed,
            robots: self.session.robots,
            model_messages: self.model_messages,
            robot_links: self.links_pinned.iter().cloned().collect(),
            schedule: self.schedule.clone(),
            link_scheduling: match self.link_class {
                LinkClass::Realtime => Scheduling::realtime(),
                LinkClass::Normal => Scheduling::default(),
            },
            features: self.features,
            fusion_deadline_ms: self.fusion_deadline_ms,
            fusion_policy: self.fusion_policy,
            align_phase: !self.no_align_phase,
        }
    }
}

impl SweepArgs {
    /// The sessions and settings of a virtual sweep.
    fn virtual_spec(&self) -> anyhow::Result<VirtualSpec> {
        let sessions = match &self.protocol {
            None => vec![VirtualSession {
                layout: self.session.layout.clone(),
                scenario: self.session.scenario,
                seed: self.session.seed,
                seconds: self.seconds,
                robots: self.session.robots as usize,
            }],
            Some(name) => {
                let protocol = Protocol::load(name).context("--protocol")?;
                protocol
                    .sessions
                    .iter()
                    .map(|s| VirtualSession {
                        layout: s.layout.clone(),
                        scenario: s.scenario,
                        seed: s.seed,
                        seconds: s.seconds.unwrap_or(protocol.seconds),
                        robots: s.robots.unwrap_or(2),
                    })
                    .collect()
            }
        };
        let threads = self.threads.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
        if threads == 0 {
            anyhow::bail!("--threads: must be at least 1");
        }
        Ok(VirtualSpec { sessions, repeats: self.repeats, compute_ms: self.compute_ms, threads })
    }
}

/// Progress of points that run side by side: each point's share of the bar.
struct SharedBar {
    bar: ProgressBar,
    fractions: std::sync::Mutex<Vec<f64>>,
}

impl SharedBar {
    fn set(&self, index: usize, fraction: f64) {
        let mut f = self.fractions.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(slot) = f.get_mut(index) {
            *slot = fraction;
        }
        self.bar.set_position((f.iter().sum::<f64>() * 100.0) as u64);
    }
}

impl SweepProgress for SharedBar {
    fn point_started(&self, _index: usize, _total: usize, condition: &Condition) {
        self.bar.set_message(format!("{} in virtual time", condition.label()));
    }

    fn point_fraction(&self, index: usize, fraction: f64) {
        self.set(index, fraction);
    }

    fn point_done(&self, index: usize, result: &PointResult) {
        self.set(index, 1.0);
        if self.bar.is_hidden() {
            println!("{}", result.one_line());
        } else {
            self.bar.println(result.one_line());
        }
    }
}

/// The scheduling class of the links' delivery threads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum LinkClass {
    /// The real-time class where permitted.
    Realtime,
    /// The normal class.
    Normal,
}

fn parse_pin(s: &str) -> Result<(u32, String), String> {
    let usage = || format!("{s:?}: expected robotN=PROFILE (e.g. robot1=lte)");
    let (robot, profile) = s.split_once('=').ok_or_else(usage)?;
    let id = robot.trim().strip_prefix("robot").unwrap_or(robot.trim());
    let id: u32 = id.parse().map_err(|_| usage())?;
    if id == 0 || profile.trim().is_empty() {
        return Err(usage());
    }
    Ok((id, profile.trim().to_owned()))
}

fn parse_event(s: &str) -> Result<LinkEvent, String> {
    let usage = || format!("{s:?}: expected robotN=PROFILE@FROM-TO (e.g. robot1=outage@2-4)");
    let (pin, times) = s.rsplit_once('@').ok_or_else(usage)?;
    let (robot, profile) = parse_pin(pin).map_err(|_| usage())?;
    let (from, to) = times.split_once('-').ok_or_else(usage)?;
    let (from_s, to_s) = (from.trim().parse().map_err(|_| usage())?, to.trim().parse().map_err(|_| usage())?);
    Ok(LinkEvent { robot, profile, from_s, to_s })
}

/// The progress bar: 100 steps per point.
struct Bar(ProgressBar);

impl SweepProgress for Bar {
    fn point_started(&self, index: usize, _total: usize, condition: &Condition) {
        self.0.set_position(index as u64 * 100);
        self.0.set_message(format!("{} over {}", condition.label(), condition.transport));
    }

    fn point_fraction(&self, index: usize, fraction: f64) {
        self.0.set_position(index as u64 * 100 + (fraction * 95.0) as u64);
    }

    fn point_done(&self, index: usize, result: &PointResult) {
        if self.0.is_hidden() {
            println!("{}", result.one_line()); // no terminal: plain lines for logs
        } else {
            self.0.println(result.one_line());
        }
        self.0.set_position((index as u64 + 1) * 100);
    }
}

fn minutes(seconds: f64) -> String {
    if seconds < 90.0 {
        format!("{seconds:.0} s")
    } else {
        format!("{:.0} min", seconds / 60.0)
    }
}

pub async fn run(args: SweepArgs) -> anyhow::Result<()> {
    if let Some(dir) = &args.replot {
        let report = SweepReport::read(dir)?;
        return write_outputs(dir, &report);
    }
    let spec = args.spec();
    if args.virtual_time {
        return run_virtual(&args, &spec);
    }
    let points = spec.plan(args.deployed)?.len();
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    println!(
        "cpml sweep: {points} points × {:.0} s (about {}); results in {}",
        args.seconds + args.warmup_s,
        minutes(points as f64 * spec.point_seconds()),
        args.out.display()
    );
    let bar = Bar(ProgressBar::new(points as u64 * 100).with_style(
        ProgressStyle::with_template("{bar:30} {pos:>5}/{len} {elapsed:>4} eta {eta} {msg}")
            .context("progress style")?,
    ));
    let report = match args.deployed {
        false => spec.run(None, &bar).await?,
        true => {
            let (keys, session, timeout) = args.client.open().await?;
            let deployed = Deployed { session, keys, links: args.links.clone(), timeout };
            let report = spec.run(Some(&deployed), &bar).await;
            crate::client_args::close(deployed.session).await?;
            report?
        }
    };
    bar.0.finish_and_clear();
    write_outputs(&args.out, &report)
}

/// `cpml sweep --virtual`: every point in virtual time, side by side on the cores.
fn run_virtual(args: &SweepArgs, spec: &SweepSpec) -> anyhow::Result<()> {
    let v = args.virtual_spec()?;
    let points = spec.plan(false)?.len();
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let seconds: f64 = v.sessions.iter().map(|s| s.seconds).sum::<f64>() * f64::from(v.repeats);
    println!(
        "cpml sweep --virtual: {points} points × {} sessions ({seconds:.0} s of session time each), {} threads; results in {}",
        v.sessions.len() * v.repeats as usize,
        v.threads,
        args.out.display()
    );
    let bar = SharedBar {
        bar: ProgressBar::new(points as u64 * 100).with_style(
            ProgressStyle::with_template("{bar:30} {pos:>5}/{len} {elapsed:>4} eta {eta} {msg}")
                .context("progress style")?,
        ),
        fractions: std::sync::Mutex::new(vec![0.0; points]),
    };
    let report = spec.run_virtual(&v, &bar)?;
    bar.bar.finish_and_clear();
    write_outputs(&args.out, &report)
}

/// The table on stdout, and sweep.json / .csv / .md and the plots in `dir`.
fn write_outputs(dir: &Path, report: &SweepReport) -> anyhow::Result<()> {
    let files = report.write(dir)?;
    let pngs = cpml_plots::sweep_plots(dir, report)?;
    print!("{}", report.to_markdown());
    println!(
        "(ms; uplink and e2e per radar frame, e2e including the wait for the partner frame; newest = per cycle \
         from its newest frame; model = the link model alone, simulated; miss = frames not fused within the budget)"
    );
    let written: Vec<String> = files.iter().map(|f| f.display().to_string()).chain(pngs).collect();
    println!("wrote {}", written.join(", "));
    Ok(())
}
