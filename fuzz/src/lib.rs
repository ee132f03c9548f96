//! The fuzz targets' bodies, shared with the regression replay test
//! (server/tests/fuzz_regressions.rs includes cases.rs).
include!("cases.rs");
