//! Who may do what on the key space (docs/security.md): the router configuration that
//! authenticates every participant with a Zenoh user name and password and lets each do only
//! what its role needs (Zenoh access control, default deny):
//!
//! - `robot<N>` publishes radar and pose under `<prefix>/robot/<N>/`, answers its own clock
//!   queryable, holds its own liveliness token, receives occupancy frames and queries the map;
//! - `server` receives every robot's radar and pose, queries their clocks, watches their
//!   liveliness, publishes occupancy frames and graph summaries, serves the map and stats, and
//!   claims regions and watches the other servers' claims (docs/regions.md);
//! - `operator` (the CLI, sweeps, dashboards) reads occupancy, graphs, map, stats, the robots'
//!   streams and liveliness, and controls the emulated links;
//! - `netem` serves the link control and statistics keys;
//! - `mesh` (only in a deployment of several routers) is another router of the deployment:
//!   routers forward everything under the prefix to each other, each enforcing the roles of
//!   its own clients. A router that opens a link authenticates with the `mesh` password; the
//!   one it opened to is known by its certificate's common name
//!   ([`crate::tls::ROUTER_COMMON_NAME`]), so a mesh runs on TLS.
//!
//! Nobody else can connect; nobody may publish under another robot's id or publish occupancy.
//!
//! Zenoh publishers send only while they know of a matching subscriber, so each role that
//! publishes through a declared publisher must also be allowed to *see* the subscribers'
//! declarations on its keys (`declare_subscriber`, egress, with the key expressions the
//! subscribers declare, wildcards included); without it its data silently stop at the
//! publisher.

use std::collections::BTreeMap;
use std::io::Read;

use serde_json::{json, Value};

/// A participant of a deployment.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Role {
    /// The fusion server.
    Server,
    /// A robot agent.
    Robot(u32),
    /// Tools that read results and steer links.
    Operator,
    /// The link emulators' control.
    Netem,
    /// Another router of a mesh.
    Mesh,
}

impl Role {
    /// The Zenoh user name of the role.
    pub fn user(&self) -> String {
        match self {
            Role::Server => "server".into(),
            Role::Robot(id) => format!("robot{id}"),
            Role::Operator => "operator".into(),
            Role::Netem => "netem".into(),
            Role::Mesh => "mesh".into(),
        }
    }

    /// Every role of a deployment with these robots (and routers in a `mesh`).
    pub fn all(robots: &[u32], mesh: bool) -> Vec<Role> {
        let mut roles = vec![Role::Server, Role::Operator, Role::Netem];
        roles.extend(robots.iter().map(|r| Role::Robot(*r)));
        if mesh {
            roles.push(Role::Mesh);
        }
        roles
    }
}

/// User name → password, as the router's dictionary file holds them (`user:password` lines).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Credentials(pub BTreeMap<String, String>);

/// A line of a credentials dictionary that is not `user:password`.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("line {line}: {why}")]
pub struct DictionaryError {
    /// 1-based.
    pub line: usize,
    /// What is wrong with it.
    pub why: &'static str,
}

impl Credentials {
    /// Fresh random passwords (128 bits from the OS) for `roles`.
    pub fn generate(roles: &[Role]) -> std::io::Result<Credentials> {
        let mut random = std::fs::File::open("/dev/urandom")?;
        let mut map = BTreeMap::new();
        for role in roles {
            let mut bytes = [0u8; 16];
            random.read_exact(&mut bytes)?;
            map.insert(role.user(), bytes.iter().map(|b| format!("{b:02x}")).collect());
        }
        Ok(Credentials(map))
    }

    /// The router's dictionary file.
    pub fn dictionary(&self) -> String {
        self.0.iter().map(|(u, p)| format!("{u}:{p}\n")).collect()
    }

    /// Reads a dictionary file; errors name the line (never its password).
    pub fn parse(text: &str) -> Result<Credentials, DictionaryError> {
        let mut map = BTreeMap::new();
        for (i, line) in text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()) {
            let bad = |why| DictionaryError { line: i + 1, why };
            let (user, password) = line.split_once(':').ok_or(bad("expected user:password"))?;
            if user.is_empty() || password.is_empty() {
                return Err(bad("empty user or password"));
            }
            map.insert(user.to_owned(), password.to_owned());
        }
        Ok(Credentials(map))
    }

    /// The password of a role.
    pub fn password(&self, role: Role) -> Option<&str> {
        self.0.get(&role.user()).map(String::as_str)
    }
}

fn rule(id: &str, messages: &[&str], flow: &str, keys: &[String]) -> Value {
    json!({ "id": id, "messages": messages, "flows": [flow], "permission": "allow", "key_exprs": keys })
}

