//! What recording costs (figures in docs/record.md, "Cost"):
//!
//! ```text
//! cargo bench -p keel-server --bench record            # 1k and 10k particles, K = 60
//! cargo bench -p keel-server --bench record -- --ticks 600
//! ```
//!
//! For the cloth at 32 x 32 (1024 particles) and 100 x 100 (10 000), the same simulation is
//! ticked A/B in alternating blocks, without and with a recording (the hash, the drag record,
//! a full state every K = 60 ticks, handed to the writer thread, which writes the MCAP file);
//! the median of each is printed, with the tick thread's share of recording (hash and hand-over
//! alone, timed around `Recorder::tick`). Then the file's size per simulated minute (3600 ticks
//! of 1/60 s) from the bytes written over the run.

use std::time::{Duration, Instant};

use keel_server::record::{state_hash, Recorder};
use keel_sim::effects::{ConstantForce, MouseSpring};
use keel_sim::{Scene, Simulation, Vec3};

fn median(xs: &mut [f64]) -> f64 {
    xs.sort_by(|a, b| a.total_cmp(b));
    xs[xs.len() / 2]
}

fn arg(name: &str, default: u64) -> u64 {
    let args: Vec<String> = std::env::args().collect();
    args.windows(2)
        .find(|w| w[0] == name)
        .and_then(|w| w[1].parse().ok())
        .unwrap_or(default)
}

fn main() {
    let ticks = arg("--ticks", 360);
    let _ = keel_server::record::this_build();
    for n in [32usize, 100] {
        let scene = Scene::default_scene()
            .with_overrides(&[format!("cloth.nx={n}"), format!("cloth.ny={n}")])
            .unwrap();
        let mut sim = Simulation::new(scene).unwrap();
        let path = std::env::temp_dir().join(format!("keel-bench-record-{n}.mcap"));
        let mut rec = Recorder::start(path.to_str().unwrap(), 60, &sim, 1, false, 0, 60.0).unwrap();
        let drag = |t: u64| {
            std::iter::once(ConstantForce {
                particle: n * n - 1,
                force: Vec3::new(0.0, 1.0 + 1e-3 * t as f64, 0.0),
            })
        };
        let none = || std::iter::empty::<MouseSpring>();
        let (mut plain, mut recorded, mut hook, mut hash) = (vec![], vec![], vec![], vec![]);
        let mut t = 0u64;
        // Alternating blocks of 10 ticks, so that both see the same cloth and machine load.
        while (t as usize) < 2 * ticks as usize {
            for with in [false, true] {
                for _ in 0..10 {
                    t += 1;
                    let t0 = Instant::now();
                    sim.set_drags(drag(t), none());
                    if with {
                        rec.drags(t, drag(t), none());
                    }
                    sim.tick();
                    let t1 = Instant::now();
                    if with {
                        rec.tick(t, true, false, 0, &sim);
                    }
                    let t2 = Instant::now();
                    let total = t2.duration_since(t0).as_secs_f64();
                    if with {
                        recorded.push(total);
                        hook.push(t2.duration_since(t1).as_secs_f64());
                    } else {
                        plain.push(total);
                        // A recording needs a hash of every tick: timed here on its own.
                        let h0 = Instant::now();
                        std::hint::black_box(state_hash(sim.state()));
                        hash.push(h0.elapsed().as_secs_f64());
                        rec.tick(t, true, false, 0, &sim);
                    }
                }
            }
        }
        let dropped = rec.dropped();
        let msg = rec.stop(Duration::from_secs(60)).unwrap_or_else(|e| e);
        let bytes = std::fs::metadata(&path).map(|m| m.len()).unwrap_or(0);
        let _ = std::fs::remove_file(&path);
        let (p, r) = (median(&mut plain), median(&mut recorded));
        println!(
            "{} particles, {} ticks each: tick {:.3} ms, recorded {:.3} ms (+{:.1}%); the \
             recorder's tick-thread part {:.1} us (hash alone {:.1} us); dropped {dropped}",
            n * n,
            plain.len(),
            p * 1e3,
            r * 1e3,
            (r / p - 1.0) * 100.0,
            median(&mut hook) * 1e6,
            median(&mut hash) * 1e6,
        );
        println!(
            "  file: {bytes} bytes over {t} ticks = {:.2} MB per simulated minute at K = 60 ({msg})",
            bytes as f64 / t as f64 * 3600.0 / 1e6
        );
    }
}
