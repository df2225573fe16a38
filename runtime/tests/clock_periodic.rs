//! `Periodic` deadlines: exact rational periods, no drift, and skipping after overruns.
//! These tests use synthetic times only, so they are deterministic and never sleep.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use dexflow_runtime::clock::{PeriodError, Periodic};

const SECOND: u64 = 1_000_000_000;

#[test]
fn sixty_hertz_is_exact_after_one_hour() {
    let start = 123_456_789_012;
    let schedule = Periodic::from_rate(start, 60.0).unwrap();
    assert_eq!(schedule.period_fraction_ns(), (50_000_000, 3));
    assert_eq!(schedule.deadline(216_000), start + 3600 * SECOND);
    assert_eq!(schedule.deadline(60), start + SECOND);
}

#[test]
fn stepping_tick_by_tick_does_not_drift() {
    let start = 5 * SECOND + 17;
    let mut schedule = Periodic::from_rate(start, 60.0).unwrap();
    let mut previous = schedule.advance(start);
    assert_eq!((previous.index, previous.scheduled_ns), (0, start));
    for _ in 0..216_000 {
        // A step that finished just before the next deadline: nothing is late.
        let now = schedule.next_deadline() - 1;
        let tick = schedule.advance(now);
        assert_eq!(tick.index, previous.index + 1);
        assert_eq!(tick.skipped, 0);
        let gap = tick.scheduled_ns - previous.scheduled_ns;
        assert!(
            gap == 16_666_666 || gap == 16_666_667,
            "gap {gap} at tick {}",
            tick.index
        );
        previous = tick;
    }
    assert_eq!(previous.index, 216_000);
    assert_eq!(previous.scheduled_ns, start + 3600 * SECOND);
}

#[test]
fn fractional_rates_become_exact_fractions() {
    // NTSC video: 30000/1001 Hz, so 30000 ticks take exactly 1001 s.
    let ntsc = Periodic::from_rate(0, 30_000.0 / 1001.0).unwrap();
    assert_eq!(ntsc.deadline(30_000), 1001 * SECOND);
    // 59.94 Hz = 2997/50 Hz.
    let video = Periodic::from_rate(0, 59.94).unwrap();
    assert_eq!(video.deadline(2997), 50 * SECOND);
    // One tick every three seconds.
    let slow = Periodic::from_rate(0, 1.0 / 3.0).unwrap();
    assert_eq!(slow.period_fraction_ns(), (3 * SECOND, 1));
    let khz = Periodic::from_rate(7, 1000.0).unwrap();
    assert_eq!(khz.period_fraction_ns(), (1_000_000, 1));
    assert_eq!(khz.deadline(3), 3_000_007);
    let fastest = Periodic::from_rate(0, 1e9).unwrap();
    assert_eq!(fastest.period_fraction_ns(), (1, 1));
    assert!((Periodic::from_rate(0, 333.0).unwrap().period_ns() - 3_003_003.003).abs() < 1e-3);
}

#[test]
fn invalid_periods_and_rates_are_refused() {
    assert_eq!(Periodic::new(0, 0), Err(PeriodError::ZeroPeriod));
    for rate in [0.0, -60.0, f64::INFINITY, f64::NEG_INFINITY] {
        assert_eq!(
            Periodic::from_rate(0, rate),
            Err(PeriodError::InvalidRate(rate))
        );
    }
    assert!(matches!(
        Periodic::from_rate(0, f64::NAN),
        Err(PeriodError::InvalidRate(_))
    ));
    for rate in [2e9, 1e-12] {
        assert_eq!(
            Periodic::from_rate(0, rate),
            Err(PeriodError::RateOutOfRange(rate))
        );
    }
    let message = Periodic::from_rate(0, 2e9).unwrap_err().to_string();
    assert!(
        message.contains("2000000000 Hz") && message.contains("at most 1e9 Hz"),
        "{message}"
    );
}

