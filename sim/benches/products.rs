//! The lever "matrix-free products from the springs" of issue 16, measured before it is
//! built: the product A x of cloth-100's assembled system (after a few implicit Euler
//! steps, so the springs are stretched) as the solver computes it today, against the same
//! product computed spring by spring.
//!
//! Why a spring at a time can be cheaper: each pair block a spring writes is
//! B = a I + b u u^T, u its direction, a and b from its stiffness across and along u, its
//! damping and h (`pair_axis`, sim/src/effects/spring.rs), and it enters A four times, +B in both diagonal blocks and -B in both
//! off-diagonal ones. So A x = D' x + sum over springs of (+k at i, -k at j), with
//! k = B (x_i - x_j) = a d + b (u . d) u and D' the diagonal blocks less the springs' B (the
//! masses and the one-particle effects). One product of five values with one difference,
//! where the block rows multiply the stored six-value B twice (once in each row), and per row
//! gathers through a column and a block index.
//!
//! The rows (per size): today's `BlockMatrix::mul`; the spring-wise product with u, a, b in
//! f64 (40 bytes a spring and two u32 ends); the same with u, a, b stored in f32 (20 bytes)
//! and the arithmetic in f64; where the CPU has AVX2 and FMA, the f64 one vectorised (one
//! register a 3-vector) on vectors of four lanes a particle. Each row: ns per product
//! (median and range of 7 passes, the rows taking turns in each), the bytes it reads
//! (matrix data, indices and the vectors, each once), its GB/s, and beside it the streaming
//! read of the same bytes (a sum with eight accumulators). Each spring-wise product is
//! checked against today's before it is timed.
//!
//! This is a measurement, not the solver's product: the assembly, the two-thread split,
//! the constraints' filter and the multigrid's level 0 would all have to change with it
//! (docs/performance.md, "matrix-free products, measured").
//!
//! cargo bench -p keel-sim --bench products [-- FILTER]   (FILTER: a size, e.g. 316x316)
//! KEEL_BENCH_PASSES=N sets the passes a row times (7; 1 for callgrind).

use std::hint::black_box;
use std::time::Instant;

use keel_sim::matrix::{BlockMatrix, Sym3};
use keel_sim::{Scene, Simulation};
use nalgebra::Vector3;

mod common;
use common::stream_read;

type Vec3 = Vector3<f64>;

/// One way of computing y = A x, into its argument.
type Product<'a> = Box<dyn FnMut(&mut Vec<Vec3>) + 'a>;

/// Spring-wise storage of A's pairs, u, a, b in f64 or f32.
struct Springs<T> {
    ends: Vec<[u32; 2]>,
    axis: Vec<[T; 5]>,
    /// The diagonal blocks less the pairs' B.
    diag: Vec<Sym3>,
    /// Per particle i, the end of the springs whose lower end is i.
    row_end: Vec<u32>,
}

/// B = a I + b u u^T from its eigen-decomposition: two equal eigenvalues a and one a + b
/// along u. None when B is not of that form (to 1e-9 of its size).
fn factor(b: &Sym3) -> Option<(Vec3, f64, f64)> {
    let m = b.get();
    let e = m.symmetric_eigen();
    let l = e.eigenvalues;
    // The odd one out: the eigenvalue farthest from the mean of the other two.
    let k = (0..3)
        .max_by(|&p, &q| {
            let off = |r: usize| {
                let (s, t) = ((r + 1) % 3, (r + 2) % 3);
                (l[r] - 0.5 * (l[s] + l[t])).abs()
            };
            off(p).total_cmp(&off(q))
        })
        .unwrap();
    let (s, t) = ((k + 1) % 3, (k + 2) % 3);
    let a = 0.5 * (l[s] + l[t]);
    let bb = l[k] - a;
    let u: Vec3 = e.eigenvectors.column(k).into();
    let rebuilt = nalgebra::Matrix3::identity() * a + u * u.transpose() * bb;
    ((rebuilt - m).abs().max() <= 1e-9 * m.abs().max().max(1e-300)).then_some((u, a, bb))
}

