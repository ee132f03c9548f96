pub mod headless;
pub mod runtime;
pub mod sim;
#[cfg(feature = "study")]
pub mod study;
