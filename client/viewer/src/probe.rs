//! `--probe FILE`: the viewer writes what it shows, for tests that drive it with a real mouse
//! (where on screen each particle is drawn, whether it is connected, what it drags). Written
//! to a temporary file and renamed, so a reader never sees half a file.

use std::path::PathBuf;

use eframe::egui::{Pos2, Rect};
use keel_client::StateSample;

use crate::link::{Conn, Hold};
use crate::penalty::Penalty;

/// What the mouse does: the particle dragged (its index, and true for a spring, false for a
/// constant force) and where the last press on the canvas was.
pub struct Pointer {
    pub dragging: Option<(usize, bool)>,
    /// Whether the server holds the drag (None without one).
    pub hold: Option<Hold>,
    pub pressed_at: Option<Pos2>,
}

pub struct Probe {
    pub path: PathBuf,
}

impl Probe {
    /// Whether the probe can be written where asked (its temporary file, then the file
    /// itself): checked before the window opens, so that a bad path is said, not silent.
    pub fn check(&self) -> Result<(), String> {
        let say =
            |e: std::io::Error| format!("--probe {}: cannot write it: {e}", self.path.display());
        let tmp = self.path.with_extension("tmp");
        std::fs::write(&tmp, "").map_err(say)?;
        std::fs::rename(&tmp, &self.path).map_err(say)?;
        std::fs::remove_file(&self.path).map_err(say)
    }

    pub fn write(
        &self,
        canvas: Rect,
        conn: &Conn,
        state: Option<&StateSample>,
        screen: &[Pos2],
        pointer: Pointer,
        penalty: Option<&Penalty>,
    ) {
        let Pointer {
            dragging,
            hold,
            pressed_at,
        } = pointer;
        let conn = match conn {
            Conn::Connected => "connected",
            Conn::Connecting { .. } => "connecting",
            Conn::Lost { .. } => "lost",
            Conn::Full { .. } => "full",
        };
        let mut s = format!(
            "{{\"canvas\":[{},{},{},{}],\"conn\":\"{conn}\",\"tick\":{},\"generation\":{},\"dragging\":{},\"drag_kind\":{},\"hold\":{},\"pressed_at\":{},\"penalty_line\":{},\"screen\":[",
            canvas.min.x,
            canvas.min.y,
            canvas.max.x,
            canvas.max.y,
            state.map_or(0, |s| s.header.tick),
            state.map_or(0, |s| s.header.generation),
            dragging.map_or("null".to_string(), |(i, _)| i.to_string()),
            match dragging {
                Some((_, true)) => "\"spring\"",
                Some((_, false)) => "\"force\"",
                None => "null",
            },
            match hold {
                Some(Hold::Pending) => "\"pending\"",
                Some(Hold::Held) => "\"held\"",
                Some(Hold::NotHeld) => "\"not held\"",
                None => "null",
            },
            // Where the last press on the canvas was, or null.
            pressed_at.map_or("null".to_string(), |p| format!("[{:.1},{:.1}]", p.x, p.y)),
            // The penalty line drawn (point, direction), or null.
            penalty.map_or("null".to_string(), |p| format!(
                "{{\"point\":[{},{},{}],\"direction\":[{},{},{}],\"k\":{}}}",
                p.point[0], p.point[1], p.point[2], p.direction[0], p.direction[1],
                p.direction[2], p.k
            )),
        );
        for (i, p) in screen.iter().enumerate() {
            if i > 0 {
                s.push(',');
            }
            s += &format!("[{:.1},{:.1}]", p.x, p.y);
        }
        s.push_str("]}\n");
        let tmp = self.path.with_extension("tmp");
        if std::fs::write(&tmp, s).is_ok() {
            let _ = std::fs::rename(&tmp, &self.path);
        }
    }
}
