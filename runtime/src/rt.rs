//! Real-time settings for a node process: `SCHED_FIFO` priority, CPU pinning and locked memory.
//!
//! Every setting is best effort. A machine without the privileges (a laptop, CI, a container)
//! must still run the graph, only with worse latency, so [`apply`] never fails: it reports, per
//! setting, whether it took effect and, if not, why in words a person can act on. [`current`]
//! reads the settings back from the kernel so the report can be checked.
//!
//! Scheduling policy and affinity are per thread on Linux: they apply to the calling thread and
//! are inherited by the threads it spawns afterwards. Call [`apply`] early on the thread that will
//! run the real-time loop, before spawning helpers that should (or should not) inherit them.

use std::fmt;

/// The lowest and highest `SCHED_FIFO` priorities Linux accepts.
const FIFO_PRIORITIES: std::ops::RangeInclusive<u8> = 1..=99;
/// Not exported by `libc`; from `include/uapi/linux/sched.h`.
const SCHED_DEADLINE: libc::c_int = 6;
const SCHED_RESET_ON_FORK: libc::c_int = 0x4000_0000;
const README_HINT: &str = "see README 'Real-time settings'";

/// The real-time settings a node asks for; `None` / `false` leaves a setting as it is.
///
/// # Example
/// ```
/// let request = dexflow_runtime::rt::RtRequest { priority: Some(80), cpu: Some(1), lock_memory: true };
/// assert_ne!(request, dexflow_runtime::rt::RtRequest::default());
/// ```
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RtRequest {
    /// `SCHED_FIFO` priority, 1 (lowest) to 99 (highest).
    pub priority: Option<u8>,
    /// The only CPU the calling thread may run on.
    pub cpu: Option<usize>,
    /// Lock all current and future memory of the process (`mlockall`), so no page fault on a
    /// swapped-out or not-yet-touched page stalls the loop.
    ///
    /// Without `CAP_IPC_LOCK`, every later mapping then counts against `ulimit -l`, and an
    /// allocation past that limit fails: size the limit for the process's peak.
    pub lock_memory: bool,
}

/// Whether one requested setting took effect.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Outcome {
    /// The kernel accepted the setting.
    Applied,
    /// The setting was refused or invalid; the process goes on without it.
    NotApplied {
        /// A complete sentence saying what was refused, why, and what would allow it.
        reason: String,
    },
}

impl Outcome {
    /// Whether the setting took effect.
    pub fn is_applied(&self) -> bool {
        matches!(self, Outcome::Applied)
    }
}

/// What [`apply`] did with each setting of an [`RtRequest`]; a setting that was not requested is
/// `None`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RtReport {
    /// The request this reports on.
    pub request: RtRequest,
    /// Outcome of `request.priority`.
    pub priority: Option<Outcome>,
    /// Outcome of `request.cpu`.
    pub cpu: Option<Outcome>,
    /// Outcome of `request.lock_memory`.
    pub lock_memory: Option<Outcome>,
}

impl RtReport {
    /// Whether every requested setting took effect (true when nothing was requested).
    pub fn all_applied(&self) -> bool {
        [&self.priority, &self.cpu, &self.lock_memory]
            .into_iter()
            .flatten()
            .all(Outcome::is_applied)
    }
}

impl fmt::Display for RtReport {
    /// One line per requested setting, e.g. `cpu: not applied: cpu 7 does not exist: ...`.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let mut lines = Vec::with_capacity(3);
        if let (Some(priority), Some(outcome)) = (self.request.priority, &self.priority) {
            lines.push(("priority", format!("SCHED_FIFO {priority}"), outcome));
        }
        if let (Some(cpu), Some(outcome)) = (self.request.cpu, &self.cpu) {
            lines.push(("cpu", format!("pinned to cpu {cpu}"), outcome));
        }
        if let Some(outcome) = &self.lock_memory {
            let what = "mlockall(MCL_CURRENT | MCL_FUTURE)".to_string();
            lines.push(("memory lock", what, outcome));
        }
        if lines.is_empty() {
            return write!(f, "no real-time settings requested");
        }
        for (number, (setting, what, outcome)) in lines.into_iter().enumerate() {
            if number > 0 {
                writeln!(f)?;
            }
            match outcome {
                Outcome::Applied => write!(f, "{setting}: applied, {what}")?,
                Outcome::NotApplied { reason } => write!(f, "{setting}: not applied: {reason}")?,
            }
        }
        Ok(())
    }
}

