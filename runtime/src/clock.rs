//! Monotonic time, absolute-deadline sleeping and drift-free periodic schedules.
//!
//! Everything here counts nanoseconds of `CLOCK_MONOTONIC` as a `u64`, which lasts about 584 years
//! from boot. Deadlines are absolute so that the time a step takes never shifts the next wake-up,
//! and periods are exact fractions so that a 60 Hz loop is still on the grid after days.
//! Nothing in this module allocates.

use std::sync::atomic::{AtomicBool, Ordering};

const NANOS_PER_SEC: u64 = 1_000_000_000;

/// Nanoseconds of `CLOCK_MONOTONIC`: the clock every dexflow deadline and timestamp uses.
///
/// It never jumps with wall-clock changes, and it is the clock
/// [`sleep_until_ns`] sleeps against, so a deadline computed from it is met by that sleep.
///
/// # Example
/// ```
/// let a = dexflow_runtime::clock::now_ns();
/// let b = dexflow_runtime::clock::now_ns();
/// assert!(b >= a);
/// ```
pub fn now_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec for the duration of the call.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    // CLOCK_MONOTONIC is mandatory on Linux and `ts` is valid, so the call cannot fail; the
    // assertion only guards against a broken libc in debug builds.
    debug_assert_eq!(rc, 0, "clock_gettime(CLOCK_MONOTONIC) failed");
    (ts.tv_sec as u64)
        .saturating_mul(NANOS_PER_SEC)
        .saturating_add(ts.tv_nsec as u64)
}

/// How a [`sleep_until_ns`] ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SleepResult {
    /// The monotonic clock reached the deadline.
    Reached,
    /// The stop flag was set, either before the sleep began or when a signal interrupted it;
    /// the deadline may not have been reached.
    Stopped,
}

/// Sleeps until `CLOCK_MONOTONIC` reaches `deadline_ns`, or until `stop` is set.
///
/// The sleep is absolute (`clock_nanosleep` with `TIMER_ABSTIME`), so being preempted between
/// computing the deadline and entering the sleep does not push the wake-up later. A signal
/// interrupts the sleep; the sleep then resumes towards the same deadline unless `stop` is set,
/// which is how a shutdown handler (that sets the flag, then signals the thread) ends a long wait.
/// `stop` is also checked before sleeping, so a stop that was requested earlier is not delayed by
/// a full period. A deadline in the past returns [`SleepResult::Reached`] at once.
///
/// # Example
/// ```
/// use std::sync::atomic::AtomicBool;
/// use dexflow_runtime::clock::{now_ns, sleep_until_ns, SleepResult};
///
/// let stop = AtomicBool::new(false);
/// let deadline = now_ns() + 1_000_000;
/// assert_eq!(sleep_until_ns(deadline, &stop), SleepResult::Reached);
/// assert!(now_ns() >= deadline);
/// ```
pub fn sleep_until_ns(deadline_ns: u64, stop: &AtomicBool) -> SleepResult {
    let deadline = libc::timespec {
        tv_sec: (deadline_ns / NANOS_PER_SEC) as libc::time_t,
        tv_nsec: (deadline_ns % NANOS_PER_SEC) as libc::c_long,
    };
    loop {
        // Acquire pairs with the Release store of whoever requests the stop, so what they wrote
        // before asking is visible once we return Stopped.
        if stop.load(Ordering::Acquire) {
            return SleepResult::Stopped;
        }
        // SAFETY: `deadline` is a valid timespec; with TIMER_ABSTIME the remainder pointer is
        // unused and may be null.
        let rc = unsafe {
            libc::clock_nanosleep(
                libc::CLOCK_MONOTONIC,
                libc::TIMER_ABSTIME,
                &deadline,
                std::ptr::null_mut(),
            )
        };
        match rc {
            0 => return SleepResult::Reached,
            libc::EINTR => continue,
            _ => {
                // EINVAL/ENOTSUP cannot happen for CLOCK_MONOTONIC and a normalised timespec.
                // Should a kernel still refuse, keep the promise of waking at or after the deadline
                // with a relative sleep rather than returning early.
                let now = now_ns();
                if now < deadline_ns {
                    std::thread::sleep(std::time::Duration::from_nanos(deadline_ns - now));
                }
                return SleepResult::Reached;
            }
        }
    }
}

