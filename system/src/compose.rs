//! The container deployment for any fleet: the Compose file of a router, the fusion server, and
//! one emulated link and one robot agent per robot, written from the robot ids alone; or, for
//! a hall split into regions, one router and one fusion server per region, the routers in a
//! mesh and each robot on its region's network (docs/regions.md).
//!
//! This is the one definition of the stack: `cpml deploy init --robots … [--regions …]` writes
//! its output beside the credentials, and the repository's `docker-compose.yml` is its output
//! for robots 1 and 2 (a test keeps them equal). Every robot gets its own link (`netem<i>`, link
//! name `robot<i>`, profile `CPML_LINK_PROFILE_<i>`), its own clock ([`ClockModel::of_robot`])
//! and its own user; a server of other than two robots takes the fleet features, as the demo
//! does.

use cpml_sim::ClockModel;
use cpml_world::Arena;
use fusion_core::graph::FeatureSet;
use fusion_core::region::Region;
use fusion_server::regions::RegionsConfig;

/// Why a fleet cannot be deployed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ComposeError {
    /// No robots, a robot 0, or a robot twice.
    #[error("--robots: {0}")]
    Robots(String),
    /// One region, a bad region name, or a name twice.
    #[error("--regions: {0}")]
    Regions(String),
}

impl ComposeError {
    /// What is wrong, without the flag's name (for a flag parser, which adds it).
    pub fn reason(&self) -> String {
        match self {
            ComposeError::Robots(why) | ComposeError::Regions(why) => why.clone(),
        }
    }
}

/// Largest fleet a deployment takes (the agent simulates at most this many robots).
pub const MAX_ROBOTS: usize = 64;

/// Checks a fleet's robot ids: 1 to [`MAX_ROBOTS`] of them, none 0, none twice.
pub fn check_robots(robots: &[u32]) -> Result<(), ComposeError> {
    if robots.is_empty() || robots.len() > MAX_ROBOTS {
        return Err(ComposeError::Robots(format!("1 to {MAX_ROBOTS} robot ids, got {}", robots.len())));
    }
    if robots.contains(&0) {
        return Err(ComposeError::Robots("robot ids start at 1".into()));
    }
    let mut sorted = robots.to_vec();
    sorted.sort_unstable();
    if let Some(w) = sorted.windows(2).find(|w| w[0] == w[1]) {
        return Err(ComposeError::Robots(format!("robot {} is listed twice", w[0])));
    }
    Ok(())
}

/// Largest number of regions (routers and servers) a deployment takes.
pub const MAX_REGIONS: usize = 8;

/// Parses region names as the command line takes them (`west,east`): 2 to [`MAX_REGIONS`]
/// names, each a key chunk (letters, digits, `-`, `_`), none twice.
pub fn parse_regions(text: &str) -> Result<Vec<String>, ComposeError> {
    let names: Vec<String> = text.split(',').map(|s| s.trim().to_owned()).collect();
    check_regions(&names)?;
    Ok(names)
}

fn check_regions(names: &[String]) -> Result<(), ComposeError> {
    let bad = |why: String| Err(ComposeError::Regions(why));
    if !(2..=MAX_REGIONS).contains(&names.len()) {
        return bad(format!(
            "2 to {MAX_REGIONS} region names (one region is the single-server deployment), got {}",
            names.len()
        ));
    }
    if let Some(n) = names.iter().find(|n| !fusion_core::region::valid_name(n) || n.starts_with('-')) {
        return bad(format!("{n:?} is not a region name: letters, digits, '-' and '_', at most 64"));
    }
    if let Some(n) = names.iter().enumerate().find_map(|(i, n)| names[..i].contains(n).then_some(n)) {
        return bad(format!("region {n:?} is listed twice"));
    }
    Ok(())
}

/// Parses robot ids as the command line takes them: a list (`1,2,5`), a range (`1..10`,
/// inclusive) or both (`1..4,9`).
pub fn parse_robots(text: &str) -> Result<Vec<u32>, ComposeError> {
    let id = |s: &str| s.trim().parse::<u32>().map_err(|_| ComposeError::Robots(format!("{s:?} is not a robot id")));
    let mut robots = Vec::new();
    for part in text.split(',') {
        match part.split_once("..") {
            Some((lo, hi)) => {
                let (lo, hi) = (id(lo)?, id(hi)?);
                if hi < lo || (hi - lo) as usize >= MAX_ROBOTS {
                    return Err(ComposeError::Robots(format!(
                        "{part:?}: a range from low to high, at most {MAX_ROBOTS} ids"
                    )));
                }
                robots.extend(lo..=hi);
            }
            None => robots.push(id(part)?),
        }
    }
    check_robots(&robots)?;
    Ok(robots)
}

