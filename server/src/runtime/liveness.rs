//! Watching the dragging clients' nodes, on a thread of its own: listing the iceoryx2 nodes
//! reads the file system (a fraction of a millisecond), too slow for a 1 kHz tick. The
//! thread scans every 100 ms while drags exist, removes the stale resources of dead nodes and
//! hands their ids to the loop, which ends their drags at its next tick.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use iceoryx2::config::Config;
use iceoryx2::node::NodeView;
use iceoryx2::prelude::*;

const PERIOD: Duration = Duration::from_millis(100);
/// Dead ids held for the loop at most (more than the drags it can have).
const CAPACITY: usize = 64;

pub struct Liveness {
    dead: Arc<Mutex<Vec<u128>>>,
    wanted: Arc<AtomicBool>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl Liveness {
    pub fn start(config: Config) -> Self {
        let dead = Arc::new(Mutex::new(Vec::with_capacity(CAPACITY)));
        let wanted = Arc::new(AtomicBool::new(false));
        let stop = Arc::new(AtomicBool::new(false));
        let (d, w, s) = (dead.clone(), wanted.clone(), stop.clone());
        let thread = std::thread::Builder::new()
            .name("keel-liveness".into())
            .spawn(move || {
                while !s.load(Ordering::Relaxed) {
                    std::thread::sleep(PERIOD);
                    if w.load(Ordering::Relaxed) {
                        scan(&config, &d);
                    }
                }
            })
            .ok();
        Liveness {
            dead,
            wanted,
            stop,
            thread,
        }
    }

    /// Scan only while somebody holds a drag.
    pub fn set_wanted(&self, wanted: bool) {
        self.wanted.store(wanted, Ordering::Relaxed);
    }

    /// Moves the dead ids found since the last call into `out` (never allocates: `out` and
    /// the shared list have the same capacity). Never blocks the loop: skipped when busy.
    pub fn take_dead(&self, out: &mut Vec<u128>) {
        out.clear();
        if let Ok(mut d) = self.dead.try_lock() {
            out.extend(d.drain(..).take(out.capacity()));
        }
    }
}

fn scan(config: &Config, dead: &Mutex<Vec<u128>>) {
    let mut found = [0u128; CAPACITY];
    let mut n = 0;
    let _ = Node::<ipc::Service>::list(config, |state| {
        if let NodeState::Dead(view) = state {
            if n < CAPACITY {
                found[n] = view.id().value();
                n += 1;
            }
            let _ = view.try_remove_stale_resources();
        }
        CallbackProgression::Continue
    });
    if n > 0 {
        if let Ok(mut d) = dead.lock() {
            for id in &found[..n] {
                if d.len() < CAPACITY && !d.contains(id) {
                    d.push(*id);
                }
            }
        }
    }
}

impl Drop for Liveness {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}