#[test]
fn overruns_skip_the_missed_ticks_and_count_them() {
    let mut schedule = Periodic::new(1000, 10).unwrap();
    let tick = |index, scheduled_ns, skipped| (index, scheduled_ns, skipped);
    let mut advance = |now| {
        let t = schedule.advance(now);
        (t.index, t.scheduled_ns, t.skipped)
    };
    // Before the start, the first tick is the start.
    assert_eq!(advance(0), tick(0, 1000, 0));
    assert_eq!(advance(1000), tick(1, 1010, 0));
    // The step of tick 1 ran until 1035: ticks 2 (1020) and 3 (1030) are gone.
    assert_eq!(advance(1035), tick(4, 1040, 2));
    assert_eq!(advance(1040), tick(5, 1050, 0));
    // A deadline equal to now is due, not missed.
    assert_eq!(advance(1060), tick(6, 1060, 0));
    assert_eq!(advance(1071), tick(8, 1080, 1));
    // A long stall.
    assert_eq!(advance(1_000_000 + 1), tick(99_901, 1_000_010, 99_892));
}

#[test]
fn overruns_with_a_fractional_period_land_on_the_grid() {
    let start = 42;
    let mut schedule = Periodic::from_rate(start, 60.0).unwrap();
    schedule.advance(start);
    // One second and one nanosecond later: tick 60 (exactly 1 s) has passed, 61 is next.
    let tick = schedule.advance(start + SECOND + 1);
    assert_eq!((tick.index, tick.skipped), (61, 60));
    assert_eq!(tick.scheduled_ns, start + 61 * SECOND / 60);
    assert_eq!(schedule.next_deadline(), start + 62 * SECOND / 60);
}

/// xorshift64*, for random schedules.
struct XorShift(u64);

impl XorShift {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }
}

#[test]
fn random_schedules_keep_their_invariants() {
    let mut rng = XorShift(0x5eed);
    for _ in 0..200 {
        let start = rng.next() % (1 << 50);
        let rate = 1.0 + (rng.next() % 100_000) as f64 / 7.0;
        let mut schedule = Periodic::from_rate(start, rate).unwrap();
        let (num, den) = schedule.period_fraction_ns();
        let exact = |k: u64| start + (u128::from(k) * u128::from(num) / u128::from(den)) as u64;
        let mut now = start.saturating_sub(rng.next() % 1000);
        let mut previous: Option<u64> = None;
        for _ in 0..200 {
            let tick = schedule.advance(now);
            assert_eq!(tick.scheduled_ns, exact(tick.index));
            assert!(tick.scheduled_ns >= now, "a tick was scheduled in the past");
            let expected_index = previous.map_or(0, |p| p + 1);
            assert_eq!(tick.index, expected_index + tick.skipped);
            if tick.skipped > 0 {
                // Only ticks that were really in the past were dropped.
                assert!(exact(tick.index - 1) < now);
            }
            assert_eq!(schedule.next_deadline(), exact(tick.index + 1));
            previous = Some(tick.index);
            // The next step ends somewhere between well before the next deadline and a few
            // periods after it.
            let period = (num / den).max(1);
            now = tick.scheduled_ns + rng.next() % (4 * period);
        }
    }
}

#[test]
fn deadlines_saturate_instead_of_overflowing() {
    let mut schedule = Periodic::new(u64::MAX - 5, 10).unwrap();
    assert_eq!(schedule.deadline(1), u64::MAX);
    assert_eq!(schedule.deadline(u64::MAX), u64::MAX);
    let tick = schedule.advance(u64::MAX);
    assert_eq!(tick.scheduled_ns, u64::MAX);
    let slowest = Periodic::new(0, u64::MAX).unwrap();
    assert_eq!(slowest.deadline(u64::MAX), u64::MAX);
}

struct CountingAllocator;

thread_local! {
    static ALLOCATIONS: Cell<u64> = const { Cell::new(0) };
}

// SAFETY: every call is forwarded unchanged to the system allocator.
unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.with(|count| count.set(count.get() + 1));
        // SAFETY: forwarded with the caller's layout.
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` came from `System.alloc` with this layout.
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static ALLOCATOR: CountingAllocator = CountingAllocator;

#[test]
fn scheduling_does_not_allocate() {
    let before = ALLOCATIONS.with(Cell::get);
    let mut schedule = Periodic::from_rate(dexflow_runtime::clock::now_ns(), 59.94).unwrap();
    let mut skipped = 0;
    for step in 0..10_000u64 {
        skipped += schedule
            .advance(schedule.next_deadline() + step % 50_000_000)
            .skipped;
    }
    assert_eq!(ALLOCATIONS.with(Cell::get), before, "Periodic allocated");
    assert!(skipped > 0);
}
