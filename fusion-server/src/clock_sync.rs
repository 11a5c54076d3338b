//! The server side of clock sync: every interval, one NTP-style exchange with each robot's
//! clock queryable; the timestamps go to the core task, which owns the estimators.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use tokio::sync::mpsc;

use cpml_endpoint::{unix_now_ns, Shutdown};
use cpml_proto::keys::Keys;
use cpml_proto::v1::ClockSyncRequest;
use cpml_proto::{wire, SCHEMA_VERSION};
use fusion_core::clock_sync::Exchange;

use crate::config::clock_answer_timeout_ms;
use crate::shared::{lock, Announcement, Input, Shared};

/// Runs the exchanges until `shutdown` (or until the core task is gone): with each robot, one
/// exchange every `interval`, each waiting for its answer as long as
/// [`clock_answer_timeout_ms`] says while the next ones start on schedule, so a robot with a
/// long round trip is estimated from its first answer and a dead one delays nobody. Counts the
/// requests that got no valid answer in `failures`. Each request carries what `announcement`
/// holds for its robot.
#[allow(clippy::too_many_arguments)]
pub(crate) async fn clock_sync_loop(
    zenoh: zenoh::Session,
    keys: Keys,
    robots: Vec<u32>,
    interval: Duration,
    tx: mpsc::Sender<Input>,
    failures: Arc<AtomicU64>,
    announcement: Shared<Announcement>,
    shutdown: Shutdown,
) {
    let mut tasks = tokio::task::JoinSet::new();
    for robot in robots {
        let (zenoh, keys, tx) = (zenoh.clone(), keys.clone(), tx.clone());
        let (failures, announcement, shutdown) = (failures.clone(), announcement.clone(), shutdown.clone());
        tasks.spawn(async move {
            let mut seq = 0u64;
            let wait = Duration::from_secs_f64(clock_answer_timeout_ms(interval.as_secs_f64() * 1e3) / 1e3);
            let mut tick = tokio::time::interval(interval);
            tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
            let stopped = shutdown.signal();
            tokio::pin!(stopped);
            // the exchanges in flight; dropped (aborted) with this task at shutdown
            let mut in_flight = tokio::task::JoinSet::new();
            loop {
                tokio::select! {
                    _ = tick.tick() => {}
                    Some(done) = in_flight.join_next() => {
                        match done {
                            Ok(Some((run_id, exchange))) => {
                                if tx.send(Input::Clock { robot, run_id, exchange }).await.is_err() {
                                    return;
                                }
                            }
                            _ => {
                                failures.fetch_add(1, Ordering::Relaxed);
                            }
                        }
                        continue;
                    }
                    _ = &mut stopped => return,
                }
                seq += 1;
                let told = {
                    let a = lock(&announcement);
                    (a.offsets_ns.get(&robot).copied(), a.cycle.filter(|_| a.phase_for.contains(&robot)))
                };
                let (zenoh, keys) = (zenoh.clone(), keys.clone());
                in_flight.spawn(async move { exchange(&zenoh, &keys, robot, seq, told, wait).await });
            }
        });
    }
    while tasks.join_next().await.is_some() {}
}

/// One exchange with `robot`: its answer must echo our send time and name the robot; it
/// comes back with the run the robot answered under.
async fn exchange(
    zenoh: &zenoh::Session,
    keys: &Keys,
    robot: u32,
    seq: u64,
    (robot_offset_ns, cycle): (Option<i64>, Option<(i64, i64)>),
    timeout: Duration,
) -> Option<(u64, Exchange)> {
    let t1 = unix_now_ns();
    let request = ClockSyncRequest {
        schema_version: SCHEMA_VERSION,
        seq,
        server_send_ns: t1,
        robot_offset_ns,
        frame_phase_ns: cycle.map(|c| c.0),
        frame_period_ns: cycle.map_or(0, |c| c.1 as u64),
    };
    let replies = zenoh.get(keys.clock(robot)).payload(wire::encode(&request)).timeout(timeout).await.ok()?;
    let reply = replies.recv_async().await.ok()?;
    let t4 = unix_now_ns();
    let resp = wire::decode_clock_response(&reply.result().ok()?.payload().to_bytes()).ok()?;
    let header = resp.header.as_ref()?;
    (resp.server_send_ns == t1 && header.robot_id == robot)
        .then_some((header.run_id, Exchange { t1, t2: resp.robot_receive_ns, t3: resp.robot_transmit_ns, t4 }))
}
