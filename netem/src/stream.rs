//! One direction of a byte stream (TCP) over an emulated link, sans-IO. TCP hides loss from
//! the application: a lost segment is sent again and everything behind it waits (head-of-line
//! blocking). So a segment the link loses (random loss, HARQ failure, tail drop, outage) is
//! re-sent into the link after a retransmission timeout, doubled on each further failure of
//! the same segment; delivery is in order, so a late segment delays all later ones.
//!
//! The timeout stands for TCP's loss recovery. On a busy stream (Zenoh sends poses at 200 Hz)
//! duplicate ACKs trigger fast retransmit about one round trip after the loss; the default is
//! therefore one round trip (uplink + downlink delay) plus 1 ms for the duplicate ACKs to
//! arrive, at least 1 ms. An idle stream would wait for Linux's 200 ms minimum RTO instead:
//! set `retransmit_ms` to model that.

use std::collections::VecDeque;

use serde::Serialize;

use crate::link::{Fate, Link, LinkStats, Packet};
use crate::profile::{DirectionProfile, ProfileError};

/// Attempts per segment before the stream gives up waiting and delivers it anyway (a real
/// TCP would reset the connection after about this many RTOs).
const MAX_ATTEMPTS: u32 = 16;
/// Ceiling of the doubled retransmission timeout.
const MAX_RTO_NS: i64 = 1_000_000_000;

/// Counters of one stream direction.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, serde::Deserialize)]
pub struct StreamStats {
    /// Segments written into the stream.
    pub segments: u64,
    /// Bytes written.
    pub bytes: u64,
    /// Re-sends after a segment was lost.
    pub retransmissions: u64,
    /// Segments that waited behind an earlier, late one.
    pub head_of_line_blocked: u64,
}

impl std::ops::AddAssign for StreamStats {
    fn add_assign(&mut self, o: StreamStats) {
        self.segments += o.segments;
        self.bytes += o.bytes;
        self.retransmissions += o.retransmissions;
        self.head_of_line_blocked += o.head_of_line_blocked;
    }
}

/// Checks a retransmission timeout (`retransmit_ms`: a positive number of ms).
pub fn check_retransmit_ms(retransmit_ms: f64) -> Result<(), ProfileError> {
    if retransmit_ms.is_finite() && retransmit_ms > 0.0 {
        Ok(())
    } else {
        Err(ProfileError {
            field: "retransmit_ms".into(),
            value: retransmit_ms.to_string(),
            reason: "must be a positive number of ms",
        })
    }
}

/// One stream direction: segments in, the same bytes out in order, later.
#[derive(Debug)]
pub struct StreamLink {
    link: Link,
    retransmit_ns: i64,
    queue: VecDeque<(i64, Vec<u8>)>,
    last_due_ns: i64,
    stats: StreamStats,
}

impl StreamLink {
    /// A stream over `profile` with `seed`; `retransmit_ms` is the first retransmission timeout.
    pub fn new(profile: DirectionProfile, seed: u64, retransmit_ms: f64) -> Result<Self, ProfileError> {
        check_retransmit_ms(retransmit_ms)?;
        Ok(StreamLink {
            link: Link::new(Self::unordered(profile), seed)?,
            retransmit_ns: (retransmit_ms * 1e6) as i64,
            queue: VecDeque::new(),
            last_due_ns: i64::MIN,
            stats: StreamStats::default(),
        })
    }

    /// The stream restores order itself (and counts who waited), so its link may reorder.
    fn unordered(profile: DirectionProfile) -> DirectionProfile {
        DirectionProfile { reorder: true, ..profile }
    }

    /// The default retransmission timeout for a link whose directions have these base delays.
    pub fn default_retransmit_ms(uplink: &DirectionProfile, downlink: &DirectionProfile) -> f64 {
        (uplink.delay_ms + downlink.delay_ms + 1.0).max(1.0)
    }

    /// Replaces the profile and the retransmission timeout (segments in flight keep their time).
    pub fn set_profile(&mut self, profile: DirectionProfile, retransmit_ms: f64) -> Result<(), ProfileError> {
        check_retransmit_ms(retransmit_ms)?;
        self.link.set_profile(Self::unordered(profile))?;
        self.retransmit_ns = (retransmit_ms * 1e6) as i64;
        Ok(())
    }