/// Applies `request` to the calling thread (priority, CPU) and the process (memory lock).
///
/// Never panics and never fails: each setting that cannot be applied is reported with its reason
/// and the others are still tried. Invalid values (priority outside 1..=99, a CPU the machine does
/// not have) are rejected before asking the kernel.
///
/// # Example
/// ```no_run
/// use dexflow_runtime::rt::{apply, RtRequest};
///
/// let report = apply(&RtRequest { priority: Some(80), cpu: Some(1), lock_memory: true });
/// if !report.all_applied() {
///     eprintln!("running without some real-time settings:\n{report}");
/// }
/// ```
pub fn apply(request: &RtRequest) -> RtReport {
    // Pin first, so that a thread that becomes FIFO never runs on a CPU it was not meant to hog;
    // lock memory before raising the priority, because faulting in every page takes a while and
    // should not happen at a priority that starves the rest of that CPU.
    let cpu = request.cpu.map(pin_to_cpu);
    let lock_memory = request.lock_memory.then(lock_all_memory);
    let priority = request.priority.map(set_fifo_priority);
    RtReport {
        request: request.clone(),
        priority,
        cpu,
        lock_memory,
    }
}

/// The scheduling policy of a thread, as `sched_getscheduler` reports it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Policy {
    /// `SCHED_OTHER`, the default time-sharing policy.
    Other,
    /// `SCHED_FIFO`, real-time first-in first-out.
    Fifo,
    /// `SCHED_RR`, real-time round robin.
    RoundRobin,
    /// `SCHED_BATCH`.
    Batch,
    /// `SCHED_IDLE`.
    Idle,
    /// `SCHED_DEADLINE`.
    Deadline,
    /// A policy number this code does not know, or -1 if it could not be read.
    Unknown(i32),
}

impl fmt::Display for Policy {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Policy::Other => write!(f, "SCHED_OTHER"),
            Policy::Fifo => write!(f, "SCHED_FIFO"),
            Policy::RoundRobin => write!(f, "SCHED_RR"),
            Policy::Batch => write!(f, "SCHED_BATCH"),
            Policy::Idle => write!(f, "SCHED_IDLE"),
            Policy::Deadline => write!(f, "SCHED_DEADLINE"),
            Policy::Unknown(number) => write!(f, "policy {number}"),
        }
    }
}

/// The real-time settings in force, read back from the kernel by [`current`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RtState {
    /// Scheduling policy of the calling thread.
    pub policy: Policy,
    /// Static priority of the calling thread: 1..=99 under FIFO or RR, 0 otherwise.
    pub priority: i32,
    /// The CPUs the calling thread may run on, in increasing order.
    pub cpus: Vec<usize>,
    /// `VmLck` of the process in KiB, or `None` if `/proc/self/status` could not be read.
    pub locked_kib: Option<u64>,
}

impl RtState {
    /// Whether some memory of the process is locked (`VmLck` above zero), as after `mlockall`.
    pub fn memory_locked(&self) -> bool {
        matches!(self.locked_kib, Some(kib) if kib > 0)
    }
}

impl fmt::Display for RtState {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{} priority {}, cpus {}, ",
            self.policy,
            self.priority,
            cpu_list(&self.cpus)
        )?;
        match self.locked_kib {
            Some(kib) => write!(f, "{kib} KiB locked"),
            None => write!(f, "locked memory unknown"),
        }
    }
}

