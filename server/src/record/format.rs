//! What a recording holds, message by message (docs/record.md is the same in prose). An MCAP
//! file with four channels:
//!
//! - `/keel/session` (JSON): first a [`Session`] (build, arithmetic settings, the resolved
//!   scene, the state's tick, the drags the core had), last an [`End`] (written when the
//!   recording is finished: its absence means a truncated file or a server that died).
//! - `/keel/commands` (JSON): a [`CommandMsg`] for every change of the core, in the order the
//!   server made them, each with the tick before whose step it took effect.
//! - `/keel/hashes` (binary, [`HASH_BYTES`]): per tick, the XXH3-64 of the positions and
//!   velocities after it ([`TickHash`]).
//! - `/keel/states` (binary): the full state after a tick, every K ticks ([`FullState`]).
//!
//! Binary fields are little-endian; floats are IEEE 754 binary64 as the core holds them.

use serde::{Deserialize, Serialize};

pub const CH_SESSION: &str = "/keel/session";
pub const CH_COMMANDS: &str = "/keel/commands";
pub const CH_HASHES: &str = "/keel/hashes";
pub const CH_STATES: &str = "/keel/states";

/// The format's version, in [`Session::format`].
pub const FORMAT: u32 = 1;

/// The settings that decide the arithmetic of a step (beyond the scene's numbers).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Settings {
    pub integrator: String,
    pub solver: String,
    pub preconditioner: String,
    pub threads: u32,
    pub warm_start: bool,
    pub substeps: u32,
    /// The multigrid hierarchy's precision ("f32"/"f64") when there is one.
    pub multigrid_precision: Option<String>,
}

impl Settings {
    /// The settings that differ from `other`'s, as `name recorded X here Y` phrases.
    pub fn differences(&self, here: &Settings) -> Vec<String> {
        let mut d = Vec::new();
        let mut one = |name: &str, a: String, b: String| {
            if a != b {
                d.push(format!("{name} {a} here {b}"));
            }
        };
        one(
            "integrator",
            self.integrator.clone(),
            here.integrator.clone(),
        );
        one("solver", self.solver.clone(), here.solver.clone());
        one(
            "preconditioner",
            self.preconditioner.clone(),
            here.preconditioner.clone(),
        );
        one(
            "threads",
            self.threads.to_string(),
            here.threads.to_string(),
        );
        one(
            "warm start",
            self.warm_start.to_string(),
            here.warm_start.to_string(),
        );
        one(
            "substeps",
            self.substeps.to_string(),
            here.substeps.to_string(),
        );
        let precision = |p: &Option<String>| p.clone().unwrap_or_else(|| "none".into());
        one(
            "multigrid precision",
            precision(&self.multigrid_precision),
            precision(&here.multigrid_precision),
        );
        d
    }
}

/// What built the recording server: a replay on another build may round differently.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Build {
    /// `keel-server`'s version.
    pub version: String,
    /// XXH3-64 of the server's executable (hex): the same source built twice is another build.
    pub executable_xxh3: String,
    /// `target_arch`-`target_os`.
    pub target: String,
    /// The CPU's vector extensions as detected at run time (faer dispatches on them).
    pub cpu_features: Vec<String>,
}

/// One drag as the core saw it: a constant force or a mouse spring.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ForceRec {
    pub particle: usize,
    pub force: [f64; 3],
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SpringRec {
    pub particle: usize,
    pub target: [f64; 3],
    pub stiffness: f64,
    pub max_force: f64,
}

/// The first message of `/keel/session`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Session {
    pub format: u32,
    pub build: Build,
    pub settings: Settings,
    /// The scene's TOML as the server ran it (every `--set` and `set` applied).
    pub scene: String,
    /// The first tick recorded; the [`FullState`] of tick `start_tick - 1` is the state
    /// before it.
    pub start_tick: u64,
    pub paused: bool,
    /// Ticks of a `step` request still to run.
    pub steps_left: u64,
    pub rate_hz: f64,
    /// A full state every this many ticks.
    pub every: u64,
    pub forces: Vec<ForceRec>,
    pub springs: Vec<SpringRec>,
}

/// The last message of `/keel/session`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct End {
    /// The last tick recorded.
    pub last_tick: u64,
    /// Records the writer thread could not take in time (0: complete).
    pub dropped: u64,
    /// The tick of the first dropped record (when `dropped` > 0).
    pub first_dropped_tick: Option<u64>,
}

