//! Writing the state, the scene and the stats into shared memory, and waking the subscribers.
//!
//! The state is written straight into the loaned sample (one pass over the particles, no
//! intermediate buffer), never with a non-finite value, and not at all while nobody
//! subscribes: it is then marked stale and written as soon as someone does.

use std::mem::MaybeUninit;
use std::time::{SystemTime, UNIX_EPOCH};

use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use keel_proto::services::update;
use keel_proto::{Particle, StateHeader, Stats};

use super::budget::Accuracy;
use super::ports::Ports;
use super::topology::Topology;
use keel_sim::{Simulation, Vec3};

/// What the header of the next state sample says besides the simulation's own counters.
#[derive(Clone, Copy, Debug)]
pub struct Counters {
    pub tick: u64,
    pub generation: u64,
    pub paused: bool,
    /// What the step that made the state achieved.
    pub accuracy: Accuracy,
}

pub struct Publisher {
    /// The simulation changed since the state was last published.
    pub state_stale: bool,
    /// States not published because they were not finite (should stay 0: the core refuses
    /// such steps).
    pub refused_states: u64,
}

impl Publisher {
    pub fn new() -> Self {
        Publisher {
            state_stale: true,
            refused_states: 0,
        }
    }

    /// Lets new subscribers connect (and get the history) even while nothing is published.
    pub fn update_connections(&self, ports: &Ports) {
        let _ = ports.state.update_connections();
        let _ = ports.scene.update_connections();
        let _ = ports.stats.update_connections();
    }

    /// Publishes the state if it is stale, whether or not anybody subscribes yet: the service
    /// keeps the last sample as history, and a subscriber that joins late must get the
    /// current state first, not the one from when the previous subscriber left. Returns true
    /// if sent.
    pub fn state(&mut self, ports: &Ports, sim: &Simulation, c: Counters) -> bool {
        if !self.state_stale {
            return false;
        }
        let s = sim.state();
        let n = s.len();
        let Ok(mut sample) = ports.state.loan_slice_uninit(n) else {
            return false;
        };
        *sample.user_header_mut() = StateHeader {
            tick: c.tick,
            steps: sim.steps(),
            sim_time: sim.time(),
            generation: c.generation,
            particle_count: n as u64,
            sent_unix_ns: unix_ns(),
            paused: c.paused as u32,
            substeps: c.accuracy.substeps,
            error_estimate: c.accuracy.error_estimate,
            budget_limited: c.accuracy.budget_limited as u32,
            _reserved: 0,
        };
        // The core already refuses non-finite steps; this is the last line before the wire,
        // checked in the same pass as the copy.
        let finite = write_particles(sample.payload_mut(), &s.x, &s.v);
        // SAFETY: write_particles wrote every element: the slice has n = x.len() = v.len().
        let sample = unsafe { sample.assume_init() };
        if !finite {
            // Dropping the loan returns it unsent.
            self.refused_states += 1;
            return false;
        }
        if sample.send().is_err() {
            return false;
        }
        self.state_stale = false;
        let _ = ports
            .updates
            .notify_with_custom_event_id(EventId::new(update::STATE));
        true
    }

    /// Publishes the topology (at start and after each load), whoever listens: it is kept as
    /// history for late joiners.
    pub fn scene(&self, ports: &Ports, t: &Topology) {
        let Ok(mut sample) = ports.scene.loan_slice_uninit(t.items.len()) else {
            eprintln!("keel-server: cannot loan a scene sample");
            return;
        };
        *sample.user_header_mut() = t.header;
        let sample = sample.write_from_slice(&t.items);
        if sample.send().is_ok() {
            let _ = ports
                .updates
                .notify_with_custom_event_id(EventId::new(update::SCENE));
        }
    }

    pub fn stats(&self, ports: &Ports, stats: &Stats) {
        if ports.stats.send_copy(*stats).is_ok() {
            let _ = ports
                .updates
                .notify_with_custom_event_id(EventId::new(update::STATS));
        }
    }

    /// Tells the clients the server is going away (they would notice anyway, later).
    pub fn bye(&self, ports: &Ports) {
        let _ = ports
            .updates
            .notify_with_custom_event_id(EventId::new(update::BYE));
    }
}

