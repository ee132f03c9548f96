//! The overrides: `--set PATH=VALUE`, a value set by its dotted path before the scene is read
//! (the server's `set` command and `run --set` take the same). The second of the scene's
//! stages (spec, overrides, validate, build: see `mod.rs`).
//!
//! Why on TOML rather than on the typed spec: a path reaches any value, tables by key and
//! arrays by index, and a missing table is created, so that an effect a file does not list can
//! be added (`effects.gravity.g=[0.0,-9.81,0.0]`); the value then goes through the same
//! reading as a file's, and is refused with the same errors. A scene already read is written
//! back to TOML from its typed spec ([`to_table`]) for this: the scene keeps no TOML.
//!
//! Limit cases: an empty component (`a..b`) is refused; an index into an array must be in
//! range (there is no appending); a path through a value that is neither a table nor an
//! array is refused naming the value's path. Written back, a scene has its defaults filled
//! in (a path into a defaulted value reaches it), but no empty array, absent table or empty
//! string it did not list (a path through one creates a table, as in the file). A bare word
//! that is not a TOML value is a string (`integrator.method=rk4`). Non-finite numbers are
//! found here, before the types, so that the error names the element.

use serde::Deserialize;

use super::spec::SceneSpec;

/// The typed spec written back to TOML, for the overrides. Every value of a validated scene
/// is finite and in TOML's range, so this cannot fail; an error says what was not.
pub fn to_table(spec: &SceneSpec) -> Result<toml::Table, String> {
    toml::Table::try_from(spec).map_err(|e| format!("cannot write the scene back to TOML: {e}"))
}

/// Finds the first non-finite float, returning its dotted path.
pub fn check_finite(v: &toml::Value, path: &mut String) -> Result<(), String> {
    let descend = |path: &mut String, key: &str, v: &toml::Value| {
        let len = path.len();
        if !path.is_empty() {
            path.push('.');
        }
        path.push_str(key);
        let r = check_finite(v, path);
        path.truncate(len);
        r
    };
    match v {
        toml::Value::Float(f) if !f.is_finite() => Err(path.clone()),
        toml::Value::Table(t) => t.iter().try_for_each(|(k, v)| descend(path, k, v)),
        toml::Value::Array(a) => a
            .iter()
            .enumerate()
            .try_for_each(|(i, v)| descend(path, &i.to_string(), v)),
        _ => Ok(()),
    }
}

/// A `--set` value: any TOML value (number, bool, array, quoted string); a bare word that is
/// not one is taken as a string, so `integrator.method=rk4` works.
pub fn parse_value(text: &str) -> toml::Value {
    #[derive(Deserialize)]
    struct Wrap {
        v: toml::Value,
    }
    toml::from_str::<Wrap>(&format!("v = {text}"))
        .map(|w| w.v)
        .unwrap_or_else(|_| {
            // A number TOML will not take: out of f64's range (1e400, which Rust reads as
            // inf) or spelt as Rust prints it (NaN): a float, so that the scene's check
            // names the field and says why ("must be a finite number"), not "a string".
            // Only text with a digit, or NaN itself: a word such as Infinity stays a string.
            let t = text.trim();
            match t.parse::<f64>() {
                Ok(v) if t == "NaN" || t.chars().any(|c| c.is_ascii_digit()) => {
                    toml::Value::Float(v)
                }
                _ => toml::Value::String(text.to_string()),
            }
        })
}

/// Sets a dotted path (array elements by index) in a table, creating missing tables.
pub fn set_path(table: &mut toml::Table, path: &str, value: toml::Value) -> Result<(), String> {
    let parts: Vec<&str> = path.split('.').collect();
    if parts.iter().any(|p| p.is_empty()) {
        return Err("empty component in the path".into());
    }
    let mut cur: &mut toml::Value = table
        .entry(parts[0].to_string())
        .or_insert_with(|| toml::Value::Table(toml::Table::new()));
    if parts.len() == 1 {
        *cur = value;
        return Ok(());
    }
    for (k, part) in parts.iter().enumerate().skip(1) {
        let last = k == parts.len() - 1;
        cur = match cur {
            toml::Value::Table(t) => {
                if last {
                    t.insert(part.to_string(), value);
                    return Ok(());
                }
                t.entry(part.to_string())
                    .or_insert_with(|| toml::Value::Table(toml::Table::new()))
            }
            toml::Value::Array(a) => {
                let i: usize = part.parse().map_err(|_| {
                    format!(
                        "`{part}` is not an index into the array at `{}`",
                        parts[..k].join(".")
                    )
                })?;
                let len = a.len();
                let slot = a.get_mut(i).ok_or_else(|| {
                    format!(
                        "index {i} is out of range: `{}` has {len} elements",
                        parts[..k].join(".")
                    )
                })?;
                if last {
                    *slot = value;
                    return Ok(());
                }
                slot
            }
            _ => {
                return Err(format!(
                    "`{}` is not a table or an array",
                    parts[..k].join(".")
                ))
            }
        };
    }
    unreachable!("the loop returns at the last component")
}
