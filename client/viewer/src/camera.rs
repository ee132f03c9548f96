//! The orthographic orbit camera: world <-> screen, and the view plane a drag moves in.
//!
//! Orthographic rather than perspective so that a drag target is exact: the cursor maps to
//! one point of the plane through the grabbed particle, facing the viewer.

pub type V3 = [f64; 3];

pub fn add(a: V3, b: V3) -> V3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

pub fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

pub fn scale(a: V3, s: f64) -> V3 {
    [a[0] * s, a[1] * s, a[2] * s]
}

pub fn dot(a: V3, b: V3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

pub fn cross(a: V3, b: V3) -> V3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

pub fn norm(a: V3) -> f64 {
    dot(a, a).sqrt()
}

pub fn normalize(a: V3) -> Option<V3> {
    let n = norm(a);
    (n.is_finite() && n > 1e-300).then(|| scale(a, 1.0 / n))
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Camera {
    /// Rotation about the world y axis (radians); 0 looks along -z.
    pub yaw: f64,
    /// Elevation (radians), kept inside (-90°, 90°) so "up" stays defined.
    pub pitch: f64,
    /// Pixels per metre.
    pub zoom: f64,
    /// The world point at the middle of the canvas.
    pub center: V3,
}

pub const MAX_PITCH: f64 = 89.0 * std::f64::consts::PI / 180.0;

impl Default for Camera {
    fn default() -> Self {
        Camera {
            yaw: 0.0,
            pitch: 0.0,
            zoom: 100.0,
            center: [0.0; 3],
        }
    }
}

impl Camera {
    /// (right, up, toward the eye): an orthonormal basis.
    pub fn basis(&self) -> (V3, V3, V3) {
        let (sy, cy) = self.yaw.sin_cos();
        let (sp, cp) = self.pitch.clamp(-MAX_PITCH, MAX_PITCH).sin_cos();
        let eye = [cp * sy, sp, cp * cy];
        let right = [cy, 0.0, -sy];
        let up = cross(eye, right);
        (right, up, eye)
    }

    /// Screen offset from the canvas middle (x right, y down, pixels) and depth toward the eye.
    pub fn project(&self, p: V3) -> (f64, f64, f64) {
        let (r, u, e) = self.basis();
        let d = sub(p, self.center);
        (self.zoom * dot(d, r), -self.zoom * dot(d, u), dot(d, e))
    }

    /// The world point under the screen offset (sx, sy) on the view plane at `depth`.
    pub fn unproject(&self, sx: f64, sy: f64, depth: f64) -> V3 {
        let (r, u, e) = self.basis();
        let z = self.zoom.max(1e-12);
        add(
            self.center,
            add(add(scale(r, sx / z), scale(u, -sy / z)), scale(e, depth)),
        )
    }

    /// Depth of a world point (to keep a drag in the plane through the grabbed particle).
    pub fn depth(&self, p: V3) -> f64 {
        self.project(p).2
    }

    pub fn orbit(&mut self, dx_px: f64, dy_px: f64) {
        self.yaw -= dx_px * 0.01;
        self.pitch = (self.pitch + dy_px * 0.01).clamp(-MAX_PITCH, MAX_PITCH);
    }

    /// Moves the view so the content follows the cursor.
    pub fn pan(&mut self, dx_px: f64, dy_px: f64) {
        let (r, u, _) = self.basis();
        let z = self.zoom.max(1e-12);
        self.center = sub(self.center, add(scale(r, dx_px / z), scale(u, -dy_px / z)));
    }

    pub fn zoom_by(&mut self, factor: f64) {
        if factor.is_finite() && factor > 0.0 {
            self.zoom = (self.zoom * factor).clamp(1e-3, 1e9);
        }
    }

    /// Frames the points in a canvas of w x h pixels. Flat scenes (no extent along z) are
    /// seen face-on; others from an oblique angle so that a sheet in the x-z plane is not
    /// seen edge-on.
    pub fn fit(&mut self, points: &[V3], w: f64, h: f64) {
        let finite: Vec<&V3> = points
            .iter()
            .filter(|p| p.iter().all(|c| c.is_finite()))
            .collect();
        if finite.is_empty() {
            return;
        }
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for p in &finite {
            for k in 0..3 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
        let ext = sub(hi, lo);
        let size = ext[0].max(ext[1]).max(ext[2]);
        if ext[2] <= 1e-9 * size.max(1.0) {
            self.yaw = 0.0;
            self.pitch = 0.0;
        } else {
            self.yaw = 0.6;
            self.pitch = 0.5;
        }
        self.center = scale(add(lo, hi), 0.5);
        // Up to 70 % of the smaller canvas side; a single point gets 100 px per metre.
        self.zoom = if size > 1e-9 {
            0.7 * w.min(h).max(50.0) / (size * 1.3)
        } else {
            100.0
        };
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: V3, b: V3) -> bool {
        norm(sub(a, b)) < 1e-9
    }

    #[test]
    fn unproject_inverts_project_at_the_same_depth() {
        let mut c = Camera {
            yaw: 0.7,
            pitch: -0.3,
            zoom: 250.0,
            center: [0.1, -0.2, 0.3],
        };
        for p in [[0.0, 0.0, 0.0], [1.0, 2.0, -3.0], [-0.5, 0.25, 4.0]] {
            let (x, y, d) = c.project(p);
            assert!(close(c.unproject(x, y, d), p));
        }
        c.orbit(40.0, 500.0);
        assert!(c.pitch <= MAX_PITCH);
        let p = [0.3, 0.4, 0.5];
        let (x, y, d) = c.project(p);
        assert!(close(c.unproject(x, y, d), p));
    }

    #[test]
    fn the_default_view_looks_along_minus_z_with_y_up() {
        let c = Camera::default();
        let (x, y, _) = c.project([1.0, 1.0, 0.0]);
        assert!((x - 100.0).abs() < 1e-9 && (y + 100.0).abs() < 1e-9);
        // A cursor move to the right is a move along +x in the view plane.
        let a = c.unproject(0.0, 0.0, 0.0);
        let b = c.unproject(50.0, 0.0, 0.0);
        assert!(close(sub(b, a), [0.5, 0.0, 0.0]));
    }

    #[test]
    fn fit_frames_a_flat_scene_face_on_and_ignores_non_finite_points() {
        let mut c = Camera::default();
        let pts = [[0.0, 0.0, 0.0], [2.0, 1.0, 0.0], [f64::NAN, 0.0, 0.0]];
        c.fit(&pts, 800.0, 600.0);
        assert_eq!((c.yaw, c.pitch), (0.0, 0.0));
        assert!(close(c.center, [1.0, 0.5, 0.0]));
        let (x, _, _) = c.project([2.0, 1.0, 0.0]);
        assert!(x > 0.0 && x < 400.0);
    }
}