/// A change of the core.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "op", rename_all = "snake_case")]
pub enum Command {
    Pause,
    Resume,
    Step {
        ticks: u64,
    },
    /// A running step cut short because its client left (its pending answer dropped): the
    /// ticks it had left are not taken.
    StepCut,
    Reset,
    Rate {
        hz: f64,
    },
    /// A load swapped in: the scene's TOML.
    Load {
        scene: String,
    },
    /// A `set` swapped in, and the scene's TOML after it.
    Set {
        path: String,
        value: String,
        scene: String,
    },
    /// The drags the core was given, complete; `expired` and `dead` count the drags that
    /// ended since the last record by their lease and by their client's death.
    Drags {
        forces: Vec<ForceRec>,
        springs: Vec<SpringRec>,
        expired: u64,
        dead: u64,
    },
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CommandMsg {
    pub tick: u64,
    #[serde(flatten)]
    pub command: Command,
}

/// `/keel/hashes`: tick u64, steps u64, time f64, hash u64, flags u32 (bit 0 stepped,
/// bit 1 paused, bit 2 stalled), substep_limit u32 (the attempts a budgeted tick was allowed,
/// `runtime.step_budget`; 0 without a budget): the one input of a tick that comes from the
/// wall clock, so the replay takes it from here.
pub const HASH_BYTES: usize = 40;

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TickHash {
    pub tick: u64,
    pub steps: u64,
    pub time: f64,
    pub hash: u64,
    pub flags: u32,
    pub substep_limit: u32,
}

pub const STEPPED: u32 = 1;
pub const PAUSED: u32 = 2;
pub const STALLED: u32 = 4;

impl TickHash {
    pub fn encode(&self) -> [u8; HASH_BYTES] {
        let mut b = [0u8; HASH_BYTES];
        b[0..8].copy_from_slice(&self.tick.to_le_bytes());
        b[8..16].copy_from_slice(&self.steps.to_le_bytes());
        b[16..24].copy_from_slice(&self.time.to_le_bytes());
        b[24..32].copy_from_slice(&self.hash.to_le_bytes());
        b[32..36].copy_from_slice(&self.flags.to_le_bytes());
        b[36..40].copy_from_slice(&self.substep_limit.to_le_bytes());
        b
    }

    pub fn decode(b: &[u8]) -> Result<TickHash, String> {
        if b.len() != HASH_BYTES {
            return Err(format!(
                "a {CH_HASHES} message is {HASH_BYTES} bytes, got {}",
                b.len()
            ));
        }
        Ok(TickHash {
            tick: u64_at(b, 0),
            steps: u64_at(b, 8),
            time: f64::from_bits(u64_at(b, 16)),
            hash: u64_at(b, 24),
            flags: u32::from_le_bytes(b[32..36].try_into().unwrap_or_default()),
            substep_limit: u32::from_le_bytes(b[36..40].try_into().unwrap_or_default()),
        })
    }
}

/// `/keel/states`: tick u64, steps u64, time f64, n u64, then the positions (3n f64,
/// x0 y0 z0 x1 ...), then the velocities (3n f64).
pub const STATE_HEADER_BYTES: usize = 32;

#[derive(Clone, Debug, PartialEq)]
pub struct FullState {
    pub tick: u64,
    pub steps: u64,
    pub time: f64,
    /// Positions then velocities, 6n values.
    pub xv: Vec<f64>,
}

impl FullState {
    pub fn particles(&self) -> usize {
        self.xv.len() / 6
    }

    pub fn decode(b: &[u8]) -> Result<FullState, String> {
        let bad = || format!("a {CH_STATES} message of {} bytes is malformed", b.len());
        if b.len() < STATE_HEADER_BYTES {
            return Err(bad());
        }
        let n = usize::try_from(u64_at(b, 24)).map_err(|_| bad())?;
        let want = n
            .checked_mul(48)
            .and_then(|x| x.checked_add(STATE_HEADER_BYTES))
            .ok_or_else(bad)?;
        if b.len() != want {
            return Err(bad());
        }
        let xv = b[STATE_HEADER_BYTES..]
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().unwrap_or_default()))
            .collect();
        Ok(FullState {
            tick: u64_at(b, 0),
            steps: u64_at(b, 8),
            time: f64::from_bits(u64_at(b, 16)),
            xv,
        })
    }
}

