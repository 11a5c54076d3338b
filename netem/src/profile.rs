//! What one direction of a link does to packets. Data (TOML), validated with errors that name
//! the field. Semantics follow Linux `tc netem` where it has them; differences are noted.

use serde::{Deserialize, Serialize};

use crate::trace::{DelayHistogram, DelayTrace, DeliveryTrace, TraceError};

/// Distribution of the jitter added to the base delay.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum JitterDistribution {
    /// No jitter.
    #[default]
    None,
    /// delay + jitter·N(0, 1).
    Normal,
    /// Uniform on [delay − jitter, delay + jitter] (netem's `uniform`: sd = jitter/√3).
    Uniform,
    /// delay + jitter·X, X a standardised Pareto with α = 3 (mean 0, sd 1, heavy right tail).
    Pareto,
    /// delay + jitter·X, X = (0.25·N + 0.75·Pareto) rescaled to sd 1 (netem's `paretonormal` mix).
    ParetoNormal,
    /// delay + jitter·X, X drawn from an empirical table in the kernel netem `.dist` format
    /// (integers scaled by 8192, e.g. iproute2's `normal.dist`); see `jitter.table_file`.
    Table,
}

/// Jitter settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct Jitter {
    /// Distribution.
    pub distribution: JitterDistribution,
    /// Scale (σ for the standardised distributions, half-width for uniform), ms.
    pub jitter_ms: f64,
    /// Correlation of successive draws, [0, 1): X_t = ρ·X_{t−1} + √(1−ρ²)·X_new. Unlike
    /// netem's (which shrinks the spread as ρ grows), this keeps the configured spread.
    pub correlation: f64,
    /// For `table`: the `.dist` file, relative to the profile file.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub table_file: Option<String>,
    /// For `table`: the values (scaled by 8192), filled by [`DirectionProfile::load_files`] or
    /// written inline.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub table: Vec<i16>,
}

/// HARQ-style retransmission of transport blocks, as a radio MAC does: each attempt fails with
/// `bler`; a failed block is retried after `retransmission_rtt_ms`, at most
/// `max_retransmissions` times, then lost. Residual block loss is bler^(K+1).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Harq {
    /// Block error rate of one attempt.
    pub bler: f64,
    /// Retransmissions after the first attempt (K).
    pub max_retransmissions: u32,
    /// Time from a failed attempt to its retransmission, ms.
    pub retransmission_rtt_ms: f64,
}

/// Loss model.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[serde(tag = "model", rename_all = "kebab-case", deny_unknown_fields)]
pub enum Loss {
    /// No random loss.
    #[default]
    None,
    /// Each packet is lost with probability `p`.
    Bernoulli {
        /// Loss probability.
        p: f64,
    },
    /// Gilbert–Elliott with netem's `gemodel p r 1-h 1-k` meaning, in continuous time: the
    /// chain steps once per `slot_ms` whether or not packets flow, so the loss pattern does
    /// not depend on the traffic.
    GilbertElliott {
        /// P(good → bad) per slot.
        p: f64,
        /// P(bad → good) per slot.
        r: f64,
        /// Loss probability in the bad state (netem `1-h`, default 1).
        #[serde(default = "one")]
        one_minus_h: f64,
        /// Loss probability in the good state (netem `1-k`, default 0).
        #[serde(default)]
        one_minus_k: f64,
        /// Slot length, ms (default 1).
        #[serde(default = "one")]
        slot_ms: f64,
    },
}

fn one() -> f64 {
    1.0
}

/// A scheduled blackout: nothing gets through from `start_ms` for `duration_ms`, repeating
/// every `period_ms` if set (times since the link started).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Outage {
    /// Start, ms.
    pub start_ms: f64,
    /// Length, ms.
    pub duration_ms: f64,
    /// Repetition period, ms.
    #[serde(default)]
    pub period_ms: Option<f64>,
}

/// What the rate limiter counts of a datagram.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RateAccounting {
    /// The bytes the proxy forwards (the UDP payload, or a TCP segment's data).
    #[default]
    Payload,
    /// The packet on an Ethernet wire, as tc-netem counts it: the payload plus
    /// [`RateAccounting::PACKET_HEADER_BYTES`] (Ethernet 14, IPv4 20, UDP 8).
    Packet,
}

