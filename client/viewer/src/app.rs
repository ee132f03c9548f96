//! The window: the panel (connection, stats, controls, scene picker) and the canvas (the
//! particles and springs, the drag and its force).

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use eframe::egui::{self, Color32, Event, PointerButton, Pos2, Rect, Sense, Stroke, Vec2};
use keel_client::{SceneTopology, StateSample};
use keel_proto::{item, Stats};

use crate::camera::{self, Camera, V3};
use crate::link::{lock, Cmd, Conn, Hold, Link};
use crate::penalty::{self, Penalty};

/// The viewer's mouse-spring stiffness to start with (per unit mass, 1/s^2): stiffer than the
/// server's default (`SceneHeader::drag_stiffness`, 400/s^2), as a cloth particle weighs a
/// gram and 400/s^2 barely moves it against its springs.
const START_STIFFNESS: f64 = 1e4;
use crate::probe::{Pointer, Probe};

/// A press this close (pixels) to a particle grabs it.
const PICK_RADIUS: f32 = 14.0;
/// The side panel's width in points, margins included: the widest stats row fits.
const PANEL_WIDTH: f32 = 400.0;

#[derive(Clone, Copy, Debug, PartialEq)]
enum Gesture {
    /// Dragging a particle: the view-plane depth it was grabbed at.
    Particle {
        index: usize,
        spring: bool,
        depth: f64,
    },
    Orbit,
    Pan,
}

pub struct ViewerApp {
    link: Link,
    camera: Camera,
    /// Fit the view at the next state (new scene, or the button).
    refit: bool,
    gesture: Option<(Gesture, PointerButton)>,
    /// The last cursor position (canvas coordinates, pixels).
    cursor: Option<Pos2>,
    /// Where the last press on the canvas was (for the probe).
    pressed_at: Option<Pos2>,
    /// The force (N) or target (m) last sent for the held drag.
    drag_vector: Option<V3>,
    stiffness: f64,
    /// Newtons per metre of cursor offset for a constant-force drag.
    force_gain: f64,
    step_count: u64,
    scene_files: Vec<PathBuf>,
    picked_scene: usize,
    /// The scene's penalty line, by the link's epoch (its connects) and the scene's generation: a
    /// restarted server starts again at generation 1, and the old server's line and fit
    /// stayed on its scene (found from outside).
    penalty: Option<((u64, u64), Option<Penalty>)>,
    /// The session and generation of the state the view was last fitted to.
    fitted: Option<(u64, u64)>,
    probe: Option<Probe>,
    last_probe: Instant,
}

impl ViewerApp {
    pub fn new(link: Link, scenes_dir: PathBuf, probe: Option<Probe>) -> Self {
        let scene_files = list_scenes(&scenes_dir);
        ViewerApp {
            link,
            camera: Camera::default(),
            refit: true,
            gesture: None,
            cursor: None,
            pressed_at: None,
            drag_vector: None,
            stiffness: START_STIFFNESS,
            force_gain: 1.0,
            step_count: 1,
            scene_files,
            picked_scene: 0,
            penalty: None,
            fitted: None,
            probe,
            last_probe: Instant::now() - Duration::from_secs(1),
        }
    }
}