/// Writes a full state's message into `out` (cleared first).
pub fn encode_state(tick: u64, steps: u64, time: f64, xv: &[f64], out: &mut Vec<u8>) {
    out.clear();
    out.extend_from_slice(&tick.to_le_bytes());
    out.extend_from_slice(&steps.to_le_bytes());
    out.extend_from_slice(&time.to_le_bytes());
    out.extend_from_slice(&((xv.len() / 6) as u64).to_le_bytes());
    for v in xv {
        out.extend_from_slice(&v.to_le_bytes());
    }
}

fn u64_at(b: &[u8], at: usize) -> u64 {
    u64::from_le_bytes(b[at..at + 8].try_into().unwrap_or_default())
}

/// The JSON schema of `/keel/commands` (MCAP schema `keel.Command`, encoding jsonschema).
pub const COMMAND_SCHEMA: &str = r##"{
  "title": "keel.Command",
  "type": "object",
  "required": ["tick", "op"],
  "properties": {
    "tick": {"type": "integer", "description": "the tick before whose step the change took effect"},
    "op": {"enum": ["pause", "resume", "step", "reset", "rate", "load", "set", "drags"]},
    "ticks": {"type": "integer", "description": "step: ticks asked for"},
    "hz": {"type": "number", "description": "rate: the new tick rate"},
    "path": {"type": "string", "description": "set: the dotted path"},
    "value": {"type": "string", "description": "set: the value as sent"},
    "scene": {"type": "string", "description": "load, set: the scene's TOML after it"},
    "forces": {"type": "array", "items": {"type": "object",
      "properties": {"particle": {"type": "integer"}, "force": {"type": "array", "items": {"type": "number"}}}}},
    "springs": {"type": "array", "items": {"type": "object",
      "properties": {"particle": {"type": "integer"}, "target": {"type": "array", "items": {"type": "number"}},
                     "stiffness": {"type": "number"}, "max_force": {"type": "number"}}}},
    "expired": {"type": "integer", "description": "drags: ended by their lease since the last record"},
    "dead": {"type": "integer", "description": "drags: ended by their client's death since the last record"}
  }
}"##;

/// The JSON schema of `/keel/session` (MCAP schema `keel.Session`).
pub const SESSION_SCHEMA: &str = r##"{
  "title": "keel.Session",
  "description": "first message: the session (format, build, settings, scene, start_tick, paused, steps_left, rate_hz, every, forces, springs); last: the end (last_tick, dropped, first_dropped_tick)",
  "type": "object"
}"##;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hashes_and_states_round_trip_and_bad_lengths_are_refused() {
        let h = TickHash {
            tick: 7,
            steps: 9,
            time: 0.125,
            hash: u64::MAX - 3,
            flags: STEPPED | STALLED,
            substep_limit: 3,
        };
        assert_eq!(TickHash::decode(&h.encode()), Ok(h));
        assert!(TickHash::decode(&[0; 39]).unwrap_err().contains("40 bytes"));
        let xv: Vec<f64> = (0..12).map(|i| i as f64 * 0.1).collect();
        let mut b = Vec::new();
        encode_state(3, 4, 0.5, &xv, &mut b);
        let s = FullState::decode(&b).unwrap();
        assert_eq!((s.tick, s.steps, s.time, s.particles()), (3, 4, 0.5, 2));
        assert_eq!(s.xv, xv);
        assert!(FullState::decode(&b[..b.len() - 1])
            .unwrap_err()
            .contains("malformed"));
    }

    #[test]
    fn commands_are_json_with_their_tick_and_op() {
        let c = CommandMsg {
            tick: 12,
            command: Command::Drags {
                forces: vec![ForceRec {
                    particle: 3,
                    force: [0.1, -2.0, 1e-300],
                }],
                springs: vec![],
                expired: 1,
                dead: 0,
            },
        };
        let j = serde_json::to_string(&c).unwrap();
        assert!(j.starts_with(r#"{"tick":12,"op":"drags""#), "{j}");
        assert_eq!(serde_json::from_str::<CommandMsg>(&j).unwrap(), c);
    }
}