impl RateAccounting {
    /// Ethernet, IPv4 and UDP headers: what a UDP datagram of `n` payload bytes occupies on
    /// the wire beyond them (a TCP segment's header is 12 bytes longer: add them with
    /// `rate_overhead_bytes`).
    pub const PACKET_HEADER_BYTES: i64 = 14 + 20 + 8;

    /// The bytes the rate counts for `payload_bytes` with `overhead_bytes` more (at least 1).
    pub fn counted_bytes(self, payload_bytes: usize, overhead_bytes: i64) -> i64 {
        let headers = match self {
            RateAccounting::Payload => 0,
            RateAccounting::Packet => Self::PACKET_HEADER_BYTES,
        };
        (payload_bytes as i64 + headers + overhead_bytes).max(1)
    }
}

/// One direction of a link.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DirectionProfile {
    /// Base one-way delay, ms.
    pub delay_ms: f64,
    /// Jitter.
    pub jitter: Jitter,
    /// Random loss.
    pub loss: Loss,
    /// Serialisation rate, Mbit/s (unset: unlimited).
    pub rate_mbps: Option<f64>,
    /// What the rate counts of a datagram: its payload (default) or the whole packet on an
    /// Ethernet wire, as tc-netem's `rate` does.
    pub rate_accounting: RateAccounting,
    /// Bytes added to (or, negative, taken from) every datagram's counted size: tc-netem's
    /// `rate RATE PACKETOVERHEAD` (e.g. a link layer's framing).
    pub rate_overhead_bytes: i64,
    /// Byte limit of the queue in front of the rate limiter; beyond it packets are tail-dropped.
    pub queue_bytes: usize,
    /// Transport block size, bytes: a datagram is carried in ⌈size / mtu⌉ blocks and is
    /// delivered only if all of them are (unset: one block).
    pub mtu_bytes: Option<usize>,
    /// HARQ retransmissions per block (unset: none).
    pub harq: Option<Harq>,
    /// Probability that a packet is delivered twice.
    pub duplicate: f64,
    /// Whether packets may overtake each other (with jitter); otherwise order is preserved.
    pub reorder: bool,
    /// Scheduled blackouts.
    pub outages: Vec<Outage>,
    /// A Mahimahi delivery-opportunity trace: when the link can carry bytes (replaces
    /// `rate_mbps`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub delivery_trace: Option<DeliveryTrace>,
    /// A per-packet delay/loss trace: each packet's delay (plus `delay_ms`) or loss, as
    /// measured.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub delay_trace: Option<DelayTrace>,
    /// A measured delay histogram each packet's delay (plus `delay_ms`) is drawn from.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub delay_histogram: Option<DelayHistogram>,
}

impl Default for DirectionProfile {
    fn default() -> Self {
        DirectionProfile {
            delay_ms: 0.0,
            jitter: Jitter::default(),
            loss: Loss::None,
            rate_mbps: None,
            rate_accounting: RateAccounting::Payload,
            rate_overhead_bytes: 0,
            queue_bytes: 1 << 20,
            mtu_bytes: None,
            harq: None,
            duplicate: 0.0,
            reorder: false,
            outages: Vec::new(),
            delivery_trace: None,
            delay_trace: None,
            delay_histogram: None,
        }
    }
}

/// An invalid profile value.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field} = {value}: {reason}")]
pub struct ProfileError {
    /// The field, e.g. `loss.p`.
    pub field: String,
    /// The value as written.
    pub value: String,
    /// The valid range.
    pub reason: &'static str,
}

