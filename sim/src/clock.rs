//! The step's own stopwatch: the assembly, solve and setup seconds of a
//! [`StepReport`](crate::StepReport), which the server sends in its `stats` and the benches
//! break a step down by.
//!
//! Why it can be switched off: a clock read costs tens of nanoseconds (38 ns for
//! `Instant::now` and a difference on this machine, docs/performance.md "the step's
//! stopwatch"), and a step reads it at every boundary between assembly and solve, and
//! around each preconditioner setup: 15 times in a one-particle rodas4 step, a third of
//! that step's time. A caller that does not read the breakdown (the accuracy study) turns it
//! off with [`crate::Simulation::set_timing`]; the times are then 0. It is on by default,
//! so a step reports its breakdown unless asked not to. Off, a step reads no clock on the
//! caller's thread (the helper thread of `solver.threads = 2` still bounds its spin-wait by
//! the clock, solve/helper.rs); its results are the same either way (the clock is only
//! read, never branched on).

use std::time::Instant;

/// Whether the step's stopwatch runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Clock {
    on: bool,
}

/// A point in time as a [`Clock`] read it (nothing when the clock is off).
#[derive(Clone, Copy, Debug)]
pub struct Mark(Option<Instant>);

impl Clock {
    pub const ON: Clock = Clock { on: true };
    pub const OFF: Clock = Clock { on: false };

    pub fn new(on: bool) -> Clock {
        Clock { on }
    }

    pub fn is_on(self) -> bool {
        self.on
    }

    /// Now, when the clock runs.
    #[inline]
    pub fn mark(self) -> Mark {
        Mark(self.on.then(Instant::now))
    }
}

impl Default for Clock {
    fn default() -> Clock {
        Clock::ON
    }
}

impl Mark {
    /// Seconds from this mark to `later` (0 when either was taken with the clock off).
    #[inline]
    pub fn until(self, later: Mark) -> f64 {
        match (self.0, later.0) {
            (Some(a), Some(b)) => b.saturating_duration_since(a).as_secs_f64(),
            _ => 0.0,
        }
    }

    /// Seconds since this mark (0, and no clock read, when it was taken with the clock off).
    #[inline]
    pub fn elapsed(self) -> f64 {
        self.0.map_or(0.0, |a| a.elapsed().as_secs_f64())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_off_clock_measures_nothing_and_an_on_one_measures_time() {
        let (a, b) = (Clock::OFF.mark(), Clock::OFF.mark());
        assert_eq!((a.until(b), a.elapsed()), (0.0, 0.0));
        let a = Clock::ON.mark();
        std::thread::sleep(std::time::Duration::from_millis(2));
        let b = Clock::ON.mark();
        assert!(
            a.until(b) >= 0.002 && a.elapsed() >= a.until(b),
            "{a:?} {b:?}"
        );
        // An on mark against an off one: nothing to measure.
        assert_eq!(a.until(Clock::OFF.mark()), 0.0);
    }
}
