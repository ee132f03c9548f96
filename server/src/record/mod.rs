//! Recording a session, and replaying it bit for bit (docs/record.md).
//!
//! The tick thread's side is [`Recorder`]: it hashes the state after each tick (XXH3-64 of the
//! position and velocity bytes, [`state_hash`]), copies the full state every K ticks into a
//! buffer from a preallocated pool, and hands fixed-size records to the writer thread
//! ([`writer`]) through a bounded channel that was allocated when the recording began. It never
//! blocks and never allocates in steady state: when the channel is full (the writer fell
//! behind) the record is dropped, counted, and the recording is marked incomplete (its
//! [`format::End`] says so, and a replay refuses it).
//!
//! [`replay`] re-runs a recording through the server's own `Runtime` (the same `apply`, load
//! swap and `advance` the tick uses) and compares every tick's hash.

pub mod format;
pub mod replay;
pub mod writer;

use std::sync::mpsc::{Receiver, SyncSender, TrySendError};
use std::sync::Arc;
use std::time::Duration;

use keel_sim::effects::{ConstantForce, MouseSpring};
use keel_sim::simulation::MAX_DRAGS;
use keel_sim::{Scene, Simulation, State};
use xxhash_rust::xxh3::Xxh3;

use format::{Build, Command, ForceRec, Session, Settings, SpringRec, TickHash};

/// A full state every this many ticks unless `--record-every` says otherwise.
pub const DEFAULT_EVERY: u64 = 60;
/// Records the writer may be behind by before the tick drops one.
pub const QUEUE: usize = 256;
/// Full-state buffers in flight (the pool the tick takes from).
pub const STATE_BUFFERS: usize = 8;

/// XXH3-64 over the positions' bytes then the velocities' (the f64 values as the core holds
/// them, native little-endian). XXH3: fast (GB/s, a few microseconds for 10k particles) and
/// its output is fixed by its specification on every platform; not cryptographic, which a
/// check of determinism does not need.
pub fn state_hash(s: &State) -> u64 {
    let mut h = Xxh3::new();
    h.update(bytemuck::cast_slice(&s.x));
    h.update(bytemuck::cast_slice(&s.v));
    h.digest()
}

/// The arithmetic settings of a running simulation.
pub fn settings(sim: &Simulation) -> Settings {
    let spec = &sim.scene().spec;
    Settings {
        integrator: sim.integrator().name().to_string(),
        solver: spec.solver.kind.wire_name(),
        preconditioner: spec.solver.preconditioner.wire_name(),
        threads: spec.solver.threads,
        warm_start: spec.solver.warm_start,
        substeps: sim.substeps(),
        multigrid_precision: match sim.solver() {
            keel_sim::solve::LinearSolver::Pcg(p) => p.multigrid_precision().map(str::to_string),
            _ => None,
        },
    }
}

/// A serde enum's name as the scene file writes it.
trait WireName {
    fn wire_name(&self) -> String;
}

impl<T: serde::Serialize> WireName for T {
    fn wire_name(&self) -> String {
        match serde_json::to_value(self) {
            Ok(serde_json::Value::String(s)) => s,
            Ok(v) => v.to_string(),
            Err(_) => "?".into(),
        }
    }
}

/// This executable's build: version, a hash of its bytes, target, CPU features. Read once
/// (the executable's bytes are hashed on the first call: `run` makes it at start-up, so that
/// a recording's writer does not spend its first ticks on it) and kept.
pub fn this_build() -> Build {
    static BUILD: std::sync::OnceLock<Build> = std::sync::OnceLock::new();
    BUILD
        .get_or_init(|| {
            let exe = std::env::current_exe()
                .and_then(std::fs::read)
                .map(|b| format!("{:016x}", xxhash_rust::xxh3::xxh3_64(&b)))
                .unwrap_or_else(|e| format!("unknown ({e})"));
            Build {
                version: env!("CARGO_PKG_VERSION").to_string(),
                executable_xxh3: exe,
                target: format!("{}-{}", std::env::consts::ARCH, std::env::consts::OS),
                cpu_features: cpu_features(),
            }
        })
        .clone()
}