fn springs_of<T: Copy>(m: &BlockMatrix, to: impl Fn(f64) -> T) -> Springs<T> {
    let (rows, cols, index, blocks) = (m.row_start(), m.cols(), m.block_index(), m.stored_blocks());
    let n = m.dim();
    let mut diag: Vec<Sym3> = (0..n).map(|i| blocks[i]).collect();
    let (mut ends, mut axis, mut row_end) = (Vec::new(), Vec::new(), Vec::new());
    for i in 0..n {
        for k in rows[i] as usize..rows[i + 1] as usize {
            let j = cols[k] as usize;
            if j <= i {
                continue;
            }
            let b = &blocks[index[k] as usize];
            let (u, a, bb) = factor(b)
                .unwrap_or_else(|| panic!("pair ({i}, {j}): its block {b:?} is not a I + b u u^T"));
            for p in [i, j] {
                for c in 0..3 {
                    diag[p].d[c] -= b.d[c];
                    diag[p].o[c] -= b.o[c];
                }
            }
            ends.push([i as u32, j as u32]);
            axis.push([to(u.x), to(u.y), to(u.z), to(a), to(bb)]);
        }
        row_end.push(ends.len() as u32);
    }
    Springs {
        ends,
        axis,
        diag,
        row_end,
    }
}

/// y = A x spring by spring; `f` widens a stored value to f64. The springs are in the
/// order of their lower end i (the matrix's row order), and row i's sum is kept in a
/// register: added to y_i through memory spring after spring, the adds were a chain of
/// store-to-load round trips (0.87x the block rows' time at 100 x 100 that way, tried).
#[inline(always)]
fn spring_mul<T: Copy>(s: &Springs<T>, f: impl Fn(T) -> f64, x: &[Vec3], y: &mut [Vec3]) {
    for ((yi, d), xi) in y.iter_mut().zip(&s.diag).zip(x) {
        *yi = d.mul(xi);
    }
    let mut k0 = 0;
    for i in 0..x.len() {
        let k1 = s.row_end[i] as usize;
        let xi = x[i];
        let mut acc = Vec3::zeros();
        for (&[_, j], ax) in s.ends[k0..k1].iter().zip(&s.axis[k0..k1]) {
            let j = j as usize;
            let u = Vec3::new(f(ax[0]), f(ax[1]), f(ax[2]));
            let d = xi - x[j];
            let k = d * f(ax[3]) + u * (f(ax[4]) * u.dot(&d));
            acc += k;
            y[j] -= k;
        }
        y[i] += acc;
        k0 = k1;
    }
}

#[inline(never)]
fn spring_mul_f64(s: &Springs<f64>, x: &[Vec3], y: &mut [Vec3]) {
    spring_mul(s, |v| v, x, y);
}

#[inline(never)]
fn spring_mul_f32(s: &Springs<f32>, x: &[Vec3], y: &mut [Vec3]) {
    spring_mul(s, f64::from, x, y);
}

/// That `s` holds what [`spring_mul_avx2`]'s unchecked accesses rely on.
#[cfg(target_arch = "x86_64")]
fn check_springs<T>(s: &Springs<T>) {
    let n = s.diag.len();
    assert!(s.axis.len() == s.ends.len() && s.row_end.len() == n);
    assert!(s
        .ends
        .iter()
        .all(|&[i, j]| (i as usize) < n && (j as usize) < n));
    assert!(s.row_end.windows(2).all(|w| w[0] <= w[1]));
    assert!(s.row_end.last().is_none_or(|&e| e as usize == s.ends.len()));
}

