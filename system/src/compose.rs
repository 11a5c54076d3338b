//! The container deployment for any fleet: the Compose file of a router, the fusion server, and
//! one emulated link and one robot agent per robot, written from the robot ids alone.
//!
//! This is the one definition of the stack: `cpml deploy init --robots …` writes its output
//! beside the credentials, and the repository's `docker-compose.yml` is its output for robots
//! 1 and 2 (a test keeps them equal). Every robot gets its own link (`netem<i>`, link name
//! `robot<i>`, profile `CPML_LINK_PROFILE_<i>`), its own clock ([`ClockModel::of_robot`]) and
//! its own user; a server of other than two robots takes the fleet features, as the demo does.

use cpml_sim::ClockModel;
use fusion_core::graph::FeatureSet;

/// Why a fleet cannot be deployed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ComposeError {
    /// No robots, a robot 0, or a robot twice.
    #[error("--robots: {0}")]
    Robots(String),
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

/// The Compose file for `robots`. `secrets_dir` is where the credentials are, relative to the
/// file (`CPML_SECRETS_DIR` overrides it at `up`).
pub fn compose_file(robots: &[u32], secrets_dir: &str) -> Result<String, ComposeError> {
    check_robots(robots)?;
    let n = robots.len();
    let ids = robots.iter().map(u32::to_string).collect::<Vec<_>>().join(",");
    let mut f = String::new();
    let mut w = |text: String| f.push_str(&text);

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

x-health: &health
  interval: 2s
  timeout: 5s
  retries: 60

services:
  router:
    image: cpml/router:${{CPML_IMAGE_TAG:-local}}
    restart: unless-stopped
    command: ["--zenoh-config", "/etc/cpml/router.json5"]
    volumes:
      - ${{CPML_SECRETS_DIR:-{secrets_dir}}}:/etc/cpml:ro
    ports:
      - "127.0.0.1:${{CPML_ROUTER_PORT:-7447}}:7447"
    environment:
      # refused logins are logged (Zenoh reports them at debug)
      RUST_LOG: ${{RUST_LOG:-info,zenoh_transport::unicast::establishment::accept=debug}}
      # the health check connects as the operator, over TLS
      CPML_TLS_CA: /etc/cpml/ca/ca.pem
      CPML_ZENOH_USER: operator
      CPML_ZENOH_PASSWORD: ${{CPML_PASSWORD_OPERATOR:?run cpml deploy init and pass --env-file}}
    healthcheck:
      <<: *health
      test: ["CMD", "/usr/local/bin/cpml", "ping", "--mode", "client", "--connect", "tls/127.0.0.1:7447", "--no-multicast-scouting"]
    networks: [cpml]

  server:
    image: cpml/fusion-server:${{CPML_IMAGE_TAG:-local}}
    restart: unless-stopped
    command: ["--mode", "client", "--connect", "tls/router:7447", "--no-multicast-scouting"]
    environment:
      RUST_LOG: ${{RUST_LOG:-info}}
      CPML_TLS_CA: /etc/cpml-ca/ca.pem
      CPML_LAYOUT: ${{CPML_LAYOUT:-layout1}}
      CPML_ROBOT_IDS: "{ids}"
"#,
        s = if n == 1 { "" } else { "s" },
    ));
    if FeatureSet::shipped_for(n) == FeatureSet::Fleet {
        w("      # robot-count-free features and the model shipped for them (docs/fleets.md)\n".into());
        w("      CPML_GRAPH_FEATURES: fleet\n".into());
    }
    w(r#"      CPML_ZENOH_USER: server
      CPML_ZENOH_PASSWORD: ${CPML_PASSWORD_SERVER:?run cpml deploy init and pass --env-file}
      # the map survives a crash or an upgrade: restored at start, written every 5 s
      CPML_MAP_SNAPSHOT: /var/lib/cpml/map.snapshot
    volumes:
      - server-state:/var/lib/cpml
      - ${CPML_SECRETS_DIR:-@SECRETS@}/ca:/etc/cpml-ca:ro
    depends_on:
      router:
        condition: service_healthy
    healthcheck:
      <<: *health
      test: ["CMD", "/usr/local/bin/cpml", "ping", "--mode", "client", "--connect", "tls/router:7447", "--no-multicast-scouting", "--query", "cpml/server/stats"]
    networks: [cpml]
"#
    .replace("@SECRETS@", secrets_dir));

    // the deployment's CA certificate, alone: the rest of the secrets stay with the router
    let ca_volume = format!("    volumes:\n      - ${{CPML_SECRETS_DIR:-{secrets_dir}}}/ca:/etc/cpml-ca:ro\n");
    for (k, &id) in robots.iter().enumerate() {
        let netem_env = if k == 0 {
            format!(
                r#"    environment: &netem
      RUST_LOG: ${{RUST_LOG:-info}}
      CPML_NETEM_LINK: robot{id}
      CPML_NETEM_TRANSPORT: tcp
      CPML_NETEM_LISTEN_ADDR: 0.0.0.0:7447
      CPML_NETEM_UPSTREAM: router:7447
      CPML_NETEM_PROFILE: ${{CPML_LINK_PROFILE_{id}:-ideal}}
      CPML_NETEM_SEED: "{id}"
      CPML_MODE: client
      CPML_CONNECT: tls/router:7447
      CPML_TLS_CA: /etc/cpml-ca/ca.pem
      CPML_NO_MULTICAST_SCOUTING: "true"
      CPML_ZENOH_USER: netem
      CPML_ZENOH_PASSWORD: ${{CPML_PASSWORD_NETEM:?run cpml deploy init and pass --env-file}}
"#
            )
        } else {
            format!(
                r#"    environment:
      <<: *netem
      CPML_NETEM_LINK: robot{id}
      CPML_NETEM_PROFILE: ${{CPML_LINK_PROFILE_{id}:-ideal}}
      CPML_NETEM_SEED: "{id}"
"#
            )
        };
        w(format!(
            r#"
  netem{id}:
    image: cpml/netem:${{CPML_IMAGE_TAG:-local}}
    restart: unless-stopped
{netem_env}{ca_volume}    depends_on:
      router:
        condition: service_healthy
    healthcheck:
      <<: *health
      test: ["CMD", "/usr/local/bin/cpml", "ping", "--query", "cpml/netem/robot{id}/stats"]
    networks: [cpml]
"#
        ));
    }

    for (k, &id) in robots.iter().enumerate() {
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
      server:
        condition: service_healthy
      netem{id}:
        condition: service_healthy
    healthcheck:
      <<: *health
{why_health}      test: ["CMD", "/usr/local/bin/cpml", "ping", "--mode", "client", "--connect", "tls/router:7447", "--no-multicast-scouting", "--alive", "cpml/alive/robot/{id}"]
    networks: [cpml]
"#
        ));
    }
    w("\nvolumes:\n  server-state: {}\n\nnetworks:\n  cpml:\n    driver: bridge\n".into());
    Ok(f)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_repository_compose_file_is_the_two_robot_deployment() {
        let repo = include_str!("../../docker-compose.yml");
        let generated = compose_file(&[1, 2], "./deploy/secrets").unwrap();
        assert!(
            repo == generated,
            "docker-compose.yml differs from `cpml deploy init --robots 1,2`: regenerate it\n{generated}"
        );
    }

    #[test]
    fn every_robot_gets_a_link_an_agent_and_a_user() {
        let f = compose_file(&[1, 2, 3, 7], ".").unwrap();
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
        let two = compose_file(&[1, 2], ".").unwrap();
        assert!(!two.contains("CPML_GRAPH_FEATURES") && !two.contains(r#""--robots", "#));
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