/// Reads the calling thread's policy, priority and CPUs, and the process's locked memory.
///
/// # Example
/// ```
/// let state = dexflow_runtime::rt::current();
/// assert!(!state.cpus.is_empty());
/// println!("{state}");
/// ```
pub fn current() -> RtState {
    // SAFETY: pid 0 names the calling thread; the call has no memory arguments.
    let raw_policy = unsafe { libc::sched_getscheduler(0) };
    let policy = match raw_policy & !SCHED_RESET_ON_FORK {
        _ if raw_policy < 0 => Policy::Unknown(-1),
        libc::SCHED_OTHER => Policy::Other,
        libc::SCHED_FIFO => Policy::Fifo,
        libc::SCHED_RR => Policy::RoundRobin,
        libc::SCHED_BATCH => Policy::Batch,
        libc::SCHED_IDLE => Policy::Idle,
        SCHED_DEADLINE => Policy::Deadline,
        other => Policy::Unknown(other),
    };
    let mut param = libc::sched_param { sched_priority: 0 };
    // SAFETY: `param` is a valid, writable sched_param.
    let priority = if unsafe { libc::sched_getparam(0, &mut param) } == 0 {
        param.sched_priority
    } else {
        0
    };
    RtState {
        policy,
        priority,
        cpus: allowed_cpus(),
        locked_kib: locked_kib(),
    }
}

fn set_fifo_priority(priority: u8) -> Outcome {
    let priority = match check_priority(priority) {
        Ok(priority) => priority,
        Err(reason) => return Outcome::NotApplied { reason },
    };
    let param = libc::sched_param {
        sched_priority: libc::c_int::from(priority),
    };
    // SAFETY: pid 0 names the calling thread and `param` is a valid sched_param.
    if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } == 0 {
        return Outcome::Applied;
    }
    let errno = last_errno();
    let detail = if errno == libc::EPERM {
        format!(
            "EPERM (needs CAP_SYS_NICE or an rtprio limit of at least {priority}; `ulimit -r` \
             is {} here; {README_HINT})",
            limit_text(libc::RLIMIT_RTPRIO, 1)
        )
    } else {
        errno_text(errno)
    };
    Outcome::NotApplied {
        reason: format!("SCHED_FIFO priority {priority} refused by the OS: {detail}"),
    }
}

/// Rejects priorities Linux would refuse anyway, so the reason names the valid range instead of
/// a bare EINVAL.
fn check_priority(priority: u8) -> Result<u8, String> {
    if FIFO_PRIORITIES.contains(&priority) {
        Ok(priority)
    } else {
        Err(format!(
            "SCHED_FIFO priority {priority} is out of range: Linux accepts {} (lowest) to {} \
             (highest)",
            FIFO_PRIORITIES.start(),
            FIFO_PRIORITIES.end()
        ))
    }
}

fn pin_to_cpu(cpu: usize) -> Outcome {
    // SAFETY: sysconf has no memory arguments.
    let configured = unsafe { libc::sysconf(libc::_SC_NPROCESSORS_CONF) };
    if configured > 0 && cpu >= configured as usize {
        let configured = configured as usize;
        let range = if configured == 1 {
            "1 CPU, cpu 0".to_string()
        } else {
            format!("{configured} CPUs, 0 to {}", configured - 1)
        };
        return Outcome::NotApplied {
            reason: format!("cpu {cpu} does not exist: this machine has {range}"),
        };
    }
    let set_size = libc::CPU_SETSIZE as usize;
    if cpu >= set_size {
        return Outcome::NotApplied {
            reason: format!(
                "cpu {cpu} cannot be named: a cpu_set_t holds cpus 0 to {}",
                set_size - 1
            ),
        };
    }
    // SAFETY: an all-zero cpu_set_t is the empty set.
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    // SAFETY: `cpu` is below CPU_SETSIZE, checked above, so the bit lies inside `set`.
    unsafe { libc::CPU_SET(cpu, &mut set) };
    // SAFETY: pid 0 names the calling thread; `set` is a valid cpu_set_t of the size passed.
    let rc = unsafe { libc::sched_setaffinity(0, std::mem::size_of_val(&set), &set) };
    if rc == 0 {
        return Outcome::Applied;
    }
    let errno = last_errno();
    let reason = if errno == libc::EINVAL {
        format!(
            "cpu {cpu} is not one this process may run on (allowed: {}); a cgroup cpuset or \
             taskset restricts it",
            cpu_list(&allowed_cpus())
        )
    } else {
        format!(
            "pinning to cpu {cpu} refused by the OS: {}",
            errno_text(errno)
        )
    };
    Outcome::NotApplied { reason }
}