fn list_scenes(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .map(|rd| {
            rd.flatten()
                .map(|e| e.path())
                .filter(|p| p.extension().is_some_and(|x| x == "toml"))
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}

fn fmt_sci(x: f64) -> String {
    if x == 0.0 {
        "0".into()
    } else if x.abs() >= 1e-2 && x.abs() < 1e4 {
        format!("{x:.3}")
    } else {
        format!("{x:.2e}")
    }
}

impl eframe::App for ViewerApp {
    fn ui(&mut self, ui: &mut egui::Ui, _frame: &mut eframe::Frame) {
        // Copies: the link thread keeps writing while this frame draws.
        let (conn, state, scene, stats, message, sessions, epoch, hold) = {
            let s = lock(&self.link.shared);
            (
                s.conn.clone(),
                s.state.clone(),
                s.scene.clone(),
                s.stats,
                s.message.clone(),
                s.sessions,
                s.epoch,
                s.hold,
            )
        };
        let connected = conn == Conn::Connected;
        if !connected
            && self
                .gesture
                .is_some_and(|(g, _)| matches!(g, Gesture::Particle { .. }))
        {
            // The server forgot the drag with its death; so does the view.
            self.gesture = None;
            self.drag_vector = None;
        }
        self.track_generation(epoch, state.as_ref(), scene.as_ref());

        // A fixed width: sized to its content, the panel grew and shrank as the stats' digits
        // changed, and the canvas, and every particle on it, moved with it.
        egui::Panel::left("panel")
            .exact_size(PANEL_WIDTH)
            .resizable(false)
            .show(ui, |ui| {
                self.panel(
                    ui,
                    &conn,
                    stats.as_ref(),
                    scene.as_ref(),
                    &message,
                    sessions,
                );
            });
        egui::CentralPanel::default().show(ui, |ui| {
            self.canvas(ui, &conn, state.as_ref(), scene.as_ref(), hold);
        });
        // Redraw at the server's rate anyway: the link thread also asks on each new state.
        ui.ctx().request_repaint_after(Duration::from_millis(100));
    }
}

impl ViewerApp {
    fn track_generation(
        &mut self,
        session: u64,
        state: Option<&StateSample>,
        scene: Option<&SceneTopology>,
    ) {
        // Another session (a server restarted): the last server's line goes before the new
        // scene arrives.
        if self
            .penalty
            .as_ref()
            .is_some_and(|((s, _), _)| *s != session)
        {
            self.penalty = None;
        }
        let Some(st) = state else { return };
        let g = (session, st.header.generation);
        if self.fitted != Some(g) {
            self.fitted = Some(g);
            self.refit = true;
        }
        if let Some(sc) = scene {
            let sg = (session, sc.header.generation);
            if self.penalty.as_ref().is_none_or(|(pg, _)| *pg != sg) {
                self.penalty = Some((sg, Penalty::of(sc)));
            }
        }
    }

    fn panel(
        &mut self,
        ui: &mut egui::Ui,
        conn: &Conn,
        stats: Option<&Stats>,
        scene: Option<&SceneTopology>,
        message: &str,
        sessions: u64,
    ) {
        ui.heading("Keel");
        ui.label(format!("namespace `{}`", self.link_namespace()));
        let (text, color) = match conn {
            Conn::Connected if sessions > 1 => {
                ("connected (reconnected)".to_string(), Color32::GREEN)
            }
            Conn::Connected => ("connected".to_string(), Color32::GREEN),
            Conn::Connecting { attempts, .. } => (
                format!("no server yet: trying ({attempts})"),
                Color32::YELLOW,
            ),
            Conn::Lost { attempts, .. } => (
                format!("server gone: reconnecting ({attempts})"),
                Color32::from_rgb(255, 90, 90),
            ),
            Conn::Full { attempts, .. } => (
                format!("the server is full: trying again ({attempts})"),
                Color32::from_rgb(255, 160, 60),
            ),
        };
        ui.colored_label(color, text);
        if let Some(sc) = scene {
            ui.label(format!(
                "scene `{}`: {} particles, {} springs",
                sc.header.name(),
                sc.header.particle_count,
                sc.header.edge_count
            ));
        }
        ui.separator();

        ui.strong("Stats");
        egui::Grid::new("stats").num_columns(2).show(ui, |ui| {
            let mut row = |k: &str, v: String| {
                ui.label(k);
                ui.monospace(v);
                ui.end_row();
            };
            match stats {
                Some(s) => {
                    row("tick rate", format!("{:.1} Hz", s.rate_hz));
                    row("real-time factor", format!("{:.3}", s.real_time_factor));
                    row("step time", format!("{:.3} ms", s.step_seconds * 1e3));
                    row(
                        "iterations",
                        format!("{} (newton {})", s.iterations, s.newton_iterations),
                    );
                    row("residual", fmt_sci(s.residual));
                    row(
                        "error estimate",
                        format!(
                            "{} (max {} over 1 s)",
                            fmt_sci(s.error_estimate),
                            fmt_sci(s.max_error_estimate)
                        ),
                    );
                    row(
                        "substeps / tick",
                        if s.step_budget > 0.0 {
                            format!(
                                "{} (budget {:.0}%: at most {})",
                                s.substeps,
                                s.step_budget * 100.0,
                                s.substep_limit
                            )
                        } else {
                            s.substeps.to_string()
                        },
                    );
                    row(
                        "budget-limited",
                        format!(
                            "{} ({} ticks)",
                            if s.budget_limited != 0 { "yes" } else { "no" },
                            s.budget_limited_ticks
                        ),
                    );
                    row("converged", (s.converged != 0).to_string());
                    row(
                        "overruns",
                        format!("{} ({} periods missed)", s.overruns, s.missed_ticks),
                    );
                    row(
                        "longest tick gap",
                        format!("{:.1} ms", s.max_tick_gap_seconds * 1e3),
                    );
                    row("step / t", format!("{} / {:.2} s", s.steps, s.sim_time));
                    row(
                        "drags",
                        format!("{} active, {} refused", s.active_drags, s.rejected_drags),
                    );
                    row("paused", (s.paused != 0).to_string());
                }
                None => row("", "no stats yet".into()),
            }
        });
        if let Some(s) = stats {
            // Each reason refused so far, with its count: below the grid, wrapped to the
            // panel's width (the grid's cells do not wrap).
            for (code, n) in s.rejected_drags_by.iter().enumerate() {
                if *n > 0 {
                    let why = keel_proto::refusal::describe(code as u32)
                        .unwrap_or("a reason this viewer does not know");
                    ui.label(format!("refused {n} drag(s): {why}"));
                }
            }
        }
        if let Some(s) = stats.filter(|s| s.stalled != 0) {
            // Loud, outside the grid: the run is frozen until the scene changes.
            ui.colored_label(
                Color32::from_rgb(255, 90, 90),
                format!(
                    "stalled at step {} (t = {:.3} s): a step failed every fallback; \
                     drag, set, load or reset to go on ({} stall(s) so far)",
                    s.steps + 1,
                    s.sim_time,
                    s.stalls
                ),
            );
        }
        ui.separator();

        ui.strong("Control");
        ui.add_enabled_ui(matches!(conn, Conn::Connected), |ui| {
            ui.horizontal(|ui| {
                if ui.button("Pause").clicked() {
                    self.link.send(Cmd::Pause);
                }
                if ui.button("Resume").clicked() {
                    self.link.send(Cmd::Resume);
                }
                if ui.button("Reset").clicked() {
                    self.link.send(Cmd::Reset);
                }
            });
            ui.horizontal(|ui| {
                if ui.button("Step").clicked() {
                    self.link.send(Cmd::Step(self.step_count));
                }
                ui.add(egui::DragValue::new(&mut self.step_count).range(1..=10_000));
                ui.label("ticks");
            });
            ui.horizontal(|ui| {
                let names: Vec<String> = self
                    .scene_files
                    .iter()
                    .map(|p| {
                        p.file_name()
                            .map(|n| n.to_string_lossy().into_owned())
                            .unwrap_or_default()
                    })
                    .collect();
                let shown = names
                    .get(self.picked_scene)
                    .cloned()
                    .unwrap_or_else(|| "(no scenes)".into());
                egui::ComboBox::from_id_salt("scene")
                    .selected_text(shown)
                    .show_ui(ui, |ui| {
                        for (i, n) in names.iter().enumerate() {
                            ui.selectable_value(&mut self.picked_scene, i, n);
                        }
                    });
                if ui.button("Load").clicked() {
                    if let Some(p) = self.scene_files.get(self.picked_scene) {
                        self.link.send(Cmd::Load(p.clone()));
                    }
                }
            });
        });
        if !message.is_empty() {
            ui.label(message);
        }
        ui.separator();

        ui.strong("Drag");
        ui.label("press a particle and drag: a spring to the cursor");
        ui.label("Shift + drag: a constant force");
        ui.horizontal(|ui| {
            ui.label("spring k");
            ui.add(
                egui::DragValue::new(&mut self.stiffness)
                    .range(1.0..=1e6)
                    .speed(10.0),
            );
            ui.label("1/s²");
        });
        ui.horizontal(|ui| {
            ui.label("force");
            ui.add(
                egui::DragValue::new(&mut self.force_gain)
                    .range(1e-4..=1e5)
                    .speed(0.05),
            );
            ui.label("N per m");
        });
        ui.label("right-drag: orbit; middle-drag: pan; wheel: zoom");
        if ui.button("Fit view").clicked() {
            self.refit = true;
        }
    }

    fn link_namespace(&self) -> String {
        crate::NAMESPACE.get().cloned().unwrap_or_default()
    }

    fn canvas(
        &mut self,
        ui: &mut egui::Ui,
        conn: &Conn,
        state: Option<&StateSample>,
        scene: Option<&SceneTopology>,
        hold: Option<Hold>,
    ) {
        let (response, painter) = ui.allocate_painter(ui.available_size(), Sense::click_and_drag());
        let rect = response.rect;
        painter.rect_filled(rect, 0.0, Color32::from_gray(22));
        let mid = rect.center();
        let positions: Vec<V3> = state
            .map(|s| s.particles.iter().map(|p| p.position).collect())
            .unwrap_or_default();
        if self.refit && !positions.is_empty() {
            self.camera
                .fit(&positions, rect.width() as f64, rect.height() as f64);
            self.refit = false;
        }
        let cam = self.camera;
        let to_screen = |p: V3| -> (Pos2, f64) {
            let (x, y, d) = cam.project(p);
            (Pos2::new(mid.x + x as f32, mid.y + y as f32), d)
        };
        let screen: Vec<Pos2> = positions.iter().map(|&p| to_screen(p).0).collect();

        self.input(ui, rect, &positions, &screen);

        // Penalty line and its region, and LINE constraints: drawn first, under the particles.
        if let Some((_, Some(pen))) = &self.penalty {
            if let Some(dir) = camera::normalize(pen.direction) {
                let far = 1e3 / cam.zoom.max(1e-9) * 10.0;
                let a = to_screen(camera::add(pen.point, camera::scale(dir, -far))).0;
                let b = to_screen(camera::add(pen.point, camera::scale(dir, far))).0;
                // The region: where the penalty holds the particle, drawn as a band around
                // the line (its true width, f/k, is micrometres: far below a pixel).
                let band = Stroke::new(22.0, Color32::from_rgba_unmultiplied(80, 140, 255, 40));
                painter.line_segment([a, b], band);
                painter.line_segment([a, b], Stroke::new(1.5, Color32::from_rgb(90, 150, 255)));
                let off = positions
                    .first()
                    .map(|&p| penalty::distance(pen, p))
                    .unwrap_or(0.0);
                painter.text(
                    rect.left_bottom() + Vec2::new(10.0, -10.0),
                    egui::Align2::LEFT_BOTTOM,
                    format!(
                        "penalty line: k = {:.1e} N/m pulls back by k·d; particle 0 is d = {:.2e} m off it",
                        pen.k, off
                    ),
                    egui::FontId::proportional(14.0),
                    Color32::from_rgb(140, 180, 255),
                );
            }
        }
        if let Some(sc) = scene {
            // A LINE constraint passes through its particle's initial position, on the wire.
            for it in sc.of_kind(item::LINE) {
                if let Some(dir) = camera::normalize(it.direction) {
                    let p0 = it.point;
                    let far = 1e4 / cam.zoom.max(1e-9);
                    let a = to_screen(camera::add(p0, camera::scale(dir, -far))).0;
                    let b = to_screen(camera::add(p0, camera::scale(dir, far))).0;
                    painter.line_segment([a, b], Stroke::new(1.0, Color32::from_rgb(90, 200, 255)));
                }
            }
        }

        // Springs.
        if let Some(sc) = scene {
            let stroke = Stroke::new(1.0, Color32::from_gray(150));
            for (a, b) in sc.edges() {
                if let (Some(&pa), Some(&pb)) = (screen.get(a as usize), screen.get(b as usize)) {
                    painter.line_segment([pa, pb], stroke);
                }
            }
        }
        // Particles; pinned ones red.
        let pinned: Vec<bool> = {
            let mut v = vec![false; screen.len()];
            if let Some(sc) = scene {
                for i in sc.pinned() {
                    if let Some(x) = v.get_mut(i as usize) {
                        *x = true;
                    }
                }
            }
            v
        };
        let r = if screen.len() > 200 { 2.5 } else { 6.0 };
        let live = matches!(conn, Conn::Connected);
        for (i, &p) in screen.iter().enumerate() {
            let c = if pinned[i] {
                Color32::from_rgb(230, 70, 70)
            } else if live {
                Color32::from_rgb(235, 235, 235)
            } else {
                Color32::from_gray(110)
            };
            painter.circle_filled(p, if pinned[i] { r + 1.5 } else { r }, c);
        }

        // The drag: the particle, the spring to the cursor or the force arrow.
        if let (Some((Gesture::Particle { index, spring, .. }, _)), Some(v)) =
            (self.gesture, self.drag_vector)
        {
            if let Some(&p) = screen.get(index) {
                // A drag the server does not hold is drawn grey, and says so.
                let refused = hold == Some(Hold::NotHeld);
                let orange = if refused {
                    Color32::from_gray(140)
                } else {
                    Color32::from_rgb(255, 160, 30)
                };
                painter.circle_stroke(p, r + 6.0, Stroke::new(2.0, orange));
                let label = if spring {
                    let t = to_screen(v).0;
                    painter.line_segment([p, t], Stroke::new(2.0, orange));
                    painter.circle_filled(t, 4.0, orange);
                    let d = positions
                        .get(index)
                        .map(|&x| camera::norm(camera::sub(v, x)));
                    format!(
                        "spring drag of particle {index}: k = {:.0}/s², {:.3} m to the target",
                        self.stiffness,
                        d.unwrap_or(0.0)
                    )
                } else {
                    // The arrow shows the force at the drag's own scale: gain N per metre.
                    let tip = positions
                        .get(index)
                        .map(|&x| {
                            to_screen(camera::add(x, camera::scale(v, 1.0 / self.force_gain))).0
                        })
                        .unwrap_or(p);
                    let red = if refused {
                        orange
                    } else {
                        Color32::from_rgb(255, 90, 60)
                    };
                    painter.arrow(p, tip - p, Stroke::new(2.5, red));
                    format!(
                        "force drag of particle {index}: |F| = {:.3} N",
                        camera::norm(v)
                    )
                };
                let label = if refused {
                    format!("{label}: not held by the server (refused: see the panel)")
                } else {
                    label
                };
                painter.text(
                    rect.left_top() + Vec2::new(10.0, 34.0),
                    egui::Align2::LEFT_TOP,
                    label,
                    egui::FontId::proportional(14.0),
                    orange,
                );
            }
        }

        // Connection banner.
        let banner = match conn {
            Conn::Connected => None,
            Conn::Connecting { .. } => Some((
                format!(
                    "waiting for a keel server in namespace `{}`…",
                    self.link_namespace()
                ),
                Color32::YELLOW,
            )),
            Conn::Lost { .. } => Some((
                "the server went away: reconnecting…".to_string(),
                Color32::from_rgb(255, 90, 90),
            )),
            Conn::Full { detail, .. } => Some((detail.clone(), Color32::from_rgb(255, 160, 60))),
        };
        if let Some((text, color)) = banner {
            painter.text(
                rect.center_top() + Vec2::new(0.0, 10.0),
                egui::Align2::CENTER_TOP,
                text,
                egui::FontId::proportional(20.0),
                color,
            );
        }

        if let Some(probe) = &self.probe {
            if self.last_probe.elapsed() >= Duration::from_millis(100) {
                self.last_probe = Instant::now();
                let dragging = match self.gesture {
                    Some((Gesture::Particle { index, spring, .. }, _)) => Some((index, spring)),
                    _ => None,
                };
                let pen = self.penalty.as_ref().and_then(|(_, p)| p.as_ref());
                let pointer = Pointer {
                    dragging,
                    hold,
                    pressed_at: self.pressed_at,
                };
                probe.write(rect, conn, state, &screen, pointer, pen);
            }
        }
    }

    /// Pointer input in event order: a press, moves and a release within one frame are all
    /// seen (per-frame pointer state would miss a fast drag).
    fn input(&mut self, ui: &egui::Ui, rect: Rect, positions: &[V3], screen: &[Pos2]) {
        let events = ui.input(|i| i.events.clone());
        let mid = rect.center();
        for ev in events {
            match ev {
                Event::PointerButton {
                    pos,
                    button,
                    pressed: true,
                    modifiers,
                } if rect.contains(pos) && self.gesture.is_none() => {
                    self.cursor = Some(pos);
                    self.pressed_at = Some(pos);
                    let near = (button == PointerButton::Primary)
                        .then(|| nearest(screen, pos))
                        .flatten();
                    self.gesture = match (button, near) {
                        (PointerButton::Primary, Some(index)) => {
                            let depth = self.camera.depth(positions[index]);
                            let spring = !modifiers.shift;
                            let g = Gesture::Particle {
                                index,
                                spring,
                                depth,
                            };
                            let v = self.drag_target(g, pos, mid, positions);
                            self.drag_vector = v;
                            if let Some(vector) = v {
                                self.link.send(Cmd::DragStart {
                                    particle: index as u64,
                                    spring,
                                    vector,
                                    stiffness: self.stiffness,
                                });
                            }
                            Some((g, button))
                        }
                        (PointerButton::Primary | PointerButton::Secondary, _) => {
                            Some((Gesture::Orbit, button))
                        }
                        (PointerButton::Middle, _) => Some((Gesture::Pan, button)),
                        _ => None,
                    };
                }
                Event::PointerMoved(pos) => {
                    let prev = self.cursor.replace(pos);
                    match self.gesture {
                        Some((g @ Gesture::Particle { .. }, _)) => {
                            if let Some(v) = self.drag_target(g, pos, mid, positions) {
                                self.drag_vector = Some(v);
                                self.link.send(Cmd::DragMove(v));
                            }
                        }
                        Some((Gesture::Orbit, _)) => {
                            if let Some(p) = prev {
                                self.camera
                                    .orbit((pos.x - p.x) as f64, (pos.y - p.y) as f64);
                            }
                        }
                        Some((Gesture::Pan, _)) => {
                            if let Some(p) = prev {
                                self.camera.pan((pos.x - p.x) as f64, (pos.y - p.y) as f64);
                            }
                        }
                        None => {}
                    }
                }
                Event::PointerButton {
                    button,
                    pressed: false,
                    ..
                } if self.gesture.is_some_and(|(_, b)| b == button) => {
                    if matches!(self.gesture, Some((Gesture::Particle { .. }, _))) {
                        self.link.send(Cmd::DragEnd);
                        self.drag_vector = None;
                    }
                    self.gesture = None;
                }
                Event::MouseWheel { delta, .. }
                    if self.cursor.is_some_and(|c| rect.contains(c)) =>
                {
                    self.camera.zoom_by((delta.y as f64 * 0.1).exp());
                }
                _ => {}
            }
        }
        // A constant force follows the particle as it moves away from the cursor.
        if let (Some((g @ Gesture::Particle { spring: false, .. }, _)), Some(c)) =
            (self.gesture, self.cursor)
        {
            if let Some(v) = self.drag_target(g, c, mid, positions) {
                if self.drag_vector != Some(v) {
                    self.drag_vector = Some(v);
                    self.link.send(Cmd::DragMove(v));
                }
            }
        }
    }

    /// The cursor on the drag's view plane: the spring's target, or for a constant force
    /// gain x (cursor - particle).
    fn drag_target(&self, g: Gesture, pos: Pos2, mid: Pos2, positions: &[V3]) -> Option<V3> {
        let Gesture::Particle {
            index,
            spring,
            depth,
        } = g
        else {
            return None;
        };
        let target = self
            .camera
            .unproject((pos.x - mid.x) as f64, (pos.y - mid.y) as f64, depth);
        let v = if spring {
            target
        } else {
            camera::scale(camera::sub(target, *positions.get(index)?), self.force_gain)
        };
        v.iter().all(|c| c.is_finite()).then_some(v)
    }
}

fn nearest(screen: &[Pos2], pos: Pos2) -> Option<usize> {
    screen
        .iter()
        .enumerate()
        .map(|(i, p)| (i, p.distance(pos)))
        .filter(|(_, d)| *d <= PICK_RADIUS)
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .map(|(i, _)| i)
}
