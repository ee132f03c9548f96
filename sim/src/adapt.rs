//! Adaptive stepping: a PI step-size controller on the integrators' error estimates.
//!
//! A step whose error estimate err (the weighted RMS norm of its estimated local error,
//! scaled by `integrator.atol` and `rtol`: `StepReport::error_estimate`) is at most 1 is
//! accepted, and the next h is
//!   h_next = h SAFETY err^(-BETA1/k) err_prev^(BETA2/k),  clamped to [MIN_FACTOR, MAX_FACTOR] h,
//! with k = q + 1, q the order of the estimate ([`IntegratorKind::estimate_order_with`]; with
//! step doubling the method's own order), err_prev the previous accepted step's estimate (at
//! least ERR_PREV_FLOOR). This is Gustafsson's PI
//! controller (K. Gustafsson, "Control theoretic techniques for stepsize selection in explicit
//! Runge-Kutta methods", ACM TOMS 17 (1991) 533-554; Hairer & Wanner, Solving ODEs II, 2nd ed.,
//! IV.8 "Step size control") with the constants of Hairer and Wanner's codes and of
//! DifferentialEquations.jl's `PIController` (beta1 = 0.7/k, beta2 = 0.4/k, safety 0.9). A
//! step above 1 is rejected and retaken from its start with
//!   h_retry = h max(MIN_FACTOR, SAFETY err^(-1/k))
//! (the plain controller: after a rejection the history says nothing useful), and the step
//! after a rejection may not grow h (Hairer, Norsett & Wanner I, II.4). h never falls below
//! MIN_DT_RATIO times the first h: a step there is accepted whatever its estimate and flagged
//! (`StepReport::at_min_dt`), so a run cannot grind to a halt. bdf2 takes its variable-step
//! form after a change of h and may grow h by at most 2x a step (its zero-stable range).
//!
//! A step the guards would refuse (non-finite, an energy rise, a solve that did not
//! converge: [`crate::guard`]) is, in an adaptive run, rejected like one above the
//! tolerance and retaken from its start with h REFUSAL_FACTOR h ([`Controller::refuse`]),
//! without the guards' retry ladder: Hairer and Wanner's codes cut h the same way on a
//! failed step, where no error estimate exists (RADAU5 halves h when Newton diverges; RODAS
//! halves it on a singular matrix and gives up after 5 in a row; Solving ODEs II, IV.8 and
//! the codes' sources). The cut is 1/2, as theirs; MIN_FACTOR (1/5, what a rejection whose
//! estimate is far too large gets) was measured against it on the budgeted tick: ros34pw2's
//! substeps cost 0.70x and it overran 21% less with 1/2 (docs/performance.md, "Issue 16, the
//! refusal cut"), implicit-euler the same.
//! The limit cases: at the controller's floor (MIN_DT_RATIO), after MAX_REFUSALS refusals
//! within one step, and for an attempt whose h a budgeted tick forces, the attempt is
//! judged as a fixed-h step is (the ladder, then a stall with its message if every rung
//! fails). So a step never loops: every rejection multiplies h by at most SAFETY, the
//! refusals of a step are bounded, and they are counted (`StepReport::refusal_rejections`;
//! tests in sim/tests/rosenbrock.rs).

use super::integrate::{Estimate, BDF2_MAX_RATIO};
use super::IntegratorKind;

/// Safety factor on the predicted optimal h.
pub const SAFETY: f64 = 0.9;
/// Proportional and integral exponents (over k = q + 1).
pub const BETA1: f64 = 0.7;
pub const BETA2: f64 = 0.4;
/// The most h shrinks or grows in one step (bdf2 grows by at most
/// [`BDF2_MAX_RATIO`], the ratio up to which it keeps its history).
pub const MIN_FACTOR: f64 = 0.2;
pub const MAX_FACTOR: f64 = 5.0;
/// The smallest err_prev the integral term uses (Hairer's DOPRI5: facold >= 1e-4).
pub const ERR_PREV_FLOOR: f64 = 1e-4;
/// The smallest h, relative to the first.
pub const MIN_DT_RATIO: f64 = 1e-8;
/// The cut of h after a step the guards would refuse (no estimate to size it by).
pub const REFUSAL_FACTOR: f64 = 0.5;
/// Refusals of one adaptive step rejected with a smaller h; the attempt after them goes down
/// the guards' retry ladder instead (4 cuts by REFUSAL_FACTOR: h / 16).
pub const MAX_REFUSALS: u32 = 4;

#[derive(Clone, Debug)]
pub struct Controller {
    h: f64,
    h_min: f64,
    k: f64,
    /// MAX_FACTOR, or for bdf2 the step ratio up to which it keeps its history.
    max_factor: f64,
    err_prev: f64,
    rejected_last: bool,
    accepted: u64,
    rejected: u64,
    refused: u64,
}

impl Controller {
    /// A controller for `kind` with its embedded estimate, starting with the step `h0`.
    pub fn new(kind: IntegratorKind, h0: f64) -> Controller {
        Controller::for_estimate(kind, Estimate::Embedded, h0)
    }

    /// A controller for `kind` with the error estimate `estimate` (whose order sets k),
    /// starting with the step `h0`.
    pub fn for_estimate(kind: IntegratorKind, estimate: Estimate, h0: f64) -> Controller {
        Controller {
            h: h0,
            h_min: h0 * MIN_DT_RATIO,
            k: f64::from(kind.estimate_order_with(estimate) + 1),
            max_factor: if kind == IntegratorKind::Bdf2 {
                BDF2_MAX_RATIO
            } else {
                MAX_FACTOR
            },
            err_prev: 1.0,
            rejected_last: false,
            accepted: 0,
            rejected: 0,
            refused: 0,
        }
    }