fn lock_all_memory() -> Outcome {
    // SAFETY: mlockall has no memory arguments.
    if unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) } == 0 {
        return Outcome::Applied;
    }
    let errno = last_errno();
    let detail = match errno {
        libc::ENOMEM => format!(
            "ENOMEM (the process is larger than the locked-memory limit, `ulimit -l` is {} KiB; \
             needs CAP_IPC_LOCK or a higher memlock limit; {README_HINT})",
            limit_text(libc::RLIMIT_MEMLOCK, 1024)
        ),
        libc::EPERM => format!("EPERM (needs CAP_IPC_LOCK; {README_HINT})"),
        _ => errno_text(errno),
    };
    Outcome::NotApplied {
        reason: format!("mlockall refused by the OS: {detail}"),
    }
}

fn allowed_cpus() -> Vec<usize> {
    // SAFETY: an all-zero cpu_set_t is the empty set.
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    // SAFETY: pid 0 names the calling thread; `set` is a writable cpu_set_t of the size passed.
    if unsafe { libc::sched_getaffinity(0, std::mem::size_of_val(&set), &mut set) } != 0 {
        return Vec::new();
    }
    (0..libc::CPU_SETSIZE as usize)
        // SAFETY: every index is below CPU_SETSIZE, so inside `set`.
        .filter(|&cpu| unsafe { libc::CPU_ISSET(cpu, &set) })
        .collect()
}

fn locked_kib() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|line| line.starts_with("VmLck:"))?;
    line.trim_start_matches("VmLck:")
        .trim()
        .trim_end_matches("kB")
        .trim()
        .parse()
        .ok()
}

/// A soft resource limit, divided by `unit`, as `ulimit` prints it.
fn limit_text(resource: ResourceId, unit: libc::rlim_t) -> String {
    let mut limit = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: `limit` is a valid, writable rlimit.
    if unsafe { libc::getrlimit(resource, &mut limit) } != 0 {
        return "unknown".to_string();
    }
    if limit.rlim_cur == libc::RLIM_INFINITY {
        "unlimited".to_string()
    } else {
        (limit.rlim_cur / unit).to_string()
    }
}

#[cfg(all(target_os = "linux", target_env = "gnu"))]
type ResourceId = libc::__rlimit_resource_t;
#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
type ResourceId = libc::c_int;

fn last_errno() -> i32 {
    std::io::Error::last_os_error().raw_os_error().unwrap_or(0)
}

/// `NAME: description` for an errno, so a reason can be searched for and read.
fn errno_text(errno: i32) -> String {
    let name = match errno {
        libc::EPERM => "EPERM",
        libc::ESRCH => "ESRCH",
        libc::EINVAL => "EINVAL",
        libc::ENOMEM => "ENOMEM",
        libc::EAGAIN => "EAGAIN",
        libc::EFAULT => "EFAULT",
        libc::ENOSYS => "ENOSYS",
        _ => {
            return format!(
                "errno {errno}: {}",
                std::io::Error::from_raw_os_error(errno)
            );
        }
    };
    let description = std::io::Error::from_raw_os_error(errno).to_string();
    // std appends " (os error N)", which adds nothing once the name is given.
    let description = description.split(" (os error").next().unwrap_or_default();
    format!("{name}: {description}")
}

