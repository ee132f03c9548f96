//! Control requests as data: [`Control::parse`] turns a wire request into a [`Control`],
//! checking everything that needs no server state (the op, the text, the step count, the
//! rate, the `PATH=VALUE` form), and `Runtime::apply` (in `server.rs`) carries it out. A
//! `Control` is plain data, so it can be unit-tested, logged, and turned back into the same
//! request ([`Control::to_request`]) for a replay.
//!
//! Each request is carried out at once (between ticks) and answered ok or with the error; a
//! failed request changes nothing. Two are exceptions in timing: `step N`, whose N ticks run
//! on the schedule, one per period, the answer coming when the last one is done; and a load or
//! a `set`, built off the tick thread (`loader.rs`) and answered when it is swapped in.

use keel_proto::{op, ControlRequest};

use super::check_rate;

/// Most ticks one `step` request may ask for.
pub const MAX_STEP: u64 = 10_000_000;

/// One control request, parsed and checked as far as it can be without the server.
#[derive(Clone, Debug, PartialEq)]
pub enum Control {
    /// Answers with the status; changes nothing.
    Ping,
    Pause,
    /// Steps again; cuts a running `step` short.
    Resume,
    /// `ticks` ticks (1 to [`MAX_STEP`]), only while paused.
    Step {
        ticks: u64,
    },
    /// Back to the scene's initial state, drags kept.
    Reset,
    /// A scene file the server reads.
    LoadPath(String),
    /// A scene's TOML.
    LoadText(String),
    /// A new tick rate (Hz), within the server's range.
    SetRate {
        hz: f64,
    },
    /// A scene value by dotted path (as `--set`), both trimmed. `integrator.dt` changes h in
    /// the running simulation; any other path rebuilds it, keeping the motion.
    SetValue {
        path: String,
        value: String,
    },
    Shutdown,
    /// Start recording the session to this file (docs/record.md).
    RecordStart(String),
    RecordStop,
}

/// What a request asks of the loop beyond its answer.
#[derive(Debug, PartialEq, Eq)]
pub enum Outcome {
    /// Answer now with this message.
    Done(String),
    /// Answer when the queued steps are done.
    Stepping,
    /// Answer when the load or `set` being built off the tick thread is swapped in.
    Loading,
    /// Answer, then shut down.
    Shutdown,
}

impl Control {
    /// The request as data, or the error naming what is wrong with it.
    pub fn parse(req: &ControlRequest) -> Result<Control, String> {
        // Judged for every op, also those that read no text (the docs say so).
        if req.text_len as usize > req.text.len() {
            return Err(format!(
                "the request's text_len {} is over its text's {} bytes",
                req.text_len,
                req.text.len()
            ));
        }
        let text = || {
            req.text()
                .map(str::to_string)
                .ok_or_else(|| "the request's text is not valid UTF-8".to_string())
        };
        Ok(match req.op {
            op::PING => Control::Ping,
            op::PAUSE => Control::Pause,
            op::RESUME => Control::Resume,
            op::STEP => {
                if req.count == 0 || req.count > MAX_STEP {
                    return Err(format!(
                        "step count must be between 1 and {MAX_STEP}, got {}",
                        req.count
                    ));
                }
                Control::Step { ticks: req.count }
            }
            op::RESET => Control::Reset,
            op::LOAD_PATH => Control::LoadPath(text()?),
            op::LOAD_TEXT => Control::LoadText(text()?),
            op::SET_RATE => Control::SetRate {
                hz: check_rate(req.value)?,
            },
            op::SET_VALUE => {
                let t = text()?;
                let (path, value) = t
                    .split_once('=')
                    .ok_or_else(|| format!("`{t}`: a value is set as PATH=VALUE"))?;
                let (path, value) = (path.trim(), value.trim());
                if path.is_empty() {
                    return Err(format!("`{t}`: the PATH of PATH=VALUE is empty"));
                }
                Control::SetValue {
                    path: path.to_string(),
                    value: value.to_string(),
                }
            }
            op::SHUTDOWN => Control::Shutdown,
            op::RECORD_START => {
                let path = text()?;
                if path.trim().is_empty() {
                    return Err("record start needs a file to write".into());
                }
                Control::RecordStart(path)
            }
            op::RECORD_STOP => Control::RecordStop,
            other => return Err(format!("unknown control operation {other}")),
        })
    }

    /// The wire request that parses back into this (for a replay of a logged command).
    pub fn to_request(&self) -> Result<ControlRequest, String> {
        Ok(match self {
            Control::Ping => ControlRequest::new(op::PING),
            Control::Pause => ControlRequest::new(op::PAUSE),
            Control::Resume => ControlRequest::new(op::RESUME),
            Control::Step { ticks } => {
                let mut r = ControlRequest::new(op::STEP);
                r.count = *ticks;
                r
            }
            Control::Reset => ControlRequest::new(op::RESET),
            Control::LoadPath(p) => ControlRequest::with_text(op::LOAD_PATH, p)?,
            Control::LoadText(t) => ControlRequest::with_text(op::LOAD_TEXT, t)?,
            Control::SetRate { hz } => {
                let mut r = ControlRequest::new(op::SET_RATE);
                r.value = *hz;
                r
            }
            Control::SetValue { path, value } => {
                ControlRequest::with_text(op::SET_VALUE, &format!("{path}={value}"))?
            }
            Control::Shutdown => ControlRequest::new(op::SHUTDOWN),
            Control::RecordStart(p) => ControlRequest::with_text(op::RECORD_START, p)?,
            Control::RecordStop => ControlRequest::new(op::RECORD_STOP),
        })
    }