    /// The h the next attempt takes.
    pub fn h(&self) -> f64 {
        self.h
    }

    /// Steps accepted and attempts rejected for accuracy so far.
    pub fn counts(&self) -> (u64, u64) {
        (self.accepted, self.rejected)
    }

    /// Attempts refused by the guards and rejected with a smaller h so far.
    pub fn refusals(&self) -> u64 {
        self.refused
    }

    /// True when `h` is at the controller's floor.
    pub fn at_floor(&self, h: f64) -> bool {
        h <= self.h_min * (1.0 + 1e-12)
    }

    /// A step of `h` accepted with estimate `err`: the next h.
    pub fn accept(&mut self, err: f64, h: f64) {
        let e = err.max(1e-10);
        let mut factor = SAFETY * e.powf(-BETA1 / self.k) * self.err_prev.powf(BETA2 / self.k);
        factor = factor.clamp(MIN_FACTOR, self.max_factor);
        if self.rejected_last {
            factor = factor.min(1.0);
        }
        self.h = (h * factor).max(self.h_min);
        self.err_prev = err.max(ERR_PREV_FLOOR);
        self.rejected_last = false;
        self.accepted += 1;
    }

    /// An attempt of `h` rejected with estimate `err` (> 1, or not finite): the h to retry.
    pub fn reject(&mut self, err: f64, h: f64) {
        let factor = if err.is_finite() {
            (SAFETY * err.powf(-1.0 / self.k)).clamp(MIN_FACTOR, 1.0)
        } else {
            MIN_FACTOR
        };
        self.h = (h * factor).max(self.h_min);
        self.rejected_last = true;
        self.rejected += 1;
    }

    /// An attempt of `h` the guards would refuse (blow-up, non-finite, unconverged): the h to
    /// retry, REFUSAL_FACTOR h (not below the floor); the next accepted step may not grow h.
    pub fn refuse(&mut self, h: f64) {
        self.h = (h * REFUSAL_FACTOR).max(self.h_min);
        self.rejected_last = true;
        self.refused += 1;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_estimate_at_the_tolerance_keeps_h_near_the_safety_factor() {
        let mut c = Controller::new(IntegratorKind::Rk4, 0.1);
        c.accept(1.0, 0.1);
        assert!((c.h() - 0.1 * SAFETY).abs() < 1e-15, "{}", c.h());
    }

    #[test]
    fn growth_and_shrinking_are_bounded() {
        let mut c = Controller::new(IntegratorKind::ExplicitEuler, 1.0);
        c.accept(0.0, 1.0);
        assert_eq!(c.h(), MAX_FACTOR);
        c.reject(1e30, 1.0);
        assert_eq!(c.h(), MIN_FACTOR);
        c.reject(f64::NAN, 1.0);
        assert_eq!(c.h(), MIN_FACTOR);
    }

    #[test]
    fn a_rejection_shrinks_h_as_the_estimate_asks_and_the_next_step_does_not_grow() {
        let mut c = Controller::new(IntegratorKind::Ros34pw2, 1.0);
        // k = 3: err = 8 asks for h 0.9 / 2.
        c.reject(8.0, 1.0);
        assert!((c.h() - 0.45).abs() < 1e-12, "{}", c.h());
        c.accept(1e-6, 0.45);
        assert!(c.h() <= 0.45, "grew after a rejection: {}", c.h());
        c.accept(1e-6, 0.45);
        assert!(c.h() > 0.45, "grows again afterwards: {}", c.h());
        assert_eq!(c.counts(), (2, 1));
    }

    #[test]
    fn the_integral_term_holds_back_growth_after_a_much_smaller_estimate() {
        // The same estimate 0.5, once after an estimate of 1 and once after 0.01: the second
        // grows h less (err_prev^(beta2/k) < 1), which damps the swings of h that the plain
        // controller makes when the estimate jumps.
        let mut a = Controller::new(IntegratorKind::Rk4, 1.0);
        a.accept(1.0, 1.0);
        a.accept(0.5, 1.0);
        let mut b = Controller::new(IntegratorKind::Rk4, 1.0);
        b.accept(0.01, 1.0);
        b.accept(0.5, 1.0);
        assert!(a.h() > b.h(), "{} vs {}", a.h(), b.h());
    }

    #[test]
    fn a_refusal_cuts_h_by_its_factor_down_to_the_floor_and_holds_back_growth() {
        let mut c = Controller::new(IntegratorKind::Rodas4, 1.0);
        c.refuse(1.0);
        assert_eq!(c.h(), REFUSAL_FACTOR);
        c.accept(1e-9, REFUSAL_FACTOR);
        assert!(c.h() <= REFUSAL_FACTOR, "grew after a refusal: {}", c.h());
        for _ in 0..40 {
            let h = c.h();
            c.refuse(h);
        }
        assert!(c.at_floor(c.h()), "{}", c.h());
        assert_eq!((c.counts(), c.refusals()), ((1, 0), 41));
    }

    #[test]
    fn h_stops_at_its_floor() {
        let mut c = Controller::new(IntegratorKind::Rk4, 1.0);
        for _ in 0..100 {
            let h = c.h();
            c.reject(1e9, h);
        }
        assert!(c.at_floor(c.h()));
        assert!((c.h() - MIN_DT_RATIO).abs() < 1e-20);
    }
}
