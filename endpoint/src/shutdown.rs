//! One shutdown signal for a whole process or in-process system: the binaries trigger it on
//! SIGINT/SIGTERM, the in-process system on `stop()`, and every task that must end — agents,
//! the server, its clock-sync loop, link control — waits on a clone of it. Tasks end by
//! returning, never by being aborted, so each one drains what it holds.

use std::future::Future;
use std::time::{SystemTime, UNIX_EPOCH};

use tokio::sync::watch;

/// Wall-clock time, ns since the Unix epoch: the server clock and the "true" time the
/// simulated robot clocks drift from.
pub fn unix_now_ns() -> i64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_nanos() as i64).unwrap_or(0)
}

/// A shutdown signal shared by clones: once triggered it stays triggered.
#[derive(Debug, Clone)]
pub struct Shutdown {
    tx: watch::Sender<bool>,
}

impl Default for Shutdown {
    fn default() -> Self {
        Shutdown { tx: watch::Sender::new(false) }
    }
}

impl Shutdown {
    /// A signal not yet triggered.
    pub fn new() -> Self {
        Shutdown::default()
    }

    /// Triggers it: every [`Shutdown::signal`] completes.
    pub fn trigger(&self) {
        self.tx.send_replace(true);
    }

    /// Whether it has been triggered.
    pub fn is_triggered(&self) -> bool {
        *self.tx.borrow()
    }

    /// Completes once the signal is triggered (at once if it already was).
    pub fn signal(&self) -> impl Future<Output = ()> + Send + 'static {
        let mut rx = self.tx.subscribe();
        async move {
            let _ = rx.wait_for(|&s| s).await;
        }
    }

    /// Triggers the signal on SIGINT (Ctrl-C) or SIGTERM, from a background task.
    pub fn trigger_on_signals(&self) {
        let this = self.clone();
        tokio::spawn(async move {
            crate::shutdown_signal().await;
            this.trigger();
        });
    }
}

#[cfg(test)]
mod tests {
    use super::Shutdown;

    #[tokio::test]
    async fn clones_share_one_signal_and_it_stays_triggered() {
        let s = Shutdown::new();
        let waiting = tokio::spawn(s.clone().signal());
        assert!(!s.is_triggered());
        s.clone().trigger();
        tokio::time::timeout(std::time::Duration::from_secs(5), waiting).await.unwrap().unwrap();
        assert!(s.is_triggered());
        tokio::time::timeout(std::time::Duration::from_secs(5), s.signal()).await.unwrap();
        // after the fact too
    }
}