/// A profile that could not be read: its file, its TOML, its jitter table, or a value (the
/// error names the direction and field).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LoadError {
    /// The file could not be read.
    #[error("reading {path}: {message}")]
    Io {
        /// The file.
        path: String,
        /// The cause.
        message: String,
    },
    /// Not TOML, or not a profile (unknown or mistyped field).
    #[error("{origin}: {message}")]
    Parse {
        /// Where the text came from (a file, a shipped name, "control message").
        origin: String,
        /// The parser's message (names the field and line).
        message: String,
    },
    /// A file the profile names (jitter table, trace, histogram) could not be read or parsed.
    #[error("{origin}: {prefix}{field} {path}: {message}")]
    Table {
        /// Where the profile came from.
        origin: String,
        /// `uplink.` / `downlink.` for a link profile, empty for one direction.
        prefix: &'static str,
        /// The field naming the file, e.g. `jitter.table_file`, `delay_trace.file`.
        field: &'static str,
        /// The table file.
        path: String,
        /// What is wrong.
        message: String,
    },
    /// A value out of range.
    #[error("{origin}: {prefix}{error}")]
    Invalid {
        /// Where the profile came from.
        origin: String,
        /// `uplink.` / `downlink.` for a link profile, empty for one direction or the link.
        prefix: &'static str,
        /// The field and why.
        error: ProfileError,
    },
    /// Neither a shipped profile's name nor a readable file.
    #[error("unknown profile {name:?} ({message}); shipped: {shipped}")]
    Unknown {
        /// What was asked for.
        name: String,
        /// Why it is no file.
        message: String,
        /// The shipped names.
        shipped: String,
    },
}

fn check(ok: bool, field: &str, value: impl std::fmt::Display, reason: &'static str) -> Result<(), ProfileError> {
    if ok {
        Ok(())
    } else {
        Err(ProfileError { field: field.to_owned(), value: value.to_string(), reason })
    }
}

fn probability(field: &str, v: f64) -> Result<(), ProfileError> {
    check((0.0..=1.0).contains(&v), field, v, "must be a probability in [0, 1]")
}

impl DirectionProfile {
    /// Parses one direction's profile from TOML (`origin` names the text in errors), with
    /// `jitter.table_file` resolved relative to `base`, and validates it.
    pub fn from_toml(text: &str, origin: &str, base: &std::path::Path) -> Result<Self, LoadError> {
        let mut p: DirectionProfile =
            toml::from_str(text).map_err(|e| LoadError::Parse { origin: origin.to_owned(), message: e.to_string() })?;
        p.load_files(origin, "", base)?;
        p.validate().map_err(|error| LoadError::Invalid { origin: origin.to_owned(), prefix: "", error })?;
        Ok(p)
    }

