//! `keel-server replay FILE`: re-runs a recording headless, as fast as it goes, through the
//! server's own `Runtime` (`apply`, the load swap, `advance`: no second stepping loop), and
//! compares every tick's state hash with the recorded one. Identical, or the first tick that
//! differs, with the largest difference at the first full state from there.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use iceoryx2::node::NodeWaitFailure;
use keel_proto::Namespace;

use keel_sim::{Scene, Simulation};

use super::format::{
    Build, CommandMsg, End, FullState, Session, TickHash, CH_COMMANDS, CH_HASHES, CH_SESSION,
    CH_STATES, PAUSED, STALLED, STEPPED,
};
use super::{settings, state_hash, this_build};
use crate::runtime::drags::Drags;
use crate::runtime::liveness::Liveness;
use crate::runtime::ports::Ports;
use crate::runtime::server::Runtime;
use crate::runtime::DragLimits;

#[derive(Debug, clap::Args)]
pub struct ReplayArgs {
    /// The recording (`run --record FILE` or `keel record start FILE`).
    pub file: PathBuf,
    /// Replay a recording made by another build, CPU or arithmetic settings, and report how
    /// they differ (bit-equality is then not promised).
    #[arg(long)]
    pub allow_drift: bool,
    /// Replay at the recorded rate and publish every replayed tick's state, stats and scene
    /// under this namespace, as a server does: `keel watch`, the viewer and the Python
    /// subscriber can watch the recorded session (drags and control requests are not taken).
    #[arg(long, value_name = "NAMESPACE")]
    pub publish: Option<String>,
    /// With --publish: publish from this tick on. The ticks before it are replayed as fast
    /// as they go (each still checked against its hash): a full state does not hold the
    /// solver's history (the warm start, BDF2's previous step, the budget controller's), so
    /// a replay started from one would not be bit-exact.
    #[arg(long, value_name = "TICK", requires = "publish")]
    pub from: Option<u64>,
}

/// A recording, read whole.
pub struct Recording {
    pub session: Session,
    pub end: Option<End>,
    pub commands: Vec<CommandMsg>,
    pub hashes: Vec<TickHash>,
    pub states: BTreeMap<u64, FullState>,
    /// Every channel's topic, in the order met.
    pub topics: Vec<String>,
}

impl Recording {
    pub fn read(path: &std::path::Path) -> Result<Recording, String> {
        let name = path.display();
        // Only a regular file: reading a FIFO waits for a writer, for good.
        let meta = std::fs::metadata(path).map_err(|e| format!("{name}: cannot read: {e}"))?;
        if !meta.is_file() {
            return Err(format!(
                "{name}: not a regular file (a recording is a file `record` wrote)"
            ));
        }
        let bytes = std::fs::read(path).map_err(|e| format!("{name}: cannot read: {e}"))?;
        let broken = |e: &dyn std::fmt::Display| {
            format!("{name}: not a complete keel recording (truncated or corrupt?): {e}")
        };
        if !bytes.starts_with(mcap::MAGIC) {
            return Err(format!(
                "{name}: not an MCAP file (it does not begin with MCAP's magic bytes): a \
                 recording is a file `record` wrote"
            ));
        }
        check_whole(&bytes).map_err(|e| broken(&e))?;
        // Chunk CRCs checked: a flipped byte anywhere in the data is found.
        let stream = mcap::MessageStream::new_with_options(
            &bytes,
            mcap::read::Options::ValidateChunkCrcs.into(),
        )
        .map_err(|e| broken(&e))?;
        let mut session = None;
        let mut end = None;
        let mut commands = Vec::new();
        let mut hashes = Vec::new();
        let mut states = BTreeMap::new();
        let mut topics: Vec<String> = Vec::new();
        for m in stream {
            let m = m.map_err(|e| broken(&e))?;
            let topic = m.channel.topic.as_str();
            if !topics.iter().any(|t| t == topic) {
                topics.push(topic.to_string());
            }
            let data = &m.data[..];
            match topic {
                CH_SESSION if session.is_none() => {
                    session = Some(
                        strict::<Session>(data)
                            .map_err(|e| broken(&format!("its session record: {e}")))?,
                    )
                }
                CH_SESSION => {
                    end = Some(
                        strict::<End>(data).map_err(|e| broken(&format!("its end record: {e}")))?,
                    )
                }
                CH_COMMANDS => commands.push(
                    strict::<CommandMsg>(data)
                        .map_err(|e| broken(&format!("command {}: {e}", m.sequence)))?,
                ),
                CH_HASHES => hashes.push(TickHash::decode(data).map_err(|e| broken(&e))?),
                CH_STATES => {
                    let s = FullState::decode(data).map_err(|e| broken(&e))?;
                    states.insert(s.tick, s);
                }
                _ => {}
            }
        }
        let session = session.ok_or_else(|| broken(&"it has no session record"))?;
        // Each full state must be the state its tick's hash was taken of.
        let by_tick: BTreeMap<u64, u64> = hashes.iter().map(|h| (h.tick, h.hash)).collect();
        for (tick, s) in &states {
            let h = xxhash_rust::xxh3::xxh3_64(bytemuck::cast_slice(&s.xv));
            if by_tick.get(tick).is_some_and(|&want| want != h) {
                return Err(broken(&format!(
                    "the full state of tick {tick} does not match its hash"
                )));
            }
        }
        if session.format != super::format::FORMAT {
            return Err(format!(
                "{name}: recording format {} (this build reads {})",
                session.format,
                super::format::FORMAT
            ));
        }
        Ok(Recording {
            session,
            end,
            commands,
            hashes,
            states,
            topics,
        })
    }
}

