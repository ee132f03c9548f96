//! The recording's writer thread: takes [`Record`]s from the bounded queue, encodes them
//! (JSON for the session and the commands, the binary layouts of [`format`] for hashes and
//! states) and writes the MCAP file. Full-state buffers go back to the tick's pool once
//! written. The file is finished (summary, footer) when the queue ends.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::sync::mpsc::{self, Receiver, SyncSender};

use mcap::records::MessageHeader;
use mcap::{WriteOptions, Writer};

use super::format::{self, Command, CommandMsg, ForceRec, Session, SpringRec};
use super::{scene_toml, this_build, Record, QUEUE, STATE_BUFFERS};

type Queues = (
    SyncSender<Record>,
    Receiver<Vec<f64>>,
    Receiver<Result<String, String>>,
);

/// Starts the writer on `file`: it writes the session and the initial state first. Returns
/// the queue, the pool of state buffers (`values` f64 each) and the channel of its result.
pub fn spawn(
    file: File,
    path: &str,
    session: Session,
    initial: Record,
    values: usize,
) -> Result<Queues, String> {
    let (queue, records) = mpsc::sync_channel::<Record>(QUEUE);
    let (pool_back, pool) = mpsc::sync_channel::<Vec<f64>>(STATE_BUFFERS);
    for _ in 0..STATE_BUFFERS {
        let _ = pool_back.try_send(Vec::with_capacity(values));
    }
    let (done_tx, done) = mpsc::sync_channel(1);
    let path = path.to_string();
    std::thread::Builder::new()
        .name("keel-recorder".into())
        .spawn(move || {
            let r = write_all(file, &path, session, initial, records, pool_back);
            if let Err(e) = &r {
                eprintln!("keel-server: recording {path}: {e}");
            }
            let _ = done_tx.send(r);
        })
        .map_err(|e| format!("cannot start the recording's writer thread: {e}"))?;
    Ok((queue, pool, done))
}

struct Channels {
    session: u16,
    commands: u16,
    hashes: u16,
    states: u16,
    seq: [u32; 4],
}

