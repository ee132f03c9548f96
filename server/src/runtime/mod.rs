//! `keel-server run`: the interactive server. One tick thread, one loop, no busy spin (loads
//! are built on a thread of their own, [`loader`], and swapped in between ticks).
//!
//! One tick, file by file:
//! [`ticker`] decides when the tick is due and the loop in [`server`] waits for it in the
//! iceoryx2 WaitSet (woken early by control requests, answered by [`commands`]) ->
//! [`drags`] drains the drag commands, keeps the latest per client, ends expired or orphaned
//! drags (dead clients are spotted by [`liveness`] on its own thread) and hands them to the
//! core -> the core steps (`Simulation::tick`, or with a `runtime.step_budget` the
//! budgeted tick of [`budget`]) -> [`publish`]
//! writes the state, the stats (and the scene after a load) and notifies the subscribers ->
//! [`ticker`] schedules the next tick and counts overruns. [`ports`] creates the iceoryx2
//! node and services (with the settings of `keel-proto`) and cleans up after crashed runs.

pub mod budget;
pub mod commands;
pub mod drags;
pub mod liveness;
pub mod loader;
pub mod ports;
pub mod publish;
pub mod realtime;
pub mod server;
pub mod ticker;
pub mod topology;

use std::path::PathBuf;

use keel_proto::{Namespace, DEFAULT_DRAG_LEASE_MS, DEFAULT_NAMESPACE};

use keel_sim::scene::load_scene;
use keel_sim::Simulation;

#[derive(Debug, clap::Args)]
pub struct RunArgs {
    /// The scene file (default: the embedded cloth scene).
    #[arg(long)]
    pub scene: Option<PathBuf>,
    /// Ticks per second (each tick advances the scene's substeps).
    #[arg(long, default_value_t = 60.0)]
    pub rate: f64,
    /// Services live under this namespace; servers of different namespaces never meet.
    #[arg(long, default_value = DEFAULT_NAMESPACE)]
    pub namespace: String,
    /// Override a scene value by its dotted path (repeatable).
    #[arg(long = "set", value_name = "PATH=VALUE")]
    pub sets: Vec<String>,
    /// Start paused.
    #[arg(long)]
    pub paused: bool,
    /// A drag with no update for this long ends (milliseconds).
    #[arg(long, default_value_t = DEFAULT_DRAG_LEASE_MS)]
    pub lease_ms: u64,
    /// Drags asking for a larger force (N) are refused, for constant forces and spring limits.
    #[arg(long, default_value_t = 1e6)]
    pub max_drag_force: f64,
    /// Mouse springs stiffer than this (per unit mass, 1/s^2) are refused.
    #[arg(long, default_value_t = 1e6)]
    pub max_drag_stiffness: f64,
    /// Mouse-spring targets farther than this from the origin (m) are refused.
    #[arg(long, default_value_t = 1e6)]
    pub max_drag_distance: f64,
    /// Real-time scheduling for the tick thread (SCHED_FIFO) and locked memory, where the
    /// system permits; what it refuses is reported and the run goes on without it.
    #[arg(long)]
    pub realtime: bool,
    /// The SCHED_FIFO priority of --realtime (1 to 99).
    #[arg(long, default_value_t = 20)]
    pub realtime_priority: i32,
    /// Pin the tick thread to this CPU (an error if the process may not run on it).
    #[arg(long, value_name = "N")]
    pub cpu: Option<usize>,
    /// Record the session to FILE from the first tick (MCAP; `keel-server replay FILE`
    /// re-runs it bit for bit; docs/record.md).
    #[arg(long, value_name = "FILE")]
    pub record: Option<String>,
    /// A recording's full state every K ticks (for seeking).
    #[arg(long, value_name = "K", default_value_t = crate::record::DEFAULT_EVERY)]
    pub record_every: u64,
}

/// The limits a drag command must respect.
#[derive(Clone, Copy, Debug)]
pub struct DragLimits {
    pub lease: std::time::Duration,
    pub max_force: f64,
    pub max_stiffness: f64,
    pub max_distance: f64,
}

pub use keel_proto::{MAX_RATE_HZ, MIN_RATE_HZ};

pub fn check_rate(hz: f64) -> Result<f64, String> {
    if hz.is_finite() && (MIN_RATE_HZ..=MAX_RATE_HZ).contains(&hz) {
        Ok(hz)
    } else {
        Err(format!(
            "the rate must be between {MIN_RATE_HZ} and {MAX_RATE_HZ} Hz, got {hz:?}"
        ))
    }
}

pub fn run(args: &RunArgs) -> Result<(), String> {
    // iceoryx2 warns on stderr about normal things (no config file); IOX2_LOG_LEVEL overrides.
    iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);
    let ns = Namespace::new(&args.namespace).map_err(|e| e.to_string())?;
    let rate = check_rate(args.rate).map_err(|e| format!("--rate: {e}"))?;
    let positive = |name: &str, v: f64| {
        if v.is_finite() && v > 0.0 {
            Ok(v)
        } else {
            Err(format!("{name} must be a finite number > 0, got {v}"))
        }
    };
    if args.lease_ms == 0 {
        // A lease of 0 would end every drag before its first refresh.
        return Err("--lease-ms must be >= 1 (a drag with no update for this long ends)".into());
    }
    let limits = DragLimits {
        lease: std::time::Duration::from_millis(args.lease_ms),
        max_force: positive("--max-drag-force", args.max_drag_force)?,
        max_stiffness: positive("--max-drag-stiffness", args.max_drag_stiffness)?,
        max_distance: positive("--max-drag-distance", args.max_drag_distance)?,
    };
    if !(1..=99).contains(&args.realtime_priority) {
        return Err(format!(
            "--realtime-priority must be between 1 and 99, got {}",
            args.realtime_priority
        ));
    }
    realtime::check_cpu(args.cpu)?;
    let sched = realtime::Options {
        realtime: args.realtime,
        priority: args.realtime_priority,
        cpu: args.cpu,
    };
    let scene = load_scene(args.scene.as_deref(), &args.sets, None, None)?;
    let sim = Simulation::new(scene).map_err(|e| e.to_string())?;
    // The build's identity (a hash of this executable) is read now, off any tick.
    let _ = crate::record::this_build();
    let record = server::RecordOptions {
        file: args.record.clone(),
        every: args.record_every,
    };
    let served = server::serve(&ns, sim, rate, args.paused, limits, sched, record);
    if served.is_err() {
        // A start that failed after the ports were made (its nodes are gone with them):
        // iceoryx2's node counter too, as at a clean shutdown.
        ports::remove_leftovers(&ns);
    }
    served
}
