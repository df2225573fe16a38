//! A fixed-size, log-linear histogram of `u64` values (latencies in nanoseconds).
//!
//! Buckets follow the HDR layout: values below 128 get one bucket each, and every power of two
//! above is cut into 64 equal sub-buckets. A bucket is therefore never wider than 1/64 of its
//! lowest value, which bounds the relative error of every quantile, over the whole `u64` range, in
//! 3776 counters (about 30 KiB) allocated once. Recording is a few integer operations and never
//! allocates, so it can sit inside a real-time loop.

use dexflow_schemas::ZeroCopySend;
use serde::{Deserialize, Serialize};

/// log2 of the number of sub-buckets per power of two.
const SUB_BUCKET_BITS: u32 = 6;
const SUB_BUCKETS: usize = 1 << SUB_BUCKET_BITS;
/// Values below this are counted exactly, one bucket per value.
const EXACT_LIMIT: usize = 2 * SUB_BUCKETS;
/// Counters of a histogram: one group of 64 for every bit position from 7 to 63, plus the 128
/// exact buckets.
pub const BUCKETS: usize = (u64::BITS - SUB_BUCKET_BITS) as usize * SUB_BUCKETS + SUB_BUCKETS;

/// A histogram of `u64` values with exact count, min, max and mean, and quantiles within 1/64.
///
/// # Example
/// ```
/// use dexflow_runtime::histogram::Histogram;
///
/// let mut latencies = Histogram::new();
/// for ns in [12_000, 15_000, 11_000, 250_000] {
///     latencies.record(ns);
/// }
/// assert_eq!(latencies.count(), 4);
/// assert_eq!(latencies.max(), 250_000);
/// let p50 = latencies.value_at_quantile(0.5);
/// assert!(p50.abs_diff(12_000) <= 12_000 / 64);
/// ```
#[derive(Clone, PartialEq, Eq)]
pub struct Histogram {
    counts: Box<[u64; BUCKETS]>,
    count: u64,
    // u128 so that the mean stays exact even for sums of many huge values.
    sum: u128,
    min: u64,
    max: u64,
}

impl Histogram {
    /// The largest relative error of a quantile: `|reported - true| <= true * MAX_RELATIVE_ERROR`.
    pub const MAX_RELATIVE_ERROR: f64 = 1.0 / SUB_BUCKETS as f64;

    /// An empty histogram. This is its only allocation.
    pub fn new() -> Self {
        // Built on the heap directly: a 30 KiB array would otherwise pass through the stack.
        let counts: Box<[u64]> = vec![0; BUCKETS].into_boxed_slice();
        let counts: Box<[u64; BUCKETS]> = match counts.try_into() {
            Ok(counts) => counts,
            Err(_) => unreachable!("the vector has exactly BUCKETS elements"),
        };
        Self {
            counts,
            count: 0,
            sum: 0,
            min: u64::MAX,
            max: 0,
        }
    }

    /// Records one value.
    pub fn record(&mut self, value: u64) {
        self.record_n(value, 1);
    }

    /// Records `times` occurrences of the same value.
    pub fn record_n(&mut self, value: u64, times: u64) {
        if times == 0 {
            return;
        }
        let slot = &mut self.counts[bucket_index(value)];
        *slot = slot.saturating_add(times);
        self.count = self.count.saturating_add(times);
        self.sum = self
            .sum
            .saturating_add(u128::from(value) * u128::from(times));
        self.min = self.min.min(value);
        self.max = self.max.max(value);
    }

    /// Records a duration in nanoseconds, clamped to `u64::MAX` (584 years).
    pub fn record_duration(&mut self, duration: std::time::Duration) {
        self.record(u64::try_from(duration.as_nanos()).unwrap_or(u64::MAX));
    }

    /// How many values were recorded.
    pub fn count(&self) -> u64 {
        self.count
    }

    /// The smallest recorded value, exactly; 0 when nothing was recorded.
    pub fn min(&self) -> u64 {
        if self.count == 0 { 0 } else { self.min }
    }

    /// The largest recorded value, exactly; 0 when nothing was recorded.
    pub fn max(&self) -> u64 {
        self.max
    }

    /// The exact arithmetic mean of the recorded values, as a float; 0 when nothing was recorded.
    pub fn mean(&self) -> f64 {
        if self.count == 0 {
            0.0
        } else {
            self.sum as f64 / self.count as f64
        }
    }

