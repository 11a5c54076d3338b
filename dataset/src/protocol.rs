//! The dataset protocol file: which sessions to simulate and how they split.

use std::path::Path;

use serde::{Deserialize, Serialize};

use cpml_world::Scenario;

/// Which split a session belongs to (whole sessions, never frames).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Split {
    /// Training.
    Train,
    /// Validation (early stopping, threshold tuning).
    Validation,
    /// Test (reported metrics only).
    Test,
}

/// One session of the protocol.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SessionEntry {
    /// Unique id, used as the file name.
    pub id: String,
    /// Layout name or file.
    pub layout: String,
    /// Scenario.
    pub scenario: Scenario,
    /// Session seed.
    pub seed: u64,
    /// Split.
    pub split: Split,
    /// Seconds, overriding the protocol's.
    #[serde(default)]
    pub seconds: Option<f64>,
    /// Robots in the session (1..=64; two if unset).
    #[serde(default)]
    pub robots: Option<usize>,
}

/// A protocol: sessions and their split.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Protocol {
    /// Name.
    pub name: String,
    /// Seconds per session.
    pub seconds: f64,
    /// Sessions.
    #[serde(rename = "session")]
    pub sessions: Vec<SessionEntry>,
}

/// The thesis protocol shipped in `datasets/thesis-protocol.toml`.
pub const THESIS_PROTOCOL: &str = include_str!("../../datasets/thesis-protocol.toml");
/// The fleet protocol shipped in `datasets/fleet-protocol.toml`: the thesis's sessions with
/// 2, 4 and 8 robots in turn.
pub const FLEET_PROTOCOL: &str = include_str!("../../datasets/fleet-protocol.toml");
/// The leave-one-layout-out protocol shipped in `datasets/layout-out-protocol.toml`: trains on
/// generated layouts and layouts 1 and 2, tests on layout 3 and on generated layouts no
/// session trains on.
pub const LAYOUT_OUT_PROTOCOL: &str = include_str!("../../datasets/layout-out-protocol.toml");

/// A protocol that cannot be read or used; the message names the file and field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{origin}: {message}")]
pub struct ProtocolError {
    /// The file (or `thesis-protocol.toml`).
    pub origin: String,
    /// What is wrong, naming the field.
    pub message: String,
}