fn cpu_features() -> Vec<String> {
    #[allow(unused_mut)]
    let mut f: Vec<&str> = Vec::new();
    #[cfg(target_arch = "x86_64")]
    {
        for (name, on) in [
            ("sse4.2", std::arch::is_x86_feature_detected!("sse4.2")),
            ("avx", std::arch::is_x86_feature_detected!("avx")),
            ("avx2", std::arch::is_x86_feature_detected!("avx2")),
            ("fma", std::arch::is_x86_feature_detected!("fma")),
            ("avx512f", std::arch::is_x86_feature_detected!("avx512f")),
        ] {
            if on {
                f.push(name);
            }
        }
    }
    #[cfg(target_arch = "aarch64")]
    {
        if std::arch::is_aarch64_feature_detected!("neon") {
            f.push("neon");
        }
    }
    f.into_iter().map(String::from).collect()
}

/// The scene's TOML as it runs (every override applied).
pub fn scene_toml(scene: &Scene) -> Result<String, String> {
    toml::to_string(&scene.spec).map_err(|e| format!("cannot write the scene as TOML: {e}"))
}

/// The drags the core holds, as records.
pub fn core_drags(sim: &Simulation) -> (Vec<ForceRec>, Vec<SpringRec>) {
    let e = sim.effects();
    (
        e.drag_forces.forces.iter().map(force_rec).collect(),
        e.drag_springs.springs.iter().map(spring_rec).collect(),
    )
}

pub fn force_rec(f: &ConstantForce) -> ForceRec {
    ForceRec {
        particle: f.particle,
        force: f.force.into(),
    }
}

pub fn spring_rec(s: &MouseSpring) -> SpringRec {
    SpringRec {
        particle: s.particle,
        target: s.target.into(),
        stiffness: s.stiffness,
        max_force: s.max_force,
    }
}

/// Refuses recorded drags the core cannot take: a particle out of range (the core would
/// index past its arrays), a non-finite force or target, a stiffness or force limit that is
/// not a finite number > 0, or more than [`MAX_DRAGS`] of either kind.
pub fn check_drags(forces: &[ForceRec], springs: &[SpringRec], n: usize) -> Result<(), String> {
    if forces.len() > MAX_DRAGS || springs.len() > MAX_DRAGS {
        return Err(format!(
            "{} forces and {} springs, more than the {MAX_DRAGS} a simulation holds",
            forces.len(),
            springs.len()
        ));
    }
    let positive = |x: f64| x.is_finite() && x > 0.0;
    for f in forces {
        if f.particle >= n {
            return Err(format!(
                "a force on particle {}, of a scene of {n} particles",
                f.particle
            ));
        }
        if !f.force.iter().all(|c| c.is_finite()) {
            return Err(format!(
                "a non-finite force {:?} on particle {}",
                f.force, f.particle
            ));
        }
    }
    for s in springs {
        if s.particle >= n {
            return Err(format!(
                "a spring on particle {}, of a scene of {n} particles",
                s.particle
            ));
        }
        if !s.target.iter().all(|c| c.is_finite())
            || !positive(s.stiffness)
            || !positive(s.max_force)
        {
            return Err(format!(
                "a spring on particle {} with target {:?}, stiffness {} and force limit {}: \
                 the target must be finite, the stiffness and limit finite numbers > 0",
                s.particle, s.target, s.stiffness, s.max_force
            ));
        }
    }
    Ok(())
}

/// Recorded forces as the core takes them.
pub fn forces(f: &[ForceRec]) -> impl Iterator<Item = ConstantForce> + '_ {
    f.iter().map(|f| ConstantForce {
        particle: f.particle,
        force: f.force.into(),
    })
}

/// Recorded mouse springs as the core takes them.
pub fn springs(s: &[SpringRec]) -> impl Iterator<Item = MouseSpring> + '_ {
    s.iter().map(|s| MouseSpring {
        particle: s.particle,
        target: s.target.into(),
        stiffness: s.stiffness,
        max_force: s.max_force,
    })
}

/// A drag as the tick hands it over: fixed size, no allocation.
#[derive(Clone, Copy, Debug, Default)]
pub struct RawDrag {
    pub spring: bool,
    pub particle: usize,
    pub v: [f64; 3],
    pub stiffness: f64,
    pub max_force: f64,
}

