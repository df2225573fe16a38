//! The histogram against an exact reference (a sorted vector) on random data of several shapes.

use dexflow_runtime::histogram::{Histogram, Summary};

/// xorshift64*: small, deterministic and good enough to shape test data.
struct XorShift(u64);

impl XorShift {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }

    /// Uniform in (0, 1], never 0 so that logarithms stay finite.
    fn unit(&mut self) -> f64 {
        ((self.next() >> 11) + 1) as f64 / (1u64 << 53) as f64
    }
}

/// Float to u64, saturating, as a latency measurement would be clamped.
fn clamp(value: f64) -> u64 {
    if value >= u64::MAX as f64 {
        u64::MAX
    } else {
        value as u64
    }
}

type Distribution = fn(&mut XorShift) -> u64;

const DISTRIBUTIONS: &[(&str, Distribution)] = &[
    ("constant", |_| 42_000),
    ("small uniform", |rng| rng.next() % 300),
    ("microsecond uniform", |rng| 10_000 + rng.next() % 90_000),
    ("full-range uniform", |rng| rng.next()),
    ("exponential", |rng| clamp(-rng.unit().ln() * 50_000.0)),
    ("log-uniform over all of u64", |rng| {
        clamp(2f64.powf(rng.unit() * 64.0))
    }),
    // alpha 1.1: the mean barely exists and the far tail dominates p99.9.
    ("pareto", |rng| clamp(1_000.0 * rng.unit().powf(-1.0 / 1.1))),
    ("latency with rare stalls", |rng| {
        if rng.next() % 1000 == 0 {
            5_000_000 + rng.next() % 50_000_000
        } else {
            20_000 + rng.next() % 2_000
        }
    }),
];

const QUANTILES: &[f64] = &[
    0.0, 1e-6, 0.001, 0.01, 0.1, 0.25, 0.5, 0.75, 0.9, 0.99, 0.999, 0.9999, 0.99999, 1.0,
];

/// The nearest-rank quantile: the `ceil(q * n)`-th smallest value.
fn reference_quantile(sorted: &[u64], q: f64) -> u64 {
    let n = sorted.len() as u64;
    let rank = if q <= 0.0 {
        1
    } else {
        ((q * n as f64).ceil() as u64).clamp(1, n)
    };
    sorted[(rank - 1) as usize]
}

fn sample(seed: u64, count: usize, distribution: Distribution) -> Vec<u64> {
    let mut rng = XorShift(seed);
    (0..count).map(|_| distribution(&mut rng)).collect()
}

fn histogram_of(values: &[u64]) -> Histogram {
    let mut histogram = Histogram::new();
    for &value in values {
        histogram.record(value);
    }
    histogram
}

fn assert_within_bucket_error(name: &str, q: f64, reported: u64, truth: u64) {
    // Reporting the bucket's upper end never understates, and the bucket is at most truth/64
    // wide. In integers, to stay exact near u64::MAX.
    assert!(
        reported >= truth,
        "{name}: q={q} reported {reported} < true {truth}"
    );
    assert!(
        u128::from(reported - truth) * 64 <= u128::from(truth),
        "{name}: q={q} reported {reported}, true {truth}: error above 1/64"
    );
}

#[test]
fn exact_statistics_and_quantiles_within_one_64th_on_every_distribution() {
    for (seed, &(name, distribution)) in DISTRIBUTIONS.iter().enumerate() {
        let mut values = sample(seed as u64 + 1, 20_000, distribution);
        let histogram = histogram_of(&values);
        values.sort_unstable();

        assert_eq!(histogram.count(), values.len() as u64, "{name}");
        assert_eq!(histogram.min(), values[0], "{name}");
        assert_eq!(histogram.max(), *values.last().unwrap(), "{name}");
        let sum: u128 = values.iter().map(|&v| u128::from(v)).sum();
        assert_eq!(histogram.mean(), sum as f64 / values.len() as f64, "{name}");

        let mut rng = XorShift(0xdecaf + seed as u64);
        let random_quantiles = (0..200).map(|_| rng.unit());
        for q in QUANTILES.iter().copied().chain(random_quantiles) {
            let truth = reference_quantile(&values, q);
            assert_within_bucket_error(name, q, histogram.value_at_quantile(q), truth);
        }
        assert_eq!(
            histogram.value_at_quantile(0.0),
            values[0],
            "{name}: q=0 is the min"
        );
        assert_eq!(
            histogram.value_at_quantile(1.0),
            histogram.max(),
            "{name}: q=1 is the max"
        );
    }
}