/// One router's part of a deployment: its router, its fusion server, its network and the
/// robots on it.
struct Site {
    /// The region it serves (None: the single-router deployment, the whole hall).
    region: Option<String>,
    router: String,
    server: String,
    network: String,
    robots: Vec<u32>,
}

impl Site {
    fn env(&self, what: &str) -> String {
        region_env(what, self.region.as_deref().unwrap_or_default())
    }
}

/// The environment variable `CPML_<WHAT>_<REGION>` of a region's services (the region's name
/// in capitals, `-` as `_`), e.g. `CPML_ROUTER_PORT_WEST`.
pub fn region_env(what: &str, region: &str) -> String {
    format!("CPML_{what}_{}", region.to_uppercase().replace('-', "_"))
}

/// The sites of a deployment: one for the whole hall, or one per region, each taking an equal
/// share of the robots in id order.
fn sites(robots: &[u32], regions: &[String]) -> Vec<Site> {
    if regions.is_empty() {
        let router = "router".to_owned();
        return vec![Site {
            region: None,
            router,
            server: "server".into(),
            network: "cpml".into(),
            robots: robots.to_vec(),
        }];
    }
    let k = regions.len();
    regions
        .iter()
        .enumerate()
        .map(|(r, name)| Site {
            region: Some(name.clone()),
            router: format!("router-{name}"),
            server: format!("server-{name}"),
            network: format!("cpml-{name}"),
            robots: robots.iter().enumerate().filter(|(j, _)| j * k / robots.len() == r).map(|(_, &id)| id).collect(),
        })
        .collect()
}

/// The router names of a deployment, as its certificate must hold them.
pub fn router_names(regions: &[String]) -> Vec<String> {
    match regions.is_empty() {
        true => vec!["router".into()],
        false => regions.iter().map(|r| format!("router-{r}")).collect(),
    }
}

/// The `[regions]` table of each region's server, as `(region, TOML)`: equal east–west bands of
/// `arena` (the outer two reach far beyond it, so the split tiles any hall), the server primary
/// for its region and standby for all the others.
pub fn region_server_configs(regions: &[String], arena: &Arena) -> Result<Vec<(String, String)>, ComposeError> {
    check_regions(regions)?;
    let k = regions.len();
    let width_m = (arena.x_max_m - arena.x_min_m) / k as f64;
    let edge = |i: usize| match i {
        0 => -1e4,
        i if i == k => 1e4,
        // centimetres: a boundary a person can read and type
        i => ((arena.x_min_m + width_m * i as f64) * 100.0).round() / 100.0,
    };
    let area: Vec<Region> = (0..k).map(|i| Region::x_band(&regions[i], edge(i), edge(i + 1))).collect();
    #[derive(serde::Serialize)]
    struct File {
        regions: RegionsConfig,
    }
    regions
        .iter()
        .map(|name| {
            let regions = RegionsConfig {
                area: area.clone(),
                primary: vec![name.clone()],
                standby: regions.iter().filter(|r| *r != name).cloned().collect(),
                ..Default::default()
            };
            let text = toml::to_string_pretty(&File { regions }).map_err(|e| ComposeError::Regions(e.to_string()))?;
            let header = format!(
                "# The {name} region's fusion server (written by cpml deploy init; docs/regions.md): every\n\
                 # server of the hall has the same areas, and its own primary and standby regions.\n"
            );
            Ok((name.clone(), header + &text))
        })
        .collect()
}

