//! Named link profiles: both directions of a link, as data files users copy and edit
//! (`netem/profiles/*.toml`, each with its sources in comments).

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::profile::{DirectionProfile, LoadError};

/// A link: uplink (robot → server) and downlink.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LinkProfile {
    /// Short name.
    pub name: String,
    /// What it stands for.
    #[serde(default)]
    pub description: String,
    /// Robot → server.
    #[serde(default)]
    pub uplink: DirectionProfile,
    /// Server → robot.
    #[serde(default)]
    pub downlink: DirectionProfile,
    /// TCP front-end only: the first retransmission timeout, ms (unset: one round trip + 1 ms,
    /// see `stream::StreamLink`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub retransmit_ms: Option<f64>,
}

/// The measured delay histograms shipped in `netem/profiles/measured/` (unchanged from the
/// DETERMINISTIC6G data sets, CC BY-ND 4.0; sources in its README), by the name a profile
/// gives them (`measured/<file>`).
pub const MEASURED: [(&str, &str); 6] = [
    (
        "measured/5G-midband-Uplink_PD-Wireless-5G-2a.csv",
        include_str!("../profiles/measured/5G-midband-Uplink_PD-Wireless-5G-2a.csv"),
    ),
    (
        "measured/5G-midband-Downlink_PD-Wireless-5G-2a.csv",
        include_str!("../profiles/measured/5G-midband-Downlink_PD-Wireless-5G-2a.csv"),
    ),
    (
        "measured/5G-URLLC-mmW-Uplink_PD-Wireless-5G-3a.csv",
        include_str!("../profiles/measured/5G-URLLC-mmW-Uplink_PD-Wireless-5G-3a.csv"),
    ),
    (
        "measured/5G-URLLC-mmW-Downlink_PD-Wireless-5G-3a.csv",
        include_str!("../profiles/measured/5G-URLLC-mmW-Downlink_PD-Wireless-5G-3a.csv"),
    ),
    ("measured/5G-mmW-UL-histData.csv", include_str!("../profiles/measured/5G-mmW-UL-histData.csv")),
    ("measured/5G-mmW-DL-histData.csv", include_str!("../profiles/measured/5G-mmW-DL-histData.csv")),
];

/// A shipped measurement's text by its `measured/…` name.
pub fn measured(name: &str) -> Option<&'static str> {
    MEASURED.iter().find(|(n, _)| *n == name).map(|(_, t)| *t)
}

const BUILTIN: [(&str, &str); 11] = [
    ("ideal", include_str!("../profiles/ideal.toml")),
    ("6g-hrllc", include_str!("../profiles/6g-hrllc.toml")),
    ("5g-urllc", include_str!("../profiles/5g-urllc.toml")),
    ("5g-embb", include_str!("../profiles/5g-embb.toml")),
    ("wifi6", include_str!("../profiles/wifi6.toml")),
    ("wifi6-congested", include_str!("../profiles/wifi6-congested.toml")),
    ("lte", include_str!("../profiles/lte.toml")),
    ("outage", include_str!("../profiles/outage.toml")),
    ("5g-midband-measured", include_str!("../profiles/5g-midband-measured.toml")),
    ("5g-urllc-mmw-measured", include_str!("../profiles/5g-urllc-mmw-measured.toml")),
    ("5g-mmw-measured", include_str!("../profiles/5g-mmw-measured.toml")),
];