#[test]
fn quantiles_never_decrease_with_q() {
    for (seed, &(name, distribution)) in DISTRIBUTIONS.iter().enumerate() {
        let histogram = histogram_of(&sample(seed as u64 + 100, 5_000, distribution));
        let mut previous = 0;
        for step in 0..=1000 {
            let value = histogram.value_at_quantile(f64::from(step) / 1000.0);
            assert!(value >= previous, "{name}: quantile {step}/1000 went down");
            previous = value;
        }
    }
}

#[test]
fn out_of_range_quantiles_clamp_to_the_extremes() {
    let histogram = histogram_of(&[10, 20, 3_000_000]);
    assert_eq!(histogram.value_at_quantile(-1.0), 10);
    assert_eq!(histogram.value_at_quantile(f64::NAN), 10);
    assert_eq!(histogram.value_at_quantile(2.0), 3_000_000);
    assert_eq!(histogram.value_at_quantile(f64::INFINITY), 3_000_000);
}

#[test]
fn buckets_partition_the_recorded_values() {
    for (seed, &(name, distribution)) in DISTRIBUTIONS.iter().enumerate() {
        let mut values = sample(seed as u64 + 200, 10_000, distribution);
        let histogram = histogram_of(&values);
        values.sort_unstable();

        let mut remaining = values.as_slice();
        let mut previous_high: Option<u64> = None;
        for (low, high, count) in histogram.iter_buckets() {
            assert!(low <= high, "{name}: bucket {low}..={high}");
            if let Some(previous_high) = previous_high {
                assert!(
                    low > previous_high,
                    "{name}: buckets overlap or are out of order"
                );
            }
            previous_high = Some(high);
            assert!(count > 0, "{name}: empty bucket {low}..={high} listed");
            // The sorted values in this bucket are exactly the next `count` ones.
            let inside = remaining.iter().take_while(|&&v| v <= high).count();
            assert_eq!(inside as u64, count, "{name}: bucket {low}..={high}");
            assert!(remaining[..inside].iter().all(|&v| v >= low), "{name}");
            if low >= 128 {
                assert!(
                    (high - low) as f64 <= low as f64 / 64.0,
                    "{name}: bucket too wide"
                );
            } else {
                assert_eq!(low, high, "{name}: values below 128 are counted exactly");
            }
            remaining = &remaining[inside..];
        }
        assert!(
            remaining.is_empty(),
            "{name}: {} values in no bucket",
            remaining.len()
        );
    }
}

#[test]
fn merging_equals_recording_both() {
    let a = sample(7, 8_000, DISTRIBUTIONS[6].1);
    let b = sample(8, 3_000, DISTRIBUTIONS[7].1);
    let mut merged = histogram_of(&a);
    merged.merge(&histogram_of(&b));
    let both: Vec<u64> = a.iter().chain(&b).copied().collect();
    let direct = histogram_of(&both);
    assert_eq!(merged, direct);
    assert_eq!(merged.summary(), direct.summary());

    // Merging into or from an empty histogram changes nothing.
    let mut empty = Histogram::new();
    empty.merge(&direct);
    assert_eq!(empty, direct);
    let mut unchanged = direct.clone();
    unchanged.merge(&Histogram::new());
    assert_eq!(unchanged, direct);
}

