//! Measured link behaviour, replayed: Mahimahi delivery-opportunity traces (when the link can
//! carry bytes), per-packet delay/loss traces (what each probe of a measurement saw) and delay
//! histograms (a measured one-way delay distribution). Pure data and lookups; `link::Link`
//! applies them.
//!
//! Each is a table in a direction's profile with a `file` (read relative to the profile file,
//! or from the shipped `measured/` set) or its values written inline; a loaded profile carries
//! the values, so it travels whole in a control message.

use rand::Rng;
use serde::{Deserialize, Serialize};

/// Bytes one Mahimahi delivery opportunity carries (its `mm-link` man page: "each delivery
/// opportunity represents the ability to deliver 1500 bytes").
pub const OPPORTUNITY_BYTES: i64 = 1500;

/// Most rows a trace may hold (a day of 1 ms probes is 86.4 M; this keeps a profile in memory
/// bounded).
pub const MAX_TRACE_ROWS: usize = 10_000_000;

/// A Mahimahi link trace: one line per delivery opportunity, its time in integer ms since the
/// trace began (non-decreasing; several lines may share a ms). The trace repeats with a period
/// of its last time, as `mm-link` does. Replaces `rate_mbps`: a datagram leaves at the
/// opportunity that carries its last byte; bytes an opportunity cannot use are wasted, and a
/// datagram larger than 1500 bytes spans opportunities.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct DeliveryTrace {
    /// The trace file (Mahimahi format), relative to the profile file.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub file: Option<String>,
    /// The opportunities, ms (filled from `file`, or written inline).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub opportunities_ms: Vec<u64>,
}

/// Which packet a delay-trace row applies to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TraceIndex {
    /// The row in force at the packet's send time (`t_ms`, since the link started; the
    /// trace repeats): the link behaves as measured whatever the traffic.
    #[default]
    Time,
    /// Row k for the k-th packet sent into the link (repeating): the measured sequence,
    /// packet for packet.
    Packet,
}

/// One probe of a measurement: when it was sent and its one-way delay, or `None` if it was
/// lost.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TraceRow {
    /// Send time since the measurement began, ms.
    pub t_ms: f64,
    /// One-way delay, ms; `None` for a lost probe.
    pub delay_ms: Option<f64>,
}

/// A per-packet delay/loss trace: a CSV with a header naming `t_ms` and `delay_ms` (other
/// columns ignored); a `delay_ms` that is empty, `lost`, `nan` or `-` marks a lost probe. The
/// link's `delay_ms` is added to every delay (a fixed path beyond the measured one); jitter
/// must be off. With `index = "time"`, the trace's period is its last `t_ms` plus its mean
/// probe gap.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct DelayTrace {
    /// The trace file (CSV), relative to the profile file.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub file: Option<String>,
    /// Which packet a row applies to.
    #[serde(default)]
    pub index: TraceIndex,
    /// The rows (filled from `file`, or written inline).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub rows: Vec<TraceRow>,
}

/// A measured one-way delay distribution: rows of a bin's lower bound (ms) and its weight
/// (count or fraction), tab-, comma- or space-separated, as the DETERMINISTIC6G data sets
/// publish them; the last row only closes the last bin (weight 0). Each packet's delay is
/// drawn from a bin by weight, uniformly within it, plus the link's `delay_ms`; jitter must be
/// off.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct DelayHistogram {
    /// The histogram file, relative to the profile file (or `measured/…`, a shipped one).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub file: Option<String>,
    /// `[lower bound ms, weight]` rows (filled from `file`, or written inline).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub bins: Vec<[f64; 2]>,
}

/// A trace or histogram that does not parse or is not valid.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TraceError {
    /// A line that is no value of the expected kind.
    #[error("line {line}: {message}")]
    Line {
        /// 1-based.
        line: usize,
        /// What is wrong.
        message: String,
    },
    /// The table as a whole is not valid.
    #[error("{0}")]
    Table(String),
}

fn line_error(line: usize, message: impl Into<String>) -> TraceError {
    TraceError::Line { line, message: message.into() }
}

fn check_rows(n: usize) -> Result<(), TraceError> {
    if n > MAX_TRACE_ROWS {
        return Err(TraceError::Table(format!("{n} rows; at most {MAX_TRACE_ROWS}")));
    }
    Ok(())
}

/// Parses a Mahimahi trace: one integer ms per line, non-decreasing, `#` comments allowed.
pub fn parse_mahimahi(text: &str) -> Result<Vec<u64>, TraceError> {
    let mut out: Vec<u64> = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let word = line.split('#').next().unwrap_or("").trim();
        if word.is_empty() {
            continue;
        }
        let ms: u64 = word.parse().map_err(|_| line_error(n + 1, format!("{word:?} is not a whole number of ms")))?;
        if out.last().is_some_and(|&last| ms < last) {
            return Err(line_error(n + 1, format!("{ms} ms comes before the line above (times must not decrease)")));
        }
        out.push(ms);
        check_rows(out.len())?;
    }
    validate_opportunities(&out)?;
    Ok(out)
}

