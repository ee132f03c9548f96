//! The tick schedule: absolute deadlines on a fixed grid (so waiting never drifts), overrun
//! counting, and the real-time factor.
//!
//! We keep the deadlines ourselves instead of the WaitSet's `attach_interval`: after a long
//! tick that interval fires again at once for the slot it missed, while an overrun here drops
//! the missed slots and re-anchors the grid at the end of the late tick (no catch-up burst,
//! no spiral of death). The loop still waits in the WaitSet, with the time left as timeout.

use std::time::{Duration, Instant};

pub struct Ticker {
    rate_hz: f64,
    period: Duration,
    /// When the next tick is due.
    due: Instant,
    pub overruns: u64,
    /// Simulated and wall seconds accumulated for the real-time factor.
    window_sim: f64,
    window_start: Instant,
    pub real_time_factor: f64,
}

/// epoll (under the WaitSet) rounds its timeout up to whole milliseconds: wait there only
/// for whole milliseconds short of the deadline, and sleep the rest precisely.
const COARSE_SLACK: Duration = Duration::from_millis(1);

/// What the loop should do next.
pub enum Wait {
    /// The tick is due now.
    Tick,
    /// Wait in the WaitSet for this long (woken early by notifications).
    WaitSet(Duration),
    /// Less than the WaitSet's resolution is left: sleep it precisely.
    Sleep(Duration),
}

impl Ticker {
    pub fn new(rate_hz: f64, now: Instant) -> Self {
        Ticker {
            rate_hz,
            period: Duration::from_secs_f64(1.0 / rate_hz),
            due: now,
            overruns: 0,
            window_sim: 0.0,
            window_start: now,
            real_time_factor: 0.0,
        }
    }

    pub fn rate_hz(&self) -> f64 {
        self.rate_hz
    }

    pub fn period(&self) -> Duration {
        self.period
    }

    /// A new rate takes effect from now on.
    pub fn set_rate(&mut self, rate_hz: f64, now: Instant) {
        self.rate_hz = rate_hz;
        self.period = Duration::from_secs_f64(1.0 / rate_hz);
        self.due = now + self.period;
    }

    pub fn next(&self, now: Instant) -> Wait {
        match self.due.checked_duration_since(now) {
            None => Wait::Tick,
            Some(left) if left.is_zero() => Wait::Tick,
            Some(left) if left > COARSE_SLACK * 2 => {
                // Whole milliseconds, at least one short of the deadline.
                let ms = (left - COARSE_SLACK).as_millis() as u64;
                Wait::WaitSet(Duration::from_millis(ms))
            }
            Some(left) => Wait::Sleep(left),
        }
    }

    /// Called when a tick's work is done: schedules the next one and counts an overrun when
    /// the work ran past the next deadline. `sim_seconds` is what the tick advanced.
    pub fn finish(&mut self, now: Instant, sim_seconds: f64) {
        let next = self.due + self.period;
        if now > next {
            self.overruns += 1;
            // Late: the missed slots are dropped and the next tick starts now.
            self.due = now;
        } else {
            self.due = next;
        }
        self.window_sim += sim_seconds;
        let wall = now.duration_since(self.window_start).as_secs_f64();
        if wall >= 1.0 {
            self.real_time_factor = self.window_sim / wall;
            self.window_sim = 0.0;
            self.window_start = now;
        }
    }
}