    /// A value at quantile `q`: the `ceil(q * count)`-th smallest recorded value, to within the
    /// width of its bucket (a relative error of at most [`Self::MAX_RELATIVE_ERROR`]).
    ///
    /// The bucket's upper end is reported, so a latency quantile is never understated (except
    /// where that end is clamped to the exact maximum). `q <= 0` (and NaN) gives the exact
    /// minimum, `q >= 1` the exact maximum, and an empty histogram gives 0.
    pub fn value_at_quantile(&self, q: f64) -> u64 {
        if self.count == 0 {
            return 0;
        }
        if q.is_nan() || q <= 0.0 {
            return self.min;
        }
        if q >= 1.0 {
            return self.max;
        }
        let rank = ((q * self.count as f64).ceil() as u64).clamp(1, self.count);
        let mut seen = 0u64;
        for (index, &count) in self.counts.iter().enumerate() {
            seen = seen.saturating_add(count);
            if seen >= rank {
                let (_, high) = bucket_bounds(index);
                return high.clamp(self.min, self.max);
            }
        }
        // Only reachable if bucket counts saturated; the maximum is then the honest answer.
        self.max
    }

    /// Adds every value recorded in `other` to this histogram, as if they had been recorded here.
    pub fn merge(&mut self, other: &Histogram) {
        for (mine, theirs) in self.counts.iter_mut().zip(other.counts.iter()) {
            *mine = mine.saturating_add(*theirs);
        }
        self.count = self.count.saturating_add(other.count);
        self.sum = self.sum.saturating_add(other.sum);
        self.min = self.min.min(other.min);
        self.max = self.max.max(other.max);
    }

    /// Forgets every recorded value, keeping the allocation.
    pub fn reset(&mut self) {
        self.counts.fill(0);
        self.count = 0;
        self.sum = 0;
        self.min = u64::MAX;
        self.max = 0;
    }

    /// The non-empty buckets in increasing order, as `(low, high, count)` with both ends
    /// inclusive: every value `v` with `low <= v <= high` falls in that bucket.
    ///
    /// # Example
    /// ```
    /// let mut histogram = dexflow_runtime::histogram::Histogram::new();
    /// histogram.record(5);
    /// histogram.record(1000);
    /// let buckets: Vec<_> = histogram.iter_buckets().collect();
    /// assert_eq!(buckets, vec![(5, 5, 1), (1000, 1007, 1)]);
    /// ```
    pub fn iter_buckets(&self) -> impl Iterator<Item = (u64, u64, u64)> + '_ {
        self.counts
            .iter()
            .enumerate()
            .filter(|(_, count)| **count > 0)
            .map(|(index, &count)| {
                let (low, high) = bucket_bounds(index);
                (low, high, count)
            })
    }

    /// Copies this histogram into its shared-memory form (no allocation).
    pub fn write_to(&self, data: &mut HistogramData) {
        data.counts.copy_from_slice(&self.counts[..]);
        data.count = self.count;
        data.sum_low = self.sum as u64;
        data.sum_high = (self.sum >> 64) as u64;
        data.min = self.min;
        data.max = self.max;
    }

    /// The histogram a [`HistogramData`] holds.
    pub fn from_data(data: &HistogramData) -> Self {
        let mut h = Self::new();
        h.counts.copy_from_slice(&data.counts);
        h.count = data.count;
        h.sum = u128::from(data.sum_low) | (u128::from(data.sum_high) << 64);
        h.min = data.min;
        h.max = data.max;
        h
    }

    /// What was recorded after `earlier`, a copy of this same histogram taken before: bucket
    /// counts, count and sum exactly; min and max from the outermost non-empty buckets (the
    /// lowest value of the lowest one and the highest of the highest, clamped to this
    /// histogram's exact extremes), so a window's min may be understated and its max overstated
    /// by up to one bucket's width (1/64). Counts `earlier` has that
    /// this one lacks (a histogram that was restarted) leave this one unchanged.
    ///
    /// # Example
    /// ```
    /// use dexflow_runtime::histogram::Histogram;
    /// let mut h = Histogram::new();
    /// h.record(10);
    /// let before = h.clone();
    /// h.record(20);
    /// h.record(30);
    /// let window = h.since(&before);
    /// assert_eq!((window.count(), window.min(), window.max()), (2, 20, 30));
    /// ```
    pub fn since(&self, earlier: &Histogram) -> Histogram {
        let restarted = self
            .counts
            .iter()
            .zip(earlier.counts.iter())
            .any(|(now, then)| then > now);
        if restarted || earlier.count > self.count {
            return self.clone();
        }
        let mut d = Histogram::new();
        for (slot, (now, then)) in d
            .counts
            .iter_mut()
            .zip(self.counts.iter().zip(earlier.counts.iter()))
        {
            *slot = now - then;
        }
        d.count = self.count - earlier.count;
        d.sum = self.sum.saturating_sub(earlier.sum);
        if let (Some(first), Some(last)) = (
            d.counts.iter().position(|c| *c > 0),
            d.counts.iter().rposition(|c| *c > 0),
        ) {
            d.min = bucket_bounds(first).0.max(self.min);
            d.max = bucket_bounds(last).1.min(self.max);
        }
        d
    }

    /// The count, extremes, mean and the usual latency quantiles in one serialisable value.
    ///
    /// # Example
    /// ```
    /// let mut histogram = dexflow_runtime::histogram::Histogram::new();
    /// histogram.record(100);
    /// let summary = histogram.summary();
    /// assert_eq!((summary.count, summary.min, summary.p99, summary.max), (1, 100, 100, 100));
    /// ```
    pub fn summary(&self) -> Summary {
        Summary {
            count: self.count(),
            min: self.min(),
            p50: self.value_at_quantile(0.5),
            p90: self.value_at_quantile(0.9),
            p99: self.value_at_quantile(0.99),
            p999: self.value_at_quantile(0.999),
            max: self.max(),
            mean: self.mean(),
        }
    }
}