/// Every byte of the file checked, before any is read as a record: the chunks' CRCs, the
/// data section's CRC (every record before the summary: chunks, message indexes, metadata),
/// the summary's CRC, and nothing after the end magic. The message stream alone checks the
/// chunks only and stops at the data's end, so a flipped byte in a message index, the
/// metadata or the summary, or bytes appended (a second file after the first), passed.
fn check_whole(bytes: &[u8]) -> Result<(), mcap::McapError> {
    use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};
    // A chunk's CRC before any record in it is read, and no record longer than the file:
    // lengths read from a damaged file are not trusted for arithmetic.
    let options = LinearReaderOptions::default()
        .with_prevalidate_chunk_crcs(true)
        .with_record_length_limit(bytes.len())
        .with_validate_chunk_crcs(true)
        .with_validate_data_section_crc(true)
        .with_validate_summary_section_crc(true)
        .with_check_finishes_after_end_magic(true);
    let mut reader = LinearReader::new_with_options(options);
    let mut at = 0;
    while let Some(event) = reader.next_event() {
        if let LinearReadEvent::ReadRequest(need) = event? {
            let n = need.min(bytes.len() - at);
            reader.insert(n).copy_from_slice(&bytes[at..at + n]);
            reader.notify_read(n);
            at += n;
        }
    }
    Ok(())
}

/// What differs between the recording's build and this one.
fn build_drift(rec: &Build, now: &Build) -> Vec<String> {
    let mut d = Vec::new();
    if rec.version != now.version {
        d.push(format!("version {} here {}", rec.version, now.version));
    }
    if rec.executable_xxh3 != now.executable_xxh3 {
        d.push(format!(
            "executable xxh3 {} here {} (another build)",
            rec.executable_xxh3, now.executable_xxh3
        ));
    }
    if rec.target != now.target {
        d.push(format!("target {} here {}", rec.target, now.target));
    }
    if rec.cpu_features != now.cpu_features {
        d.push(format!(
            "CPU features [{}] here [{}]",
            rec.cpu_features.join(","),
            now.cpu_features.join(",")
        ));
    }
    d
}

/// The outcome of a replay.
pub enum Verdict {
    Identical { ticks: u64 },
    Diverged { tick: u64, report: String },
}

/// Runs `keel-server replay`; Ok(true) when identical.
pub fn run(args: &ReplayArgs) -> Result<bool, String> {
    iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);
    let rec = Recording::read(&args.file)?;
    let name = args.file.display().to_string();
    let publish = match &args.publish {
        Some(ns) => Some(Namespace::new(ns).map_err(|e| format!("--publish: {e}"))?),
        None => None,
    };
    if let Some(from) = args.from {
        let (first, last) = match (rec.hashes.first(), rec.hashes.last()) {
            (Some(a), Some(b)) => (a.tick, b.tick),
            _ => return Err(format!("{name}: the recording holds no tick")),
        };
        if !(first..=last).contains(&from) {
            return Err(format!(
                "--from {from}: {name} holds ticks {first} to {last}"
            ));
        }
    }
    let publish = publish.map(|ns| (ns, args.from.unwrap_or(0)));
    match replay(&rec, &name, args.allow_drift, publish.as_ref())? {
        Verdict::Identical { ticks } => {
            println!("identical: {ticks} ticks");
            Ok(true)
        }
        Verdict::Diverged { report, .. } => {
            println!("{report}");
            Ok(false)
        }
    }
}

