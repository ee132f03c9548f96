//! The link to the server: one thread that owns the keel-client connection, so that
//! connecting, waiting for control answers and noticing a dead server never block the UI.
//!
//! iceoryx2's ipc ports are !Send, so the `Client` is created, used and dropped on this
//! thread only; the UI talks to it through a channel (commands in) and a mutex (latest
//! state, scene and stats out).

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, Sender, TryRecvError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use keel_client::{Client, Drag, Error, SceneTopology, StateSample};
use keel_proto::{Stats, DRAG_REFRESH_MS};

/// What the UI asks for.
#[derive(Clone, Debug, PartialEq)]
pub enum Cmd {
    /// A mouse spring to `vector` (stiffness per unit mass, 1/s^2) or, with `spring` false, a
    /// constant force `vector` in newtons.
    DragStart {
        particle: u64,
        spring: bool,
        vector: [f64; 3],
        stiffness: f64,
    },
    DragMove([f64; 3]),
    DragEnd,
    Pause,
    Resume,
    Step(u64),
    Reset,
    Load(PathBuf),
}

#[derive(Clone, Debug, PartialEq)]
pub enum Conn {
    /// Looking for a server; `detail` says why the last try failed.
    Connecting {
        attempts: u64,
        detail: String,
    },
    Connected,
    /// Was connected; the server went away. Reconnecting.
    Lost {
        detail: String,
        attempts: u64,
    },
    /// The server has no room for this viewer (docs/protocol.md, Limits): `detail` names the
    /// limit. Trying again.
    Full {
        detail: String,
        attempts: u64,
    },
}

/// Whether the server holds the viewer's drag, by the stats' `held_drags` list
/// (`Client::holds`): a refused drag (stiffer or stronger than the server's limits, no slot
/// left) is drawn as not held, not as taken.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Hold {
    /// Sent; no stats since have listed it yet.
    Pending,
    Held,
    /// Not listed by the stats of more than `PENDING_STATS` ticks and `PENDING_TIME` after it
    /// was sent (a bridge's transit delays the listing), or no
    /// longer listed after it was: the server refused or dropped it.
    NotHeld,
}

/// Stats samples after a drag's start that may still predate the server's reading of it.
const PENDING_STATS: u32 = 3;
/// And the time a start may take to be listed (through keel-bridge, tens of milliseconds).
const PENDING_TIME: Duration = Duration::from_millis(300);

/// What the UI reads each frame.
pub struct Shared {
    pub conn: Conn,
    pub state: Option<StateSample>,
    pub scene: Option<SceneTopology>,
    pub stats: Option<Stats>,
    /// The last control answer or error, for the panel.
    pub message: String,
    /// Times a connection was made (1 = the first; more = reconnected).
    pub sessions: u64,
    /// Rises at every connect, also one that then found the server full (never falls, as
    /// `sessions` does then): what the view keys its fit and penalty line on.
    pub epoch: u64,
    /// States received in this process.
    pub states_received: u64,
    /// Whether the server holds the drag the viewer makes; None without one.
    pub hold: Option<Hold>,
}

pub struct Link {
    pub shared: Arc<Mutex<Shared>>,
    tx: Sender<Cmd>,
    quit: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

/// Called by the link thread when something new arrived, or when the process was asked to
/// terminate (true).
pub type Notify = Box<dyn Fn(bool) + Send>;

impl Link {
    pub fn start(namespace: String, notify: Notify) -> Link {
        let shared = Arc::new(Mutex::new(Shared {
            conn: Conn::Connecting {
                attempts: 0,
                detail: String::new(),
            },
            state: None,
            scene: None,
            stats: None,
            message: String::new(),
            sessions: 0,
            epoch: 0,
            states_received: 0,
            hold: None,
        }));
        let (tx, rx) = std::sync::mpsc::channel();
        let quit = Arc::new(AtomicBool::new(false));
        let thread = {
            let shared = shared.clone();
            let quit = quit.clone();
            std::thread::Builder::new()
                .name("keel-link".into())
                .spawn(move || run(&namespace, &shared, &rx, &quit, &notify))
                .ok()
        };
        if thread.is_none() {
            lock(&shared).message = "could not start the link thread".into();
        }
        Link {
            shared,
            tx,
            quit,
            thread,
        }
    }

