//! A second thread for PCG's row-parallel loops (`solver.threads = 2`): one persistent helper,
//! woken per job through a condition variable, so a job allocates nothing and an idle helper
//! does not spin on the core the rest of the server shares.

use std::hint::spin_loop;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering::SeqCst};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// After a job the helper waits this long for the next one before it sleeps: waking a
/// sleeping thread costs tens of microseconds here, and between two products of a solve the
/// caller runs a V-cycle (half a millisecond at 10k particles, when it is not split). With
/// 50 us the helper slept between every two products, and two threads took 0.67-0.73 ms a
/// 32 x 32 step against 0.53-0.57 ms on one; with 2 ms, 0.54-0.57 against 0.53-0.57, and
/// 7.45-7.58 against 7.58-7.69 ms at 100 x 100 (alternated rounds, docs/performance.md,
/// "Issue 16, two threads that keep one thread's bits"). The price: the helper's core spins
/// through a step and 2 ms after it.
const SPIN: Duration = Duration::from_millis(2);

/// A job for the helper, its lifetime erased: [`Helper::join`] does not return before the
/// helper has finished with it.
#[derive(Clone, Copy)]
struct Job(*const (dyn Fn() + Sync));

// SAFETY: the closure behind the pointer is Sync, and it outlives its use (see `join`).
unsafe impl Send for Job {}

#[derive(Default)]
struct Shared {
    job: Mutex<Option<Job>>,
    /// Jobs posted and jobs finished so far.
    posted: AtomicU64,
    finished: AtomicU64,
    /// The helper is (about to be) asleep on `wake`; set and read under `sleep`.
    sleeping: AtomicBool,
    quit: AtomicBool,
    /// A job panicked on the helper: `join` panics in turn, on the caller's thread.
    panicked: AtomicBool,
    sleep: Mutex<()>,
    wake: Condvar,
}

impl Shared {
    fn post(&self) {
        self.posted.fetch_add(1, SeqCst);
        if self.sleeping.load(SeqCst) {
            let _g = self.sleep.lock().unwrap_or_else(|p| p.into_inner());
            self.wake.notify_one();
        }
    }
}

pub struct Helper {
    shared: Arc<Shared>,
    thread: Option<JoinHandle<()>>,
}

impl Helper {
    pub fn new() -> std::io::Result<Self> {
        let shared = Arc::new(Shared::default());
        let theirs = shared.clone();
        let thread = std::thread::Builder::new()
            .name("keel-solver-helper".into())
            .spawn(move || serve(&theirs))?;
        Ok(Helper {
            shared,
            thread: Some(thread),
        })
    }

    /// Runs `mine` on this thread and `theirs` on the helper; returns when both are done.
    /// `&mut self`: one job at a time (two callers racing for the slot would be unsound).
    pub fn join(&mut self, mine: impl FnOnce(), theirs: &(dyn Fn() + Sync)) {
        // SAFETY: only the lifetime is erased; this function waits below until the helper
        // has run the job, so `theirs` outlives every use of the pointer.
        let job = Job(unsafe {
            std::mem::transmute::<*const (dyn Fn() + Sync + '_), *const (dyn Fn() + Sync)>(theirs)
        });
        *self.shared.job.lock().unwrap_or_else(|p| p.into_inner()) = Some(job);
        let ticket = self.shared.posted.load(SeqCst) + 1;
        self.shared.post();
        // Waits in its drop, so even a panic in `mine` does not leave `theirs` borrowed.
        {
            let _wait = Finished {
                shared: &self.shared,
                ticket,
            };
            mine();
        }
        if self.shared.panicked.swap(false, SeqCst) {
            panic!("a job on the solver's helper thread panicked");
        }
    }
}

/// Waits until the helper has finished job `ticket`.
struct Finished<'a> {
    shared: &'a Shared,
    ticket: u64,
}

impl Drop for Finished<'_> {
    fn drop(&mut self) {
        // The helper's half is about as long as the caller's: wait for it without sleeping.
        let mut spins = 0u32;
        while self.shared.finished.load(SeqCst) < self.ticket {
            spins += 1;
            if spins < 1 << 16 {
                spin_loop();
            } else {
                std::thread::yield_now();
            }
        }
    }
}

fn serve(shared: &Shared) {
    let mut seen = 0u64;
    loop {
        let since = Instant::now();
        let mut spins = 0u32;
        while shared.posted.load(SeqCst) == seen && !shared.quit.load(SeqCst) {
            spins += 1;
            if !spins.is_multiple_of(64) || since.elapsed() < SPIN {
                spin_loop();
                continue;
            }
            let mut g = shared.sleep.lock().unwrap_or_else(|p| p.into_inner());
            shared.sleeping.store(true, SeqCst);
            while shared.posted.load(SeqCst) == seen && !shared.quit.load(SeqCst) {
                g = shared.wake.wait(g).unwrap_or_else(|p| p.into_inner());
            }
            shared.sleeping.store(false, SeqCst);
        }
        if shared.quit.load(SeqCst) {
            return;
        }
        seen += 1;
        let job = shared.job.lock().unwrap_or_else(|p| p.into_inner()).take();
        if let Some(job) = job {
            // SAFETY: `join` keeps the closure alive until `finished` reaches its ticket.
            let run = std::panic::AssertUnwindSafe(|| unsafe { (*job.0)() });
            if std::panic::catch_unwind(run).is_err() {
                shared.panicked.store(true, SeqCst);
            }
        }
        shared.finished.store(seen, SeqCst);
    }
}

impl Drop for Helper {
    fn drop(&mut self) {
        self.shared.quit.store(true, SeqCst);
        self.shared.sleeping.store(true, SeqCst);
        self.shared.post();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicUsize, Ordering};

    #[test]
    fn both_halves_run_before_join_returns() {
        let mut h = Helper::new().unwrap();
        let count = AtomicUsize::new(0);
        for round in 1..=100 {
            let mut mine = 0;
            h.join(|| mine = 1, &|| {
                count.fetch_add(1, Ordering::SeqCst);
            });
            assert_eq!(mine, 1);
            assert_eq!(count.load(Ordering::SeqCst), round);
        }
    }
}