impl Protocol {
    /// Parses protocol TOML; errors name the field; ids must be unique file-safe names.
    pub fn from_toml(text: &str, origin: &str) -> Result<Protocol, ProtocolError> {
        let bad = |message: String| ProtocolError { origin: origin.to_owned(), message };
        let p: Protocol = toml::from_str(text).map_err(|e| bad(e.to_string()))?;
        if !(p.seconds.is_finite() && p.seconds > 0.0) {
            return Err(bad(format!("seconds = {} must be positive", p.seconds)));
        }
        let mut seen = std::collections::BTreeSet::new();
        for (i, s) in p.sessions.iter().enumerate() {
            if s.id.is_empty() || !s.id.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_') {
                return Err(bad(format!("session[{i}].id {:?} must be letters, digits, - or _", s.id)));
            }
            if !seen.insert(&s.id) {
                return Err(bad(format!("session[{i}].id {:?} appears twice", s.id)));
            }
            if let Some(sec) = s.seconds.filter(|v| !(v.is_finite() && *v > 0.0)) {
                return Err(bad(format!("session[{i}].seconds = {sec} must be positive")));
            }
            if let Some(r) = s.robots.filter(|r| !(1..=64).contains(r)) {
                return Err(bad(format!("session[{i}].robots = {r} must be 1 to 64")));
            }
        }
        Ok(p)
    }

    /// Reads a protocol file, or a shipped protocol: `thesis`, `fleet` or `layout-out`.
    pub fn load(name_or_path: &str) -> Result<Protocol, ProtocolError> {
        match name_or_path {
            "thesis" => return Protocol::from_toml(THESIS_PROTOCOL, "thesis-protocol.toml"),
            "fleet" => return Protocol::from_toml(FLEET_PROTOCOL, "fleet-protocol.toml"),
            "layout-out" => return Protocol::from_toml(LAYOUT_OUT_PROTOCOL, "layout-out-protocol.toml"),
            _ => {}
        }
        let text = std::fs::read_to_string(Path::new(name_or_path))
            .map_err(|e| ProtocolError { origin: name_or_path.to_owned(), message: format!("reading it: {e}") })?;
        Protocol::from_toml(&text, name_or_path)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn thesis_protocol_has_the_thesis_split() {
        let p = Protocol::load("thesis").unwrap();
        assert_eq!(p.sessions.len(), 34);
        let count =
            |layout: &str, split: Split| p.sessions.iter().filter(|s| s.layout == layout && s.split == split).count();
        assert_eq!(
            [count("layout1", Split::Train), count("layout2", Split::Train), count("layout3", Split::Train)],
            [14, 6, 2]
        );
        assert_eq!(
            [
                count("layout1", Split::Validation),
                count("layout2", Split::Validation),
                count("layout3", Split::Validation)
            ],
            [3, 1, 1]
        );
        assert_eq!(
            [count("layout1", Split::Test), count("layout2", Split::Test), count("layout3", Split::Test)],
            [3, 2, 2]
        );
    }

    #[test]
    fn the_fleet_protocol_is_the_thesis_split_with_larger_fleets() {
        let (thesis, fleet) = (Protocol::load("thesis").unwrap(), Protocol::load("fleet").unwrap());
        assert_eq!(fleet.sessions.len(), thesis.sessions.len());
        for (t, f) in thesis.sessions.iter().zip(&fleet.sessions) {
            assert_eq!((&t.id, &t.layout, t.seed, t.split), (&f.id, &f.layout, f.seed, f.split));
        }
        for n in [2, 4, 8] {
            assert!(fleet.sessions.iter().any(|s| s.robots == Some(n) && s.split == Split::Train), "{n} robots");
        }
    }

    #[test]
    fn the_layout_out_protocol_never_trains_on_what_it_tests() {
        let p = Protocol::load("layout-out").unwrap();
        let layouts = |split: Split| -> std::collections::BTreeSet<&str> {
            p.sessions.iter().filter(|s| s.split == split).map(|s| s.layout.as_str()).collect()
        };
        let (train, validation, test) = (layouts(Split::Train), layouts(Split::Validation), layouts(Split::Test));
        assert!(train.is_disjoint(&test), "{:?}", train.intersection(&test).collect::<Vec<_>>());
        assert!(test.contains("layout3") && !train.contains("layout3"));
        assert!(train.contains("layout1") && train.contains("layout2"));
        let generated =
            |set: &std::collections::BTreeSet<&str>| set.iter().filter(|l| l.starts_with("generated:")).count();
        assert!(generated(&train) >= 10 && generated(&test) >= 5 && generated(&validation) >= 2);
        for s in &p.sessions {
            cpml_world::Layout::load(&s.layout).unwrap();
        }
        for n in [2, 4, 8] {
            assert!(p.sessions.iter().any(|s| s.robots == Some(n) && s.split == Split::Test), "{n} robots");
        }
    }

    #[test]
    fn bad_protocols_name_the_problem() {
        let base = "name='x'\nseconds=1.0\n";
        let e = Protocol::from_toml(
            &format!("{base}[[session]]\nid='a b'\nlayout='layout1'\nscenario='random'\nseed=1\nsplit='train'\n"),
            "p",
        )
        .unwrap_err()
        .to_string();
        assert!(e.starts_with("p: session[0].id"), "{e}");
        let e = Protocol::from_toml(
            &format!("{base}[[session]]\nid='a'\nlayout='layout1'\nscenario='random'\nseed=1\nsplit='holdout'\n"),
            "p",
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("holdout"), "{e}");
    }
}
