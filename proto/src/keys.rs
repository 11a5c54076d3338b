//! Zenoh key expressions of SPEC §4, under a configurable prefix (default `cpml`).

/// Why a key prefix was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("invalid key prefix {prefix:?}: {reason}")]
pub struct PrefixError {
    /// The prefix given.
    pub prefix: String,
    /// What is wrong with it.
    pub reason: &'static str,
}

/// The key expressions of one CPML deployment.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Keys {
    prefix: String,
}

impl Default for Keys {
    fn default() -> Self {
        Keys { prefix: "cpml".to_owned() }
    }
}

impl Keys {
    /// Keys under `prefix`, e.g. `cpml` or `site3/cpml`: non-empty chunks, no wildcards.
    pub fn new(prefix: &str) -> Result<Self, PrefixError> {
        let bad = |reason| Err(PrefixError { prefix: prefix.to_owned(), reason });
        if prefix.is_empty() {
            return bad("it is empty");
        }
        if prefix.split('/').any(str::is_empty) {
            return bad("it has an empty chunk (leading, trailing or double '/')");
        }
        if prefix.contains(['*', '$', '?', '#']) {
            return bad("it contains a wildcard or reserved character (* $ ? #)");
        }
        Ok(Keys { prefix: prefix.to_owned() })
    }

    /// The prefix itself.
    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    /// `<prefix>/robot/<id>/radar`.
    pub fn radar(&self, robot_id: u32) -> String {
        format!("{}/robot/{robot_id}/radar", self.prefix)
    }
    /// `<prefix>/robot/<id>/pose`.
    pub fn pose(&self, robot_id: u32) -> String {
        format!("{}/robot/{robot_id}/pose", self.prefix)
    }
    /// `<prefix>/robot/<id>/clock`: the agent's clock-sync queryable.
    pub fn clock(&self, robot_id: u32) -> String {
        format!("{}/robot/{robot_id}/clock", self.prefix)
    }
    /// `<prefix>/robot/*/<stream>`: one stream of every robot.
    pub fn all_robots(&self, stream: &str) -> String {
        format!("{}/robot/*/{stream}", self.prefix)
    }
    /// `<prefix>/alive/robot/<id>`: a robot's liveliness token.
    pub fn alive_robot(&self, robot_id: u32) -> String {
        format!("{}/alive/robot/{robot_id}", self.prefix)
    }
    /// `<prefix>/alive/robot/*`: every robot's liveliness token.
    pub fn alive_robots(&self) -> String {
        format!("{}/alive/robot/*", self.prefix)
    }
    /// `<prefix>/alive/server`.
    pub fn alive_server(&self) -> String {
        format!("{}/alive/server", self.prefix)
    }
    /// `<prefix>/occupancy/frame`.
    pub fn occupancy_frame(&self) -> String {
        format!("{}/occupancy/frame", self.prefix)
    }
    /// `<prefix>/occupancy/map`.
    pub fn occupancy_map(&self) -> String {
        format!("{}/occupancy/map", self.prefix)
    }
    /// `<prefix>/server/graph`: per-cycle graph summaries.
    pub fn server_graph(&self) -> String {
        format!("{}/server/graph", self.prefix)
    }
    /// `<prefix>/server/stats`.
    pub fn server_stats(&self) -> String {
        format!("{}/server/stats", self.prefix)
    }
    /// `<prefix>/region/<region>/<role>/<server>`: a fusion server's liveliness claim on a
    /// region (`role`: primary or standby; `server`: its unique id).
    pub fn region_token(&self, region: &str, role: &str, server: &str) -> String {
        format!("{}/region/{region}/{role}/{server}", self.prefix)
    }
    /// `<prefix>/region/*/*/*`: every server's claims.
    pub fn region_tokens(&self) -> String {
        format!("{}/region/*/*/*", self.prefix)
    }
    /// The (region, role, server) of a region token's key.
    pub fn region_token_of<'a>(&self, key: &'a str) -> Option<(&'a str, &'a str, &'a str)> {
        let rest = key.strip_prefix(&self.prefix)?.strip_prefix("/region/")?;
        let mut parts = rest.split('/');
        let (region, role, server) = (parts.next()?, parts.next()?, parts.next()?);
        parts.next().is_none().then_some((region, role, server))
    }
    /// `<prefix>/netem/<link>/config`.
    pub fn netem_config(&self, link: &str) -> String {
        format!("{}/netem/{link}/config", self.prefix)
    }
    /// `<prefix>/netem/<link>/stats`.
    pub fn netem_stats(&self, link: &str) -> String {
        format!("{}/netem/{link}/stats", self.prefix)
    }

    /// The robot id in a key of the form `<prefix>/robot/<id>/...` or `<prefix>/alive/robot/<id>`.
    pub fn robot_id_of(&self, key: &str) -> Option<u32> {
        let rest = key.strip_prefix(&self.prefix)?.strip_prefix('/')?;
        let rest = rest.strip_prefix("alive/").unwrap_or(rest);
        let id = rest.strip_prefix("robot/")?.split('/').next()?;
        canonical_id(id)
    }
}

/// A robot id written the one way the agents write it: decimal digits, no sign, no leading
/// zero, within `u32`. `01`, `+1` and `1.0` name no robot, so one robot cannot be reached
/// under several keys (a key-based access rule would miss all but one of them).
fn canonical_id(id: &str) -> Option<u32> {
    let digits = id.bytes().all(|b| b.is_ascii_digit());
    let leading_zero = id.len() > 1 && id.starts_with('0');
    match digits && !leading_zero {
        true => id.parse().ok(),
        false => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_follow_the_spec() {
        let k = Keys::default();
        assert_eq!(k.radar(2), "cpml/robot/2/radar");
        assert_eq!(k.alive_robots(), "cpml/alive/robot/*");
        assert_eq!(k.robot_id_of("cpml/robot/17/pose"), Some(17));
        assert_eq!(k.robot_id_of("cpml/alive/robot/3"), Some(3));
        assert_eq!(k.robot_id_of("cpml/robot/x/pose"), None);
        for odd in ["01", "+1", "1.0", "", "-1", "4294967296", " 1"] {
            assert_eq!(k.robot_id_of(&format!("cpml/robot/{odd}/pose")), None, "{odd:?}");
        }
        assert_eq!(k.robot_id_of("cpml/robot/0/pose"), Some(0));
        assert_eq!(k.robot_id_of("cpml/robot/4294967295/radar"), Some(u32::MAX));
        assert_eq!(k.robot_id_of("other/robot/1/pose"), None);
        assert_eq!(Keys::new("lab/cpml").unwrap().pose(1), "lab/cpml/robot/1/pose");
        let token = k.region_token("west", "primary", "a1b2");
        assert_eq!(token, "cpml/region/west/primary/a1b2");
        assert_eq!(k.region_token_of(&token), Some(("west", "primary", "a1b2")));
        assert_eq!(k.region_token_of("cpml/region/west/primary/a/b"), None);
        assert_eq!(k.region_token_of("cpml/region/west/primary"), None);
    }

    #[test]
    fn bad_prefixes_are_refused() {
        for p in ["", "a//b", "/cpml", "cpml/", "cp*ml", "a/$b"] {
            assert!(Keys::new(p).is_err(), "{p:?}");
        }
    }
}