impl LinkProfile {
    /// Names of the shipped profiles.
    pub fn builtin_names() -> impl Iterator<Item = &'static str> {
        BUILTIN.iter().map(|(n, _)| *n)
    }

    /// Parses and validates link-profile TOML, reading the files it names relative to `base`;
    /// errors name the direction and field.
    pub fn from_toml(text: &str, origin: &str, base: &Path) -> Result<LinkProfile, LoadError> {
        Self::parse(text, origin, Some(base))
    }

    /// [`LinkProfile::from_toml`] for text from elsewhere (a control message): no file is
    /// read on its sender's behalf, so tables and traces must come with their values inline
    /// (a loaded profile serialises that way).
    pub fn from_toml_inline(text: &str, origin: &str) -> Result<LinkProfile, LoadError> {
        Self::parse(text, origin, None)
    }

    fn parse(text: &str, origin: &str, base: Option<&Path>) -> Result<LinkProfile, LoadError> {
        let mut p: LinkProfile =
            toml::from_str(text).map_err(|e| LoadError::Parse { origin: origin.to_owned(), message: e.to_string() })?;
        for (prefix, d) in [("uplink.", &mut p.uplink), ("downlink.", &mut p.downlink)] {
            match base {
                Some(base) => d.load_files(origin, prefix, base)?,
                None => {
                    if let Some(field) = d.unread_files().first() {
                        return Err(LoadError::Parse {
                            origin: origin.to_owned(),
                            message: format!(
                                "{prefix}{field}: files are not read for a remote; send the values inline (a loaded profile carries them)"
                            ),
                        });
                    }
                }
            }
            d.validate().map_err(|error| LoadError::Invalid { origin: origin.to_owned(), prefix, error })?;
        }
        if let Some(rto) = p.retransmit_ms {
            crate::stream::check_retransmit_ms(rto).map_err(|error| LoadError::Invalid {
                origin: origin.to_owned(),
                prefix: "",
                error,
            })?;
        }
        Ok(p)
    }

    /// One line per shipped profile: its name and description.
    pub fn shipped_summary() -> String {
        BUILTIN
            .iter()
            .filter_map(|(name, _)| LinkProfile::shipped(name))
            .map(|p| format!("{:<16} {}\n", p.name, p.description))
            .collect()
    }

    /// A shipped profile by name (`None` if there is none of that name).
    pub fn shipped(name: &str) -> Option<LinkProfile> {
        let (_, text) = BUILTIN.iter().find(|(n, _)| *n == name)?;
        LinkProfile::from_toml(text, name, Path::new(".")).ok()
    }

    /// A shipped profile by name, or a profile file by path.
    pub fn load(name_or_path: &str) -> Result<LinkProfile, LoadError> {
        if let Some(p) = LinkProfile::shipped(name_or_path) {
            return Ok(p);
        }
        let path = Path::new(name_or_path);
        let text = std::fs::read_to_string(path).map_err(|e| LoadError::Unknown {
            name: name_or_path.to_owned(),
            message: e.to_string(),
            shipped: Self::builtin_names().collect::<Vec<_>>().join(", "),
        })?;
        LinkProfile::from_toml(&text, name_or_path, path.parent().unwrap_or(Path::new(".")))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::{Fate, Link, Packet};

    /// Residual loss and the 99.999th-percentile one-way delay (ms) of 200-byte datagrams.
    fn measure(d: &DirectionProfile) -> (f64, f64) {
        let mut link = Link::new(d.clone(), 1).unwrap();
        let n = 200_000usize;
        let mut delays: Vec<i64> = Vec::with_capacity(n);
        let mut lost = 0;
        for i in 0..n {
            let now = i as i64 * 1_000_000;
            match link.send(now, Packet { bytes: vec![0; 200], flow: 0 }) {
                Fate::Scheduled(at) => delays.push(at - now),
                _ => lost += 1,
            }
            while link.poll_transmit(now).is_some() {}
        }
        delays.sort_unstable();
        (lost as f64 / n as f64, delays[(delays.len() as f64 * 0.99999) as usize - 1] as f64 / 1e6)
    }

    #[test]
    fn shipped_profiles_load_and_rank_as_their_sources_say() {
        for name in LinkProfile::builtin_names() {
            let p = LinkProfile::load(name).unwrap();
            assert_eq!(p.name, name);
        }
        let (loss_6g, p_6g) = measure(&LinkProfile::load("6g-hrllc").unwrap().uplink);
        let (loss_urllc, p_urllc) = measure(&LinkProfile::load("5g-urllc").unwrap().uplink);
        let (_, p_lte) = measure(&LinkProfile::load("lte").unwrap().uplink);
        assert!(loss_6g == 0.0 && p_6g < 0.3, "6g: loss {loss_6g}, p99.999 {p_6g} ms");
        assert!(loss_urllc < 1e-4 && p_urllc <= 1.0 + 0.25, "urllc: loss {loss_urllc}, p99.999 {p_urllc} ms");
        assert!(p_lte > 10.0 * p_urllc, "lte p99.999 {p_lte} ms");
        let e = LinkProfile::load("7g").unwrap_err();
        assert!(matches!(e, LoadError::Unknown { .. }) && e.to_string().contains("5g-urllc"), "{e}");
    }
}