    pub fn send(&self, cmd: Cmd) {
        // Fails only when the thread is gone, which the panel shows already.
        let _ = self.tx.send(cmd);
    }
}

impl Drop for Link {
    fn drop(&mut self) {
        self.quit.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// A poisoned lock only means a panic elsewhere; the data is still the latest we have.
pub fn lock(m: &Mutex<Shared>) -> std::sync::MutexGuard<'_, Shared> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

fn run(ns: &str, shared: &Mutex<Shared>, rx: &Receiver<Cmd>, quit: &AtomicBool, notify: &Notify) {
    let mut attempts = 0u64;
    // A full server is said once on stderr until it has room (or says something else), and
    // its tries are counted across the connects that reach it: each connect answers (the
    // control port has room) and then finds no subscriber slot, and the line was printed,
    // the counter reset and a session counted at every try (found from outside).
    let mut full = Full::default();
    while !quit.load(Ordering::Relaxed) {
        attempts += 1;
        match Client::connect(ns, Duration::from_millis(500)) {
            Ok(mut c) => {
                attempts = 0;
                {
                    let mut s = lock(shared);
                    s.conn = Conn::Connected;
                    s.sessions += 1;
                    s.epoch += 1;
                    // A new server may have another scene: forget the old one, and the old
                    // server's state and stats, so that nothing (the view, its probe, a
                    // press) takes the last server's particles for this one's before its
                    // first state arrives.
                    s.scene = None;
                    s.state = None;
                    s.stats = None;
                    s.hold = None;
                }
                notify(false);
                // Commands sent while disconnected are stale (a drag long released).
                while rx.try_recv().is_ok() {}
                let end = session(&mut c, shared, rx, quit, notify);
                drop(c);
                match end {
                    End::Quit => break,
                    End::Terminate => {
                        notify(true);
                        break;
                    }
                    End::Lost(detail) => {
                        full = Full::default();
                        lock(shared).conn = Conn::Lost {
                            detail,
                            attempts: 0,
                        };
                        notify(false);
                    }
                    End::Full(detail) => {
                        // No session ran: it does not count as one.
                        let mut s = lock(shared);
                        s.sessions = s.sessions.saturating_sub(1);
                        drop(s);
                        full.say(shared, detail);
                        notify(false);
                        sleep_unless(quit, Duration::from_millis(250));
                    }
                }
            }
            Err(e @ Error::Full { .. }) => {
                full.say(shared, e.to_string());
                notify(false);
                while rx.try_recv().is_ok() {}
                sleep_unless(quit, Duration::from_millis(250));
            }
            Err(e) => {
                full = Full::default();
                {
                    let mut s = lock(shared);
                    let detail = e.to_string();
                    s.conn = match &s.conn {
                        Conn::Lost { detail: d, .. } => Conn::Lost {
                            detail: d.clone(),
                            attempts,
                        },
                        _ => Conn::Connecting { attempts, detail },
                    };
                }
                notify(false);
                // Commands cannot reach anyone now.
                while rx.try_recv().is_ok() {}
                sleep_unless(quit, Duration::from_millis(250));
            }
        }
    }
}

/// A full server's tries: said once on stderr (and in the window) until it has room again.
#[derive(Default)]
struct Full {
    said: Option<String>,
    tries: u64,
}

impl Full {
    fn say(&mut self, shared: &Mutex<Shared>, detail: String) {
        self.tries += 1;
        if self.said.as_deref() != Some(detail.as_str()) {
            eprintln!("keel-viewer: {detail}; trying again");
            self.said = Some(detail.clone());
        }
        lock(shared).conn = Conn::Full {
            detail,
            attempts: self.tries,
        };
    }
}

fn sleep_unless(quit: &AtomicBool, d: Duration) {
    let start = Instant::now();
    while start.elapsed() < d && !quit.load(Ordering::Relaxed) {
        std::thread::sleep(Duration::from_millis(10));
    }
}

enum End {
    /// The UI closed.
    Quit,
    /// SIGINT or SIGTERM: iceoryx2's node caught it, so the window must close itself.
    Terminate,
    Lost(String),
    /// A port the server had no room for (a state subscriber, ...).
    Full(String),
}

fn session(
    c: &mut Client,
    shared: &Mutex<Shared>,
    rx: &Receiver<Cmd>,
    quit: &AtomicBool,
    notify: &Notify,
) -> End {
    let mut drag: Option<Drag> = None;
    let mut last_sent = Instant::now();
    let lost = |e: Error| match e {
        Error::Full { .. } => End::Full(e.to_string()),
        e => End::Lost(e.to_string()),
    };
    if let Err(e) = c.subscribe_state() {
        return lost(e);
    }
    let mut generation = None;
    // The drag whose hold is watched (its handle), the stats since it was sent that did not
    // list it, and whether any did.
    let mut watched: Option<u32> = None;
    let mut watched_since = Instant::now();
    let mut unlisted = 0u32;
    let mut was_held = false;
    loop {
        if quit.load(Ordering::Relaxed) {
            if let Some(d) = drag.take() {
                let _ = c.release(d);
            }
            return End::Quit;
        }
        // Commands, in order: a drag's start, moves and end must reach the server as made.
        loop {
            let cmd = match rx.try_recv() {
                Ok(cmd) => cmd,
                Err(TryRecvError::Empty) => break,
                Err(TryRecvError::Disconnected) => return End::Quit,
            };
            match apply(c, &mut drag, cmd) {
                Ok(Some(msg)) => lock(shared).message = msg,
                Ok(None) => {}
                Err(e @ (Error::ServerGone { .. } | Error::NoServer { .. })) => return lost(e),
                Err(e) => lock(shared).message = e.to_string(),
            }
            last_sent = Instant::now();
        }
        let handle = drag.as_ref().map(Drag::handle);
        if handle != watched {
            watched = handle;
            watched_since = Instant::now();
            unlisted = 0;
            was_held = false;
            lock(shared).hold = handle.map(|_| Hold::Pending);
        }
        if let Some(d) = drag.as_mut() {
            if last_sent.elapsed() >= Duration::from_millis(DRAG_REFRESH_MS) {
                if let Err(e) = c.refresh(d) {
                    lock(shared).message = e.to_string();
                }
                last_sent = Instant::now();
            }
        }

        let mut fresh = false;
        // Zero timeout: the known scene at once, or a Timeout when none came yet.
        match c.scene(Duration::ZERO) {
            Ok(sc) if generation != Some(sc.header.generation) => {
                generation = Some(sc.header.generation);
                lock(shared).scene = Some(sc);
                fresh = true;
            }
            Ok(_) | Err(Error::Timeout(_)) => {}
            Err(e) => return lost(e),
        }
        match c.try_state() {
            Ok(Some(st)) => {
                let mut s = lock(shared);
                s.state = Some(st);
                s.states_received += 1;
                fresh = true;
            }
            Ok(None) => {}
            Err(e) => return lost(e),
        }
        match c.try_stats() {
            Ok(Some(st)) => {
                let hold = drag.as_ref().map(|d| {
                    if c.holds(&st, d) {
                        was_held = true;
                        Hold::Held
                    } else {
                        unlisted += 1;
                        if was_held
                            || (unlisted > PENDING_STATS && watched_since.elapsed() > PENDING_TIME)
                        {
                            Hold::NotHeld
                        } else {
                            Hold::Pending
                        }
                    }
                });
                let mut s = lock(shared);
                s.stats = Some(st);
                s.hold = hold;
                fresh = true;
            }
            Ok(None) => {}
            Err(e) => return lost(e),
        }
        if fresh {
            notify(false);
        }
        // Also notices the server's death (its node) and its goodbye.
        match c.idle(Duration::from_millis(3)) {
            Ok(true) => {}
            Ok(false) => {
                if let Some(d) = drag.take() {
                    let _ = c.release(d);
                }
                return End::Terminate;
            }
            Err(e) => return lost(e),
        }
    }
}

/// Carries out one command; Some(text) to show in the panel.
fn apply(c: &mut Client, drag: &mut Option<Drag>, cmd: Cmd) -> Result<Option<String>, Error> {
    match cmd {
        Cmd::DragStart {
            particle,
            spring,
            vector,
            stiffness,
        } => {
            if let Some(d) = drag.take() {
                c.release(d)?;
            }
            *drag = Some(if spring {
                c.drag_to(particle, vector, Some(stiffness))?
            } else {
                c.drag_force(particle, vector)?
            });
            Ok(None)
        }
        Cmd::DragMove(v) => {
            if let Some(d) = drag.as_mut() {
                c.update_drag(d, v)?;
            }
            Ok(None)
        }
        Cmd::DragEnd => {
            if let Some(d) = drag.take() {
                c.release(d)?;
            }
            Ok(None)
        }
        Cmd::Pause => c
            .pause()
            .map(|s| Some(format!("paused at step {}", s.steps))),
        Cmd::Resume => c.resume().map(|_| Some("running".into())),
        Cmd::Step(n) => c
            .step(n)
            .map(|s| Some(format!("stepped {n}: step {}", s.steps))),
        Cmd::Reset => c.reset().map(|_| Some("reset".into())),
        Cmd::Load(p) => {
            let path = std::fs::canonicalize(&p)
                .map_err(|e| Error::Invalid(format!("{}: {e}", p.display())))?;
            c.load_path(&path.to_string_lossy()).map(|s| {
                Some(format!(
                    "loaded {} ({} particles)",
                    p.display(),
                    s.particle_count
                ))
            })
        }
    }
}
