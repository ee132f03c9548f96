//! Recording adds no allocation to the steady-state tick: the hash, the drag record and the
//! full state every K ticks (into a buffer of the preallocated pool) handed to the writer
//! thread. Counted by a global allocator on this (the tick's) thread only: the writer thread
//! encodes and writes, and allocates as it likes.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use keel_server::record::Recorder;
use keel_sim::effects::{ConstantForce, MouseSpring};
use keel_sim::{Scene, Simulation, Vec3};

struct Counting;

thread_local! {
    static COUNTING: Cell<bool> = const { Cell::new(false) };
    static ALLOCS: Cell<usize> = const { Cell::new(0) };
}

fn note() {
    // try_with: the thread-locals may be gone while a thread ends.
    let _ = COUNTING.try_with(|c| {
        if c.get() {
            let _ = ALLOCS.try_with(|a| a.set(a.get() + 1));
        }
    });
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        note();
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        note();
        unsafe { System.realloc(p, l, n) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn a_recorded_tick_allocates_nothing_on_the_tick_thread() {
    let path =
        std::env::temp_dir().join(format!("keel-record-no-alloc-{}.mcap", std::process::id()));
    let scene = Scene::default_scene()
        .with_overrides(&["cloth.nx=8".into(), "cloth.ny=8".into()])
        .unwrap();
    let mut sim = Simulation::new(scene).unwrap();
    // As `keel-server run` does at start-up: the executable is hashed before any tick.
    let _ = keel_server::record::this_build();
    // K = 3: full states often, so that the pool is exercised.
    let mut rec =
        Recorder::start(path.to_str().unwrap(), 3, &sim, 1, false, 0, 60.0).expect("recording");
    let forces = |t: u64| {
        std::iter::once(ConstantForce {
            particle: 5,
            force: Vec3::new(0.1 * t as f64, 1.0, 0.0),
        })
    };
    let springs = |_t: u64| {
        std::iter::once(MouseSpring {
            particle: 7,
            target: Vec3::new(0.0, 0.5, 0.0),
            stiffness: 100.0,
            max_force: 10.0,
        })
    };
    let tick = |sim: &mut Simulation, rec: &mut Recorder, t: u64| {
        sim.set_drags(forces(t), springs(t));
        rec.ended(0, 0);
        rec.drags(t, forces(t), springs(t));
        sim.tick();
        rec.tick(t, true, false, 0, sim);
    };
    for t in 1..=30 {
        tick(&mut sim, &mut rec, t);
        // The writer keeps up with a tick of this size: let it, so that no record drops.
        std::thread::sleep(std::time::Duration::from_millis(2));
    }
    COUNTING.with(|c| c.set(true));
    for t in 31..=90 {
        tick(&mut sim, &mut rec, t);
        COUNTING.with(|c| c.set(false));
        std::thread::sleep(std::time::Duration::from_millis(2));
        COUNTING.with(|c| c.set(true));
    }
    COUNTING.with(|c| c.set(false));
    let allocs = ALLOCS.with(|a| a.get());
    assert_eq!(rec.dropped(), 0, "the writer kept up");
    let msg = rec
        .stop(std::time::Duration::from_secs(10))
        .expect("a complete recording");
    assert!(msg.contains("recorded 90 tick(s)"), "{msg}");
    let _ = std::fs::remove_file(&path);
    assert_eq!(
        allocs, 0,
        "allocations on the tick thread over 60 recorded ticks"
    );
}
