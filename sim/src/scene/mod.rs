//! Scenes: a TOML file listing the particles (or a cloth generator), the effects with their
//! parameters, the constraints, the integrator, the solver and the step h. The format is
//! documented in docs/scenes.md.
//!
//! One file per stage: [`spec`] (the typed schema, unknown fields refused; the effects' parts
//! in their own files, `effects/*.rs`, the cloth's in [`cloth`]), [`overrides`] (`--set` by
//! dotted path), [`validate`] (sizes, ranges, indices), [`build`] (the [`Blueprint`]
//! [`crate::Simulation::new`] takes). A file is read text -> TOML table (finiteness checked)
//! -> spec -> validation, giving a [`Scene`]: its origin and its [`SceneSpec`], no TOML. An
//! override writes the spec back to TOML, sets the value by its path and reads the table
//! again the same way. A scene is built (this file's [`Scene::build`], or
//! `Simulation::new(scene)`) by way of its blueprint: scene -> blueprint -> simulation, one
//! way.
//!
//! Every error is a [`SceneError`] naming the file and the dotted path of the field
//! (`scenes/x.toml: particles.3.mass: mass must be > 0`), empty when the error is about the
//! whole file (not TOML, too big, not enough memory). Bad input is an error, never a panic.

use std::fmt;
use std::path::Path;

pub mod build;
pub mod cloth;
pub mod overrides;
pub mod spec;
pub mod validate;

pub use self::build::Blueprint;
pub use self::cloth::ClothSpec;
pub use self::overrides::{parse_value, set_path};
pub use self::spec::*;
pub use crate::effects::EffectsSpec;

use crate::integrate::IntegratorKind;
use crate::sizes;
use crate::Simulation;

/// The cloth scene, embedded so the server runs with no arguments.
pub const DEFAULT_SCENE: &str = include_str!("../../../scenes/cloth.toml");

#[derive(Clone, Debug, PartialEq)]
pub struct SceneError {
    /// The file (or `"<text>"`) the scene came from.
    pub origin: String,
    /// The dotted path of the offending field, empty when the error is about the whole file.
    pub field: String,
    pub message: String,
}

impl fmt::Display for SceneError {
    fn fmt(&self, f: &mut fmt::Formatter) -> fmt::Result {
        if self.field.is_empty() {
            write!(f, "{}: {}", self.origin, self.message)
        } else {
            write!(f, "{}: {}: {}", self.origin, self.field, self.message)
        }
    }
}

impl std::error::Error for SceneError {}

/// A parsed, validated scene: where it came from and what it says.
#[derive(Clone, Debug)]
pub struct Scene {
    pub origin: String,
    pub spec: SceneSpec,
}

impl Scene {
    pub fn from_file(path: &Path) -> Result<Scene, SceneError> {
        let origin = path.display().to_string();
        // At most 64 MiB, checked from the metadata before reading and bounded while reading.
        let text = sizes::read_scene_file(path).map_err(|message| SceneError {
            origin: origin.clone(),
            field: String::new(),
            message,
        })?;
        Scene::from_text(&text, &origin)
    }

    /// The embedded default scene (the cloth).
    pub fn default_scene() -> Scene {
        Scene::from_text(DEFAULT_SCENE, "<default cloth scene>")
            .expect("the default scene is valid")
    }

    pub fn from_text(text: &str, origin: &str) -> Result<Scene, SceneError> {
        let table: toml::Table = toml::from_str(text).map_err(|e| SceneError {
            origin: origin.to_string(),
            field: String::new(),
            message: toml_error(text, &e),
        })?;
        Scene::from_table(table, origin)
    }