/// What the tick thread hands to the writer. The drag list is inline (a few kB): boxing it
/// would allocate on every tick that changes a drag, and the channel's slots are allocated
/// once, when the recording begins.
#[allow(clippy::large_enum_variant)]
pub enum Record {
    Command {
        tick: u64,
        wall_ns: u64,
        command: Command,
    },
    /// A load or `set` swapped in (the writer writes the scene's TOML).
    Scene {
        tick: u64,
        wall_ns: u64,
        set: Option<(String, String)>,
        scene: Arc<Scene>,
    },
    Drags {
        tick: u64,
        wall_ns: u64,
        count: usize,
        drags: [RawDrag; MAX_DRAGS],
        expired: u64,
        dead: u64,
    },
    Hash {
        wall_ns: u64,
        hash: TickHash,
    },
    State {
        wall_ns: u64,
        tick: u64,
        steps: u64,
        time: f64,
        xv: Vec<f64>,
    },
    /// The last record: the writer writes it and finishes the file.
    End(format::End),
}

pub(crate) fn wall_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

/// Whether a recording could be made at `path`, judged before the server makes its ports
/// (`run --record`): a regular file that no other process records to, or none yet in a
/// directory that exists. Creates and removes nothing (a file created for the check and
/// removed by path could be another process's, made meanwhile).
pub fn check_path(path: &str) -> Result<(), String> {
    non_regular(path)?;
    match std::fs::OpenOptions::new().write(true).open(path) {
        Ok(file) => match file.try_lock() {
            Ok(()) => Ok(()),
            Err(std::fs::TryLockError::WouldBlock) => Err(busy(path)),
            Err(std::fs::TryLockError::Error(e)) if lock_unsupported(&e) => Ok(()),
            Err(std::fs::TryLockError::Error(e)) => Err(format!("{path}: cannot lock: {e}")),
        },
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            let p = std::path::Path::new(path);
            let dir = match p.parent() {
                Some(d) if !d.as_os_str().is_empty() => d,
                _ => std::path::Path::new("."),
            };
            if dir.is_dir() {
                Ok(())
            } else {
                Err(format!(
                    "{path}: cannot create: No such file or directory (os error 2)"
                ))
            }
        }
        Err(e) => Err(format!("{path}: cannot create: {e}")),
    }
}

/// A FIFO (whose open blocks until a reader comes, on the thread that runs the ticks) or a
/// device (/dev/full) is no recording.
fn non_regular(path: &str) -> Result<(), String> {
    if let Ok(meta) = std::fs::metadata(path) {
        if !meta.is_file() {
            return Err(format!(
                "{path}: not a regular file (a recording is written to a file, new or \
                 replaced)"
            ));
        }
    }
    Ok(())
}

/// A file system without flock (NFS without its lock daemon, some FUSE ones): the recording
/// goes on unlocked, as before the lock, with a warning.
fn lock_unsupported(e: &std::io::Error) -> bool {
    e.kind() == std::io::ErrorKind::Unsupported || e.raw_os_error() == Some(libc::ENOLCK)
}

fn busy(path: &str) -> String {
    format!(
        "{path}: a recording to this file is in progress (its lock is held: by another \
         process, or by this server's writer still finishing); choose another path"
    )
}

/// Opens `path` for a new recording: created, or replaced only once this process holds its
/// exclusive lock (flock), so that a second server recording to the same file is refused
/// instead of truncating the first one's file under it (both said they recorded, and
/// neither file could be replayed: found from outside). The lock lives with the writer's
/// file, until the recording ends.
fn create_locked(path: &str) -> Result<std::fs::File, String> {
    let file = std::fs::OpenOptions::new()
        .write(true)
        .create(true)
        .truncate(false)
        .open(path)
        .map_err(|e| format!("{path}: cannot create: {e}"))?;
    match file.try_lock() {
        Ok(()) => {}
        Err(std::fs::TryLockError::WouldBlock) => return Err(busy(path)),
        Err(std::fs::TryLockError::Error(e)) if lock_unsupported(&e) => eprintln!(
            "keel-server: warning: {path}: its file system has no locks ({e}): another process \
             recording to it would not be kept out"
        ),
        Err(std::fs::TryLockError::Error(e)) => return Err(format!("{path}: cannot lock: {e}")),
    }
    file.set_len(0)
        .map_err(|e| format!("{path}: cannot replace: {e}"))?;
    Ok(file)
}

