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

/// How a proxy's threads ask to be scheduled.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Scheduling {
    /// Run the delivery threads in the real-time class (`SCHED_FIFO`), so a busy machine's
    /// ordinary processes cannot delay a due delivery. Needs CAP_SYS_NICE (or an
    /// `RLIMIT_RTPRIO`); where refused, the threads stay in the normal class and
    /// [`SchedulingReport`] says why. The kernel's real-time throttling (95 % of each second by
    /// default) keeps a spinning thread from taking a whole core.
    pub realtime: bool,
    /// `SCHED_FIFO` priority, 1..=99 (default 10).
    pub priority: u8,
    /// Pin the delivery threads to this CPU (unset: wherever the kernel puts them).
    pub cpu: Option<usize>,
}

impl Default for Scheduling {
    /// The normal class, unpinned (real time, if asked for, at [`Scheduling::DEFAULT_PRIORITY`]).
    fn default() -> Self {
        Scheduling { realtime: false, priority: Self::DEFAULT_PRIORITY, cpu: None }
    }
}

impl Scheduling {
    /// The default real-time priority: above ordinary work, below the kernel's own threads.
    pub const DEFAULT_PRIORITY: u8 = 10;

    /// Real time at the default priority, no pinning.
    pub fn realtime() -> Self {
        Scheduling { realtime: true, ..Scheduling::default() }
    }

    /// Checks the fields; the error names the bad one.
    pub fn validate(&self) -> Result<(), crate::profile::ProfileError> {
        let bad =
            |field: &str, value: String, reason| crate::profile::ProfileError { field: field.into(), value, reason };
        if self.realtime && !(1..=99).contains(&self.priority) {
            return Err(bad("scheduling.priority", self.priority.to_string(), "must be in 1..=99"));
        }
        // SAFETY: sysconf has no preconditions.
        let configured = unsafe { libc::sysconf(libc::_SC_NPROCESSORS_CONF) }.max(1) as usize;
        if let Some(cpu) = self.cpu.filter(|&c| c >= configured.min(libc::CPU_SETSIZE as usize)) {
            return Err(bad("scheduling.cpu", cpu.to_string(), "is not a CPU of this machine"));
        }
        Ok(())
    }

    /// Applies the settings to the calling thread and says what it got.
    pub fn apply_to_this_thread(&self) -> SchedulingReport {
        let mut report = SchedulingReport::default();
        if self.realtime {
            let param = libc::sched_param { sched_priority: i32::from(self.priority) };
            // SAFETY: pid 0 is the calling thread; `param` is a valid sched_param.
            if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } == 0 {
                report.realtime = true;
            } else {
                report.refused.push(format!("real-time class refused: {}", std::io::Error::last_os_error()));
            }
        }
        if let Some(cpu) = self.cpu {
            // SAFETY: a zeroed cpu_set_t is empty; CPU_SET stays within it for cpu < CPU_SETSIZE
            // (checked); pid 0 is the calling thread.
            let pinned = cpu < libc::CPU_SETSIZE as usize
                && unsafe {
                    let mut set: libc::cpu_set_t = std::mem::zeroed();
                    libc::CPU_SET(cpu, &mut set);
                    libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) == 0
                };
            if pinned {
                report.cpu = Some(cpu);
            } else {
                report.refused.push(format!("pinning to CPU {cpu} refused: {}", std::io::Error::last_os_error()));
            }
        }
        report
    }
}

/// What a proxy's delivery threads got of what [`Scheduling`] asked.
#[derive(Debug, Clone, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub struct SchedulingReport {
    /// They run in the real-time class.
    pub realtime: bool,
    /// The CPU they are pinned to.
    pub cpu: Option<usize>,
    /// Why a request was not granted (empty: everything asked for was).
    pub refused: Vec<String>,
}

/// Nanoseconds on `CLOCK_REALTIME` (what kernel receive timestamps use).
pub fn realtime_ns() -> i64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: `ts` is a valid timespec to write into.
    unsafe { libc::clock_gettime(libc::CLOCK_REALTIME, &mut ts) };
    timespec_ns(&ts)
}

