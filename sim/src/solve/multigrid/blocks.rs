//! The hierarchy's numbers: each precision's scalar and four-lane vector ([`Real`] for
//! f32, f64 and f64-in-columns), and each block kind's products, sums and conversions
//! ([`Blk`] for the symmetric form and for three columns). The types are declared in
//! `mod.rs`, with why each is laid out as it is; this file is their arithmetic, which the
//! sweeps and the Galerkin products run in their inner loops (so every method is inlined).

use super::*;

impl Real for f32 {
    type X4 = f32x4;
    type Block = Sym<f32>;
    fn of(x: f64) -> Self {
        x as f32
    }
    fn get(self) -> f64 {
        self as f64
    }
    fn splat(x: Self) -> f32x4 {
        f32x4::splat(x)
    }
    fn pack(a: [Self; 4]) -> f32x4 {
        f32x4::new(a)
    }
    fn lanes(x: f32x4) -> [Self; 4] {
        x.to_array()
    }
}

impl Real for f64 {
    type X4 = f64x4;
    type Block = Sym<f64>;
    fn of(x: f64) -> Self {
        x
    }
    fn get(self) -> f64 {
        self
    }
    fn splat(x: Self) -> f64x4 {
        f64x4::splat(x)
    }
    fn pack(a: [Self; 4]) -> f64x4 {
        f64x4::new(a)
    }
    fn lanes(x: f64x4) -> [Self; 4] {
        x.to_array()
    }
}

impl Real for Any64 {
    type X4 = f64x4;
    type Block = Cols<Any64>;
    fn of(x: f64) -> Self {
        Any64(x)
    }
    fn get(self) -> f64 {
        self.0
    }
    fn splat(x: Self) -> f64x4 {
        f64x4::splat(x.0)
    }
    fn pack(a: [Self; 4]) -> f64x4 {
        f64x4::new(a.map(|x| x.0))
    }
    fn lanes(x: f64x4) -> [Self; 4] {
        x.to_array().map(Any64)
    }
}

impl<T: Real> Blk<T> for Cols<T> {
    const SHARED: bool = false;

    fn holds(_: &Mat3) -> bool {
        true
    }

    fn of(m: &Mat3) -> Self {
        let col = |c: usize| {
            T::pack([
                T::of(m[(0, c)]),
                T::of(m[(1, c)]),
                T::of(m[(2, c)]),
                T::default(),
            ])
        };
        Cols([col(0), col(1), col(2)])
    }

    fn get(&self) -> Mat3 {
        let cols = self.0.map(T::lanes);
        Mat3::from_fn(|r, c| cols[c][r].get())
    }

    #[inline(always)]
    fn mul(&self, x: &V4<T>) -> V4<T> {
        let l = T::lanes(x.0);
        V4(self.0[0] * T::splat(l[0]) + self.0[1] * T::splat(l[1]) + self.0[2] * T::splat(l[2]))
    }

    fn transpose(&self) -> Self {
        let c = self.0.map(T::lanes);
        let col = |r: usize| T::pack([c[0][r], c[1][r], c[2][r], T::default()]);
        Cols([col(0), col(1), col(2)])
    }

    #[inline(always)]
    fn add_scaled(&mut self, w: T, b: &Self) {
        let w = T::splat(w);
        for c in 0..3 {
            self.0[c] += w * b.0[c];
        }
    }
}

impl<T: Real> Blk<T> for Sym<T> {
    const SHARED: bool = true;

    fn holds(m: &Mat3) -> bool {
        m[(0, 1)] == m[(1, 0)] && m[(1, 2)] == m[(2, 1)] && m[(2, 0)] == m[(0, 2)]
    }

    /// The diagonal and (A01, A12, A20): of an unsymmetric `m`, a symmetric neighbour (the
    /// smoother's inverse diagonal blocks, which a computed inverse leaves symmetric to
    /// rounding only, are kept so).
    fn of(m: &Mat3) -> Self {
        let f = |r: usize, c: usize| T::of(m[(r, c)]);
        Sym {
            d: T::pack([f(0, 0), f(1, 1), f(2, 2), T::default()]),
            o: T::pack([f(0, 1), f(1, 2), f(2, 0), T::default()]),
        }
    }

    #[inline(always)]
    fn of_sym(s: &Sym3) -> Self {
        let f = |v: [f64; 3]| T::pack([T::of(v[0]), T::of(v[1]), T::of(v[2]), T::default()]);
        Sym {
            d: f(s.d),
            o: f(s.o),
        }
    }

    fn get(&self) -> Mat3 {
        let (d, o) = (T::lanes(self.d), T::lanes(self.o));
        Sym3 {
            d: [d[0].get(), d[1].get(), d[2].get()],
            o: [o[0].get(), o[1].get(), o[2].get()],
        }
        .get()
    }

    /// Each rotation keeps its fourth lane in place (zero in x and in O), so it is one
    /// shuffle of one register.
    #[inline(always)]
    fn mul(&self, x: &V4<T>) -> V4<T> {
        let [x0, x1, x2, x3] = T::lanes(x.0);
        let [o0, o1, o2, o3] = T::lanes(self.o);
        let next = T::pack([x1, x2, x0, x3]);
        let after = T::pack([x2, x0, x1, x3]);
        let o_after = T::pack([o2, o0, o1, o3]);
        V4(self.d * x.0 + self.o * next + o_after * after)
    }

    fn transpose(&self) -> Self {
        *self
    }

    #[inline(always)]
    fn add_scaled(&mut self, w: T, b: &Self) {
        let w = T::splat(w);
        self.d += w * b.d;
        self.o += w * b.o;
    }
}

impl<T: Real> V4<T> {
    pub(super) fn of(v: &Vec3) -> Self {
        V4(T::pack([T::of(v.x), T::of(v.y), T::of(v.z), T::default()]))
    }

    pub(super) fn get(&self) -> Vec3 {
        let l = T::lanes(self.0);
        Vec3::new(l[0].get(), l[1].get(), l[2].get())
    }

    #[inline(always)]
    pub(super) fn add_scaled(&mut self, w: T, y: &V4<T>) {
        self.0 += T::splat(w) * y.0;
    }
}
