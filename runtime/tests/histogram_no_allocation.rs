//! Recording and reading a histogram must not allocate, so it can run inside a real-time loop.
//! A counting allocator, per thread so parallel tests do not disturb each other, checks that.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use dexflow_runtime::histogram::Histogram;

struct CountingAllocator;

thread_local! {
    static ALLOCATIONS: Cell<u64> = const { Cell::new(0) };
}

// SAFETY: every call is forwarded unchanged to the system allocator; counting has no effect on
// the memory handed out.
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

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCATIONS.with(|count| count.set(count.get() + 1));
        // SAFETY: forwarded with the caller's pointer, layout and size.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static ALLOCATOR: CountingAllocator = CountingAllocator;

fn allocations() -> u64 {
    ALLOCATIONS.with(Cell::get)
}

#[test]
fn recording_merging_and_reading_do_not_allocate() {
    let mut histogram = Histogram::new();
    let mut other = Histogram::new();
    let before = allocations();

    let mut value = 1u64;
    for _ in 0..100_000 {
        value = value
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1);
        histogram.record(value >> (value % 64));
        other.record_n(value % 1_000_000, 3);
    }
    histogram.record(0);
    histogram.record(u64::MAX);
    histogram.merge(&other);
    let summary = histogram.summary();
    let mut total = 0;
    for (_, _, count) in histogram.iter_buckets() {
        total += count;
    }
    let quantile = histogram.value_at_quantile(0.999);
    let mean = histogram.mean();
    other.reset();

    assert_eq!(
        allocations(),
        before,
        "the histogram allocated after creation"
    );
    assert_eq!(total, histogram.count());
    assert!(quantile <= summary.max && mean > 0.0);
}