/// Why a [`Periodic`] schedule could not be built.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum PeriodError {
    /// A zero period would make every tick due at the same instant.
    #[error("a period of 0 ns is not a schedule: use a period of at least 1 ns")]
    ZeroPeriod,
    /// The rate is zero, negative, infinite or NaN.
    #[error("rate {0} Hz is not a positive, finite number of ticks per second")]
    InvalidRate(f64),
    /// The rate is positive but outside what nanosecond deadlines can express.
    #[error(
        "rate {0} Hz is out of range: a rate must be at most 1e9 Hz (a period of 1 ns) and at \
         least 2^-32 Hz (one tick in 136 years)"
    )]
    RateOutOfRange(f64),
}

/// One tick of a [`Periodic`] schedule, as returned by [`Periodic::advance`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Tick {
    /// Index `k` of the tick: its deadline is `start + k * period`.
    pub index: u64,
    /// Absolute `CLOCK_MONOTONIC` deadline of the tick, to pass to [`sleep_until_ns`].
    pub scheduled_ns: u64,
    /// How many ticks before this one were already in the past and were dropped, because the
    /// previous step overran. Zero when the loop keeps up.
    pub skipped: u64,
}

/// The position of a [`Periodic`] schedule, as handed to a hot-swap replacement.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SchedulePhase {
    /// Deadline of tick 0.
    pub start_ns: u64,
    /// Period numerator, ns.
    pub period_num: u64,
    /// Period denominator.
    pub period_den: u64,
    /// The next tick to run.
    pub next_index: u64,
}

/// A fixed-rate schedule of absolute deadlines `start + k * period`.
///
/// The period is held as an exact fraction of nanoseconds, `period_num / period_den`, and each
/// deadline is computed from its integer index `k` rather than by adding a rounded period
/// repeatedly. So a 60 Hz schedule (a period of 16 666 666.6… ns) has its tick 216 000 exactly
/// 3600 s after the start, and consecutive deadlines differ by 16 666 666 or 16 666 667 ns.
///
/// # Example
/// ```
/// use std::sync::atomic::AtomicBool;
/// use dexflow_runtime::clock::{now_ns, sleep_until_ns, Periodic, SleepResult};
///
/// let stop = AtomicBool::new(false);
/// let mut schedule = Periodic::from_rate(now_ns(), 1000.0).unwrap();
/// for _ in 0..3 {
///     let tick = schedule.advance(now_ns());
///     if sleep_until_ns(tick.scheduled_ns, &stop) == SleepResult::Stopped {
///         break;
///     }
///     // ... one step of the node, then report tick.skipped if it is not zero ...
/// }
/// ```
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Periodic {
    start_ns: u64,
    period_num: u64,
    period_den: u64,
    next_index: u64,
}

impl Periodic {
    /// A schedule whose tick 0 is at `start_ns` and whose ticks are `period_ns` apart.
    ///
    /// # Example
    /// ```
    /// let schedule = dexflow_runtime::clock::Periodic::new(5_000, 1_000).unwrap();
    /// assert_eq!(schedule.next_deadline(), 5_000);
    /// assert_eq!(schedule.deadline(3), 8_000);
    /// ```
    pub fn new(start_ns: u64, period_ns: u64) -> Result<Self, PeriodError> {
        if period_ns == 0 {
            return Err(PeriodError::ZeroPeriod);
        }
        Ok(Self {
            start_ns,
            period_num: period_ns,
            period_den: 1,
            next_index: 0,
        })
    }