/// The checks `parse_mahimahi` makes, for inline opportunities.
pub fn validate_opportunities(ms: &[u64]) -> Result<(), TraceError> {
    check_rows(ms.len())?;
    if ms.is_empty() {
        return Err(TraceError::Table("no delivery opportunities".into()));
    }
    if ms.windows(2).any(|w| w[1] < w[0]) {
        return Err(TraceError::Table("opportunity times must not decrease".into()));
    }
    if ms.last().copied().unwrap_or(0) == 0 {
        return Err(TraceError::Table("the trace must last longer than 0 ms (its last time is its period)".into()));
    }
    Ok(())
}

fn split_fields(line: &str) -> Vec<&str> {
    line.split([',', '\t', ' ']).map(str::trim).filter(|w| !w.is_empty()).collect()
}

/// Parses a delay/loss trace CSV (see [`DelayTrace`]).
pub fn parse_delay_trace(text: &str) -> Result<Vec<TraceRow>, TraceError> {
    let mut lines = text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty() && !l.trim_start().starts_with('#'));
    let Some((header_line, header)) = lines.next() else {
        return Err(TraceError::Table("empty: expected a header naming t_ms and delay_ms".into()));
    };
    let names = split_fields(header);
    let column = |name: &str| {
        names.iter().position(|n| *n == name).ok_or_else(|| {
            line_error(header_line + 1, format!("the header {header:?} has no {name} column (t_ms,delay_ms expected)"))
        })
    };
    let (t_col, d_col) = (column("t_ms")?, column("delay_ms")?);
    let mut rows = Vec::new();
    for (n, line) in lines {
        let fields: Vec<&str> = line.split(',').map(str::trim).collect();
        let fields = if fields.len() == 1 { split_fields(line) } else { fields };
        let field = |i: usize| fields.get(i).copied().unwrap_or("");
        let t_ms: f64 =
            field(t_col).parse().map_err(|_| line_error(n + 1, format!("t_ms {:?} is not a number", field(t_col))))?;
        let delay_ms = match field(d_col) {
            "" | "lost" | "nan" | "NaN" | "-" => None,
            d => Some(d.parse::<f64>().map_err(|_| line_error(n + 1, format!("delay_ms {d:?} is not a number")))?),
        };
        rows.push(TraceRow { t_ms, delay_ms });
        check_rows(rows.len())?;
    }
    validate_delay_rows(&rows)?;
    Ok(rows)
}

/// The checks `parse_delay_trace` makes, for inline rows.
pub fn validate_delay_rows(rows: &[TraceRow]) -> Result<(), TraceError> {
    check_rows(rows.len())?;
    if rows.is_empty() {
        return Err(TraceError::Table("no rows".into()));
    }
    for (i, r) in rows.iter().enumerate() {
        if !(r.t_ms.is_finite() && r.t_ms >= 0.0) {
            return Err(TraceError::Table(format!("row {}: t_ms {} must be a non-negative number", i + 1, r.t_ms)));
        }
        if i > 0 && r.t_ms < rows[i - 1].t_ms {
            return Err(TraceError::Table(format!("row {}: t_ms {} comes before the row above", i + 1, r.t_ms)));
        }
        if let Some(d) = r.delay_ms {
            if !(d.is_finite() && d >= 0.0) {
                return Err(TraceError::Table(format!("row {}: delay_ms {d} must be a non-negative number", i + 1)));
            }
        }
    }
    Ok(())
}

/// Parses a delay histogram (see [`DelayHistogram`]); `#` comments allowed.
pub fn parse_histogram(text: &str) -> Result<Vec<[f64; 2]>, TraceError> {
    let mut bins = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let line = line.split('#').next().unwrap_or("");
        let fields = split_fields(line);
        if fields.is_empty() {
            continue;
        }
        let [low, weight] = fields[..] else {
            return Err(line_error(n + 1, format!("expected a bin's lower bound (ms) and its weight, got {line:?}")));
        };
        let num = |w: &str| w.parse::<f64>().map_err(|_| line_error(n + 1, format!("{w:?} is not a number")));
        bins.push([num(low)?, num(weight)?]);
        check_rows(bins.len())?;
    }
    validate_histogram(&bins)?;
    Ok(bins)
}