/// A timespec in ns (`time_t` is not 64 bits everywhere, hence the casts).
#[allow(clippy::unnecessary_cast)]
fn timespec_ns(ts: &libc::timespec) -> i64 {
    ts.tv_sec as i64 * 1_000_000_000 + ts.tv_nsec as i64
}

/// Maps kernel receive timestamps onto a thread's monotonic epoch, so a datagram's time in
/// the link starts when the kernel queued it, not when the proxy thread woke up to read it
/// (tens of µs on a busy machine — a 6G link's budget). Like Linux netem, which stamps at
/// enqueue.
#[derive(Debug, Clone, Copy)]
pub struct ArrivalClock {
    realtime_minus_epoch_ns: i64,
}

impl ArrivalClock {
    /// Calibrated now against `epoch_now_ns` (the caller's monotonic clock read now).
    pub fn new(epoch_now_ns: i64) -> Self {
        ArrivalClock { realtime_minus_epoch_ns: realtime_ns() - epoch_now_ns }
    }

    /// The epoch time of a kernel timestamp, never later than `epoch_now_ns`.
    pub fn arrival(&self, kernel_realtime_ns: Option<i64>, epoch_now_ns: i64) -> i64 {
        kernel_realtime_ns.map_or(epoch_now_ns, |t| (t - self.realtime_minus_epoch_ns).min(epoch_now_ns))
    }
}

// asm-generic/socket.h (x86-64, arm64); the libc crate does not define them for Linux
const SO_RCVBUFFORCE: libc::c_int = 33;
const SO_MEMINFO: libc::c_int = 55;

/// The receive buffer every input socket of a proxy asks for, bytes: at 10 K datagrams/s of
/// 1.5 kB, 250 ms of traffic waits there if the proxy's thread stalls.
pub const RECEIVE_BUFFER_BYTES: usize = 4 << 20;

fn set_int(fd: RawFd, option: libc::c_int, value: libc::c_int) -> bool {
    // SAFETY: a valid socket fd and a c_int option value of the right size.
    unsafe {
        libc::setsockopt(
            fd,
            libc::SOL_SOCKET,
            option,
            &value as *const libc::c_int as *const libc::c_void,
            std::mem::size_of::<libc::c_int>() as libc::socklen_t,
        ) == 0
    }
}

/// Gives `fd` a receive buffer of `bytes` — past the system's `rmem_max` where the process
/// may (`SO_RCVBUFFORCE`, CAP_NET_ADMIN), else as much as `SO_RCVBUF` grants — and returns
/// the size the kernel reports (it doubles the request for its bookkeeping).
pub fn size_receive_buffer(fd: RawFd, bytes: usize) -> usize {
    let want = libc::c_int::try_from(bytes).unwrap_or(libc::c_int::MAX);
    if !set_int(fd, SO_RCVBUFFORCE, want) {
        set_int(fd, libc::SO_RCVBUF, want);
    }
    let mut got: libc::c_int = 0;
    let mut len = std::mem::size_of::<libc::c_int>() as libc::socklen_t;
    // SAFETY: `got` and `len` are live locals of the sizes given.
    let ok = unsafe {
        libc::getsockopt(
            fd,
            libc::SOL_SOCKET,
            libc::SO_RCVBUF,
            &mut got as *mut libc::c_int as *mut libc::c_void,
            &mut len,
        )
    } == 0;
    if ok {
        got.max(0) as usize
    } else {
        0
    }
}

/// Datagrams the kernel has dropped at `fd` because its receive buffer was full
/// (`SO_MEMINFO`, `SK_MEMINFO_DROPS`), if the kernel tells.
pub fn socket_drops(fd: RawFd) -> Option<u64> {
    let mut info = [0u32; 16];
    let mut len = std::mem::size_of_val(&info) as libc::socklen_t;
    // SAFETY: `info` and `len` are live locals; the kernel writes at most `len` bytes.
    let ok =
        unsafe { libc::getsockopt(fd, libc::SOL_SOCKET, SO_MEMINFO, info.as_mut_ptr() as *mut libc::c_void, &mut len) }
            == 0;
    let drops = libc::SK_MEMINFO_DROPS as usize;
    (ok && (len as usize) > drops * 4).then(|| u64::from(info[drops]))
}

