#![no_main]
// Drag commands decoded, validated by runtime::drags, applied and stepped (fuzz/src/cases.rs).
libfuzzer_sys::fuzz_target!(|data: &[u8]| keel_fuzz::drag_command(data));
