//! What more than one of the core's benches uses (`mod common;` in each).

use std::hint::black_box;
use std::time::Instant;

/// GB/s of a plain streaming read of `bytes` bytes (a sum with eight independent
/// accumulators, so it is not bound by the latency of one add chain), best of a few passes.
pub fn stream_read(bytes: usize) -> f64 {
    let v = vec![1.0f64; bytes / 8];
    let mut best = f64::INFINITY;
    for _ in 0..5 {
        let t = Instant::now();
        let mut acc = [0.0f64; 8];
        for c in v.chunks_exact(8) {
            for (a, x) in acc.iter_mut().zip(c) {
                *a += x;
            }
        }
        black_box(acc);
        best = best.min(t.elapsed().as_secs_f64());
    }
    bytes as f64 / best / 1e9
}