/// The two halves of an exchange on `keys`: what the role sends (`id`, ingress at the router)
/// and what comes back to it (`id-back`, egress), e.g. a query and its reply.
fn exchange(id: &str, sends: &[&str], receives: &[&str], keys: &[String]) -> [Value; 2] {
    [rule(id, sends, "ingress", keys), rule(&format!("{id}-back"), receives, "egress", keys)]
}

/// Every message kind Zenoh's access control knows.
const ALL_MESSAGES: [&str; 9] = [
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "declare_queryable",
    "reply",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
];

/// The access-control rules, subjects and policies for `robots` under `prefix`, with the
/// `mesh` role when the deployment has several routers.
pub fn access_control(prefix: &str, robots: &[u32], mesh: bool) -> Value {
    let k = |suffix: &str| format!("{prefix}/{suffix}");
    let (mut rules, mut subjects, mut policies) = (Vec::new(), Vec::new(), Vec::new());
    let mut role = |role: Role, role_rules: Vec<Value>| {
        let user = role.user();
        let ids: Vec<Value> = role_rules.iter().map(|r| r["id"].clone()).collect();
        rules.extend(role_rules);
        subjects.push(json!({ "id": user, "usernames": [user] }));
        policies.push(json!({ "id": user, "rules": ids, "subjects": [user] }));
    };
    let robot_streams = vec![k("robot/*/radar"), k("robot/*/pose")];
    let watch = ["declare_liveliness_subscriber", "liveliness_query"];
    let seen = ["liveliness_token", "reply"];
    for &id in robots {
        let r = |name: &str| format!("robot{id}-{name}");
        let own = |s: &str| k(&format!("robot/{id}/{s}"));
        let token = k(&format!("alive/robot/{id}"));
        let mut rules = vec![
            rule(&r("publish"), &["put"], "ingress", &[own("radar"), own("pose")]),
            // a publisher sends only once it knows a subscriber exists: it must see the
            // server's declarations, which are wildcards over the robots
            rule(&r("publish-match"), &["declare_subscriber"], "egress", &robot_streams),
            rule(&r("alive"), &["liveliness_token"], "ingress", std::slice::from_ref(&token)),
        ];
        rules.extend(exchange(&r("clock"), &["declare_queryable", "reply"], &["query"], &[own("clock")]));
        // health checks: a robot may see its own token
        rules.extend(exchange(&r("alive-check"), &["liveliness_query"], &seen, &[token]));
        rules.extend(exchange(
            &r("occupancy"),
            &["declare_subscriber", "query"],
            &["put", "reply"],
            &[k("occupancy/**")],
        ));
        role(Role::Robot(id), rules);
    }
    let served = vec![k("occupancy/map"), k("server/stats")];
    let results = vec![k("occupancy/frame"), k("server/graph")];
    let mut server = vec![
        rule("server-alive", &["liveliness_token"], "ingress", &[k("alive/server")]),
        rule("server-publish", &["put"], "ingress", &results),
        rule("server-publish-match", &["declare_subscriber"], "egress", &[k("occupancy/**"), k("server/**")]),
    ];
    server.extend(exchange("server-subscribe", &["declare_subscriber"], &["put"], &robot_streams));
    server.extend(exchange("server-clock", &["query"], &["reply"], &[k("robot/*/clock")]));
    server.extend(exchange("server-liveliness", &watch, &seen, &[k("alive/robot/*")]));
    // servers of a hall split into regions claim regions and watch each other's claims
    server.push(rule("server-region-claims", &["liveliness_token"], "ingress", &[k("region/*/*/*")]));
    server.extend(exchange("server-regions", &watch, &seen, &[k("region/*/*/*")]));
    server.extend(exchange("server-serve", &["declare_queryable", "reply"], &["query"], &served));
    // health checks: the server may ask its own stats
    server.extend(exchange("server-self-check", &["query"], &["reply"], &[k("server/stats")]));
    role(Role::Server, server);
    let links = vec![k("netem/**")];
    let mut operator = vec![rule("operator-link-set", &["put"], "ingress", &[k("netem/*/config")])];
    operator.extend(exchange("operator-ask", &["query"], &["reply"], &[served, links.clone()].concat()));
    // reading is the operator's job (sweeps measure the uplink from the robots' streams)
    operator.extend(exchange(
        "operator-subscribe",
        &["declare_subscriber"],
        &["put"],
        &[results, robot_streams].concat(),
    ));
    operator.push(rule("operator-link-set-match", &["declare_subscriber"], "egress", &[k("netem/*/config")]));
    operator.extend(exchange("operator-liveliness", &watch, &seen, &[k("alive/**")]));
    role(Role::Operator, operator);
    let mut netem = Vec::new();
    netem.extend(exchange(
        "netem-serve",
        &["declare_queryable", "reply", "declare_subscriber"],
        &["query", "put"],
        &links,
    ));
    // health checks: a link node may ask its own stats
    netem.extend(exchange("netem-self-check", &["query"], &["reply"], &links));
    role(Role::Netem, netem);
    if mesh {
        let user = Role::Mesh.user();
        let rules_mesh = [("ingress", "mesh-in"), ("egress", "mesh-out")]
            .map(|(flow, id)| rule(id, &ALL_MESSAGES, flow, &[k("**")]));
        policies.push(json!({ "id": user, "rules": ["mesh-in", "mesh-out"], "subjects": [user, "mesh-routers"] }));
        rules.extend(rules_mesh);
        subjects.push(json!({ "id": user, "usernames": [user] }));
        subjects.push(json!({ "id": "mesh-routers", "cert_common_names": [crate::tls::ROUTER_COMMON_NAME] }));
    }
    json!({
        "enabled": true,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    })
}