#[test]
fn edge_values_zero_and_u64_max() {
    let mut histogram = Histogram::new();
    histogram.record(0);
    histogram.record(u64::MAX);
    assert_eq!(
        (histogram.min(), histogram.max(), histogram.count()),
        (0, u64::MAX, 2)
    );
    assert_eq!(histogram.mean(), u64::MAX as f64 / 2.0);
    assert_eq!(histogram.value_at_quantile(0.5), 0);
    assert_eq!(histogram.value_at_quantile(0.75), u64::MAX);
    assert_eq!(histogram.value_at_quantile(1.0), u64::MAX);
    let buckets: Vec<_> = histogram.iter_buckets().collect();
    assert_eq!(buckets, vec![(0, 0, 1), (127 << 57, u64::MAX, 1)]);

    // Many maximal values must not overflow the sum behind the mean.
    let mut maxima = Histogram::new();
    maxima.record_n(u64::MAX, 1 << 40);
    assert_eq!(maxima.mean(), u64::MAX as f64);
    assert_eq!(maxima.value_at_quantile(0.5), u64::MAX);

    let mut durations = Histogram::new();
    durations.record_duration(std::time::Duration::MAX);
    assert_eq!(
        durations.max(),
        u64::MAX,
        "durations beyond u64 nanoseconds clamp"
    );
}

#[test]
fn every_value_below_128_is_exact() {
    let values: Vec<u64> = (0..128).collect();
    let histogram = histogram_of(&values);
    for (value, (low, high, count)) in histogram.iter_buckets().enumerate() {
        assert_eq!((low, high, count), (value as u64, value as u64, 1));
    }
    for &value in &values {
        let q = (value + 1) as f64 / 128.0;
        assert_eq!(histogram.value_at_quantile(q), value);
    }
}

#[test]
fn reset_and_empty_histograms() {
    let empty = Histogram::new();
    let zero = Summary {
        count: 0,
        min: 0,
        p50: 0,
        p90: 0,
        p99: 0,
        p999: 0,
        max: 0,
        mean: 0.0,
    };
    assert_eq!(empty.summary(), zero);
    assert_eq!(empty.iter_buckets().count(), 0);

    let mut histogram = histogram_of(&sample(9, 1_000, DISTRIBUTIONS[4].1));
    histogram.reset();
    assert_eq!(histogram, empty);
    histogram.record(5);
    assert_eq!(
        (histogram.min(), histogram.max()),
        (5, 5),
        "reset forgets the old extremes"
    );
}

#[test]
fn summary_matches_quantiles_and_round_trips_through_json() {
    let histogram = histogram_of(&sample(10, 10_000, DISTRIBUTIONS[7].1));
    let summary = histogram.summary();
    assert_eq!(summary.count, 10_000);
    assert_eq!(summary.p50, histogram.value_at_quantile(0.5));
    assert_eq!(summary.p90, histogram.value_at_quantile(0.9));
    assert_eq!(summary.p99, histogram.value_at_quantile(0.99));
    assert_eq!(summary.p999, histogram.value_at_quantile(0.999));
    assert!(summary.min <= summary.p50 && summary.p50 <= summary.p90);
    assert!(summary.p90 <= summary.p99 && summary.p99 <= summary.p999);
    assert!(summary.p999 <= summary.max);

    let json = serde_json::to_string(&summary).unwrap();
    for field in ["count", "min", "p50", "p90", "p99", "p999", "max", "mean"] {
        assert!(json.contains(&format!("\"{field}\":")), "{json}");
    }
    let back: Summary = serde_json::from_str(&json).unwrap();
    assert_eq!(back, summary);
    let unknown = json.replacen('{', "{\"p95\":1,", 1);
    assert!(
        serde_json::from_str::<Summary>(&unknown).is_err(),
        "unknown fields are refused"
    );
}