/// The tick thread's end of a recording.
pub struct Recorder {
    path: String,
    every: u64,
    queue: SyncSender<Record>,
    pool: Receiver<Vec<f64>>,
    done: Receiver<Result<String, String>>,
    dropped: u64,
    first_dropped: Option<u64>,
    last_tick: u64,
    /// Lease expiries and dead clients since the last drag record.
    expired: u64,
    dead: u64,
}

impl Recorder {
    /// Creates `path` and starts the writer; the recording begins with the state of the
    /// simulation now (the state after tick `next_tick - 1`). The caller then rebases the
    /// simulation on that state ([`rebase`]), as a replay does.
    pub fn start(
        path: &str,
        every: u64,
        sim: &Simulation,
        next_tick: u64,
        paused: bool,
        steps_left: u64,
        rate_hz: f64,
    ) -> Result<Recorder, String> {
        if every == 0 {
            return Err("--record-every must be at least 1".into());
        }
        // Only a regular file (or none yet).
        non_regular(path)?;
        let file = create_locked(path)?;
        let (forces, springs) = core_drags(sim);
        let session = Session {
            format: format::FORMAT,
            build: Build {
                version: env!("CARGO_PKG_VERSION").into(),
                // Filled in by the writer thread (it reads the executable).
                executable_xxh3: String::new(),
                target: String::new(),
                cpu_features: Vec::new(),
            },
            settings: settings(sim),
            scene: scene_toml(sim.scene())?,
            start_tick: next_tick,
            paused,
            steps_left,
            rate_hz,
            every,
            forces,
            springs,
        };
        let s = sim.state();
        let mut xv = Vec::with_capacity(6 * s.len());
        fill(&mut xv, s);
        let initial = Record::State {
            wall_ns: wall_ns(),
            tick: next_tick.saturating_sub(1),
            steps: sim.steps(),
            time: sim.time(),
            xv,
        };
        let (queue, pool, done) = writer::spawn(file, path, session, initial, 6 * s.len())?;
        Ok(Recorder {
            path: path.to_string(),
            every,
            queue,
            pool,
            done,
            dropped: 0,
            first_dropped: None,
            last_tick: next_tick.saturating_sub(1),
            expired: 0,
            dead: 0,
        })
    }

    pub fn path(&self) -> &str {
        &self.path
    }

    pub fn dropped(&self) -> u64 {
        self.dropped
    }

