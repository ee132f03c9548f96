//! Loads and `set`s off the tick thread. Reading a scene file, parsing its TOML, validating
//! it and building the new simulation (and its topology) can take a second for a big scene;
//! all of it runs on a thread of its own (`keel-loader`, one request at a time), while the
//! loop goes on ticking the running scene. The loop swaps the result in between two ticks and
//! answers the request then; a load that fails leaves the running scene as it was. The
//! simulation a load replaces is dropped on that thread too (its buffers and its solver's
//! helper thread can take a while to free and join).
//!
//! The thread is started once, with the server, before the tick thread takes a real-time
//! priority or a CPU (`--realtime`, `--cpu`): threads inherit both, and a loader at the tick
//! thread's SCHED_FIFO priority on its CPU would wait behind a loop that never sleeps.

use std::sync::mpsc::{self, Receiver, Sender};
use std::sync::Arc;

use keel_sim::{Scene, Simulation};

use super::budget::probe_cost;
use super::topology::{topology, Announce, Topology};

/// What to build.
pub enum Job {
    /// A scene file the server reads.
    Path(String),
    /// A scene's TOML.
    Text(String),
    /// `PATH=VALUE` on the current scene.
    Set {
        base: Arc<Scene>,
        path: String,
        value: String,
    },
}

/// A built scene, ready to be swapped in.
pub struct Built {
    pub scene: Scene,
    /// The new simulation and what clients draw of it (its generation is set at the swap);
    /// None for a change of `integrator.dt`, which the running simulation takes as it is.
    pub sim: Option<(Simulation, Topology)>,
    /// The `set` this came from (path, value), None for a load.
    pub set: Option<(String, String)>,
    /// Seconds one attempt of the new scene's budgeted tick costs ([`probe_cost`]), measured
    /// here so that the tick thread does not stop for it; None without a budget.
    pub probe: Option<f64>,
}

/// A mouse-spring drag's defaults, which the topology announces.
#[derive(Clone, Copy, Debug)]
pub struct DragDefaults {
    pub stiffness: f64,
    pub max_force: f64,
}

enum Work {
    Build(Job, DragDefaults, Sender<Result<Built, String>>),
    Drop(Box<Simulation>),
}

/// The loader thread's end of the work queue. Dropping it ends the thread.
pub struct Loader {
    work: Sender<Work>,
}

impl Loader {
    /// Starts the thread (call before the tick thread's scheduling is changed).
    pub fn start() -> Result<Loader, String> {
        let (work, jobs) = mpsc::channel::<Work>();
        std::thread::Builder::new()
            .name("keel-loader".into())
            .spawn(move || {
                for w in jobs {
                    match w {
                        Work::Build(job, drag, reply) => {
                            // Bad input is an error, never a panic; should a bug panic all
                            // the same, the thread stays for the next load.
                            let built =
                                std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                                    build(job, drag)
                                }))
                                .unwrap_or_else(|_| {
                                    Err("building the scene failed on a bug (a panic); the \
                                     running scene is kept"
                                        .into())
                                });
                            let _ = reply.send(built);
                        }
                        Work::Drop(sim) => drop(sim),
                    }
                }
            })
            .map_err(|e| format!("cannot start the loader thread: {e}"))?;
        Ok(Loader { work })
    }

    /// Queues the job; its result (or the error to answer) arrives on the receiver.
    pub fn spawn(&self, job: Job, drag: DragDefaults) -> Receiver<Result<Built, String>> {
        let (tx, rx) = mpsc::channel();
        // A loader that is gone drops `tx`: the receiver then reports it disconnected.
        let _ = self.work.send(Work::Build(job, drag, tx));
        rx
    }

    /// Drops a replaced simulation on the loader thread (here, if that thread is gone).
    pub fn drop_later(&self, sim: Simulation) {
        let _ = self.work.send(Work::Drop(Box::new(sim)));
    }
}

fn build(job: Job, drag: DragDefaults) -> Result<Built, String> {
    let (scene, set) = match job {
        Job::Path(p) => (
            Scene::from_file(std::path::Path::new(&p)).map_err(|e| e.to_string())?,
            None,
        ),
        Job::Text(t) => (
            Scene::from_text(&t, "<scene text>").map_err(|e| e.to_string())?,
            None,
        ),
        Job::Set { base, path, value } => {
            let scene = base.with_value(&path, &value).map_err(|e| e.to_string())?;
            (scene, Some((path, value)))
        }
    };
    let probe = (scene.spec.runtime.step_budget > 0.0).then(|| probe_cost(&scene));
    if set.as_ref().is_some_and(|(p, _)| p == "integrator.dt") {
        return Ok(Built {
            scene,
            sim: None,
            set,
            probe,
        });
    }
    let sim = Simulation::new(scene.clone()).map_err(|e| e.to_string())?;
    let topo = topology(
        &sim,
        Announce {
            name: &scene.spec.name,
            generation: 0,
            drag_stiffness: drag.stiffness,
            drag_max_force: drag.max_force,
        },
    );
    Ok(Built {
        scene,
        sim: Some((sim, topo)),
        set,
        probe,
    })
}
