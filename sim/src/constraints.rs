//! Hard constraints, enforced exactly by Baraff & Witkin's filter.
//!
//! Each constrained particle has a filter S_i = I - sum p p^T over its constrained directions
//! p: 0 when pinned, d d^T on a line of direction d, I - n n^T on a plane of normal n. The
//! solvers only ever move dv inside the filtered subspace, so a constraint holds to rounding
//! at any stiffness and step. Lines and planes pass through the particle's initial position.

use super::{Mat3, Vec3};

#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Constraint {
    Pin,
    Line { direction: Vec3 },
    Plane { normal: Vec3 },
}

#[derive(Clone, Debug, Default)]
pub struct Constraints {
    /// (particle, filter), sorted by particle, one entry per constrained particle.
    filters: Vec<(usize, Mat3)>,
    /// For each particle, its index in `filters`, or u32::MAX when free.
    index: Vec<u32>,
    /// The constraints as given (particle, kind), for readers that draw them.
    list: Vec<(usize, Constraint)>,
}

impl Constraints {
    pub fn new(n: usize, list: &[(usize, Constraint)]) -> Self {
        let mut dirs: Vec<Vec<Vec3>> = vec![Vec::new(); n];
        for &(i, c) in list {
            match c {
                Constraint::Pin => dirs[i].extend([Vec3::x(), Vec3::y(), Vec3::z()]),
                Constraint::Plane { normal } => dirs[i].push(normal),
                Constraint::Line { direction } => {
                    let d = crate::unit(direction).unwrap_or_else(Vec3::x);
                    let a = if d.x.abs() < 0.9 {
                        Vec3::x()
                    } else {
                        Vec3::y()
                    };
                    let p = d.cross(&a).normalize();
                    dirs[i].extend([p, d.cross(&p)]);
                }
            }
        }
        let mut filters = Vec::new();
        let mut index = vec![u32::MAX; n];
        for (i, ds) in dirs.iter().enumerate() {
            if ds.is_empty() {
                continue;
            }
            // Orthonormalise the constrained directions (Gram-Schmidt), then S = I - sum p p^T.
            let mut basis: Vec<Vec3> = Vec::new();
            for d in ds {
                let mut p = *d;
                for b in &basis {
                    p -= b * b.dot(&p);
                }
                if p.norm() > 1e-9 {
                    basis.push(p.normalize());
                }
            }
            let mut s = Mat3::identity();
            for b in &basis {
                s -= b * b.transpose();
            }
            index[i] = filters.len() as u32;
            filters.push((i, s));
        }
        Constraints {
            filters,
            index,
            list: list.to_vec(),
        }
    }

    /// The constraints as given to [`Constraints::new`]: (particle, kind), in that order.
    pub fn list(&self) -> &[(usize, Constraint)] {
        &self.list
    }

    pub fn is_empty(&self) -> bool {
        self.filters.is_empty()
    }

    /// The filter of particle i, or None when it is free (S = I).
    pub fn filter_of(&self, i: usize) -> Option<&Mat3> {
        match self.index.get(i) {
            Some(&k) if k != u32::MAX => Some(&self.filters[k as usize].1),
            _ => None,
        }
    }

    /// The particles that have a filter (S != I), in the order they were given.
    pub fn filtered(&self) -> impl Iterator<Item = usize> + '_ {
        self.filters.iter().map(|&(i, _)| i)
    }

    pub fn is_pinned(&self, i: usize) -> bool {
        self.filter_of(i).is_some_and(|s| s.norm() == 0.0)
    }

    /// v <- S v, in place.
    pub fn filter(&self, v: &mut [Vec3]) {
        for (i, s) in &self.filters {
            v[*i] = s * v[*i];
        }
    }

    pub fn constrained(&self) -> impl Iterator<Item = (usize, &Mat3)> {
        self.filters.iter().map(|(i, s)| (*i, s))
    }

    /// || S b ||, without allocating.
    pub fn filtered_norm(&self, b: &[Vec3]) -> f64 {
        if self.filters.is_empty() {
            return super::state::norm(b);
        }
        let filtered = || {
            b.iter()
                .enumerate()
                .map(|(i, bi)| self.filter_of(i).map_or(*bi, |s| s * bi))
        };
        let mut sum = 0.0;
        for v in filtered() {
            sum += v.norm_squared();
        }
        // Scale-safe where the squares leave f64's range (`norm_of`).
        super::state::norm_of(sum, filtered)
    }
}