/// `0-3,6,8-9`, the notation of taskset and /sys cpu lists.
fn cpu_list(cpus: &[usize]) -> String {
    if cpus.is_empty() {
        return "none".to_string();
    }
    let mut text = String::new();
    let mut index = 0;
    while index < cpus.len() {
        let first = cpus[index];
        let mut last = first;
        while index + 1 < cpus.len() && cpus[index + 1] == last + 1 {
            index += 1;
            last = cpus[index];
        }
        if !text.is_empty() {
            text.push(',');
        }
        if first == last {
            text.push_str(&first.to_string());
        } else {
            text.push_str(&format!("{first}-{last}"));
        }
        index += 1;
    }
    text
}

#[cfg(test)]
mod tests {
    //! `apply` changes the scheduling of whoever calls it and locks the memory of the whole
    //! process, so the tests that call it re-execute this test binary as a child process running
    //! only [`rt_child`], and check what the child reports.

    use super::*;
    use std::process::{Command, Stdio};
    use std::sync::mpsc;
    use std::time::Duration;

    const CHILD_CASE: &str = "DEXFLOW_RT_TEST_CHILD_CASE";
    const CHILD_TEST: &str = "rt::tests::rt_child";
    const CHILD_TIMEOUT: Duration = Duration::from_secs(60);

    /// Runs `case` in a child process and returns its output once it has passed.
    fn run_child(case: &str) -> String {
        let exe = std::env::current_exe().expect("path of the test binary");
        let child = Command::new(exe)
            .args([CHILD_TEST, "--exact", "--nocapture", "--test-threads=1"])
            .env(CHILD_CASE, case)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("re-executing the test binary");
        let pid = child.id();
        let (sender, receiver) = mpsc::channel();
        std::thread::spawn(move || {
            let _ = sender.send(child.wait_with_output());
        });
        let output = match receiver.recv_timeout(CHILD_TIMEOUT) {
            Ok(output) => output.expect("collecting the child's output"),
            Err(_) => {
                // SAFETY: kill has no memory arguments; `pid` is the child spawned above, which
                // has not been reaped since its waiter has not returned.
                unsafe { libc::kill(pid as libc::pid_t, libc::SIGKILL) };
                panic!("child case {case} did not finish within {CHILD_TIMEOUT:?}");
            }
        };
        let stdout = String::from_utf8_lossy(&output.stdout).into_owned();
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert!(
            output.status.success() && stdout.contains("1 passed"),
            "child case {case} failed ({}):\n{stdout}\n{stderr}",
            output.status
        );
        stdout
    }

    /// Only does something in a child started by [`run_child`]; in the normal run it passes
    /// without touching the process.
    #[test]
    fn rt_child() {
        let Ok(case) = std::env::var(CHILD_CASE) else {
            return;
        };
        match case.as_str() {
            "settings" => child_applies_settings(),
            "rejections" => child_rejects_invalid_values(),
            other => panic!("unknown child case {other}"),
        }
    }