/// The checks `parse_histogram` makes, for inline bins.
pub fn validate_histogram(bins: &[[f64; 2]]) -> Result<(), TraceError> {
    check_rows(bins.len())?;
    if bins.len() < 2 {
        return Err(TraceError::Table("at least two rows: a bin and the row that closes it".into()));
    }
    for (i, [low, weight]) in bins.iter().enumerate() {
        if !(low.is_finite() && *low >= 0.0) {
            return Err(TraceError::Table(format!("row {}: lower bound {low} must be a non-negative number", i + 1)));
        }
        if i > 0 && *low <= bins[i - 1][0] {
            return Err(TraceError::Table(format!("row {}: lower bound {low} must exceed the row above", i + 1)));
        }
        if !(weight.is_finite() && *weight >= 0.0) {
            return Err(TraceError::Table(format!("row {}: weight {weight} must be a non-negative number", i + 1)));
        }
    }
    if bins[bins.len() - 1][1] != 0.0 {
        return Err(TraceError::Table("the last row only closes the last bin: its weight must be 0".into()));
    }
    if bins.iter().map(|b| b[1]).sum::<f64>() <= 0.0 {
        return Err(TraceError::Table("every weight is 0".into()));
    }
    Ok(())
}

/// Where a Mahimahi trace stands: the next opportunity not yet used, and the bytes left in the
/// last one used.
#[derive(Debug, Clone, Copy, Default)]
pub struct OpportunityCursor {
    next: u64,
    last_ns: Option<i64>,
    left_bytes: i64,
}

/// Time (ns since the link started) of opportunity `k` of a repeating trace.
fn opportunity_ns(ms: &[u64], k: u64) -> i64 {
    let n = ms.len() as u64;
    let period_ms = ms[ms.len() - 1];
    ((k / n) * period_ms + ms[(k % n) as usize]) as i64 * 1_000_000
}

/// The first opportunity strictly after `t_ns` (an opportunity at the arrival instant has
/// already passed, as in `mm-link`, which spends due opportunities before it queues).
fn first_after(ms: &[u64], t_ns: i64) -> u64 {
    let n = ms.len() as u64;
    let period_ns = ms[ms.len() - 1] as i64 * 1_000_000;
    let t_ns = t_ns.max(0);
    let cycle = (t_ns / period_ns) as u64;
    let within = t_ns - cycle as i64 * period_ns;
    let i = ms.partition_point(|&m| (m as i64 * 1_000_000) <= within) as u64;
    cycle * n + i
}

impl OpportunityCursor {
    /// When a datagram of `bytes` arriving at `arrival_ns` (since the link started) leaves.
    pub fn depart(&mut self, ms: &[u64], arrival_ns: i64, bytes: usize) -> i64 {
        let mut need = bytes.max(1) as i64;
        let mut at = arrival_ns;
        // the last opportunity's spare bytes serve a datagram that was already waiting at its
        // instant (one arriving at that instant comes after it, as in `mm-link`)
        if let Some(last) = self.last_ns.filter(|&l| l > arrival_ns && self.left_bytes > 0) {
            let used = need.min(self.left_bytes);
            need -= used;
            self.left_bytes -= used;
            at = last;
        }
        if need > 0 {
            let mut k = self.next.max(first_after(ms, arrival_ns));
            loop {
                at = opportunity_ns(ms, k);
                k += 1;
                need -= OPPORTUNITY_BYTES;
                if need <= 0 {
                    break;
                }
            }
            self.next = k;
            self.last_ns = Some(at);
            self.left_bytes = -need;
        }
        at
    }
}

impl DelayTrace {
    /// The row for a packet sent at `since_start_ns` as the `packet_index`-th packet.
    pub fn row(&self, since_start_ns: i64, packet_index: u64) -> TraceRow {
        let rows = &self.rows;
        match self.index {
            TraceIndex::Packet => rows[(packet_index % rows.len() as u64) as usize],
            TraceIndex::Time => {
                let (first, last) = (rows[0].t_ms, rows[rows.len() - 1].t_ms);
                let gap = if rows.len() > 1 { (last - first) / (rows.len() - 1) as f64 } else { 0.0 };
                let period = last + gap;
                let t = since_start_ns as f64 / 1e6;
                let t = if period > 0.0 { t.rem_euclid(period) } else { t };
                // the row in force: the last one at or before t (before the first: the last)
                let i = rows.partition_point(|r| r.t_ms <= t);
                rows[if i == 0 { rows.len() - 1 } else { i - 1 }]
            }
        }
    }
}