    /// Writes one segment at `now_ns`; returns when it will be delivered.
    pub fn send(&mut self, now_ns: i64, segment: Vec<u8>) -> i64 {
        self.stats.segments += 1;
        self.stats.bytes += segment.len() as u64;
        let (mut t, mut rto) = (now_ns, self.retransmit_ns);
        let mut at = None;
        for _ in 0..MAX_ATTEMPTS {
            match self.link.send(t, Packet { bytes: segment.clone(), flow: 0 }) {
                Fate::Scheduled(due) => {
                    at = Some(due);
                    break;
                }
                Fate::Lost | Fate::QueueFull | Fate::Outage => {
                    self.stats.retransmissions += 1;
                    t += rto;
                    rto = (rto * 2).min(MAX_RTO_NS);
                }
            }
        }
        // the link holds its own copy (and any duplicate, which TCP would discard): drop them
        while self.link.poll_transmit(i64::MAX).is_some() {}
        let at = at.unwrap_or(t);
        if at < self.last_due_ns {
            self.stats.head_of_line_blocked += 1;
        }
        let due = at.max(self.last_due_ns);
        self.last_due_ns = due;
        self.queue.push_back((due, segment));
        due
    }

    /// When the next segment is due.
    pub fn poll_timeout(&self) -> Option<i64> {
        self.queue.front().map(|(t, _)| *t)
    }

    /// The next segment due at or before `now_ns`.
    pub fn poll_transmit(&mut self, now_ns: i64) -> Option<Vec<u8>> {
        if self.queue.front()?.0 > now_ns {
            return None;
        }
        self.queue.pop_front().map(|(_, s)| s)
    }

    /// The underlying link's counters and the stream's own.
    pub fn stats(&self) -> (LinkStats, StreamStats) {
        (self.link.stats(), self.stats)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::profile::Loss;

    #[test]
    fn a_lossless_stream_is_just_the_delay() {
        let mut s = StreamLink::new(DirectionProfile { delay_ms: 2.0, ..Default::default() }, 1, 5.0).unwrap();
        assert_eq!(s.send(0, b"ab".to_vec()), 2_000_000);
        assert_eq!(s.send(10, b"cd".to_vec()), 2_000_010);
        assert!(s.poll_transmit(1_999_999).is_none());
        assert_eq!(s.poll_transmit(2_000_010).unwrap(), b"ab");
        assert_eq!(s.poll_transmit(2_000_010).unwrap(), b"cd");
        assert_eq!(s.stats().1.retransmissions, 0);
    }

    /// Every segment arrives, in order; loss turns into delay, and later segments queue
    /// behind a retransmitted one.
    #[test]
    fn loss_becomes_retransmission_delay_and_head_of_line_blocking() {
        let profile = DirectionProfile { delay_ms: 1.0, loss: Loss::Bernoulli { p: 0.1 }, ..Default::default() };
        let mut s = StreamLink::new(profile, 3, 12.0).unwrap();
        let n = 200_000u32;
        let mut delays = Vec::new();
        for i in 0..n {
            let now = i64::from(i) * 5_000_000; // 200 Hz, like poses
            let due = s.send(now, i.to_le_bytes().to_vec());
            delays.push(due - now);
        }
        let mut expect = 0u32;
        while let Some(seg) = s.poll_transmit(i64::MAX) {
            assert_eq!(seg, expect.to_le_bytes(), "in order, none missing");
            expect += 1;
        }
        assert_eq!(expect, n);
        let (_, st) = s.stats();
        // E[retransmissions per segment] = p / (1 − p)
        let per_segment = st.retransmissions as f64 / f64::from(n);
        assert!((per_segment - 0.1 / 0.9).abs() < 0.01, "{per_segment}");
        delays.sort_unstable();
        assert_eq!(delays[delays.len() / 2], 1_000_000, "most segments see only the delay");
        // a loss costs 12 ms, and the next two segments (5 and 10 ms later) wait behind it
        assert!(st.head_of_line_blocked as f64 > 1.5 * st.retransmissions as f64, "{st:?}");
        assert!(delays[(delays.len() as f64 * 0.99) as usize] >= 12_000_000);
    }
}