    /// Whether this process may use SCHED_FIFO, found on a throwaway thread so the test thread's
    /// own scheduling is decided by `apply` alone.
    fn fifo_permitted() -> bool {
        std::thread::spawn(|| {
            let param = libc::sched_param { sched_priority: 1 };
            // SAFETY: pid 0 names this short-lived probe thread; `param` is valid.
            unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) == 0 }
        })
        .join()
        .unwrap_or(false)
    }

    fn child_applies_settings() {
        let before = current();
        let cpu = *before.cpus.last().expect("at least one allowed cpu");
        let permitted = fifo_permitted();
        let request = RtRequest {
            priority: Some(10),
            cpu: Some(cpu),
            lock_memory: true,
        };
        let report = apply(&request);
        let after = current();
        println!("FIFO permitted: {permitted}\nbefore: {before}\n{report}\nafter: {after}");
        assert_eq!(report.to_string().lines().count(), 3);

        match report.priority.as_ref().expect("priority was requested") {
            Outcome::Applied => {
                assert!(
                    permitted,
                    "apply reported FIFO applied where the probe was refused"
                );
                assert_eq!((after.policy, after.priority), (Policy::Fifo, 10));
            }
            Outcome::NotApplied { reason } => {
                assert!(
                    !permitted,
                    "FIFO is permitted here but apply refused it: {reason}"
                );
                assert!(reason.contains("refused by the OS"), "{reason}");
                assert_eq!(
                    (after.policy, after.priority),
                    (before.policy, before.priority)
                );
            }
        }
        // Pinning the calling thread to a CPU it may already use is always permitted.
        assert_eq!(report.cpu, Some(Outcome::Applied));
        assert_eq!(after.cpus, vec![cpu]);
        match report
            .lock_memory
            .as_ref()
            .expect("memory lock was requested")
        {
            Outcome::Applied => assert!(after.memory_locked(), "{after}"),
            Outcome::NotApplied { reason } => assert!(reason.contains("mlockall"), "{reason}"),
        }
        // A FIFO thread must still sleep and wake normally; the child never spins.
        std::thread::sleep(Duration::from_millis(5));
    }

    fn child_rejects_invalid_values() {
        let before = current();
        for priority in [0, 100] {
            let report = apply(&RtRequest {
                priority: Some(priority),
                cpu: Some(9999),
                lock_memory: false,
            });
            println!("{report}");
            let Some(Outcome::NotApplied { reason }) = &report.priority else {
                panic!("priority {priority} was not rejected: {report:?}");
            };
            assert!(
                reason.contains(&format!("priority {priority} is out of range")),
                "{reason}"
            );
            let Some(Outcome::NotApplied { reason }) = &report.cpu else {
                panic!("cpu 9999 was not rejected: {report:?}");
            };
            assert!(
                reason.starts_with("cpu 9999 does not exist: this machine has"),
                "{reason}"
            );
            assert_eq!(report.lock_memory, None);
            assert!(!report.all_applied());
            let text = report.to_string();
            assert_eq!(text.lines().count(), 2, "{text}");
            assert!(
                text.lines().all(|line| line.contains(": not applied: ")),
                "{text}"
            );
        }
        assert_eq!(current(), before, "a rejected request changed the process");
    }

    #[test]
    fn apply_reports_and_verifies_fifo_affinity_and_memory_lock_in_a_child() {
        let output = run_child("settings");
        assert!(output.contains("priority: "), "{output}");
    }

    #[test]
    fn apply_rejects_bad_priority_and_missing_cpu_in_a_child() {
        let output = run_child("rejections");
        assert!(
            output.contains("cpu: not applied: cpu 9999 does not exist"),
            "{output}"
        );
    }

    #[test]
    fn priorities_outside_1_to_99_are_rejected_with_the_valid_range() {
        for priority in [0, 100, 255] {
            let reason = check_priority(priority).expect_err("out of range");
            assert!(reason.contains("1 (lowest) to 99 (highest)"), "{reason}");
        }
        for priority in [1, 50, 99] {
            assert_eq!(check_priority(priority), Ok(priority));
        }
    }

    #[test]
    fn an_empty_request_changes_nothing_and_says_so() {
        let before = current();
        let report = apply(&RtRequest::default());
        assert!(report.all_applied());
        assert_eq!(report.to_string(), "no real-time settings requested");
        assert_eq!(current(), before);
    }

    #[test]
    fn cpu_lists_use_taskset_notation() {
        assert_eq!(cpu_list(&[]), "none");
        assert_eq!(cpu_list(&[0]), "0");
        assert_eq!(cpu_list(&[0, 1, 2, 3, 6, 8, 9]), "0-3,6,8-9");
    }

    #[test]
    fn errno_text_names_the_error() {
        assert_eq!(errno_text(libc::EPERM), "EPERM: Operation not permitted");
        assert!(errno_text(libc::EIO).starts_with("errno 5: "));
    }
}