/// Replays `rec`; with `publish` (a namespace and a tick), at the recorded rate under that
/// namespace from that tick on, as fast as it goes before it.
pub fn replay(
    rec: &Recording,
    name: &str,
    allow_drift: bool,
    publish: Option<&(Namespace, u64)>,
) -> Result<Verdict, String> {
    let mut ports = None;
    let verdict = run_ticks(rec, name, allow_drift, publish, &mut ports);
    if let (Some((ns, _)), Some(p)) = (publish, ports) {
        drop(p);
        crate::runtime::ports::remove_leftovers(ns);
    }
    verdict
}

fn run_ticks(
    rec: &Recording,
    name: &str,
    allow_drift: bool,
    publish: Option<&(Namespace, u64)>,
    ports_out: &mut Option<Ports>,
) -> Result<Verdict, String> {
    let s = &rec.session;
    let end = rec.end.as_ref().ok_or_else(|| {
        format!(
            "{name}: the recording has no end record (truncated, or the server died while \
             recording)"
        )
    })?;
    if end.dropped > 0 {
        return Err(format!(
            "{name}: the recording is incomplete: {} record(s) were dropped from tick {} on \
             (the writer fell behind); it cannot be replayed",
            end.dropped,
            end.first_dropped_tick.unwrap_or(0)
        ));
    }
    if rec.hashes.last().map(|h| h.tick) != Some(end.last_tick) {
        return Err(format!(
            "{name}: its end record says the last tick is {}, its hashes end at {} (ticks \
             missing or added)",
            end.last_tick,
            rec.hashes
                .last()
                .map_or("no tick".to_string(), |h| format!("tick {}", h.tick))
        ));
    }
    // A command can name the tick after the last (swapped in just before the recording
    // stopped), no later one: such a command was dropped silently, and the file called
    // identical though a command in it never ran (found from outside).
    if let Some(c) = rec
        .commands
        .iter()
        .find(|c| c.tick > end.last_tick.saturating_add(1))
    {
        return Err(format!(
            "{name}: a command of tick {} comes after the recording's last tick {}",
            c.tick, end.last_tick
        ));
    }
    let scene = Scene::from_text(&s.scene, name).map_err(|e| e.to_string())?;
    let sim = Simulation::new(scene).map_err(|e| e.to_string())?;
    let mut drift = build_drift(&s.build, &this_build());
    let here = settings(&sim);
    if here != s.settings {
        drift.push(format!(
            "arithmetic settings: {}",
            s.settings.differences(&here).join(", ")
        ));
    }
    if !drift.is_empty() {
        if !allow_drift {
            return Err(format!(
                "{name} was recorded under other conditions than this replay's: {}; bit-equality \
                 holds only on the same build, CPU features and settings (--allow-drift replays \
                 it anyway and reports the drift)",
                drift.join("; ")
            ));
        }
        for d in &drift {
            println!("drift: {d}");
        }
    }

    let limits = DragLimits {
        lease: std::time::Duration::from_millis(keel_proto::DEFAULT_DRAG_LEASE_MS),
        max_force: f64::INFINITY,
        max_stiffness: f64::INFINITY,
        max_distance: f64::INFINITY,
    };
    let drags = Drags::new(limits);
    let topo = Runtime::first_topology(&sim, &drags);
    let liveness = Liveness::start(iceoryx2::config::Config::global_config().clone());
    let mut rt = Runtime::new(sim, topo, drags, s.rate_hz, s.paused, liveness, [0, 0])
        .map_err(|e| format!("{name}: its session: {e}"))?;

    let first = s.start_tick;
    let initial = rec.states.get(&first.saturating_sub(1)).ok_or_else(|| {
        format!(
            "{name}: the recording has no initial state (tick {})",
            first.saturating_sub(1)
        )
    })?;
    let mut state = rt.sim().state().clone();
    if initial.particles() != state.len() {
        return Err(format!(
            "{name}: the initial state has {} particles, its scene {}",
            initial.particles(),
            state.len()
        ));
    }
    unpack(initial, &mut state);
    rt.replay_begin(
        first.saturating_sub(1),
        s.paused,
        s.steps_left,
        &s.forces,
        &s.springs,
        &state,
        initial.time,
        initial.steps,
    )
    .map_err(|e| format!("{name}: {e}"))?;

    let from = publish.map_or(0, |(_, from)| *from);
    if let Some((ns, _)) = publish {
        let p = Ports::create(ns, rt.sim().state().len(), rt.topology_items())?;
        // A SIGCONT after a SIGTERM (`timeout`, systemd) no longer erases it.
        let asked = keel_proto::services::keep_termination_requests(&p.node);
        // Kept by the caller either way: it removes the namespace's files after them.
        *ports_out = Some(p);
        if asked {
            return Err(format!("{name}: replay interrupted before its first tick"));
        }
        eprintln!(
            "keel-server: replaying {name} at {} Hz in namespace `{ns}`",
            s.rate_hz
        );
    }
    let ports = ports_out.as_ref();
    let mut due = Instant::now();
    let mut commands = rec.commands.iter().peekable();
    let mut diverged: Option<(u64, String)> = None;
    let mut ticks = 0;
    for h in &rec.hashes {
        let tick = rt_tick_next(&mut ticks, first);
        if h.tick < tick {
            return Err(format!(
                "{name}: a hash of tick {} comes again or out of order (after tick {})",
                h.tick,
                tick - 1
            ));
        }
        if h.tick != tick {
            return Err(format!(
                "{name}: the hash of tick {tick} is missing (the next is tick {})",
                h.tick
            ));
        }
        while let Some(c) = commands.next_if(|c| c.tick <= tick) {
            if c.tick < tick {
                return Err(format!(
                    "{name}: a command of tick {} is out of order (at tick {tick})",
                    c.tick
                ));
            }
            rt.replay_command(&c.command)
                .map_err(|e| format!("tick {tick}: replaying {:?}: {e}", op_name(c)))?;
            if let Some(p) = ports.filter(|_| tick >= from) {
                rt.replay_publish_changes(p);
            }
            if let super::format::Command::Set { scene, path, .. } = &c.command {
                if super::scene_toml(rt.scene())? != *scene && diverged.is_none() {
                    // A difference like any other: refused unless --allow-drift.
                    let what =
                        format!("tick {tick}: `set {path}` gave another scene than recorded");
                    if !allow_drift {
                        return Err(format!(
                            "{name}: {what} (--allow-drift replays it anyway and reports the \
                             drift)"
                        ));
                    }
                    println!("drift: {what}");
                }
            }
        }
        let stepped = rt.replay_tick(h.substep_limit);
        let got = state_hash(rt.sim().state());
        if let Some(p) = ports.filter(|_| tick >= from) {
            if tick == from {
                due = Instant::now();
            }
            rt.replay_publish(p);
            // On the recorded rate's grid; SIGINT or SIGTERM ends the replay.
            due += Duration::from_secs_f64(1.0 / rt.rate_hz());
            let left = due.saturating_duration_since(Instant::now());
            if let Err(NodeWaitFailure::TerminationRequest) = p.node.wait(left) {
                rt.bye(p);
                return Err(format!("{name}: replay interrupted at tick {tick}"));
            }
        }
        if diverged.is_none() {
            let sim = rt.sim();
            let flag = |on: bool, bit: u32| if on { bit } else { 0 };
            let flags = flag(stepped, super::format::STEPPED)
                | flag(rt.is_paused(), super::format::PAUSED)
                | flag(sim.stall().is_some(), super::format::STALLED);
            let words = |f: u32| {
                let mut w = Vec::new();
                for (bit, word) in [
                    (super::format::STEPPED, "stepped"),
                    (super::format::PAUSED, "paused"),
                    (super::format::STALLED, "stalled"),
                ] {
                    if f & bit != 0 {
                        w.push(word);
                    }
                }
                if w.is_empty() {
                    "none".to_string()
                } else {
                    w.join(", ")
                }
            };
            let why = if got != h.hash {
                Some(format!(
                    "hash recorded {:016x}, replayed {got:016x}",
                    h.hash
                ))
            } else if flags != h.flags & (STEPPED | PAUSED | STALLED) {
                Some(format!(
                    "flags recorded {}, replayed {}",
                    words(h.flags),
                    words(flags)
                ))
            } else if sim.steps() != h.steps || sim.time().to_bits() != h.time.to_bits() {
                Some(format!(
                    "steps and time recorded {} and {:e} s, replayed {} and {:e} s",
                    h.steps,
                    h.time,
                    sim.steps(),
                    sim.time()
                ))
            } else {
                None
            };
            if let Some(why) = why {
                diverged = Some((tick, why));
            }
        }
        if let Some((at, why)) = &diverged {
            if let Some(full) = rec.states.get(&tick) {
                let diff = largest_difference(full, rt.sim().state());
                return Ok(Verdict::Diverged {
                    tick: *at,
                    report: format!(
                        "diverged at tick {at} ({why}); largest difference at tick {tick} (the \
                         first full state from there): {diff}"
                    ),
                });
            }
        }
    }
    // What is left: a command swapped in just before the recording stopped (it names the
    // next tick, which was not recorded), judged as the server judges it; a `set`'s scene is
    // not compared (no tick of it was recorded to differ).
    for c in commands {
        rt.replay_command(&c.command)
            .map_err(|e| format!("tick {}: replaying {:?}: {e}", c.tick, op_name(c)))?;
    }
    if let Some(p) = ports {
        rt.bye(p);
    }
    if let Some((at, why)) = diverged {
        return Ok(Verdict::Diverged {
            tick: at,
            report: format!(
                "diverged at tick {at} ({why}); no full state recorded after it to measure the \
                 difference"
            ),
        });
    }
    if ticks == 0 {
        return Err(format!("{name}: the recording holds no tick"));
    }
    Ok(Verdict::Identical { ticks })
}