    /// A schedule of `rate_hz` ticks per second whose tick 0 is at `start_ns`.
    ///
    /// The rate is turned into the simplest fraction that reproduces it to `f64` precision
    /// (60 → 60/1, 59.94 → 2997/50, 30000.0/1001.0 → 30000/1001, with numerator and denominator
    /// below 2^32), and the period is then exactly `1e9 * den / num` ns.
    ///
    /// # Example
    /// ```
    /// let schedule = dexflow_runtime::clock::Periodic::from_rate(0, 60.0).unwrap();
    /// assert_eq!(schedule.deadline(216_000), 3_600_000_000_000);
    /// ```
    pub fn from_rate(start_ns: u64, rate_hz: f64) -> Result<Self, PeriodError> {
        if !rate_hz.is_finite() || rate_hz <= 0.0 {
            return Err(PeriodError::InvalidRate(rate_hz));
        }
        if rate_hz > NANOS_PER_SEC as f64 {
            return Err(PeriodError::RateOutOfRange(rate_hz));
        }
        let (ticks, seconds) =
            rate_as_fraction(rate_hz).ok_or(PeriodError::RateOutOfRange(rate_hz))?;
        // period = seconds / ticks s = 1e9 * seconds / ticks ns; seconds < 2^32 keeps this in u64.
        let mut num = NANOS_PER_SEC * seconds;
        let mut den = ticks;
        let divisor = gcd(num, den);
        num /= divisor;
        den /= divisor;
        if num < den {
            // The fraction rounded above 1e9 Hz: a sub-nanosecond period would put two ticks on
            // the same nanosecond.
            return Err(PeriodError::RateOutOfRange(rate_hz));
        }
        Ok(Self {
            start_ns,
            period_num: num,
            period_den: den,
            next_index: 0,
        })
    }

    /// The deadline of tick 0.
    pub fn start_ns(&self) -> u64 {
        self.start_ns
    }

    /// Where the schedule is: enough for a replacement node to continue on the same grid
    /// ([`Periodic::resume`]).
    pub fn phase(&self) -> SchedulePhase {
        SchedulePhase {
            start_ns: self.start_ns,
            period_num: self.period_num,
            period_den: self.period_den,
            next_index: self.next_index,
        }
    }

    /// The schedule a [`Periodic::phase`] describes, continuing at its next tick.
    ///
    /// # Example
    /// ```
    /// use dexflow_runtime::clock::Periodic;
    /// let mut old = Periodic::from_rate(1_000, 20.0).unwrap();
    /// old.advance(1_000);
    /// old.advance(50_001_000);
    /// let new = Periodic::resume(old.phase()).unwrap();
    /// assert_eq!(new.next_deadline(), old.next_deadline());
    /// assert_eq!(new.next_deadline(), 100_001_000);
    /// ```
    pub fn resume(phase: SchedulePhase) -> Result<Self, PeriodError> {
        if phase.period_num == 0 || phase.period_den == 0 || phase.period_num < phase.period_den {
            return Err(PeriodError::ZeroPeriod);
        }
        Ok(Self {
            start_ns: phase.start_ns,
            period_num: phase.period_num,
            period_den: phase.period_den,
            next_index: phase.next_index,
        })
    }

    /// The period in nanoseconds as a float, for display; deadlines use the exact fraction.
    pub fn period_ns(&self) -> f64 {
        self.period_num as f64 / self.period_den as f64
    }

    /// The exact period as `(numerator, denominator)` nanoseconds, in lowest terms.
    pub fn period_fraction_ns(&self) -> (u64, u64) {
        (self.period_num, self.period_den)
    }

    /// The deadline of tick `index`: `start + floor(index * period)`, saturating at `u64::MAX`.
    pub fn deadline(&self, index: u64) -> u64 {
        let offset = u128::from(index) * u128::from(self.period_num) / u128::from(self.period_den);
        let deadline = u128::from(self.start_ns) + offset;
        u64::try_from(deadline).unwrap_or(u64::MAX)
    }