/// Writes particle i = (x[i], v[i]) into `dst[i]` for every i, and returns whether every value
/// is finite (the copy is made either way; the caller drops a sample with a non-finite value).
///
/// The core keeps positions and velocities in two arrays and the wire interleaves them, so
/// this is not a memcpy. On x86-64 with AVX (detected at run time: the build targets baseline
/// x86-64) two particles, twelve values, are three 4-lane stores, each a blend of two loads
/// (or broadcasts) of the sources: (x0 x1 x2 v0) (v1 v2 x3 x4) (x5 v3 v4 v5). An odd last
/// particle is written on its own. The check is branch-free: c - c is +0 for a finite c and
/// NaN otherwise, OR-ed into three masks read once at the end. Measured in `cargo bench -p
/// keel-tests --bench ipc -- publish` (docs/performance.md, "Publishing the state"): the
/// publish at 10k particles went from a median 2.3x a memcpy of its bytes to 1.6x.
pub fn write_particles(dst: &mut [MaybeUninit<Particle>], x: &[Vec3], v: &[Vec3]) -> bool {
    assert!(
        dst.len() == x.len() && x.len() == v.len(),
        "write_particles: {} slots for {} positions and {} velocities",
        dst.len(),
        x.len(),
        v.len()
    );
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx") {
        // SAFETY: AVX is present (checked above); the lengths agree (asserted above).
        return unsafe { write_particles_avx(dst, x, v) };
    }
    write_particles_plain(dst, x, v)
}

/// [`write_particles`] one particle at a time (any target). c * 0 is 0 for a finite c and NaN
/// otherwise, so the sum is NaN exactly when some value is not finite.
pub fn write_particles_plain(dst: &mut [MaybeUninit<Particle>], x: &[Vec3], v: &[Vec3]) -> bool {
    let mut bad = 0.0;
    for (d, (x, v)) in dst.iter_mut().zip(x.iter().zip(v)) {
        bad += (x.x * 0.0 + x.y * 0.0 + x.z * 0.0) + (v.x * 0.0 + v.y * 0.0 + v.z * 0.0);
        d.write(Particle {
            position: [x.x, x.y, x.z],
            velocity: [v.x, v.y, v.z],
        });
    }
    bad == 0.0
}

/// [`write_particles`] with AVX's 4-lane loads and stores.
///
/// # Safety
/// The CPU has AVX, and `dst`, `x` and `v` have the same length.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
pub unsafe fn write_particles_avx(
    dst: &mut [MaybeUninit<Particle>],
    x: &[Vec3],
    v: &[Vec3],
) -> bool {
    use std::arch::x86_64::*;
    let n = dst.len();
    // Particle is #[repr(C)] of six f64 and Vec3 is three contiguous f64: both are plain
    // arrays of f64 here.
    let d = dst.as_mut_ptr().cast::<f64>();
    let xs = x.as_ptr().cast::<f64>();
    let vs = v.as_ptr().cast::<f64>();
    let (mut bad0, mut bad1, mut bad2) = (
        _mm256_setzero_pd(),
        _mm256_setzero_pd(),
        _mm256_setzero_pd(),
    );
    let pairs = n / 2;
    for j in 0..pairs {
        // SAFETY: pair j reads x and v at 6j..6j+6 and writes d at 12j..12j+12, inside
        // for j < n / 2 (the caller's lengths).
        unsafe {
            let (x, v, d) = (xs.add(6 * j), vs.add(6 * j), d.add(12 * j));
            // (x0 x1 x2 v0) (v1 v2 x3 x4) (x5 v3 v4 v5)
            let s0 = _mm256_blend_pd::<0b1000>(_mm256_loadu_pd(x), _mm256_broadcast_sd(&*v));
            let s1 =
                _mm256_blend_pd::<0b1100>(_mm256_loadu_pd(v.add(1)), _mm256_loadu_pd(x.add(1)));
            let s2 = _mm256_blend_pd::<0b0001>(
                _mm256_loadu_pd(v.add(2)),
                _mm256_broadcast_sd(&*x.add(5)),
            );
            _mm256_storeu_pd(d, s0);
            _mm256_storeu_pd(d.add(4), s1);
            _mm256_storeu_pd(d.add(8), s2);
            // c - c is +0 for a finite c and NaN otherwise: the OR of the bits is 0 exactly
            // when all twelve values are finite.
            bad0 = _mm256_or_pd(bad0, _mm256_sub_pd(s0, s0));
            bad1 = _mm256_or_pd(bad1, _mm256_sub_pd(s1, s1));
            bad2 = _mm256_or_pd(bad2, _mm256_sub_pd(s2, s2));
        }
    }
    let bad = _mm256_or_pd(bad0, _mm256_or_pd(bad1, bad2));
    let finite = _mm256_movemask_pd(_mm256_cmp_pd::<_CMP_NEQ_UQ>(bad, _mm256_setzero_pd())) == 0;
    let last = 2 * pairs;
    let tail = write_particles_plain(&mut dst[last..], &x[last..], &v[last..]);
    finite && tail
}

impl Default for Publisher {
    fn default() -> Self {
        Self::new()
    }
}