    /// Reads a TOML table: finiteness, the typed spec, validation.
    pub fn from_table(table: toml::Table, origin: &str) -> Result<Scene, SceneError> {
        let err = |field: String, message: String| SceneError {
            origin: origin.to_string(),
            field,
            message,
        };
        let table = toml::Value::Table(table);
        overrides::check_finite(&table, &mut String::new()).map_err(|path| {
            err(
                path,
                "must be a finite number (NaN and inf are refused)".into(),
            )
        })?;
        let spec: SceneSpec = serde_path_to_error::deserialize(table).map_err(|e| {
            // serde_path_to_error writes `a[0].b`; --set paths are `a.0.b`.
            let path = e.path().to_string().replace('[', ".").replace(']', "");
            let field = if path == "." { String::new() } else { path };
            // toml appends its own "in `path`" line: the field already says where.
            let message = e.into_inner().to_string();
            let message = message.split("\nin `").next().unwrap_or("").trim();
            // A value can be quoted in the message (`invalid type: string "..."`): kept short.
            err(clip(&field, MAX_REASON), clip(message, MAX_REASON))
        })?;
        validate::validate(&spec).map_err(|(f, m)| err(f, m))?;
        Ok(Scene {
            origin: origin.to_string(),
            spec,
        })
    }

    /// A copy of this scene with `path` set to `value` (a TOML value; a bare word is a
    /// string), read again from the scene written back to TOML (see [`overrides`]).
    pub fn with_value(&self, path: &str, value: &str) -> Result<Scene, SceneError> {
        let error = |message| SceneError {
            origin: self.origin.clone(),
            field: path.to_string(),
            message,
        };
        let mut table = overrides::to_table(&self.spec).map_err(error)?;
        set_path(&mut table, path, parse_value(value)).map_err(error)?;
        Scene::from_table(table, &self.origin)
    }

    /// Applies `PATH=VALUE` overrides in order, then validates the scene once: overrides
    /// that are valid only together (`cloth.nx` and `cloth.ny` on a scene without a cloth)
    /// work given together. (Each was validated alone, so the first of such a pair was
    /// refused; found from outside.)
    pub fn with_overrides(&self, sets: &[String]) -> Result<Scene, SceneError> {
        if sets.is_empty() {
            return Ok(self.clone());
        }
        let error = |field: &str, message| SceneError {
            origin: self.origin.clone(),
            field: field.to_string(),
            message,
        };
        let mut table = overrides::to_table(&self.spec).map_err(|m| error("", m))?;
        for s in sets {
            let (path, value) = s
                .split_once('=')
                .ok_or_else(|| error(s, "an override is PATH=VALUE".into()))?;
            let path = path.trim();
            set_path(&mut table, path, parse_value(value.trim())).map_err(|m| error(path, m))?;
        }
        Scene::from_table(table, &self.origin)
    }

    /// Number of particles: the listed ones, then the cloth's (saturating; a validated scene
    /// has at most [`sizes::MAX_PARTICLES`]).
    pub fn particle_count(&self) -> usize {
        self.spec.particle_count()
    }

    /// Number of springs: the listed ones, then the cloth's (saturating; a validated scene has
    /// at most [`sizes::MAX_SPRINGS`]).
    pub fn spring_count(&self) -> usize {
        self.spec.spring_count()
    }

    pub fn build(&self) -> Result<Simulation, SceneError> {
        Simulation::new(self.clone())
    }
}

/// Most characters of the offending line a TOML error quotes.
pub const MAX_CONTEXT: usize = 80;
/// Most characters of a reason (or a field path) an error repeats from its input.
pub const MAX_REASON: usize = 200;

/// `s` cut to at most `max` characters, `...` marking the cut.
fn clip(s: &str, max: usize) -> String {
    match s.char_indices().nth(max) {
        None => s.to_string(),
        Some((end, _)) => format!("{}...", &s[..end]),
    }
}

