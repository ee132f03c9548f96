//! The penalty line of a scene (the seed's particle-on-line), read from its scene file.
//!
//! The `scene` service carries edges and hard constraints but not the effects, so the viewer
//! finds the file: the one it loaded, else the file in the scenes folder whose `name` is the
//! published scene name.

use std::path::Path;

use crate::camera::{self, V3};

#[derive(Clone, Debug, PartialEq)]
pub struct Penalty {
    pub k: f64,
    pub point: V3,
    pub direction: V3,
}

/// Distance of `p` from the penalty line.
pub fn distance(pen: &Penalty, p: V3) -> f64 {
    let Some(d) = camera::normalize(pen.direction) else {
        return 0.0;
    };
    let w = camera::sub(p, pen.point);
    camera::norm(camera::sub(w, camera::scale(d, camera::dot(w, d))))
}

pub fn find(name: &str, loaded: Option<&Path>, scenes_dir: &Path) -> Option<Penalty> {
    if let Some(p) = loaded.and_then(|p| read(p, name)) {
        return Some(p);
    }
    let rd = std::fs::read_dir(scenes_dir).ok()?;
    let mut files: Vec<_> = rd.flatten().map(|e| e.path()).collect();
    files.sort();
    files.iter().find_map(|p| read(p, name))
}

/// The penalty of the scene file at `path` if its name is `name`. None for anything else,
/// including unreadable or malformed files: a missing line only hides a decoration.
fn read(path: &Path, name: &str) -> Option<Penalty> {
    let text = std::fs::read_to_string(path).ok()?;
    parse(&text, name)
}

pub fn parse(text: &str, name: &str) -> Option<Penalty> {
    let v: toml::Value = toml::from_str(text).ok()?;
    if v.get("name")?.as_str()? != name {
        return None;
    }
    let pen = v.get("effects")?.get("penalty")?;
    let num = |x: &toml::Value| x.as_float().or_else(|| x.as_integer().map(|i| i as f64));
    let vec3 = |key: &str| -> Option<V3> {
        let a = pen.get(key)?.as_array()?;
        if a.len() != 3 {
            return None;
        }
        Some([num(&a[0])?, num(&a[1])?, num(&a[2])?])
    };
    Some(Penalty {
        k: num(pen.get("k")?)?,
        point: vec3("point").unwrap_or([0.0; 3]),
        direction: vec3("direction")?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_the_penalty_of_the_named_scene_only() {
        let text = "name = \"line\"\n[effects.penalty]\nk = 1e9\npoint = [0.0, 1, 0.0]\ndirection = [1.0, 0.0, 0.0]\n";
        let p = parse(text, "line").expect("a penalty");
        assert_eq!(p.k, 1e9);
        assert_eq!(p.point, [0.0, 1.0, 0.0]);
        assert!((distance(&p, [5.0, 3.0, 0.0]) - 2.0).abs() < 1e-12);
        assert_eq!(parse(text, "other"), None);
        assert_eq!(parse("not toml [", "line"), None);
        assert_eq!(parse("name = \"line\"\n", "line"), None);
    }

    #[test]
    fn the_shipped_particle_on_line_scene_has_its_line() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scenes");
        let p = find("particle-on-line", None, &dir).expect("scenes/particle-on-line.toml");
        assert_eq!(p.direction, [1.0, 0.0, 0.0]);
        assert_eq!(find("cloth", None, &dir), None);
    }
}