pub fn unix_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A way of writing the state: [`write_particles`]'s signature.
    type Writer = fn(&mut [MaybeUninit<Particle>], &[Vec3], &[Vec3]) -> bool;

    /// Particles whose every value is distinct, so a value written to the wrong slot shows.
    fn arrays(n: usize) -> (Vec<Vec3>, Vec<Vec3>) {
        let x = (0..n)
            .map(|i| Vec3::new(i as f64 + 0.125, -(i as f64) - 0.25, 1e3 * i as f64 + 0.5))
            .collect();
        let v = (0..n)
            .map(|i| Vec3::new(-1e-3 * i as f64 - 1.0, 7.0 * i as f64 + 2.0, 0.5 - i as f64))
            .collect();
        (x, v)
    }

    /// Every way of writing: the one `state` uses, the plain one, and AVX's where it runs.
    fn writers() -> Vec<(&'static str, Writer)> {
        let mut w: Vec<(&'static str, Writer)> = vec![
            ("dispatch", write_particles),
            ("plain", write_particles_plain),
        ];
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx") {
            fn avx(d: &mut [MaybeUninit<Particle>], x: &[Vec3], v: &[Vec3]) -> bool {
                // SAFETY: AVX was detected; the callers pass equal lengths.
                unsafe { write_particles_avx(d, x, v) }
            }
            w.push(("avx", avx));
        } else {
            eprintln!("write_particles_avx not tested: this CPU has no AVX");
        }
        w
    }

    fn write(f: Writer, x: &[Vec3], v: &[Vec3]) -> (bool, Vec<Particle>) {
        // One slot more than needed, filled with a marker, to see that nothing is written
        // past the end.
        let marker = Particle {
            position: [-7.0; 3],
            velocity: [-7.0; 3],
        };
        let mut dst = vec![MaybeUninit::new(marker); x.len() + 1];
        let ok = f(&mut dst[..x.len()], x, v);
        // SAFETY: every slot was initialised with the marker, then overwritten.
        let out: Vec<Particle> = dst.iter().map(|p| unsafe { p.assume_init() }).collect();
        assert_eq!(out[x.len()], marker, "a write past the end");
        (ok, out[..x.len()].to_vec())
    }

    #[test]
    fn every_writer_interleaves_positions_and_velocities_exactly() {
        for (name, f) in writers() {
            for n in [0, 1, 2, 3, 4, 5, 8, 31, 1024] {
                let (x, v) = arrays(n);
                let (ok, out) = write(f, &x, &v);
                assert!(ok, "{name}, n = {n}: finite values reported bad");
                for i in 0..n {
                    assert_eq!(
                        out[i].position,
                        [x[i].x, x[i].y, x[i].z],
                        "{name}, n = {n}, i = {i}"
                    );
                    assert_eq!(
                        out[i].velocity,
                        [v[i].x, v[i].y, v[i].z],
                        "{name}, n = {n}, i = {i}"
                    );
                }
            }
        }
    }

    /// [`arrays`] with value `c` of particle `i` (0-2 its position, 3-5 its velocity) set to
    /// `value`.
    fn with_value(n: usize, i: usize, c: usize, value: f64) -> (Vec<Vec3>, Vec<Vec3>) {
        let (mut x, mut v) = arrays(n);
        if c < 3 {
            x[i][c] = value;
        } else {
            v[i][c - 3] = value;
        }
        (x, v)
    }

    #[test]
    fn every_writer_reports_a_nan_or_an_infinity_in_any_value_of_any_particle() {
        let extremes = [f64::MAX, -f64::MAX, f64::MIN_POSITIVE, 5e-324, -0.0];
        for (name, f) in writers() {
            for n in [1, 2, 3, 5, 9] {
                for i in 0..n {
                    for c in 0..6 {
                        for bad in [f64::NAN, -f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
                            let (x, v) = with_value(n, i, c, bad);
                            let (ok, _) = write(f, &x, &v);
                            assert!(
                                !ok,
                                "{name}: {bad} at particle {i} of {n}, value {c} not seen"
                            );
                        }
                        // The largest, the smallest and a negative zero are finite.
                        for good in extremes {
                            let (x, v) = with_value(n, i, c, good);
                            let (ok, _) = write(f, &x, &v);
                            assert!(ok, "{name}: {good:e} at particle {i} of {n} reported bad");
                        }
                    }
                }
            }
        }
    }

    #[test]
    #[should_panic(expected = "2 slots for 3 positions")]
    fn unequal_lengths_are_refused() {
        let (x, v) = arrays(3);
        let mut dst = vec![MaybeUninit::new(Particle::default()); 2];
        write_particles(&mut dst, &x, &v);
    }
}
