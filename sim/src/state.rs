//! The particle state: what the integrators advance.

use super::Vec3;

/// Positions, velocities and masses of all particles, as parallel arrays.
#[derive(Clone, Debug, PartialEq)]
pub struct State {
    pub x: Vec<Vec3>,
    pub v: Vec<Vec3>,
    pub mass: Vec<f64>,
}

impl State {
    pub fn len(&self) -> usize {
        self.x.len()
    }

    pub fn is_empty(&self) -> bool {
        self.x.is_empty()
    }

    pub fn kinetic_energy(&self) -> f64 {
        self.v
            .iter()
            .zip(&self.mass)
            .map(|(v, m)| 0.5 * m * v.norm_squared())
            .sum()
    }

    /// True when every position and velocity is finite.
    pub fn is_finite(&self) -> bool {
        all_finite(&self.x) && all_finite(&self.v)
    }

    /// A copy, allocated fallibly (see [`try_zeros`]).
    pub fn try_clone(&self, what: &str) -> Result<State, String> {
        Ok(State {
            x: try_copy(&self.x, what)?,
            v: try_copy(&self.v, what)?,
            mass: try_copy(&self.mass, what)?,
        })
    }

    /// Copies positions and velocities from `other` (same size) without allocating.
    pub fn copy_motion_from(&mut self, other: &State) {
        self.x.copy_from_slice(&other.x);
        self.v.copy_from_slice(&other.v);
    }
}

pub fn all_finite(xs: &[Vec3]) -> bool {
    xs.iter().all(|p| p.iter().all(|c| c.is_finite()))
}

/// Dot product of two stacked vectors.
pub fn dot(a: &[Vec3], b: &[Vec3]) -> f64 {
    a.iter().zip(b).map(|(p, q)| p.dot(q)).sum()
}

pub fn norm(a: &[Vec3]) -> f64 {
    norm_of(dot(a, a), || a.iter().copied())
}

/// Below this a sum of squares may have lost digits to underflow (subnormal squares).
const SQUARES_UNDERFLOW: f64 = 1e-290;

/// sqrt(`sum`), `sum` the sum of the squares of `vectors`' components, unless the squares
/// left f64's range on the way (an underflow to 0 or below the normal range, or an overflow
/// of finite components): then the norm is taken again scaled by the largest component,
/// max * ||v / max||, as BLAS's dnrm2 does. The rescan runs only in those cases, so the
/// norms of ordinary systems are the plain sum's, bit for bit. A non-finite component
/// gives its inf or NaN as before.
pub fn norm_of<I: Iterator<Item = Vec3>>(sum: f64, vectors: impl Fn() -> I) -> f64 {
    if sum.is_finite() && sum >= SQUARES_UNDERFLOW {
        return sum.sqrt();
    }
    let big = vectors().fold(0.0f64, |m, v| m.max(v.amax()));
    if big == 0.0 || !big.is_finite() {
        return sum.sqrt();
    }
    let scaled: f64 = vectors().map(|v| (v / big).norm_squared()).sum();
    big * scaled.sqrt()
}

/// `n` zero vectors, allocated fallibly: an allocation the machine cannot give is an error
/// naming what it was for and the bytes asked for, never an abort.
pub fn try_zeros(n: usize, what: &str) -> Result<Vec<Vec3>, String> {
    try_filled(n, Vec3::zeros(), what)
}

/// `n` copies of `value`, allocated fallibly (see [`try_zeros`]).
pub fn try_filled<T: Clone>(n: usize, value: T, what: &str) -> Result<Vec<T>, String> {
    let mut v = try_with_capacity(n, what)?;
    v.resize(n, value);
    Ok(v)
}

/// A copy of `xs`, allocated fallibly (see [`try_zeros`]).
pub fn try_copy<T: Clone>(xs: &[T], what: &str) -> Result<Vec<T>, String> {
    let mut v = try_with_capacity(xs.len(), what)?;
    v.extend_from_slice(xs);
    Ok(v)
}

/// An empty vector with room for `n`, allocated fallibly (see [`try_zeros`]).
pub fn try_with_capacity<T>(n: usize, what: &str) -> Result<Vec<T>, String> {
    let mut v = Vec::new();
    v.try_reserve_exact(n).map_err(|_| {
        format!(
            "out of memory: {what} needs {} bytes ({n} x {} bytes)",
            n.saturating_mul(std::mem::size_of::<T>()),
            std::mem::size_of::<T>()
        )
    })?;
    Ok(v)
}