/// Asks the kernel to stamp each datagram received on `fd` (`SO_TIMESTAMPNS`).
pub fn enable_receive_timestamps(fd: RawFd) {
    let on: libc::c_int = 1;
    // SAFETY: a valid socket fd and a c_int option value of the right size.
    unsafe {
        libc::setsockopt(
            fd,
            libc::SOL_SOCKET,
            libc::SO_TIMESTAMPNS,
            &on as *const libc::c_int as *const libc::c_void,
            std::mem::size_of::<libc::c_int>() as libc::socklen_t,
        );
    }
}

/// Receives one datagram (non-blocking socket) with its sender and kernel receive time
/// (`CLOCK_REALTIME` ns, if the socket has timestamps enabled).
pub fn recv_stamped(fd: RawFd, buf: &mut [u8]) -> std::io::Result<(usize, std::net::SocketAddr, Option<i64>)> {
    use std::net::{Ipv4Addr, Ipv6Addr, SocketAddr, SocketAddrV4, SocketAddrV6};
    // SAFETY: zeroed sockaddr_storage / msghdr are valid initial values; every pointer stored
    // in `msg` points to a live local buffer of the length given, for the duration of the call.
    unsafe {
        let mut addr: libc::sockaddr_storage = std::mem::zeroed();
        let mut control = [0u64; 16]; // 128 bytes, aligned for cmsghdr
        let mut iov = libc::iovec { iov_base: buf.as_mut_ptr() as *mut libc::c_void, iov_len: buf.len() };
        let mut msg: libc::msghdr = std::mem::zeroed();
        msg.msg_name = &mut addr as *mut libc::sockaddr_storage as *mut libc::c_void;
        msg.msg_namelen = std::mem::size_of::<libc::sockaddr_storage>() as libc::socklen_t;
        msg.msg_iov = &mut iov;
        msg.msg_iovlen = 1;
        msg.msg_control = control.as_mut_ptr() as *mut libc::c_void;
        msg.msg_controllen = std::mem::size_of_val(&control) as _;
        let n = libc::recvmsg(fd, &mut msg, libc::MSG_DONTWAIT);
        if n < 0 {
            return Err(std::io::Error::last_os_error());
        }
        let mut stamp = None;
        let mut c = libc::CMSG_FIRSTHDR(&msg);
        while !c.is_null() {
            if (*c).cmsg_level == libc::SOL_SOCKET && (*c).cmsg_type == libc::SCM_TIMESTAMPNS {
                let ts = std::ptr::read_unaligned(libc::CMSG_DATA(c) as *const libc::timespec);
                stamp = Some(timespec_ns(&ts));
            }
            c = libc::CMSG_NXTHDR(&msg, c);
        }
        let from = match i32::from(addr.ss_family) {
            libc::AF_INET => {
                let a = &*(&addr as *const libc::sockaddr_storage as *const libc::sockaddr_in);
                SocketAddr::V4(SocketAddrV4::new(
                    Ipv4Addr::from(u32::from_be(a.sin_addr.s_addr)),
                    u16::from_be(a.sin_port),
                ))
            }
            libc::AF_INET6 => {
                let a = &*(&addr as *const libc::sockaddr_storage as *const libc::sockaddr_in6);
                SocketAddr::V6(SocketAddrV6::new(
                    Ipv6Addr::from(a.sin6_addr.s6_addr),
                    u16::from_be(a.sin6_port),
                    a.sin6_flowinfo,
                    a.sin6_scope_id,
                ))
            }
            _ => return Err(std::io::Error::new(std::io::ErrorKind::InvalidData, "unknown address family")),
        };
        Ok((n as usize, from, stamp))
    }
}