/// The f64 spring-wise product with AVX2 and FMA, on vectors of four lanes a particle
/// (x, y, z, 0): one 4-lane register (unaligned loads and stores) a particle's x or y. With 3-value vectors and 4-lane
/// accesses the same loop was no faster than the scalar one (27.6 against 29.3 us at
/// 32 x 32, 271 against 231 us at 100 x 100, tried): a 4-lane store to y_j covers y_j+1's
/// first value, and a later load of y_j+1 cannot take its value from that store.
/// `wide` holds per spring (u_x, u_y, u_z, a), `s.axis[k][4]` its b.
///
/// # Safety
/// The CPU has AVX2 and FMA, and `s` is as [`springs_of`] builds it: every spring's ends
/// below the particle count, `row_end` ascending up to the spring count, one axis a
/// spring (the accesses are unchecked; [`check_springs`] checks this once).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline(never)]
unsafe fn spring_mul_avx2(s: &Springs<f64>, wide: &[[f64; 4]], x: &[[f64; 4]], y: &mut [[f64; 4]]) {
    use std::arch::x86_64::*;
    let n = s.diag.len();
    assert!(x.len() == n && y.len() == n && wide.len() == s.ends.len());
    for ((yi, d), xi) in y.iter_mut().zip(&s.diag).zip(x) {
        let v = d.mul(&Vec3::new(xi[0], xi[1], xi[2]));
        *yi = [v.x, v.y, v.z, 0.0];
    }
    let (xp, yp) = (x.as_ptr().cast::<f64>(), y.as_mut_ptr().cast::<f64>());
    let keep3 = _mm256_castsi256_pd(_mm256_setr_epi64x(-1, -1, -1, 0));
    let mut k0 = 0;
    for i in 0..n {
        let k1 = s.row_end[i] as usize;
        // SAFETY: every end is < n, so each access at 4 j is inside x and y.
        unsafe {
            let xi = _mm256_loadu_pd(xp.add(4 * i));
            let mut acc = _mm256_setzero_pd();
            for k in k0..k1 {
                let j = s.ends.get_unchecked(k)[1] as usize;
                let ax = _mm256_loadu_pd(wide.get_unchecked(k).as_ptr());
                // The fourth lanes of x are zero, so is d's.
                let d = _mm256_sub_pd(xi, _mm256_loadu_pd(xp.add(4 * j)));
                // u . d: the fourth lane of ax is a, of d zero.
                let m = _mm256_mul_pd(ax, d);
                let h = _mm_add_pd(_mm256_castpd256_pd128(m), _mm256_extractf128_pd::<1>(m));
                let dot = _mm_add_sd(h, _mm_unpackhi_pd(h, h));
                let b = _mm_load_sd(&s.axis.get_unchecked(k)[4]);
                let sb = _mm256_broadcastsd_pd(_mm_mul_sd(dot, b));
                let a = _mm256_permute4x64_pd::<0b1111_1111>(ax);
                // k = a d + (b u . d) u, its fourth lane (sb a) masked off.
                let kv = _mm256_and_pd(_mm256_fmadd_pd(sb, ax, _mm256_mul_pd(a, d)), keep3);
                acc = _mm256_add_pd(acc, kv);
                let yj = yp.add(4 * j);
                _mm256_storeu_pd(yj, _mm256_sub_pd(_mm256_loadu_pd(yj), kv));
            }
            let yi = yp.add(4 * i);
            _mm256_storeu_pd(yi, _mm256_add_pd(_mm256_loadu_pd(yi), acc));
        }
        k0 = k1;
    }
}

#[inline(never)]
fn csr_mul(m: &BlockMatrix, x: &[Vec3], y: &mut [Vec3]) {
    m.mul(x, y);
}

fn max_rel_diff(a: &[Vec3], b: &[Vec3]) -> f64 {
    let scale = a.iter().map(|v| v.amax()).fold(0.0, f64::max);
    a.iter()
        .zip(b)
        .map(|(p, q)| (p - q).amax())
        .fold(0.0, f64::max)
        / scale
}

