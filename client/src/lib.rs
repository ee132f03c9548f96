//! keel-client: connect to a Keel server by namespace, drag particles, control the run, and
//! follow its state, scene and stats with blocking waits.
//!
//! ```no_run
//! use std::time::Duration;
//! let mut c = keel_client::Client::connect("keel", Duration::from_secs(2))?;
//! c.pause()?;
//! c.step(10)?;
//! let s = c.wait_state(Duration::from_secs(1))?;
//! println!("tick {} x0 {:?}", s.header.tick, s.particles[0].position);
//! # Ok::<(), keel_client::Error>(())
//! ```
//!
//! All waits check that the server is still alive (its iceoryx2 node), so a client notices
//! within a fraction of a second that the server went away: [`Error::ServerGone`].

mod connection;
mod error;

pub use connection::{Client, Drag, SceneTopology, StateSample, Status};
pub use error::Error;
pub use keel_proto as proto;