    fn send(&mut self, tick: u64, r: Record) {
        if self.dropped > 0 {
            // Incomplete already: nothing after the gap can be replayed.
            self.dropped += 1;
            return;
        }
        match self.queue.try_send(r) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) | Err(TrySendError::Disconnected(_)) => {
                self.dropped += 1;
                self.first_dropped = Some(tick);
                eprintln!(
                    "keel-server: tick {tick}: the recording's writer fell behind (or failed); \
                     {} is incomplete from here and will not replay",
                    self.path
                );
            }
        }
    }

    /// A control's change, effective before the step of `tick`.
    pub fn command(&mut self, tick: u64, command: Command) {
        self.send(
            tick,
            Record::Command {
                tick,
                wall_ns: wall_ns(),
                command,
            },
        );
    }

    /// A load or `set` swapped in, effective before the step of `tick`.
    pub fn scene(&mut self, tick: u64, set: Option<(String, String)>, scene: Arc<Scene>) {
        self.send(
            tick,
            Record::Scene {
                tick,
                wall_ns: wall_ns(),
                set,
                scene,
            },
        );
    }

    /// Drags that ended by lease or by death since the last drag record.
    pub fn ended(&mut self, expired: u64, dead: u64) {
        self.expired += expired;
        self.dead += dead;
    }

    /// The drags just handed to the core (the same values), before the step of `tick`.
    pub fn drags(
        &mut self,
        tick: u64,
        forces: impl Iterator<Item = ConstantForce>,
        springs: impl Iterator<Item = MouseSpring>,
    ) {
        let mut drags = [RawDrag::default(); MAX_DRAGS];
        let mut count = 0;
        for f in forces.take(MAX_DRAGS) {
            drags[count] = RawDrag {
                spring: false,
                particle: f.particle,
                v: f.force.into(),
                ..RawDrag::default()
            };
            count += 1;
        }
        for s in springs {
            if count == MAX_DRAGS {
                break;
            }
            drags[count] = RawDrag {
                spring: true,
                particle: s.particle,
                v: s.target.into(),
                stiffness: s.stiffness,
                max_force: s.max_force,
            };
            count += 1;
        }
        let (expired, dead) = (self.expired, self.dead);
        self.expired = 0;
        self.dead = 0;
        self.send(
            tick,
            Record::Drags {
                tick,
                wall_ns: wall_ns(),
                count,
                drags,
                expired,
                dead,
            },
        );
    }

    /// After the tick: its hash, and the full state every K ticks.
    pub fn tick(
        &mut self,
        tick: u64,
        stepped: bool,
        paused: bool,
        substep_limit: u32,
        sim: &Simulation,
    ) {
        self.last_tick = tick;
        let s = sim.state();
        let mut flags = 0;
        for (on, bit) in [
            (stepped, format::STEPPED),
            (paused, format::PAUSED),
            (sim.stall().is_some(), format::STALLED),
        ] {
            if on {
                flags |= bit;
            }
        }
        let wall = wall_ns();
        self.send(
            tick,
            Record::Hash {
                wall_ns: wall,
                hash: TickHash {
                    tick,
                    steps: sim.steps(),
                    time: sim.time(),
                    hash: state_hash(s),
                    flags,
                    substep_limit,
                },
            },
        );
        if tick.is_multiple_of(self.every) && self.dropped == 0 {
            match self.pool.try_recv() {
                Ok(mut xv) => {
                    fill(&mut xv, s);
                    self.send(
                        tick,
                        Record::State {
                            wall_ns: wall,
                            tick,
                            steps: sim.steps(),
                            time: sim.time(),
                            xv,
                        },
                    );
                }
                Err(_) => {
                    // Every buffer is still with the writer: it is behind.
                    self.dropped += 1;
                    self.first_dropped = Some(tick);
                    eprintln!(
                        "keel-server: tick {tick}: the recording's writer fell behind; {} is \
                         incomplete from here and will not replay",
                        self.path
                    );
                }
            }
        }
    }

    /// Ends the recording: the writer finishes the file (waited for up to `wait`). The
    /// answer's message, or the error (a recording that dropped records is an error).
    pub fn stop(self, wait: Duration) -> Result<String, String> {
        let Recorder {
            path,
            queue,
            done,
            dropped,
            first_dropped,
            last_tick,
            ..
        } = self;
        // The end goes in as the last record (sent even after drops: it says so).
        let end = format::End {
            last_tick,
            dropped,
            first_dropped_tick: first_dropped,
        };
        let end_sent = queue.try_send(Record::End(end)).is_ok();
        drop(queue);
        let result = match done.recv_timeout(wait) {
            Ok(r) => r,
            Err(_) => Ok(format!(
                "recording {path}: the writer is still finishing the file"
            )),
        };
        if dropped > 0 || !end_sent {
            // The writer's own error, when it failed, is the cause (a full disk, say), not
            // its falling behind.
            let cause = match &result {
                Err(e) => format!("the writer failed: {e}"),
                Ok(_) => "the writer fell behind".to_string(),
            };
            return Err(format!(
                "recording {path} is incomplete: {dropped} record(s) dropped from tick {} on \
                 ({cause})",
                first_dropped.unwrap_or(last_tick)
            ));
        }
        result
    }
}

/// The state's positions then velocities into `xv` (cleared first; no allocation when its
/// capacity suffices).
fn fill(xv: &mut Vec<f64>, s: &State) {
    xv.clear();
    xv.extend_from_slice(bytemuck::cast_slice(&s.x));
    xv.extend_from_slice(bytemuck::cast_slice(&s.v));
}

/// Where a recording begins, on the server and in its replay alike: the motion is set anew
/// from `state` (the integrator's history and the solver's warm start forgotten, the energy
/// watch restarted), so that what follows depends on nothing the log does not hold.
pub fn rebase(sim: &mut Simulation, state: &State, time: f64, steps: u64) -> Result<(), String> {
    sim.set_motion(state)?;
    sim.set_time(time, steps);
    Ok(())
}