    /// The deadline of the tick the next [`advance`](Self::advance) returns if it is not late.
    pub fn next_deadline(&self) -> u64 {
        self.deadline(self.next_index)
    }

    /// Picks the tick to run next, given the current time, and moves the schedule past it.
    ///
    /// That is the next tick in order, unless its deadline is already before `now_ns`: then the
    /// ticks whose deadlines have passed are dropped and the first tick due at or after `now_ns`
    /// is returned, with [`Tick::skipped`] saying how many were dropped. Dropping, rather than
    /// running late ticks back to back, keeps a controller on the grid after an overrun instead
    /// of bursting to catch up.
    ///
    /// # Example
    /// ```
    /// let mut schedule = dexflow_runtime::clock::Periodic::new(0, 10).unwrap();
    /// let first = schedule.advance(0);
    /// assert_eq!((first.index, first.scheduled_ns, first.skipped), (0, 0, 0));
    /// // The step of tick 0 took 35 ns: ticks 1, 2 and 3 (at 10, 20, 30) are gone.
    /// let late = schedule.advance(35);
    /// assert_eq!((late.index, late.scheduled_ns, late.skipped), (4, 40, 3));
    /// ```
    pub fn advance(&mut self, now_ns: u64) -> Tick {
        let due = self.next_index;
        let index = due.max(self.first_index_not_before(now_ns));
        self.next_index = index.saturating_add(1);
        Tick {
            index,
            scheduled_ns: self.deadline(index),
            skipped: index - due,
        }
    }

    /// The smallest `k` with `deadline(k) >= now_ns`.
    fn first_index_not_before(&self, now_ns: u64) -> u64 {
        if now_ns <= self.start_ns {
            return 0;
        }
        // floor(k * num / den) >= d  <=>  k * num / den >= d (d is an integer)
        //                             <=>  k >= ceil(d * den / num)
        let elapsed = u128::from(now_ns - self.start_ns);
        let num = u128::from(self.period_num);
        let k = (elapsed * u128::from(self.period_den)).div_ceil(num);
        u64::try_from(k).unwrap_or(u64::MAX)
    }
}

/// The simplest fraction `ticks / seconds` equal to `rate` within `f64` precision, found from the
/// continued-fraction convergents of `rate`, with both terms at most 2^32. `None` when even the
/// first non-zero convergent does not fit (a rate below 2^-32 Hz).
fn rate_as_fraction(rate: f64) -> Option<(u64, u64)> {
    const LIMIT: u128 = 1 << 32;
    // Convergent h_n / k_n from the recurrences h_n = a_n h_{n-1} + h_{n-2}, likewise k_n.
    let (mut h_prev, mut h_prev2) = (1u128, 0u128);
    let (mut k_prev, mut k_prev2) = (0u128, 1u128);
    let mut best = None;
    let mut rest = rate;
    // An f64 has a finite continued fraction; 64 terms is well past where precision runs out.
    for _ in 0..64 {
        let whole = rest.floor();
        if whole.is_nan() || whole >= LIMIT as f64 {
            break;
        }
        let a = whole as u128;
        let h = a * h_prev + h_prev2;
        let k = a * k_prev + k_prev2;
        if h > LIMIT || k > LIMIT {
            break;
        }
        if h > 0 {
            best = Some((h as u64, k as u64));
            if (h as f64 / k as f64 - rate).abs() <= rate * f64::EPSILON {
                break;
            }
        }
        let fraction = rest - whole;
        if fraction <= 0.0 {
            break;
        }
        rest = 1.0 / fraction;
        (h_prev2, h_prev) = (h_prev, h);
        (k_prev2, k_prev) = (k_prev, k);
    }
    best
}

fn gcd(mut a: u64, mut b: u64) -> u64 {
    while b != 0 {
        (a, b) = (b, a % b);
    }
    a
}