fn rt_tick_next(ticks: &mut u64, first: u64) -> u64 {
    let t = first + *ticks;
    *ticks += 1;
    t
}

fn op_name(c: &CommandMsg) -> String {
    serde_json::to_value(&c.command)
        .ok()
        .and_then(|v| v.get("op").and_then(|o| o.as_str()).map(String::from))
        .unwrap_or_default()
}

fn unpack(full: &FullState, state: &mut keel_sim::State) {
    let n = full.particles();
    let (x, v) = full.xv.split_at(3 * n);
    for (i, p) in state.x.iter_mut().enumerate() {
        *p = keel_sim::Vec3::new(x[3 * i], x[3 * i + 1], x[3 * i + 2]);
    }
    for (i, p) in state.v.iter_mut().enumerate() {
        *p = keel_sim::Vec3::new(v[3 * i], v[3 * i + 1], v[3 * i + 2]);
    }
}

/// The largest component difference of positions and of velocities, and where.
fn largest_difference(full: &FullState, s: &keel_sim::State) -> String {
    if full.particles() != s.len() {
        return format!(
            "the recorded state has {} particles, the replay {}",
            full.particles(),
            s.len()
        );
    }
    let n = s.len();
    let worst = |recorded: &[f64], here: &[keel_sim::Vec3]| {
        let mut best = (0.0f64, 0usize);
        for (i, p) in here.iter().enumerate() {
            for k in 0..3 {
                let d = (recorded[3 * i + k] - p[k]).abs();
                if d > best.0 || d.is_nan() {
                    best = (d, i);
                }
            }
        }
        best
    };
    let (dx, ix) = worst(&full.xv[..3 * n], &s.x);
    let (dv, iv) = worst(&full.xv[3 * n..], &s.v);
    format!("position {dx:e} m (particle {ix}), velocity {dv:e} m/s (particle {iv})")
}

