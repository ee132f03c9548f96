//! The Keel server: `runtime` (`keel-server run`, the fixed-rate loop serving the core over
//! iceoryx2) `headless` (`keel-server simulate`) and `record` (`run --record`, `keel-server replay`). The physics is the `keel_sim` crate.

pub mod headless;
pub mod record;
pub mod runtime;