    /// Loads the files the profile names — `jitter.table_file`, `delivery_trace.file`,
    /// `delay_trace.file`, `delay_histogram.file` — relative to `base` (a `measured/…` name
    /// that is no file there is a shipped measurement), unless their values are already
    /// inline; errors say it is the `prefix` direction's of `origin`.
    pub fn load_files(&mut self, origin: &str, prefix: &'static str, base: &std::path::Path) -> Result<(), LoadError> {
        let read = |field: &'static str, file: &str| {
            let path = base.join(file);
            let text = std::fs::read_to_string(&path).map_err(|e| e.to_string());
            let error = move |message: String| LoadError::Table {
                origin: origin.to_owned(),
                prefix,
                field,
                path: path.display().to_string(),
                message,
            };
            let text = match text {
                Ok(text) => text,
                Err(e) => crate::profiles::measured(file).map(str::to_owned).ok_or_else(|| error(e))?,
            };
            Ok::<_, LoadError>((text, error))
        };
        if let (Some(file), true) = (&self.jitter.table_file, self.jitter.table.is_empty()) {
            let (text, error) = read("jitter.table_file", file)?;
            self.jitter.table = parse_dist_table(&text).map_err(|e| error(e.to_string()))?;
        }
        if let Some(t) = self.delivery_trace.as_mut().filter(|t| t.opportunities_ms.is_empty()) {
            if let Some(file) = &t.file {
                let (text, error) = read("delivery_trace.file", file)?;
                t.opportunities_ms = crate::trace::parse_mahimahi(&text).map_err(|e| error(e.to_string()))?;
            }
        }
        if let Some(t) = self.delay_trace.as_mut().filter(|t| t.rows.is_empty()) {
            if let Some(file) = &t.file {
                let (text, error) = read("delay_trace.file", file)?;
                t.rows = crate::trace::parse_delay_trace(&text).map_err(|e| error(e.to_string()))?;
            }
        }
        if let Some(h) = self.delay_histogram.as_mut().filter(|h| h.bins.is_empty()) {
            if let Some(file) = &h.file {
                let (text, error) = read("delay_histogram.file", file)?;
                h.bins = crate::trace::parse_histogram(&text).map_err(|e| error(e.to_string()))?;
            }
        }
        Ok(())
    }

    /// The file fields whose values are not loaded (what [`DirectionProfile::load_files`]
    /// would read).
    pub fn unread_files(&self) -> Vec<&'static str> {
        let mut unread = Vec::new();
        if self.jitter.table_file.is_some() && self.jitter.table.is_empty() {
            unread.push("jitter.table_file");
        }
        if self.delivery_trace.as_ref().is_some_and(|t| t.file.is_some() && t.opportunities_ms.is_empty()) {
            unread.push("delivery_trace.file");
        }
        if self.delay_trace.as_ref().is_some_and(|t| t.file.is_some() && t.rows.is_empty()) {
            unread.push("delay_trace.file");
        }
        if self.delay_histogram.as_ref().is_some_and(|h| h.file.is_some() && h.bins.is_empty()) {
            unread.push("delay_histogram.file");
        }
        unread
    }

    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), ProfileError> {
        check(
            self.delay_ms.is_finite() && self.delay_ms >= 0.0,
            "delay_ms",
            self.delay_ms,
            "must be a non-negative number of ms",
        )?;
        let j = &self.jitter;
        check(
            j.jitter_ms.is_finite() && j.jitter_ms >= 0.0,
            "jitter.jitter_ms",
            j.jitter_ms,
            "must be a non-negative number of ms",
        )?;
        check((0.0..1.0).contains(&j.correlation), "jitter.correlation", j.correlation, "must be in [0, 1)")?;
        if j.distribution == JitterDistribution::Table {
            check(
                !j.table.is_empty(),
                "jitter.table_file",
                j.table_file.as_deref().unwrap_or("(unset)"),
                "the table distribution needs a loaded .dist table",
            )?;
        }
        if let Some(mtu) = self.mtu_bytes {
            check((16..=1 << 20).contains(&mtu), "mtu_bytes", mtu, "must be in 16..=1048576")?;
        }
        if let Some(h) = self.harq {
            probability("harq.bler", h.bler)?;
            check(
                h.max_retransmissions <= 32,
                "harq.max_retransmissions",
                h.max_retransmissions,
                "must be at most 32",
            )?;
            check(
                h.retransmission_rtt_ms.is_finite() && h.retransmission_rtt_ms >= 0.0,
                "harq.retransmission_rtt_ms",
                h.retransmission_rtt_ms,
                "must be a non-negative number of ms",
            )?;
        }
        match self.loss {
            Loss::None => {}
            Loss::Bernoulli { p } => probability("loss.p", p)?,
            Loss::GilbertElliott { p, r, one_minus_h, one_minus_k, slot_ms } => {
                probability("loss.p", p)?;
                probability("loss.r", r)?;
                check(r > 0.0 || p == 0.0, "loss.r", r, "must be positive when p > 0 (the bad state must end)")?;
                probability("loss.one_minus_h", one_minus_h)?;
                probability("loss.one_minus_k", one_minus_k)?;
                check(
                    slot_ms.is_finite() && slot_ms > 0.0,
                    "loss.slot_ms",
                    slot_ms,
                    "must be a positive number of ms",
                )?;
            }
        }
        if let Some(rate) = self.rate_mbps {
            check(rate.is_finite() && rate > 0.0, "rate_mbps", rate, "must be a positive number of Mbit/s")?;
        }
        check(
            self.rate_overhead_bytes.abs() <= 65_535,
            "rate_overhead_bytes",
            self.rate_overhead_bytes,
            "must be within ±65535 bytes",
        )?;
        check(self.queue_bytes > 0, "queue_bytes", self.queue_bytes, "must be positive")?;
        probability("duplicate", self.duplicate)?;
        let traced = |field: &str, e: TraceError| ProfileError {
            field: field.to_owned(),
            value: e.to_string(),
            reason: "is not a valid trace",
        };
        if let Some(t) = &self.delivery_trace {
            check(self.rate_mbps.is_none(), "delivery_trace", "set", "replaces rate_mbps: unset one of them")?;
            crate::trace::validate_opportunities(&t.opportunities_ms).map_err(|e| traced("delivery_trace", e))?;
        }
        if let Some(t) = &self.delay_trace {
            crate::trace::validate_delay_rows(&t.rows).map_err(|e| traced("delay_trace", e))?;
        }
        if let Some(h) = &self.delay_histogram {
            check(
                self.delay_trace.is_none(),
                "delay_histogram",
                "set",
                "and delay_trace both give the delay: keep one",
            )?;
            crate::trace::validate_histogram(&h.bins).map_err(|e| traced("delay_histogram", e))?;
        }
        if self.delay_trace.is_some() || self.delay_histogram.is_some() {
            check(
                j.distribution == JitterDistribution::None,
                "jitter.distribution",
                format!("{:?}", j.distribution),
                "must be none with a delay trace or histogram (they give the delay's spread)",
            )?;
        }
        for (i, o) in self.outages.iter().enumerate() {
            let f = |name: &str| format!("outages[{i}].{name}");
            check(
                o.start_ms.is_finite() && o.start_ms >= 0.0,
                &f("start_ms"),
                o.start_ms,
                "must be a non-negative number of ms",
            )?;
            check(
                o.duration_ms.is_finite() && o.duration_ms > 0.0,
                &f("duration_ms"),
                o.duration_ms,
                "must be a positive number of ms",
            )?;
            if let Some(period) = o.period_ms {
                check(
                    period.is_finite() && period > o.duration_ms,
                    &f("period_ms"),
                    period,
                    "must be longer than duration_ms",
                )?;
            }
        }
        Ok(())
    }
}