/// A router's Zenoh configuration (JSON, which is JSON5): listens on `listen`, requires a user
/// name and password from `dictionary_file` of everyone, and applies [`access_control`]
/// (`mesh`: the deployment has several routers, each given this file).
pub fn router_config(prefix: &str, robots: &[u32], listen: &[String], dictionary_file: &str, mesh: bool) -> Value {
    json!({
        "mode": "router",
        "listen": { "endpoints": listen },
        "scouting": { "multicast": { "enabled": false } },
        "transport": { "auth": { "usrpwd": { "dictionary_file": dictionary_file } } },
        "access_control": access_control(prefix, robots, mesh),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zenoh_accepts_the_router_config() {
        let v = router_config("cpml", &[1, 2], &["tcp/0.0.0.0:7447".into()], "/etc/cpml/credentials.txt", false);
        let config = zenoh::Config::from_json5(&v.to_string());
        assert!(config.is_ok(), "{:?}", config.err());
        let acl = &v["access_control"];
        assert_eq!(acl["subjects"].as_array().map(Vec::len), Some(5));
        assert!(!acl.to_string().contains("mesh"), "a single router trusts no other");
        // a robot's publishing rule names only its own keys
        let rules = acl["rules"].as_array().unwrap();
        let publish = rules.iter().find(|r| r["id"] == "robot2-publish").unwrap();
        assert_eq!(publish["key_exprs"], json!(["cpml/robot/2/radar", "cpml/robot/2/pose"]));
        // nobody but the server may publish occupancy
        for r in rules {
            let publishes =
                r["flows"] == json!(["ingress"]) && r["messages"].as_array().unwrap().contains(&json!("put"));
            let occupancy =
                r["key_exprs"].as_array().unwrap().iter().any(|k| k.as_str().unwrap().contains("occupancy"));
            assert!(!(publishes && occupancy) || r["id"] == "server-publish", "{r}");
        }
    }

    #[test]
    fn a_mesh_adds_one_role_for_the_other_routers_and_nothing_else() {
        let single = access_control("cpml", &[1, 2], false);
        let meshed = access_control("cpml", &[1, 2], true);
        let v = router_config("cpml", &[1, 2], &["tls/0.0.0.0:7447".into()], "/etc/cpml/credentials.txt", true);
        assert!(zenoh::Config::from_json5(&v.to_string()).is_ok());
        let ids = |acl: &Value, what: &str| -> Vec<Value> {
            acl[what].as_array().unwrap().iter().map(|r| r["id"].clone()).collect()
        };
        let added: Vec<Value> =
            ids(&meshed, "rules").into_iter().filter(|id| !ids(&single, "rules").contains(id)).collect();
        assert_eq!(added, vec![json!("mesh-in"), json!("mesh-out")]);
        let subjects = &meshed["subjects"].as_array().unwrap()[5..];
        assert_eq!(subjects[0]["usernames"], json!(["mesh"]));
        assert_eq!(subjects[1]["cert_common_names"], json!([crate::tls::ROUTER_COMMON_NAME]));
        assert_eq!(Role::all(&[1, 2], true).last(), Some(&Role::Mesh));
        assert!(!Role::all(&[1, 2], false).contains(&Role::Mesh));
    }

    #[test]
    fn credentials_round_trip_and_bad_lines_are_named() {
        let c = Credentials::generate(&Role::all(&[1, 2], false)).unwrap();
        assert_eq!(c.0.len(), 5);
        assert!(c.password(Role::Robot(2)).is_some_and(|p| p.len() == 32));
        assert_ne!(c.password(Role::Robot(1)), c.password(Role::Robot(2)));
        assert_eq!(Credentials::parse(&c.dictionary()).unwrap(), c);
        let e = Credentials::parse("server:x\nrobot1\n").unwrap_err();
        assert_eq!(e.line, 2);
        assert!(e.to_string().starts_with("line 2"), "{e}");
    }
}