/// A record's JSON read as `T`, refusing a field `T` does not have (serde ignores one, and
/// `deny_unknown_fields` does not work with the commands' flattened tag): a recording is a
/// file anyone can edit, and a field the replay would drop is named, not ignored.
fn strict<T: serde::de::DeserializeOwned + serde::Serialize>(data: &[u8]) -> Result<T, String> {
    let given: serde_json::Value = serde_json::from_slice(data).map_err(|e| e.to_string())?;
    let t: T = serde_json::from_value(given.clone()).map_err(|e| e.to_string())?;
    let known = serde_json::to_value(&t).map_err(|e| e.to_string())?;
    match unknown_field(&given, &known, "") {
        Some(field) => Err(format!("unknown field `{field}`")),
        None => Ok(t),
    }
}

/// The first key of `given` (dotted from the top) that `known` does not have.
fn unknown_field(given: &serde_json::Value, known: &serde_json::Value, at: &str) -> Option<String> {
    use serde_json::Value;
    match (given, known) {
        (Value::Object(g), Value::Object(k)) => g.iter().find_map(|(key, v)| {
            let path = if at.is_empty() {
                key.clone()
            } else {
                format!("{at}.{key}")
            };
            match k.get(key) {
                None => Some(path),
                Some(kv) => unknown_field(v, kv, &path),
            }
        }),
        (Value::Array(g), Value::Array(k)) => g
            .iter()
            .zip(k)
            .enumerate()
            .find_map(|(i, (gv, kv))| unknown_field(gv, kv, &format!("{at}.{i}"))),
        _ => None,
    }
}