/// Parses a kernel netem distribution table: whitespace-separated integers (the standardised
/// distribution's values × 8192), `#` comments. iproute2 ships `normal.dist`, `pareto.dist`,
/// `paretonormal.dist`; `maketable` makes one from measured delays.
pub fn parse_dist_table(text: &str) -> Result<Vec<i16>, TableError> {
    let mut values = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let line = line.split('#').next().unwrap_or("");
        for word in line.split_whitespace() {
            let v: i16 = word.parse().map_err(|_| TableError::NotAValue { line: n + 1, word: word.to_owned() })?;
            values.push(v);
        }
    }
    if values.is_empty() {
        return Err(TableError::Empty);
    }
    if values.len() > 1 << 16 {
        return Err(TableError::TooMany(values.len()));
    }
    Ok(values)
}

/// A `.dist` table that does not parse.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum TableError {
    /// A word that is no 16-bit integer.
    #[error("line {line}: {word:?} is not a 16-bit integer")]
    NotAValue {
        /// 1-based.
        line: usize,
        /// The word.
        word: String,
    },
    /// No values at all.
    #[error("no values")]
    Empty,
    /// More than 65 536 values.
    #[error("{0} values; at most 65536")]
    TooMany(usize),
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dist_tables_parse_and_refuse_garbage() {
        assert_eq!(parse_dist_table("# normal\n-8192 0 8192\n  4096\n").unwrap(), vec![-8192, 0, 8192, 4096]);
        assert_eq!(parse_dist_table("1 2 x").unwrap_err(), TableError::NotAValue { line: 1, word: "x".into() });
        assert_eq!(parse_dist_table("# empty\n").unwrap_err(), TableError::Empty);
        assert!(parse_dist_table("40000").unwrap_err().to_string().contains("40000"));
    }

    #[test]
    fn toml_profiles_parse_and_bad_values_name_the_field() {
        let here = std::path::Path::new(".");
        let p = DirectionProfile::from_toml(
            "delay_ms = 0.5\nrate_mbps = 100.0\n[jitter]\ndistribution = 'pareto-normal'\njitter_ms = 0.1\n[loss]\nmodel = 'gilbert-elliott'\np = 0.01\nr = 0.3\n",
            "test",
            here,
        )
        .unwrap();
        assert_eq!(p.loss, Loss::GilbertElliott { p: 0.01, r: 0.3, one_minus_h: 1.0, one_minus_k: 0.0, slot_ms: 1.0 });
        for (text, field) in [
            ("delay_ms = -1.0", "delay_ms"),
            ("[loss]\nmodel = 'bernoulli'\np = 1.5", "loss.p"),
            ("[jitter]\ndistribution = 'lognormal'", "lognormal"),
            ("[[outages]]\nstart_ms = 0.0\nduration_ms = 5.0\nperiod_ms = 2.0", "outages[0].period_ms"),
            ("rate_mbps = 0.0", "rate_mbps"),
        ] {
            let e = DirectionProfile::from_toml(text, "test", here).unwrap_err().to_string();
            assert!(e.starts_with("test: ") && e.contains(field), "{text}: {e}");
        }
    }
}
