#![no_main]
// Scene::from_text + with_overrides + build + three steps (fuzz/src/cases.rs).
libfuzzer_sys::fuzz_target!(|data: &[u8]| keel_fuzz::scene_parser(data));
