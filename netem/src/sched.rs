//! What the proxies' delivery threads share: precise timed waits. Each direction is one thread
//! that sleeps in `ppoll` (nanosecond timeout) until its link's next delivery or an arrival;
//! tokio's 1 ms timer wheel could not emulate a 0.1 ms link. Linux (`ppoll`, `prctl`).

use std::os::fd::RawFd;

/// How close to a due delivery a thread stops sleeping and polls instead: a timed wake-up
/// costs tens of µs on a busy machine, more than the spin.
pub const SPIN_NS: i64 = 50_000;

/// Longest sleep with nothing due, so control changes are seen promptly.
pub const IDLE_NS: i64 = 20_000_000;

/// Asks the kernel to wake this thread's timed waits as exactly as it can (the default 50 µs
/// timer slack would be half a 6G link's delay).
pub fn precise_timers_for_this_thread() {
    // SAFETY: PR_SET_TIMERSLACK takes one integer argument and affects only the calling thread.
    unsafe {
        libc::prctl(libc::PR_SET_TIMERSLACK, 1 as libc::c_ulong, 0, 0, 0);
    }
}

/// How long to wait in `ppoll` when the next delivery is due at `due_ns` (`None`: nothing due).
pub fn wait_ns(due_ns: Option<i64>, now_ns: i64) -> i64 {
    match due_ns {
        Some(due) if due - now_ns <= SPIN_NS => 0,
        Some(due) => (due - now_ns - SPIN_NS).min(IDLE_NS),
        None => IDLE_NS,
    }
}

/// Waits until one of `fds` is readable (or closed) or `timeout_ns` passes; which are ready.
pub fn wait_readable(fds: &[RawFd], timeout_ns: i64) -> Vec<bool> {
    let mut polls: Vec<libc::pollfd> =
        fds.iter().map(|&fd| libc::pollfd { fd, events: libc::POLLIN, revents: 0 }).collect();
    let t = timeout_ns.max(0);
    let ts =
        libc::timespec { tv_sec: (t / 1_000_000_000) as libc::time_t, tv_nsec: (t % 1_000_000_000) as libc::c_long };
    // SAFETY: `polls` is a valid array of `polls.len()` pollfds and `ts` outlives the call.
    let n = unsafe { libc::ppoll(polls.as_mut_ptr(), polls.len() as libc::nfds_t, &ts, std::ptr::null()) };
    if n <= 0 {
        return vec![false; polls.len()];
    }
    polls.iter().map(|p| p.revents & (libc::POLLIN | libc::POLLHUP | libc::POLLERR) != 0).collect()
}
