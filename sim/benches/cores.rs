//! What a second core gives this machine, for deciding how `solver.threads = 2` may split a
//! step (docs/performance.md, "Threads"):
//!
//! - the round trip of a value between two threads through two atomics (each spins on the
//!   other's): what a handoff between the threads of a wavefront costs, once each way;
//! - a streaming read (a sum of f64 with eight accumulators) of one buffer by one thread,
//!   and by two threads at once, each reading its half, at sizes inside the L2, about a
//!   cloth-100 CG iteration at 10k particles (27 MB) and at 100k (268 MB): how much more
//!   bandwidth two cores get than one;
//! - a dependent-multiply loop on one thread and on two at once: whether the two cores
//!   compute independently;
//! - a clock read (`Instant::now` and a difference): what the step's stopwatch costs
//!   (sim/src/clock.rs).
//!
//! Both threads are started once and meet at a barrier per round, so no thread start is
//! timed. cargo bench -p keel-sim --bench cores

use std::hint::black_box;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Barrier;
use std::time::Instant;

#[repr(align(128))]
struct Line(AtomicU64);

fn round_trip(rounds: u64) -> f64 {
    let (ping, pong) = (Line(AtomicU64::new(0)), Line(AtomicU64::new(0)));
    let mut ns = 0.0;
    std::thread::scope(|s| {
        s.spawn(|| {
            for i in 1..=rounds {
                while ping.0.load(Ordering::Acquire) < i {
                    std::hint::spin_loop();
                }
                pong.0.store(i, Ordering::Release);
            }
        });
        let t = Instant::now();
        for i in 1..=rounds {
            ping.0.store(i, Ordering::Release);
            while pong.0.load(Ordering::Acquire) < i {
                std::hint::spin_loop();
            }
        }
        ns = t.elapsed().as_secs_f64() * 1e9 / rounds as f64;
    });
    ns
}

fn sum(v: &[f64]) -> f64 {
    let mut acc = [0.0f64; 8];
    for c in v.chunks_exact(8) {
        for (a, x) in acc.iter_mut().zip(c) {
            *a += x;
        }
    }
    acc.iter().sum()
}

/// Reading `bytes` bytes `passes` times: GB/s by one thread, by two (each its half, both
/// done), and each of the two threads' own GB/s on its half (the spawned thread second):
/// whether one of the two cores is the slower one. Best of five rounds each.
fn read(bytes: usize, passes: usize) -> (f64, f64, [f64; 2]) {
    let v = vec![1.0f64; bytes / 8];
    let (lo, hi) = v.split_at(v.len() / 2);
    let total = (bytes * passes) as f64;
    let one = (0..5)
        .map(|_| {
            let t = Instant::now();
            for _ in 0..passes {
                black_box(sum(black_box(&v)));
            }
            total / t.elapsed().as_secs_f64() / 1e9
        })
        .fold(0.0, f64::max);
    let barrier = Barrier::new(2);
    let (mut two, mut each) = (0.0f64, [0.0f64; 2]);
    let theirs = AtomicU64::new(u64::MAX);
    std::thread::scope(|s| {
        s.spawn(|| {
            for _ in 0..5 {
                barrier.wait();
                let t = Instant::now();
                for _ in 0..passes {
                    black_box(sum(black_box(hi)));
                }
                theirs.fetch_min(t.elapsed().as_nanos() as u64, Ordering::Relaxed);
                barrier.wait();
            }
        });
        let mut mine = 0.0f64;
        for _ in 0..5 {
            barrier.wait();
            let t = Instant::now();
            for _ in 0..passes {
                black_box(sum(black_box(lo)));
            }
            mine = mine.max(total / 2.0 / t.elapsed().as_secs_f64() / 1e9);
            barrier.wait();
            two = two.max(total / t.elapsed().as_secs_f64() / 1e9);
        }
        each[0] = mine;
    });
    each[1] = total / 2.0 / (theirs.load(Ordering::Relaxed) as f64 * 1e-9) / 1e9;
    (one, two, each)
}

fn spin_multiply(n: u64) -> f64 {
    let (mut a, b) = (1.0f64, black_box(1.000_000_1f64));
    for _ in 0..n {
        a = a * b + 1e-9;
    }
    a
}

/// Seconds for `n` dependent multiply-adds on one thread, and on each of two at once.
fn compute(n: u64) -> (f64, f64) {
    let t = Instant::now();
    black_box(spin_multiply(n));
    let one = t.elapsed().as_secs_f64();
    let barrier = Barrier::new(2);
    let mut two = 0.0;
    std::thread::scope(|s| {
        s.spawn(|| {
            barrier.wait();
            black_box(spin_multiply(n));
        });
        barrier.wait();
        let t = Instant::now();
        black_box(spin_multiply(n));
        two = t.elapsed().as_secs_f64();
    });
    (one, two)
}

fn main() {
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    println!(
        "## What a second core gives (load average {})",
        load.split_whitespace()
            .take(3)
            .collect::<Vec<_>>()
            .join(" ")
    );
    let mut trips: Vec<f64> = (0..5).map(|_| round_trip(200_000)).collect();
    trips.sort_by(f64::total_cmp);
    println!(
        "round trip between two threads: median {:.0} ns (min {:.0}, max {:.0}; a handoff one way is about half)",
        trips[2], trips[0], trips[4]
    );
    println!(
        "| buffer | one thread GB/s | two threads GB/s | ratio | the first thread's half GB/s (best) | the spawned thread's half GB/s (best) |"
    );
    println!("| --- | --- | --- | --- | --- | --- |");
    for (mb, passes) in [(2.7f64, 200), (27.0, 20), (268.0, 3)] {
        let (one, two, each) = read((mb * 1e6) as usize / 64 * 64, passes);
        println!(
            "| {mb} MB | {one:.1} | {two:.1} | {:.2} | {:.1} | {:.1} |",
            two / one,
            each[0],
            each[1]
        );
    }
    // What a step's stopwatch costs a read (sim/src/clock.rs): Instant::now and the
    // difference from the last read, median of five rounds.
    let mut clock: Vec<f64> = (0..5)
        .map(|_| {
            let n = 2_000_000u32;
            let t = Instant::now();
            let mut last = Instant::now();
            let mut total = std::time::Duration::ZERO;
            for _ in 0..n {
                let now = Instant::now();
                total += now - last;
                last = now;
            }
            black_box(total);
            t.elapsed().as_secs_f64() * 1e9 / f64::from(n)
        })
        .collect();
    clock.sort_by(f64::total_cmp);
    println!(
        "a clock read (Instant::now and a difference): median {:.1} ns (min {:.1}, max {:.1})",
        clock[2], clock[0], clock[4]
    );
    let (one, two) = compute(300_000_000);
    println!(
        "dependent multiply-adds: {one:.3} s on one thread, {two:.3} s each on two at once (ratio {:.2})",
        two / one
    );
}