/// The Compose file for `robots`, with one router and one fusion server per region of
/// `regions` (none: one router and one server for the whole hall). `secrets_dir` is where the
/// credentials are, relative to the file (`CPML_SECRETS_DIR` overrides it at `up`).
pub fn compose_file(robots: &[u32], regions: &[String], secrets_dir: &str) -> Result<String, ComposeError> {
    check_robots(robots)?;
    if !regions.is_empty() {
        check_regions(regions)?;
    }
    let n = robots.len();
    let ids = robots.iter().map(u32::to_string).collect::<Vec<_>>().join(",");
    let sites = sites(robots, regions);
    let mesh = sites.len() > 1;
    let mut f = String::new();
    let mut w = |text: String| f.push_str(&text);

    let s = if n == 1 { "" } else { "s" };
    if mesh {
        let names = regions.join(",");
        let first = &sites[0];
        w(format!(
            r#"# CPML on private networks, the hall split into regions ({names}): per region a Zenoh
# router and a fusion server (primary for its region, standby for the others: docs/regions.md),
# the routers in a mesh, {n} robot agent{s} each on its region's network with one emulated link
# (netem) per robot between that robot and its router. Every participant authenticates to its
# router and is limited to its role, the routers to each other; every Zenoh link runs on TLS
# with the deployment's own certificates (docs/security.md).
# Written by `cpml deploy init --robots {ids} --regions {names}`; works with docker-compose 1.29.
#
#   docker/build-local.sh                                   # images without a registry
#   cargo run --release -p cpml -- deploy init --robots {ids} --regions {names} --out deploy/secrets
#   docker-compose -f FILE --env-file deploy/secrets/credentials.env up -d
#   cpml query --connect tls/127.0.0.1:7447 --tls-ca deploy/secrets/ca/ca.pem --mode client \
#        --zenoh-user operator \
#        --zenoh-password "$(grep OPERATOR deploy/secrets/credentials.env | cut -d= -f2)"
#   docker-compose -f FILE --env-file deploy/secrets/credentials.env down -v
# FILE: deploy/secrets/docker-compose.yml. Any router answers for the whole hall: the query
# reaches every region's server through the mesh.
#
# Across hosts: run a region's services on each host (`up -d {router} {server} netem<i> agent<i>
# …` for its robots), publish the routers on a reachable address (CPML_PUBLISH_ADDR=0.0.0.0)
# and point each later router at the earlier routers' hosts ({addr}=host:port on the
# others' hosts, …); give deploy init the host names with --tls-names so the routers'
# certificate holds them.
#
# Every service restarts unless stopped; each server keeps its map in its own volume across
# restarts (`down -v` removes them).
#
# Settings (environment or the --env-file): CPML_LINK_PROFILE_<robot> (ideal; any shipped
# profile: 6g-hrllc, 5g-urllc, 5g-embb, wifi6, wifi6-congested, lte), CPML_LAYOUT (layout1),
# CPML_SCENARIO (horizontal-diagonal), CPML_SEED (1), CPML_ROUTER_PORT_<REGION> (7447, 7448, …),
# CPML_PUBLISH_ADDR (127.0.0.1), CPML_ROUTER_ADDR_<REGION> (its router's service), CPML_SECRETS_DIR
# ({secrets_dir}), CPML_IMAGE_TAG (local), RUST_LOG (info). docs/containers.md has the details.
"#,
            router = first.router,
            server = first.server,
            addr = first.env("ROUTER_ADDR"),
        ));
    } else {
        w(format!(
            r#"# CPML on a private network: a Zenoh router, the fusion server, {n} robot agent{s} and one
# emulated link (netem) per robot on the path between that robot and the router. Every
# participant authenticates to the router and is limited to its role, and every Zenoh link
# runs on TLS with the deployment's own certificates (docs/security.md).
# Written by `cpml deploy init --robots {ids}` (the repository's docker-compose.yml is the file
# for robots 1 and 2); works with docker-compose 1.29 (Compose Specification, no `version:`).
#
#   docker/build-local.sh                                   # images without a registry
#   cargo run --release -p cpml -- deploy init --out deploy/secrets   # [--robots 1..N]
#   docker-compose -f FILE --env-file deploy/secrets/credentials.env up -d
#   cpml query --connect tls/127.0.0.1:7447 --tls-ca deploy/secrets/ca/ca.pem --mode client \
#        --zenoh-user operator \
#        --zenoh-password "$(grep OPERATOR deploy/secrets/credentials.env | cut -d= -f2)"
#   docker-compose -f FILE --env-file deploy/secrets/credentials.env down -v
# FILE: this file (the repository's docker-compose.yml is compose's default; deploy init writes
# deploy/secrets/docker-compose.yml for its robots).
#
# Every service restarts unless stopped; the server keeps its map in the `server-state`
# volume across restarts (`down -v` removes it). credentials.env also carries
# CPML_SECRETS_DIR (where deploy init wrote) and CPML_ROUTER_PORT, so later commands need
# nothing else.
#
# Settings (environment or the --env-file): CPML_LINK_PROFILE_<robot> (ideal; any shipped
# profile: 6g-hrllc, 5g-urllc, 5g-embb, wifi6, wifi6-congested, lte), CPML_LAYOUT (layout1),
# CPML_SCENARIO (horizontal-diagonal), CPML_SEED (1), CPML_ROUTER_PORT (7447, on 127.0.0.1),
# CPML_SECRETS_DIR ({secrets_dir}), CPML_IMAGE_TAG (local), RUST_LOG (info).
# docs/containers.md has the details.
"#
        ));
    }
    w("\nx-health: &health\n  interval: 2s\n  timeout: 5s\n  retries: 60\n\nservices:\n".into());

    for (i, site) in sites.iter().enumerate() {
        let (router, server, network) = (&site.router, &site.server, &site.network);
        let mut networks = format!("[{network}]");
        let mut command = r#"["--zenoh-config", "/etc/cpml/router.json5""#.to_owned();
        let (port, user, password, why) = match mesh {
            false => (
                "127.0.0.1:${CPML_ROUTER_PORT:-7447}".to_owned(),
                "operator",
                "OPERATOR",
                "      # the health check connects as the operator, over TLS\n",
            ),
            true => {
                networks = format!("[cpml-mesh, {network}]");
                // each router opens a link to the routers before it: one link per pair
                for earlier in &sites[..i] {
                    command.push_str(&format!(
                        r#", "--connect", "tls/${{{}:-{}:7447}}""#,
                        earlier.env("ROUTER_ADDR"),
                        earlier.router
                    ));
                }
                (
                    format!("${{CPML_PUBLISH_ADDR:-127.0.0.1}}:${{{}:-{}}}", site.env("ROUTER_PORT"), 7447 + i),
                    "mesh",
                    "MESH",
                    "      # it opens its links to the other routers, and its health check connects, as `mesh`\n",
                )
            }
        };
        command.push(']');
        w(format!(
            r#"  {router}:
    image: cpml/router:${{CPML_IMAGE_TAG:-local}}
    restart: unless-stopped
    command: {command}
    volumes:
      - ${{CPML_SECRETS_DIR:-{secrets_dir}}}:/etc/cpml:ro
    ports:
      - "{port}:7447"
    environment:
      # refused logins are logged (Zenoh reports them at debug)
      RUST_LOG: ${{RUST_LOG:-info,zenoh_transport::unicast::establishment::accept=debug}}
{why}      CPML_TLS_CA: /etc/cpml/ca/ca.pem
      CPML_ZENOH_USER: {user}
      CPML_ZENOH_PASSWORD: ${{CPML_PASSWORD_{password}:?run cpml deploy init and pass --env-file}}
    healthcheck:
      <<: *health
      test: ["CMD", "/usr/local/bin/cpml", "ping", "--mode", "client", "--connect", "tls/127.0.0.1:7447", "--no-multicast-scouting"]
    networks: {networks}

  {server}:
    image: cpml/fusion-server:${{CPML_IMAGE_TAG:-local}}
    restart: unless-stopped
    command: ["--mode", "client", "--connect", "tls/{router}:7447", "--no-multicast-scouting"]
    environment:
      RUST_LOG: ${{RUST_LOG:-info}}
      CPML_TLS_CA: /etc/cpml-ca/ca.pem
      CPML_LAYOUT: ${{CPML_LAYOUT:-layout1}}
      CPML_ROBOT_IDS: "{ids}"
"#
        ));
        if FeatureSet::shipped_for(n) == FeatureSet::Fleet {
            w("      # robot-count-free features and the model shipped for them (docs/fleets.md)\n".into());
            w("      CPML_GRAPH_FEATURES: fleet\n".into());
        }
        let (region_config, region_volume, health) = match &site.region {
            None => (String::new(), String::new(), r#""--query", "cpml/server/stats""#.to_owned()),
            Some(region) => (
                format!("      # its regions (written by deploy init)\n      CPML_SERVER_CONFIG: /etc/cpml-regions/{server}.toml\n"),
                format!("      - ${{CPML_SECRETS_DIR:-{secrets_dir}}}/regions:/etc/cpml-regions:ro\n"),
                // every server answers stats: this one is up once its region's claim is seen
                format!(r#""--alive", "cpml/region/{region}/primary/*""#),
            ),
        };
        w(format!(
            r#"      CPML_ZENOH_USER: server
      CPML_ZENOH_PASSWORD: ${{CPML_PASSWORD_SERVER:?run cpml deploy init and pass --env-file}}
{region_config}      # the map survives a crash or an upgrade: restored at start, written every 5 s
      CPML_MAP_SNAPSHOT: /var/lib/cpml/map.snapshot
    volumes:
      - {server}-state:/var/lib/cpml
      - ${{CPML_SECRETS_DIR:-{secrets_dir}}}/ca:/etc/cpml-ca:ro
{region_volume}    depends_on:
      {router}:
        condition: service_healthy
    healthcheck:
      <<: *health
      test: ["CMD", "/usr/local/bin/cpml", "ping", "--mode", "client", "--connect", "tls/{router}:7447", "--no-multicast-scouting", {health}]
    networks: [{network}]
"#
        ));
    }

    // the deployment's CA certificate, alone: the rest of the secrets stay with the router
    let ca_volume = format!("    volumes:\n      - ${{CPML_SECRETS_DIR:-{secrets_dir}}}/ca:/etc/cpml-ca:ro\n");
    let site_of = |id: u32| sites.iter().find(|s| s.robots.contains(&id)).expect("every robot is on a site");
    let first_router = &sites[0].router;
    for (k, &id) in robots.iter().enumerate() {
        let site = site_of(id);
        let router = &site.router;
        let netem_env = if k == 0 {
            format!(
                r#"    environment: &netem
      RUST_LOG: ${{RUST_LOG:-info}}
      CPML_NETEM_LINK: robot{id}
      CPML_NETEM_TRANSPORT: tcp
      CPML_NETEM_LISTEN_ADDR: 0.0.0.0:7447
      CPML_NETEM_UPSTREAM: {router}:7447
      CPML_NETEM_PROFILE: ${{CPML_LINK_PROFILE_{id}:-ideal}}
      CPML_NETEM_SEED: "{id}"
      CPML_MODE: client
      CPML_CONNECT: tls/{router}:7447
      CPML_TLS_CA: /etc/cpml-ca/ca.pem
      CPML_NO_MULTICAST_SCOUTING: "true"
      CPML_ZENOH_USER: netem
      CPML_ZENOH_PASSWORD: ${{CPML_PASSWORD_NETEM:?run cpml deploy init and pass --env-file}}
"#
            )
        } else {
            let mut env = format!(
                r#"    environment:
      <<: *netem
      CPML_NETEM_LINK: robot{id}
      CPML_NETEM_PROFILE: ${{CPML_LINK_PROFILE_{id}:-ideal}}
      CPML_NETEM_SEED: "{id}"
"#
            );
            if router != first_router {
                env.push_str(&format!(
                    "      CPML_NETEM_UPSTREAM: {router}:7447\n      CPML_CONNECT: tls/{router}:7447\n"
                ));
            }
            env
        };
        let network = &site.network;
        w(format!(
            r#"
  netem{id}:
    image: cpml/netem:${{CPML_IMAGE_TAG:-local}}
    restart: unless-stopped
{netem_env}{ca_volume}    depends_on:
      {router}:
        condition: service_healthy
    healthcheck:
      <<: *health
      test: ["CMD", "/usr/local/bin/cpml", "ping", "--query", "cpml/netem/robot{id}/stats"]
    networks: [{network}]
"#
        ));
    }

    for (k, &id) in robots.iter().enumerate() {
        let site = site_of(id);
        let (router, server, network) = (&site.router, &site.server, &site.network);
        let clock = ClockModel::of_robot(id);
        let mut command = format!(
            r#"["--id", "{id}", "--mode", "client", "--connect", "tls/netem{id}:7447", "--no-multicast-scouting", "--clock-offset-ms", "{}", "--clock-drift-ppm", "{}""#,
            clock.offset_ns / 1_000_000,
            clock.drift_ppm
        );
        if n != 2 {
            // the agents simulate the whole fleet: each needs its size (two is the default)
            command.push_str(&format!(r#", "--robots", "{n}""#));
        }
        command.push(']');
        let agent_env = if k == 0 {
            format!(
                r#"    environment: &agent
      RUST_LOG: ${{RUST_LOG:-info}}
      CPML_LAYOUT: ${{CPML_LAYOUT:-layout1}}
      CPML_SCENARIO: ${{CPML_SCENARIO:-horizontal-diagonal}}
      CPML_SEED: ${{CPML_SEED:-1}}
      CPML_TLS_CA: /etc/cpml-ca/ca.pem
      CPML_ZENOH_USER: robot{id}
      CPML_ZENOH_PASSWORD: ${{CPML_PASSWORD_ROBOT{id}:?run cpml deploy init and pass --env-file}}
"#
            )
        } else {
            format!(
                r#"    environment:
      <<: *agent
      CPML_ZENOH_USER: robot{id}
      CPML_ZENOH_PASSWORD: ${{CPML_PASSWORD_ROBOT{id}:?run cpml deploy init and pass --env-file}}
"#
            )
        };
        let why =
            if k == 0 { "    # through its link: a client, so its traffic cannot go around the link\n" } else { "" };
        let why_health = if k == 0 {
            "      # straight to the router (not through the link): is this robot's token there?\n"
        } else {
            ""
        };
        w(format!(
            r#"
  agent{id}:
    image: cpml/robot-agent:${{CPML_IMAGE_TAG:-local}}
    restart: unless-stopped
{why}    command: {command}
{agent_env}{ca_volume}    depends_on:
      {server}:
        condition: service_healthy
      netem{id}:
        condition: service_healthy
    healthcheck:
      <<: *health
{why_health}      test: ["CMD", "/usr/local/bin/cpml", "ping", "--mode", "client", "--connect", "tls/{router}:7447", "--no-multicast-scouting", "--alive", "cpml/alive/robot/{id}"]
    networks: [{network}]
"#
        ));
    }
    w("\nvolumes:\n".into());
    for site in &sites {
        w(format!("  {}-state: {{}}\n", site.server));
    }
    w("\nnetworks:\n".into());
    if mesh {
        w("  cpml-mesh:\n    driver: bridge\n".into());
    }
    for site in &sites {
        w(format!("  {}:\n    driver: bridge\n", site.network));
    }
    Ok(f)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_repository_compose_file_is_the_two_robot_deployment() {
        let repo = include_str!("../../docker-compose.yml");
        let generated = compose_file(&[1, 2], &[], "./deploy/secrets").unwrap();
        assert!(
            repo == generated,
            "docker-compose.yml differs from `cpml deploy init --robots 1,2`: regenerate it\n{generated}"
        );
    }

    #[test]
    fn every_robot_gets_a_link_an_agent_and_a_user() {
        let f = compose_file(&[1, 2, 3, 7], &[], ".").unwrap();
        for id in [1, 2, 3, 7] {
            for needle in [
                format!("\n  netem{id}:\n"),
                format!("\n  agent{id}:\n"),
                format!("CPML_NETEM_LINK: robot{id}\n"),
                format!("CPML_PASSWORD_ROBOT{id}:?"),
                format!("\"tls/netem{id}:7447\""),
                format!("cpml/alive/robot/{id}\""),
            ] {
                assert_eq!(f.matches(&needle).count(), 1, "{needle:?} once in\n{f}");
            }
        }
        assert!(f.contains("CPML_ROBOT_IDS: \"1,2,3,7\"") && f.contains("CPML_GRAPH_FEATURES: fleet"));
        assert_eq!(f.matches("\"--robots\", \"4\"").count(), 4);
        assert!(f.contains("${CPML_SECRETS_DIR:-.}:/etc/cpml:ro"));
        let two = compose_file(&[1, 2], &[], ".").unwrap();
        assert!(!two.contains("CPML_GRAPH_FEATURES") && !two.contains(r#""--robots", "#));
    }

    #[test]
    fn a_split_hall_gets_a_router_and_a_server_per_region_in_a_mesh() {
        let regions = parse_regions("west,east").unwrap();
        let f = compose_file(&[1, 2, 3, 4, 5], &regions, ".").unwrap();
        let once = |needle: &str| assert_eq!(f.matches(needle).count(), 1, "{needle:?} once in\n{f}");
        for name in ["west", "east"] {
            once(&format!("\n  router-{name}:\n"));
            once(&format!("\n  server-{name}:\n"));
            once(&format!("CPML_SERVER_CONFIG: /etc/cpml-regions/server-{name}.toml\n"));
            once(&format!("\"--alive\", \"cpml/region/{name}/primary/*\""));
            once(&format!("  server-{name}-state: {{}}\n"));
            once(&format!("  cpml-{name}:\n    driver: bridge\n"));
        }
        assert!(!f.contains("\n  router:\n") && !f.contains("\n  server:\n"));
        // the east router opens the one link of the pair; the west one opens none
        assert_eq!(f.matches("\"--connect\", \"tls/${CPML_ROUTER_ADDR_WEST:-router-west:7447}\"").count(), 1);
        assert!(!f.contains("CPML_ROUTER_ADDR_EAST"));
        once("${CPML_PUBLISH_ADDR:-127.0.0.1}:${CPML_ROUTER_PORT_WEST:-7447}:7447");
        once("${CPML_PUBLISH_ADDR:-127.0.0.1}:${CPML_ROUTER_PORT_EAST:-7448}:7447");
        assert_eq!(f.matches("networks: [cpml-mesh, cpml-").count(), 2, "both routers on the mesh");
        assert_eq!(f.matches("CPML_ZENOH_USER: mesh\n").count(), 2);
        // robots 1-3 west, 4-5 east: each link upstream of its region's router
        let service = |name: &str| {
            let at = f.find(&format!("\n  {name}:\n")).unwrap() + 1;
            let end = f[at..].find("\n\n").map_or(f.len(), |e| at + e);
            f[at..end].to_owned()
        };
        for (id, region) in [(1, "west"), (2, "west"), (3, "west"), (4, "east"), (5, "east")] {
            let netem = service(&format!("netem{id}"));
            let agent = service(&format!("agent{id}"));
            assert!(netem.contains(&format!("networks: [cpml-{region}]")), "{netem}");
            assert!(
                agent.contains(&format!("networks: [cpml-{region}]")) && agent.contains(&format!("server-{region}:"))
            );
            // the first link's settings are the anchor the others inherit: east ones override it
            assert_eq!(netem.contains("CPML_NETEM_UPSTREAM: router-east:7447"), region == "east", "{netem}");
        }
        assert!(service("netem1").contains("CPML_NETEM_UPSTREAM: router-west:7447"));
        for bad in ["west", "west,west", "west,east,,", "we st,east", "-w,east", "a,b,c,d,e,f,g,h,i"] {
            assert!(parse_regions(bad).unwrap_err().to_string().starts_with("--regions: "), "{bad}");
        }
    }

    #[test]
    fn every_region_server_config_is_valid_and_they_split_the_hall() {
        let layout = cpml_world::Layout::load("layout1").unwrap();
        let regions = parse_regions("west,middle,east").unwrap();
        let configs = region_server_configs(&regions, &layout.arena).unwrap();
        let mut boundaries = Vec::new();
        for (name, text) in &configs {
            #[derive(serde::Deserialize)]
            struct File {
                regions: RegionsConfig,
            }
            let file: File = toml::from_str(text).unwrap_or_else(|e| panic!("{name}: {e}\n{text}"));
            let ownership = file.regions.ownership(&layout.arena).unwrap().expect("regions");
            assert_eq!(ownership.owned_names(), vec![name.clone()]);
            assert_eq!(file.regions.standby.len(), 2);
            boundaries = file.regions.area.iter().map(|a| a.x_max_m).collect();
        }
        let width = layout.arena.x_max_m - layout.arena.x_min_m;
        assert!((boundaries[0] - (layout.arena.x_min_m + width / 3.0)).abs() < 0.01, "{boundaries:?}");
        assert_eq!(boundaries[2], 1e4);
    }

    #[test]
    fn robot_lists_and_ranges_parse_and_bad_ones_are_named() {
        assert_eq!(parse_robots("1..4,9").unwrap(), vec![1, 2, 3, 4, 9]);
        assert_eq!(parse_robots("1,2").unwrap(), vec![1, 2]);
        assert_eq!(parse_robots("1..64").unwrap().len(), 64);
        for (bad, why) in [
            ("0,1", "start at 1"),
            ("1,1", "twice"),
            ("1..65", "at most"),
            ("4..1", "low to high"),
            ("x", "not a robot id"),
            ("1..3,2", "twice"),
        ] {
            let e = parse_robots(bad).unwrap_err().to_string();
            assert!(e.starts_with("--robots: ") && e.contains(why), "{bad}: {e}");
        }
    }
}