impl DelayHistogram {
    /// A delay drawn from the histogram, ms.
    pub fn sample_ms(&self, rng: &mut impl Rng) -> f64 {
        let bins = &self.bins;
        let total: f64 = bins.iter().map(|b| b[1]).sum();
        let mut u = rng.random::<f64>() * total;
        for w in bins.windows(2) {
            if u < w[0][1] {
                return w[0][0] + rng.random::<f64>() * (w[1][0] - w[0][0]);
            }
            u -= w[0][1];
        }
        // rounding left u at the top: the last bin with weight
        let i = bins.iter().rposition(|b| b[1] > 0.0).unwrap_or(0);
        bins[i][0]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn mahimahi_traces_parse_and_refuse_what_mm_link_refuses() {
        assert_eq!(parse_mahimahi("0\n1\n1\n# comment\n5\n").unwrap(), vec![0, 1, 1, 5]);
        let e = parse_mahimahi("3\n2\n").unwrap_err().to_string();
        assert!(e.contains("line 2") && e.contains("decrease"), "{e}");
        assert!(parse_mahimahi("0\n0\n").unwrap_err().to_string().contains("longer than 0 ms"));
        assert!(parse_mahimahi("1.5\n").unwrap_err().to_string().contains("whole number"));
        assert!(parse_mahimahi("").unwrap_err().to_string().contains("no delivery"));
    }

    #[test]
    fn opportunities_carry_1500_bytes_each_and_repeat_with_the_last_time() {
        let ms = [1, 3, 10];
        let mut c = OpportunityCursor::default();
        // two 700-byte datagrams at 0 share the 1 ms opportunity; a third spills into 3 ms
        assert_eq!(c.depart(&ms, 0, 700), 1_000_000);
        assert_eq!(c.depart(&ms, 0, 700), 1_000_000);
        assert_eq!(c.depart(&ms, 0, 700), 3_000_000);
        // arriving after an opportunity's instant, its spare bytes are gone: the next is 10 ms
        assert_eq!(c.depart(&ms, 3_000_001, 100), 10_000_000);
        // 3 000 bytes need two opportunities: 11 ms (1 + period 10) and 13 ms
        assert_eq!(c.depart(&ms, 10_500_000, 3000), 13_000_000);
        // an arrival at exactly an opportunity's time waits for the next one
        let mut c = OpportunityCursor::default();
        assert_eq!(c.depart(&ms, 3_000_000, 10), 10_000_000);
        // after a long idle spell the cursor jumps, it does not walk
        assert_eq!(c.depart(&ms, 1_000_000_000_000, 10), 1_000_001_000_000);
    }

    #[test]
    fn delay_traces_parse_and_index_by_time_or_packet() {
        let rows = parse_delay_trace("# probes\nseq,t_ms,delay_ms\n0,0,1.5\n1,1,lost\n2,2,2.25\n3,3,\n").unwrap();
        assert_eq!(rows.len(), 4);
        assert_eq!(rows[1].delay_ms, None);
        assert_eq!(rows[3].delay_ms, None);
        let mut t = DelayTrace { file: None, index: TraceIndex::Time, rows };
        // period = 3 + 1 ms
        assert_eq!(t.row(2_500_000, 99).delay_ms, Some(2.25));
        assert_eq!(t.row(4_200_000, 99).delay_ms, Some(1.5));
        t.index = TraceIndex::Packet;
        assert_eq!(t.row(0, 6).delay_ms, Some(2.25));
        for (text, want) in [
            ("t_ms\n0\n", "no delay_ms column"),
            ("t_ms,delay_ms\n1,x\n", "line 2"),
            ("t_ms,delay_ms\n2,1\n1,1\n", "before"),
            ("t_ms,delay_ms\n0,-1\n", "non-negative"),
            ("t_ms,delay_ms\n", "no rows"),
        ] {
            let e = parse_delay_trace(text).unwrap_err().to_string();
            assert!(e.contains(want), "{text:?}: {e}");
        }
    }

    #[test]
    fn histograms_parse_and_sample_within_their_bins_by_weight() {
        let bins = parse_histogram("1.0\t3\n2.0\t1\n4.0\t0\n").unwrap();
        let h = DelayHistogram { file: None, bins };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let draws: Vec<f64> = (0..100_000).map(|_| h.sample_ms(&mut rng)).collect();
        assert!(draws.iter().all(|d| (1.0..4.0).contains(d)));
        let low = draws.iter().filter(|d| **d < 2.0).count() as f64 / draws.len() as f64;
        assert!((low - 0.75).abs() < 0.01, "{low}");
        for (text, want) in [
            ("1 1\n", "two rows"),
            ("1 1\n2 1\n", "weight must be 0"),
            ("2 1\n1 0\n", "exceed"),
            ("1 0\n2 0\n", "every weight"),
            ("1 -1\n2 0\n", "weight -1"),
            ("1 1 1\n2 0\n", "line 1"),
        ] {
            let e = parse_histogram(text).unwrap_err().to_string();
            assert!(e.contains(want), "{text:?}: {e}");
        }
    }

    #[test]
    fn the_shipped_measurements_parse() {
        for text in crate::profiles::MEASURED.iter().map(|(_, t)| t) {
            let bins = parse_histogram(text).unwrap();
            assert_eq!(bins.len(), 101);
        }
    }
}