    /// The request's name, as docs/protocol.md lists it.
    pub fn name(&self) -> &'static str {
        match self {
            Control::Ping => "ping",
            Control::Pause => "pause",
            Control::Resume => "resume",
            Control::Step { .. } => "step",
            Control::Reset => "reset",
            Control::LoadPath(_) => "load path",
            Control::LoadText(_) => "load text",
            Control::SetRate { .. } => "set rate",
            Control::SetValue { .. } => "set value",
            Control::Shutdown => "shutdown",
            Control::RecordStart(_) => "record start",
            Control::RecordStop => "record stop",
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(r: ControlRequest) -> Result<Control, String> {
        Control::parse(&r)
    }

    fn with_text(op: u32, t: &str) -> ControlRequest {
        ControlRequest::with_text(op, t).unwrap()
    }

    #[test]
    fn each_op_parses_into_its_control() {
        assert_eq!(parse(ControlRequest::new(op::PING)), Ok(Control::Ping));
        assert_eq!(parse(ControlRequest::new(op::PAUSE)), Ok(Control::Pause));
        assert_eq!(parse(ControlRequest::new(op::RESUME)), Ok(Control::Resume));
        assert_eq!(parse(ControlRequest::new(op::RESET)), Ok(Control::Reset));
        assert_eq!(
            parse(ControlRequest::new(op::SHUTDOWN)),
            Ok(Control::Shutdown)
        );
        let mut step = ControlRequest::new(op::STEP);
        step.count = 7;
        assert_eq!(parse(step), Ok(Control::Step { ticks: 7 }));
        let mut rate = ControlRequest::new(op::SET_RATE);
        rate.value = 120.0;
        assert_eq!(parse(rate), Ok(Control::SetRate { hz: 120.0 }));
        assert_eq!(
            parse(with_text(op::LOAD_PATH, "/tmp/a.toml")),
            Ok(Control::LoadPath("/tmp/a.toml".into()))
        );
        assert_eq!(
            parse(with_text(op::LOAD_TEXT, "name = \"x\"")),
            Ok(Control::LoadText("name = \"x\"".into()))
        );
        // Both sides trimmed; only the first `=` splits (a value may hold one).
        assert_eq!(
            parse(with_text(op::SET_VALUE, "  integrator.dt =  0.01 ")),
            Ok(Control::SetValue {
                path: "integrator.dt".into(),
                value: "0.01".into()
            })
        );
        assert_eq!(
            parse(with_text(op::SET_VALUE, "name=\"a=b\"")),
            Ok(Control::SetValue {
                path: "name".into(),
                value: "\"a=b\"".into()
            })
        );
    }

    #[test]
    fn broken_requests_are_refused_naming_what_is_wrong() {
        let refused = |r: ControlRequest, needle: &str| match parse(r) {
            Err(m) => assert!(m.contains(needle), "`{m}` lacks `{needle}`"),
            Ok(c) => panic!("expected a refusal naming `{needle}`, got {c:?}"),
        };
        refused(ControlRequest::new(0), "unknown control operation 0");
        refused(ControlRequest::new(999), "unknown control operation 999");
        let mut step = ControlRequest::new(op::STEP);
        refused(step, "between 1 and 10000000, got 0");
        step.count = MAX_STEP + 1;
        refused(step, "got 10000001");
        for hz in [f64::NAN, 0.0, -1.0, 1e9, f64::INFINITY] {
            let mut r = ControlRequest::new(op::SET_RATE);
            r.value = hz;
            refused(r, "rate must be between");
        }
        refused(with_text(op::SET_VALUE, "no equals sign"), "PATH=VALUE");
        refused(with_text(op::RECORD_START, " "), "needs a file");
        refused(
            with_text(op::SET_VALUE, " = 3"),
            "PATH of PATH=VALUE is empty",
        );
        // A text_len past the text is refused for every op, also one that reads no text.
        for o in [op::LOAD_TEXT, op::PING, op::PAUSE] {
            let mut long = ControlRequest::new(o);
            long.text_len = u32::MAX;
            refused(long, "text_len 4294967295 is over its text's");
        }
        let mut bad = ControlRequest::new(op::LOAD_PATH);
        bad.text[..2].copy_from_slice(&[0xff, 0xfe]);
        bad.text_len = 2;
        refused(bad, "UTF-8");
    }

    #[test]
    fn a_control_turns_back_into_the_request_it_came_from() {
        let all = [
            Control::Ping,
            Control::Pause,
            Control::Resume,
            Control::Step { ticks: 3 },
            Control::Reset,
            Control::LoadPath("/scenes/cloth.toml".into()),
            Control::LoadText("name = \"t\"\n".into()),
            Control::SetRate { hz: 30.0 },
            Control::SetValue {
                path: "effects.gravity.g".into(),
                value: "[0.0, -1.0, 0.0]".into(),
            },
            Control::Shutdown,
            Control::RecordStart("/tmp/session.mcap".into()),
            Control::RecordStop,
        ];
        for c in all {
            let r = c.to_request().unwrap();
            assert_eq!(Control::parse(&r).as_ref(), Ok(&c), "{}", c.name());
        }
        let huge = Control::LoadText("x".repeat(keel_proto::CONTROL_TEXT_MAX + 1));
        assert!(huge.to_request().unwrap_err().contains("do not fit"));
    }
}