/// A TOML syntax error as one short line: `line L, column C: not valid TOML: REASON, at
/// `CONTEXT``, with at most [`MAX_CONTEXT`] characters of the line around the column (a 40 KB
/// line gives a message of a few hundred bytes, not 40 KB) and control characters escaped.
pub fn toml_error(text: &str, e: &toml::de::Error) -> String {
    let reason = clip(e.message().trim(), MAX_REASON).replace('\n', " ");
    let Some(span) = e.span() else {
        return format!("not valid TOML: {reason}");
    };
    let mut at = span.start.min(text.len());
    while !text.is_char_boundary(at) {
        at -= 1;
    }
    let line_start = text[..at].rfind('\n').map_or(0, |i| i + 1);
    let line_no = text[..line_start].matches('\n').count() + 1;
    let line_end = text[at..].find('\n').map_or(text.len(), |i| at + i);
    let line = text[line_start..line_end].trim_end_matches('\r');
    let col = text[line_start..at].chars().count();
    // The window: up to half the context before the column, the rest after.
    let chars: Vec<char> = line.chars().collect();
    let from = col.saturating_sub(MAX_CONTEXT / 2);
    let to = (from + MAX_CONTEXT).min(chars.len());
    let mut context: String = chars[from.min(to)..to]
        .iter()
        .map(|c| {
            if c.is_control() {
                c.escape_default().collect()
            } else {
                c.to_string()
            }
        })
        .collect();
    if from > 0 {
        context.insert_str(0, "...");
    }
    if to < chars.len() {
        context.push_str("...");
    }
    format!(
        "line {line_no}, column {}: not valid TOML: {reason}, at `{context}`",
        col + 1
    )
}

/// The scene a command line asks for: the file (or the embedded cloth), then every `--set`,
/// then `--integrator` and `--dt` (as the overrides `integrator.method` and `integrator.dt`).
/// Errors are the messages to print, naming the file and the field.
pub fn load_scene(
    scene: Option<&Path>,
    sets: &[String],
    integrator: Option<&str>,
    dt: Option<f64>,
) -> Result<Scene, String> {
    let base = match scene {
        Some(p) => Scene::from_file(p).map_err(|e| e.to_string())?,
        None => Scene::default_scene(),
    };
    let mut sets = sets.to_vec();
    if let Some(name) = integrator {
        if IntegratorKind::parse(name).is_none() {
            let names: Vec<_> = IntegratorKind::ALL.iter().map(|k| k.name()).collect();
            return Err(format!(
                "--integrator: unknown integrator `{name}` (one of {})",
                names.join(", ")
            ));
        }
        sets.push(format!("integrator.method=\"{name}\""));
    }
    if let Some(h) = dt {
        sets.push(format!("integrator.dt={h:e}"));
    }
    base.with_overrides(&sets).map_err(|e| e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_toml_error_names_line_and_column_and_quotes_at_most_80_characters_of_the_line() {
        let long = format!("name = \"x\"\nxs = [{}oops]\n", "1.0, ".repeat(8000));
        assert!(long.len() > 40_000);
        let e = Scene::from_text(&long, "big.toml").unwrap_err();
        let m = e.to_string();
        assert!(
            m.starts_with("big.toml: line 2, column 40007: not valid TOML: "),
            "{m}"
        );
        assert!(m.len() < 400, "{} bytes: {m}", m.len());
        let context = m.rsplit_once(", at `").unwrap().1;
        assert!(context.contains("oops"), "{m}");
        assert!(context.chars().count() <= MAX_CONTEXT + 7, "{m}");
        // A short line is quoted whole, a non-ASCII one by characters, never split.
        let e = Scene::from_text("name = \"é\" é\n", "<t>")
            .unwrap_err()
            .to_string();
        assert!(e.contains("line 1, column 12:"), "{e}");
        assert!(e.ends_with("at `name = \"é\" é`"), "{e}");
    }

    #[test]
    fn a_long_value_in_a_type_error_is_cut_short() {
        let text = format!(
            "name = \"x\"\n[integrator]\nmethod = \"implicit-euler\"\ndt = \"{}\"\n",
            "9".repeat(40_000)
        );
        let m = Scene::from_text(&text, "t.toml").unwrap_err().to_string();
        assert!(m.len() < 2 * MAX_REASON + 100, "{} bytes: {m}", m.len());
        assert!(m.contains("integrator.dt"), "{m}");
    }
}
