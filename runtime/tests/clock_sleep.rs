//! `now_ns` and `sleep_until_ns`: absolute deadlines, resuming after signals, and the stop flag.
//!
//! Per the house style these tests check outcomes (the deadline was reached, the sleep stopped),
//! never how long anything took; every wait on another thread has a timeout.

use std::cell::Cell;
use std::os::unix::thread::JoinHandleExt;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use dexflow_runtime::clock::{SleepResult, now_ns, sleep_until_ns};

const MILLISECOND: u64 = 1_000_000;
const TIMEOUT: Duration = Duration::from_secs(20);

thread_local! {
    // Per thread, so a test counts only the signals its own sleeper received. A const-initialised
    // Cell needs no lazy set-up or destructor, so touching it from a handler is safe.
    static SIGNALS_HANDLED: Cell<u64> = const { Cell::new(0) };
}

extern "C" fn count_signal(_: libc::c_int) {
    SIGNALS_HANDLED.with(|count| count.set(count.get() + 1));
}

/// A SIGUSR1 handler without SA_RESTART, so a signal makes `clock_nanosleep` return EINTR.
fn install_handler() {
    // SAFETY: an all-zero sigaction is a valid starting point; the handler only touches a
    // thread-local counter of its own thread.
    unsafe {
        let mut action: libc::sigaction = std::mem::zeroed();
        action.sa_sigaction = count_signal as extern "C" fn(libc::c_int) as libc::sighandler_t;
        libc::sigemptyset(&mut action.sa_mask);
        action.sa_flags = 0;
        assert_eq!(
            libc::sigaction(libc::SIGUSR1, &action, std::ptr::null_mut()),
            0
        );
    }
}

/// Runs `sleep_until_ns(deadline, stop)` on a thread, interrupting it with SIGUSR1 every
/// millisecond or so; `before_signals` runs once the thread has started. Returns the result, the
/// time the thread saw on waking and how many signals it handled.
fn sleep_while_signalled(
    deadline: u64,
    stop: Arc<AtomicBool>,
    before_signals: impl FnOnce(),
) -> (SleepResult, u64, u64) {
    install_handler();
    let (sender, receiver) = mpsc::channel();
    let sleeper = std::thread::spawn(move || {
        let result = sleep_until_ns(deadline, &stop);
        let woke_at = now_ns();
        let _ = sender.send((result, woke_at, SIGNALS_HANDLED.with(Cell::get)));
    });
    before_signals();
    let started = Instant::now();
    let outcome = loop {
        // SAFETY: the thread is not joined until after this loop, so its id stays valid even
        // once it has finished; the signal has a handler installed above.
        unsafe { libc::pthread_kill(sleeper.as_pthread_t(), libc::SIGUSR1) };
        match receiver.recv_timeout(Duration::from_millis(1)) {
            Ok(outcome) => break outcome,
            Err(mpsc::RecvTimeoutError::Timeout) if started.elapsed() < TIMEOUT => continue,
            Err(error) => panic!("the sleeping thread did not return: {error}"),
        }
    };
    sleeper.join().unwrap();
    outcome
}

#[test]
fn now_ns_never_goes_backwards() {
    let mut previous = now_ns();
    for _ in 0..10_000 {
        let now = now_ns();
        assert!(now >= previous);
        previous = now;
    }
    assert!(previous > 0);
}

#[test]
fn sleep_reaches_the_deadline() {
    let stop = AtomicBool::new(false);
    let deadline = now_ns() + 2 * MILLISECOND;
    assert_eq!(sleep_until_ns(deadline, &stop), SleepResult::Reached);
    assert!(now_ns() >= deadline);
}

#[test]
fn a_deadline_in_the_past_is_reached_at_once() {
    let stop = AtomicBool::new(false);
    assert_eq!(sleep_until_ns(0, &stop), SleepResult::Reached);
    assert_eq!(sleep_until_ns(now_ns(), &stop), SleepResult::Reached);
}

#[test]
fn a_stop_requested_before_the_sleep_returns_without_sleeping() {
    let stop = Arc::new(AtomicBool::new(true));
    let (sender, receiver) = mpsc::channel();
    let stop_for_thread = Arc::clone(&stop);
    std::thread::spawn(move || {
        // An hour away: only the stop flag can end this in time.
        let result = sleep_until_ns(now_ns() + 3600 * 1000 * MILLISECOND, &stop_for_thread);
        let _ = sender.send(result);
    });
    assert_eq!(receiver.recv_timeout(TIMEOUT), Ok(SleepResult::Stopped));
}

#[test]
fn signals_do_not_cut_the_sleep_short() {
    let deadline = now_ns() + 100 * MILLISECOND;
    let never = Arc::new(AtomicBool::new(false));
    let (result, woke_at, signals) = sleep_while_signalled(deadline, never, || {});
    assert_eq!(result, SleepResult::Reached);
    assert!(woke_at >= deadline, "woke {} ns early", deadline - woke_at);
    assert!(
        signals > 0,
        "no signal reached the sleeping thread, so no retry was exercised"
    );
}

#[test]
fn a_signal_after_a_stop_request_ends_the_sleep() {
    let stop = Arc::new(AtomicBool::new(false));
    let deadline = now_ns() + 3600 * 1000 * MILLISECOND;
    let stop_for_request = Arc::clone(&stop);
    let (result, woke_at, _) = sleep_while_signalled(deadline, stop, move || {
        // Give the thread time to enter the sleep, so the stop is seen on EINTR rather than
        // before sleeping; either way the result must be Stopped.
        std::thread::sleep(Duration::from_millis(20));
        stop_for_request.store(true, Ordering::Release);
    });
    assert_eq!(result, SleepResult::Stopped);
    assert!(woke_at < deadline);
}
