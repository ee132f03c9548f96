//! Replays every input in fuzz/corpus-regressions/ (crashes and slow inputs the fuzzers
//! found, plus seeds) through the fuzz targets' bodies: none may panic.

mod fuzz_cases {
    include!("../../fuzz/src/cases.rs");
}

fn replay(target: &str, run: fn(&[u8])) -> usize {
    let dir = format!(
        "{}/../fuzz/corpus-regressions/{target}",
        env!("CARGO_MANIFEST_DIR")
    );
    let mut count = 0;
    for entry in std::fs::read_dir(&dir).unwrap_or_else(|e| panic!("{dir}: {e}")) {
        let path = entry.unwrap().path();
        let data = std::fs::read(&path).unwrap();
        let name = path.display().to_string();
        std::panic::catch_unwind(|| run(&data)).unwrap_or_else(|_| panic!("{name} panics"));
        count += 1;
    }
    count
}

#[test]
fn scene_parser_regressions_do_not_panic() {
    assert!(replay("scene_parser", fuzz_cases::scene_parser) > 0);
}

#[test]
fn drag_command_regressions_do_not_panic() {
    assert!(replay("drag_command", fuzz_cases::drag_command) > 0);
}