fn main() {
    let filter: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| !a.starts_with('-'))
        .collect();
    let passes: usize = std::env::var("KEEL_BENCH_PASSES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(7);
    println!("| size | springs | product | ns, median (range) | bytes | GB/s | streaming read GB/s | of the read |");
    println!("| --- | --- | --- | --- | --- | --- | --- | --- |");
    for side in [32usize, 100, 316] {
        let label = format!("{side}x{side}");
        if !filter.is_empty() && !filter.iter().any(|f| label.contains(f.as_str())) {
            continue;
        }
        let path = format!("{}/../scenes/cloth-100.toml", env!("CARGO_MANIFEST_DIR"));
        let sets = [
            format!("cloth.nx={side}"),
            format!("cloth.ny={side}"),
            "solver.threads=1".to_string(),
        ];
        let scene = Scene::from_file(path.as_ref())
            .and_then(|s| s.with_overrides(&sets))
            .unwrap_or_else(|e| panic!("{e}"));
        let mut sim = Simulation::new(scene).unwrap_or_else(|e| panic!("{e}"));
        for _ in 0..5 {
            let r = sim.step();
            assert!(r.converged, "cloth-100 at {label}: a step did not converge");
        }
        let m = sim.matrix();
        let n = m.dim();
        let s64 = springs_of(m, |v| v);
        let s32 = springs_of(m, |v| v as f32);
        let x: Vec<Vec3> = (0..n)
            .map(|i| {
                let t = i as f64;
                Vec3::new((0.37 * t).sin(), (0.11 * t).cos(), 0.5 - (0.07 * t).sin())
            })
            .collect();
        let mut want = vec![Vec3::zeros(); n];
        csr_mul(m, &x, &mut want);
        let mut y = vec![Vec3::zeros(); n];
        spring_mul_f64(&s64, &x, &mut y);
        let e64 = max_rel_diff(&want, &y);
        assert!(
            e64 <= 1e-12,
            "{label}: the f64 spring-wise product is off by {e64:e}"
        );
        spring_mul_f32(&s32, &x, &mut y);
        let e32 = max_rel_diff(&want, &y);
        assert!(
            e32 <= 1e-6,
            "{label}: the f32 spring-wise product is off by {e32:e}"
        );
        let springs = s64.ends.len();
        let v = std::mem::size_of::<Vec3>();
        // Per spring its ends and axis values, and x_i, x_j, y_i, y_j (from cache at best,
        // counted once per particle below); per particle D' (48 bytes), x and y.
        let spring_bytes = |value: usize| springs * (8 + 5 * value) + n * (48 + 2 * v);
        #[cfg_attr(not(target_arch = "x86_64"), allow(unused_mut))]
        let mut rows: Vec<(&str, usize, Product)> = vec![
            (
                "block rows (today)",
                m.mul_bytes(),
                Box::new(|y| csr_mul(m, &x, y)),
            ),
            (
                "springs, f64",
                spring_bytes(8),
                Box::new(|y| spring_mul_f64(&s64, &x, y)),
            ),
            (
                "springs, f32 values",
                spring_bytes(4),
                Box::new(|y| spring_mul_f32(&s32, &x, y)),
            ),
        ];
        // The AVX2 row: x and y in four lanes a particle (see `spring_mul_avx2`), (u, a) in
        // one 4-lane record a spring.
        #[cfg(target_arch = "x86_64")]
        if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
            let wide: Vec<[f64; 4]> = s64.axis.iter().map(|a| [a[0], a[1], a[2], a[3]]).collect();
            let x4: Vec<[f64; 4]> = x.iter().map(|v| [v.x, v.y, v.z, 0.0]).collect();
            let mut y4 = vec![[0.0; 4]; n];
            check_springs(&s64);
            // SAFETY: AVX2 and FMA are present, and `check_springs` passed.
            unsafe { spring_mul_avx2(&s64, &wide, &x4, &mut y4) };
            let y3: Vec<Vec3> = y4.iter().map(|v| Vec3::new(v[0], v[1], v[2])).collect();
            let e = max_rel_diff(&want, &y3);
            assert!(
                e <= 1e-12,
                "{label}: the AVX2 spring-wise product is off by {e:e}"
            );
            println!("<!-- {label}: largest relative difference of AVX2's from the block rows: {e:.1e} -->");
            let s = &s64;
            // Per spring its ends, (u, a) and b; per particle D' and four-lane x and y.
            let bytes = springs * (8 + 40) + n * (48 + 64);
            rows.push((
                "springs, f64, AVX2, 4-lane vectors",
                bytes,
                // SAFETY: as above.
                Box::new(move |_| unsafe { spring_mul_avx2(s, &wide, &x4, &mut y4) }),
            ));
        }
        let reps = (2_000_000 / n).max(1);
        // The rows take turns within each pass, so a change of the machine's speed during
        // the run falls on all of them alike.
        let mut times: Vec<Vec<f64>> = vec![Vec::new(); rows.len()];
        for _ in 0..passes {
            for ((_, _, f), t) in rows.iter_mut().zip(times.iter_mut()) {
                let start = Instant::now();
                for _ in 0..reps {
                    f(&mut y);
                    black_box(&mut y);
                }
                t.push(start.elapsed().as_secs_f64() / reps as f64 * 1e9);
            }
        }
        for ((name, bytes, _), t) in rows.iter().zip(times.iter_mut()) {
            t.sort_by(f64::total_cmp);
            let ns = t[t.len() / 2];
            let gbs = *bytes as f64 / ns;
            let read = stream_read(*bytes);
            println!(
                "| {label} | {springs} | {name} | {ns:.0} ({:.0}-{:.0}) | {bytes} | {gbs:.1} | {read:.1} | {:.2} |",
                t[0],
                t[t.len() - 1],
                ns * read / *bytes as f64
            );
        }
        println!("<!-- {label}: largest relative difference from the block rows: f64 {e64:.1e}, f32 {e32:.1e} -->");
    }
}