fn write_all(
    file: File,
    path: &str,
    mut session: Session,
    initial: Record,
    records: Receiver<Record>,
    pool: SyncSender<Vec<f64>>,
) -> Result<String, String> {
    // mcap's I/O error says only "I/O error from writing, ...": the io::Error inside it
    // says what (No space left on device).
    let err = |e: mcap::McapError| match e {
        mcap::McapError::Io(io) => format!("writing {path}: {io}"),
        e => format!("writing {path}: {e}"),
    };
    let options = WriteOptions::new()
        .compression(None)
        .profile("keel")
        .library(format!("keel-server {}", env!("CARGO_PKG_VERSION")));
    let mut w = Writer::with_options(BufWriter::new(file), options).map_err(err)?;
    let json_schema = |w: &mut Writer<_>, name: &str, text: &str| {
        w.add_schema(name, "jsonschema", text.as_bytes())
    };
    let cmd_schema = json_schema(&mut w, "keel.Command", format::COMMAND_SCHEMA).map_err(err)?;
    let ses_schema = json_schema(&mut w, "keel.Session", format::SESSION_SCHEMA).map_err(err)?;
    let layout = |text: &str| BTreeMap::from([("layout".to_string(), text.to_string())]);
    let mut ch = Channels {
        session: w
            .add_channel(ses_schema, format::CH_SESSION, "json", &BTreeMap::new())
            .map_err(err)?,
        commands: w
            .add_channel(cmd_schema, format::CH_COMMANDS, "json", &BTreeMap::new())
            .map_err(err)?,
        hashes: w
            .add_channel(
                0,
                format::CH_HASHES,
                "keel.tick_hash.v1",
                &layout(
                    "little-endian: tick u64, steps u64, time f64, xxh3_64 of positions then \
                     velocities u64, flags u32 (1 stepped, 2 paused, 4 stalled), substep_limit u32",
                ),
            )
            .map_err(err)?,
        states: w
            .add_channel(
                0,
                format::CH_STATES,
                "keel.full_state.v1",
                &layout(
                    "little-endian: tick u64, steps u64, time f64, n u64, positions 3n f64, \
                     velocities 3n f64",
                ),
            )
            .map_err(err)?,
        seq: [0; 4],
    };
    session.build = this_build();
    let meta = BTreeMap::from([
        ("version".to_string(), session.build.version.clone()),
        (
            "executable_xxh3".to_string(),
            session.build.executable_xxh3.clone(),
        ),
        ("target".to_string(), session.build.target.clone()),
        (
            "cpu_features".to_string(),
            session.build.cpu_features.join(","),
        ),
        (
            "integrator".to_string(),
            session.settings.integrator.clone(),
        ),
        ("solver".to_string(), session.settings.solver.clone()),
        ("threads".to_string(), session.settings.threads.to_string()),
        ("start_tick".to_string(), session.start_tick.to_string()),
    ]);
    w.write_metadata(&mcap::records::Metadata {
        name: "keel.session".into(),
        metadata: meta,
    })
    .map_err(err)?;
    let text = serde_json::to_vec(&session).map_err(|e| e.to_string())?;
    // The session's time is the initial state's: the wall clock when the recording began.
    let started = match &initial {
        Record::State { wall_ns, .. } => *wall_ns,
        _ => super::wall_ns(),
    };
    put(&mut w, &mut ch, 0, started, &text).map_err(err)?;
    let mut bytes = Vec::new();
    let mut ticks = 0u64;
    let mut ended = false;
    for r in std::iter::once(initial).chain(records.iter()) {
        match r {
            Record::End(end) => {
                let text = serde_json::to_vec(&end).map_err(|e| e.to_string())?;
                put(&mut w, &mut ch, 0, super::wall_ns(), &text).map_err(err)?;
                ended = true;
                break;
            }
            Record::Hash { wall_ns, hash } => {
                ticks += 1;
                put(&mut w, &mut ch, 2, wall_ns, &hash.encode()).map_err(err)?;
            }
            Record::State {
                wall_ns,
                tick,
                steps,
                time,
                xv,
            } => {
                format::encode_state(tick, steps, time, &xv, &mut bytes);
                put(&mut w, &mut ch, 3, wall_ns, &bytes).map_err(err)?;
                let _ = pool.try_send(xv);
            }
            Record::Command {
                tick,
                wall_ns,
                command,
            } => command_msg(&mut w, &mut ch, tick, wall_ns, command).map_err(err)?,
            Record::Scene {
                tick,
                wall_ns,
                set,
                scene,
            } => {
                let scene = scene_toml(&scene)?;
                let command = match set {
                    Some((path, value)) => Command::Set { path, value, scene },
                    None => Command::Load { scene },
                };
                command_msg(&mut w, &mut ch, tick, wall_ns, command).map_err(err)?;
            }
            Record::Drags {
                tick,
                wall_ns,
                count,
                drags,
                expired,
                dead,
            } => {
                let d = &drags[..count];
                let command = Command::Drags {
                    forces: d
                        .iter()
                        .filter(|d| !d.spring)
                        .map(|d| ForceRec {
                            particle: d.particle,
                            force: d.v,
                        })
                        .collect(),
                    springs: d
                        .iter()
                        .filter(|d| d.spring)
                        .map(|d| SpringRec {
                            particle: d.particle,
                            target: d.v,
                            stiffness: d.stiffness,
                            max_force: d.max_force,
                        })
                        .collect(),
                    expired,
                    dead,
                };
                command_msg(&mut w, &mut ch, tick, wall_ns, command).map_err(err)?;
            }
        }
    }
    w.finish().map_err(err)?;
    Ok(format!(
        "recorded {ticks} tick(s) to {path}{}",
        if ended {
            ""
        } else {
            " (ended without its end record: a replay refuses it)"
        }
    ))
}

fn command_msg(
    w: &mut Writer<BufWriter<File>>,
    ch: &mut Channels,
    tick: u64,
    wall_ns: u64,
    command: Command,
) -> mcap::McapResult<()> {
    let text = serde_json::to_vec(&CommandMsg { tick, command }).unwrap_or_default();
    put(w, ch, 1, wall_ns, &text)
}

fn put(
    w: &mut Writer<BufWriter<File>>,
    ch: &mut Channels,
    which: usize,
    wall_ns: u64,
    data: &[u8],
) -> mcap::McapResult<()> {
    let channel_id = [ch.session, ch.commands, ch.hashes, ch.states][which];
    let sequence = ch.seq[which];
    ch.seq[which] = sequence.wrapping_add(1);
    w.write_to_known_channel(
        &MessageHeader {
            channel_id,
            sequence,
            log_time: wall_ns,
            publish_time: wall_ns,
        },
        data,
    )
}