impl Default for Histogram {
    fn default() -> Self {
        Self::new()
    }
}

impl std::fmt::Debug for Histogram {
    // The 3776 counters would drown any log line; the summary is what a reader wants.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Histogram")
            .field("count", &self.count())
            .field("min", &self.min())
            .field("max", &self.max())
            .field("mean", &self.mean())
            .finish_non_exhaustive()
    }
}

/// A compact snapshot of a [`Histogram`], in the units that were recorded (nanoseconds).
///
/// Quantiles carry the histogram's relative error of at most 1/64; `count`, `min`, `max` and
/// `mean` are exact. All fields are 0 when nothing was recorded.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Summary {
    /// Number of recorded values.
    pub count: u64,
    /// Smallest recorded value.
    pub min: u64,
    /// Median.
    pub p50: u64,
    /// 90th percentile.
    pub p90: u64,
    /// 99th percentile.
    pub p99: u64,
    /// 99.9th percentile.
    pub p999: u64,
    /// Largest recorded value.
    pub max: u64,
    /// Arithmetic mean.
    pub mean: f64,
}

/// A [`Histogram`] as plain data, for shared memory (the per-node histograms a benchmark reads).
#[repr(C)]
#[derive(Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[type_name("dexflow.HistogramData.v1")]
pub struct HistogramData {
    /// Values recorded.
    pub count: u64,
    /// Low 64 bits of the sum of the values.
    pub sum_low: u64,
    /// High 64 bits of the sum of the values.
    pub sum_high: u64,
    /// Smallest value (`u64::MAX` when empty).
    pub min: u64,
    /// Largest value.
    pub max: u64,
    /// Bucket counters.
    pub counts: [u64; BUCKETS],
}
// SAFETY: integers only; all-zero bytes are an empty histogram's counters.
unsafe impl dexflow_schemas::Plain for HistogramData {}

impl std::fmt::Debug for HistogramData {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("HistogramData")
            .field("count", &self.count)
            .field("min", &self.min)
            .field("max", &self.max)
            .finish_non_exhaustive()
    }
}

/// The bucket of `value`. Below 128 it is the value itself; above, the position of the leading
/// bit picks the group of 64 and the six bits after it pick the sub-bucket.
fn bucket_index(value: u64) -> usize {
    let significant_bits = u64::BITS - value.leading_zeros();
    let shift = significant_bits.saturating_sub(SUB_BUCKET_BITS + 1);
    // For shift > 0, value >> shift lies in 64..128, so consecutive groups follow each other
    // without gaps and the group for shift 1 starts right after the exact buckets at 128.
    ((shift as usize) << SUB_BUCKET_BITS) + (value >> shift) as usize
}

/// Inclusive `(low, high)` of the values that land in bucket `index`.
fn bucket_bounds(index: usize) -> (u64, u64) {
    if index < EXACT_LIMIT {
        return (index as u64, index as u64);
    }
    let shift = (index >> SUB_BUCKET_BITS) - 1;
    let leading = ((index & (SUB_BUCKETS - 1)) | SUB_BUCKETS) as u64;
    let low = leading << shift;
    // Written as low + (width - 1) so that the last bucket ends at u64::MAX without overflowing.
    (low, low + ((1u64 << shift) - 1))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buckets_tile_the_whole_range_without_gaps() {
        let mut expected_low = 0u64;
        for index in 0..BUCKETS {
            let (low, high) = bucket_bounds(index);
            assert_eq!(low, expected_low, "bucket {index}");
            assert!(high >= low);
            assert_eq!(bucket_index(low), index);
            assert_eq!(bucket_index(high), index);
            if index == BUCKETS - 1 {
                assert_eq!(high, u64::MAX);
            } else {
                expected_low = high + 1;
            }
        }
    }
}
