//! The clock offset between two hosts, estimated from round trips (NTP's on-wire method, with
//! its minimum-delay filter).
//!
//! Every stamp of a sample is CLOCK_MONOTONIC of the host that wrote it, and two machines'
//! monotonic clocks share neither their origin (boot) nor exactly their rate. A ping at local
//! time `t1` is answered with the peer's clock `t2` (read on arrival) and comes back at local
//! `t4`: the offset (peer minus local) is `t2 - (t1 + t4) / 2`, wrong by at most half the round
//! trip's asymmetry, so the ping with the shortest round trip of a recent window is the best
//! estimate, and half its round trip bounds the error.

use std::collections::VecDeque;

/// Pings kept: at 5 pings a second, about three seconds (a drift of even 100 ppm moves the
/// offset by 0.3 ms in that time, below what a LAN round trip resolves).
pub const WINDOW: usize = 16;

/// Pings needed before a first estimate is given.
pub const MIN_PINGS: usize = 3;

/// A round trip longer than this says nothing useful about the offset (and is not a LAN's).
pub const MAX_RTT_NS: u64 = 1_000_000_000;

/// One round trip.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Ping {
    /// Local send time.
    pub t1: u64,
    /// The peer's clock when it answered.
    pub t2: u64,
    /// Local receive time.
    pub t4: u64,
}

impl Ping {
    /// Peer clock minus local clock, ns (`None`: beyond what an i64 holds, a broken answer).
    pub fn offset(&self) -> Option<i64> {
        let mid = self.t1 as i128 + (self.t4 as i128 - self.t1 as i128) / 2;
        i64::try_from(self.t2 as i128 - mid).ok()
    }

    /// The round trip, ns.
    pub fn rtt(&self) -> u64 {
        self.t4.saturating_sub(self.t1)
    }
}

/// An offset estimate.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Estimate {
    /// Peer clock minus local clock, ns: a peer stamp `s` is local time `s - offset_ns`.
    pub offset_ns: i64,
    /// The round trip of the ping it comes from; the error is at most half of it.
    pub rtt_ns: u64,
    /// Pings in the window.
    pub pings: usize,
}

impl Estimate {
    /// A stamp of the peer's clock on this host's clock (0, "not set", stays 0).
    pub fn to_local(&self, peer_ns: u64) -> u64 {
        if peer_ns == 0 {
            return 0;
        }
        (peer_ns as i128 - self.offset_ns as i128).clamp(1, u64::MAX as i128) as u64
    }
}

/// The pings of one peer.
#[derive(Debug, Clone, Default)]
pub struct OffsetFilter {
    pings: VecDeque<Ping>,
}

impl OffsetFilter {
    /// Adds a round trip; one whose times are out of order, whose offset does not fit an i64,
    /// or whose round trip is longer than [`MAX_RTT_NS`] is ignored.
    pub fn add(&mut self, p: Ping) {
        if p.t4 < p.t1 || p.offset().is_none() || p.rtt() > MAX_RTT_NS {
            return;
        }
        if self.pings.len() == WINDOW {
            self.pings.pop_front();
        }
        self.pings.push_back(p);
    }

    /// Forgets every ping (the link was lost: the peer may have restarted, with another clock).
    pub fn clear(&mut self) {
        self.pings.clear();
    }

    /// The estimate from the shortest round trip of the window, once [`MIN_PINGS`] arrived.
    pub fn estimate(&self) -> Option<Estimate> {
        if self.pings.len() < MIN_PINGS {
            return None;
        }
        let best = self.pings.iter().min_by_key(|p| p.rtt())?;
        Some(Estimate {
            offset_ns: best.offset()?,
            rtt_ns: best.rtt(),
            pings: self.pings.len(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A peer whose clock reads `local + offset`, reached with `out` ns going and `back` returning.
    fn ping(offset: i64, t1: u64, out: u64, back: u64) -> Ping {
        Ping {
            t1,
            t2: (t1 as i64 + out as i64 + offset) as u64,
            t4: t1 + out + back,
        }
    }

    #[test]
    fn a_symmetric_round_trip_gives_the_offset_exactly() {
        for offset in [0i64, 5_000_000_000, -3_000_000_000, 17] {
            let p = ping(offset, 10_000_000_000, 200_000, 200_000);
            assert_eq!(p.offset(), Some(offset));
            assert_eq!(p.rtt(), 400_000);
        }
    }

    #[test]
    fn the_shortest_round_trip_wins_and_bounds_the_error() {
        let mut f = OffsetFilter::default();
        let offset = 1_234_567_890;
        f.add(ping(offset, 1_000_000, 3_000_000, 100_000)); // queued going out: 1.45 ms off
        assert_eq!(f.estimate(), None, "needs {MIN_PINGS} pings");
        f.add(ping(offset, 2_000_000, 150_000, 150_000)); // clean
        f.add(ping(offset, 3_000_000, 100_000, 2_000_000)); // queued coming back
        let e = f.estimate().unwrap();
        assert_eq!(e.offset_ns, offset);
        assert_eq!(e.rtt_ns, 300_000);
        assert_eq!(e.pings, 3);
        // Every ping's error is within half its round trip.
        for p in [
            ping(offset, 0, 3_000_000, 100_000),
            ping(offset, 0, 100_000, 2_000_000),
        ] {
            assert!((p.offset().unwrap() - offset).unsigned_abs() <= p.rtt() / 2);
        }
    }

    #[test]
    fn the_window_forgets_old_pings() {
        let mut f = OffsetFilter::default();
        f.add(ping(0, 0, 10, 10)); // best, then pushed out
        for i in 0..WINDOW as u64 {
            f.add(ping(1000, 1_000 + i * 1_000_000, 50_000, 50_000));
        }
        let e = f.estimate().unwrap();
        assert_eq!(e.offset_ns, 1000);
        assert_eq!(e.pings, WINDOW);
        f.clear();
        assert_eq!(f.estimate(), None);
    }

    #[test]
    fn peer_stamps_map_to_local_time_and_zero_stays_unset() {
        let e = Estimate {
            offset_ns: 5_000,
            rtt_ns: 1,
            pings: 3,
        };
        assert_eq!(e.to_local(1_000_000), 995_000);
        assert_eq!(e.to_local(0), 0);
        let back = Estimate {
            offset_ns: -5_000,
            ..e
        };
        assert_eq!(back.to_local(1_000_000), 1_005_000);
        assert_eq!(e.to_local(10), 1, "clamped, never 0 (unset)");
    }

    #[test]
    fn broken_answers_are_ignored() {
        let mut f = OffsetFilter::default();
        for _ in 0..5 {
            // An answer of u64::MAX ns: an offset beyond an i64.
            f.add(Ping {
                t1: 1,
                t2: u64::MAX,
                t4: 2,
            });
            // A two-second round trip.
            f.add(ping(0, 0, 1_000_000_000, 1_000_000_000));
        }
        assert_eq!(f.estimate(), None);
    }

    #[test]
    fn reversed_times_are_ignored() {
        let mut f = OffsetFilter::default();
        for _ in 0..5 {
            f.add(Ping {
                t1: 10,
                t2: 0,
                t4: 5,
            });
        }
        assert_eq!(f.estimate(), None);
    }
}
