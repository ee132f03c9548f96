//! Keel's wire protocol: the payload types every service carries, the service names under a
//! namespace, and every service setting, defined once here so the server (which creates the
//! services) and the clients (which open them) always agree. See docs/protocol.md.
//!
//! Only types, constants, constructors and the builder helpers live here: no behaviour.

pub mod services;
pub mod types;

pub use services::{Namespace, NamespaceError, DEFAULT_NAMESPACE};
pub use types::*;
