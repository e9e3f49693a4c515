//! When the next response is due: a blocking client that sleeps until the service's
//! notification pays a thread wake-up on top of the service's time (about 130 us on this
//! project's 2-core VM, measured with `samtm-bench act --service`), the largest part of its
//! overhead. A client that knows how long the service usually takes sleeps on a timer until
//! just before that, then spins: the wake-up happens while the service still works.
//!
//! The estimate is per kind of step, because a model step (tens of milliseconds) and a step
//! served from the ensembler's stored chunks (microseconds) differ by 1000x: with query
//! period s the model runs s steps after it last ran (and at an episode start).

use std::time::Duration;

/// Recent service times kept per kind of step.
const KEPT: usize = 8;

/// The service's recent receive-to-send times, for model steps and the others.
#[derive(Debug, Clone, Default)]
pub(crate) struct ServiceTimes {
    model: Recent,
    stored: Recent,
    /// Step index of the last step the model ran for, and the session's period then.
    last_model: Option<(u64, u64)>,
}

/// A ring of the last `KEPT` durations.
#[derive(Debug, Clone, Copy, Default)]
struct Recent {
    values: [Duration; KEPT],
    len: usize,
    next: usize,
}

impl Recent {
    fn push(&mut self, d: Duration) {
        self.values[self.next] = d;
        self.next = (self.next + 1) % KEPT;
        self.len = (self.len + 1).min(KEPT);
    }

    /// The second smallest of the kept values (the smallest with fewer than 3): low enough
    /// that the client is mostly awake before the response, without trusting one outlier.
    fn low(&self) -> Option<Duration> {
        if self.len == 0 {
            return None;
        }
        let mut v = self.values;
        let v = &mut v[..self.len];
        v.sort_unstable();
        Some(if self.len >= 3 { v[1] } else { v[0] })
    }
}

/// What a blocking wait does for one request.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct WaitPlan {
    /// Sleep on the response event (woken early by the service's notification) until this
    /// long after the send...
    pub sleep: Duration,
    /// ...then spin until this long after the send, then sleep on the event again.
    pub spin_until: Duration,
}

impl ServiceTimes {
    /// Records a served step: its index, whether the model ran, the session's period and the
    /// service's own time for it.
    pub fn record(&mut self, step: u64, model_ran: bool, period: u64, service: Duration) {
        if model_ran {
            self.model.push(service);
            self.last_model = Some((step, period.max(1)));
        } else {
            self.stored.push(service);
        }
    }

    /// Forgets the model step history (a new episode's first step always runs the model).
    pub fn episode_start(&mut self) {
        self.last_model = None;
    }

    /// The expected service time of step `step`, if it can be told.
    pub fn expected(&self, step: u64) -> Option<Duration> {
        let runs_model = match self.last_model {
            None => true,
            Some((last, period)) => step.saturating_sub(last) >= period,
        };
        if runs_model {
            self.model.low()
        } else {
            self.stored.low()
        }
    }

    /// How to wait for a request whose service time is expected to be `expected`, for a
    /// client that otherwise spins `spin` before sleeping. Short steps are spun for as
    /// before; long ones sleep until a guard of 1/64 of the expectation (at least 100 us)
    /// before it, then spin through twice the guard past it (plus `spin`).
    pub fn plan(expected: Option<Duration>, spin: Duration) -> WaitPlan {
        match expected {
            Some(e) if e > spin + Duration::from_micros(200) => {
                let guard = (e / 64).max(Duration::from_micros(100));
                WaitPlan {
                    sleep: e.saturating_sub(guard),
                    spin_until: e + 2 * guard + spin,
                }
            }
            _ => WaitPlan {
                sleep: Duration::ZERO,
                spin_until: spin,
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn us(v: u64) -> Duration {
        Duration::from_micros(v)
    }

    #[test]
    fn nothing_known_means_spin_then_sleep_as_before() {
        let t = ServiceTimes::default();
        assert_eq!(t.expected(0), None);
        assert_eq!(
            ServiceTimes::plan(None, us(50)),
            WaitPlan {
                sleep: Duration::ZERO,
                spin_until: us(50)
            }
        );
    }

    #[test]
    fn model_and_stored_steps_follow_the_period() {
        let mut t = ServiceTimes::default();
        // Period 4: the model at steps 0 and 4, the ensembler in between.
        t.record(0, true, 4, us(60_000));
        for s in 1..4 {
            t.record(s, false, 4, us(30));
        }
        assert_eq!(t.expected(2), Some(us(30)));
        assert_eq!(t.expected(4), Some(us(60_000)));
        t.record(4, true, 4, us(58_000));
        assert_eq!(t.expected(5), Some(us(30)));
        assert_eq!(t.expected(8), Some(us(58_000)));
        // An episode start runs the model whatever the index.
        t.episode_start();
        assert_eq!(t.expected(0), Some(us(58_000)));
    }

    #[test]
    fn the_estimate_is_low_but_not_the_single_outlier() {
        let mut t = ServiceTimes::default();
        for (i, v) in [60_000, 61_000, 10_000, 62_000, 59_000]
            .into_iter()
            .enumerate()
        {
            t.record(i as u64, true, 1, us(v));
        }
        // The outlier (10 ms) is the smallest; the second smallest is used.
        assert_eq!(t.expected(5), Some(us(59_000)));
        // Only the last KEPT values count.
        for i in 0..KEPT as u64 {
            t.record(10 + i, true, 1, us(20_000 + i));
        }
        assert_eq!(t.expected(100), Some(us(20_001)));
    }

    #[test]
    fn long_steps_sleep_until_just_before_they_end() {
        let p = ServiceTimes::plan(Some(us(64_000)), us(50));
        assert_eq!(p.sleep, us(63_000));
        assert_eq!(p.spin_until, us(66_050));
        // A short expected step is spun for, as without an estimate.
        let p = ServiceTimes::plan(Some(us(40)), us(50));
        assert_eq!(p.sleep, Duration::ZERO);
        assert_eq!(p.spin_until, us(50));
        // Just above the spin the guard is its floor of 100 us.
        let p = ServiceTimes::plan(Some(us(1_000)), us(50));
        assert_eq!(p.sleep, us(900));
        assert_eq!(p.spin_until, us(1_250));
    }
}
