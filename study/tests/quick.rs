//! `keel-study accuracy --quick`, through its library function: the files it writes
//! and the orders and stable step it measures.

use std::fs;

use keel_study::{accuracy, Options};

#[test]
fn quick_study_writes_its_files_and_measures_the_orders() {
    let dir = std::env::temp_dir().join(format!("keel-study-{}", std::process::id()));
    let s = accuracy(&Options {
        out: dir.clone(),
        quick: true,
        progress: false,
        problems: Vec::new(),
    })
    .expect("the quick study runs");

    let csv = fs::read_to_string(dir.join("results.csv")).expect("results.csv");
    let mut lines = csv.lines();
    let header = lines.next().expect("a header");
    assert_eq!(
        header,
        "problem,method,sweep,h,steps,tolerance,stable,error,energy_error,\
         cpu_s_per_sim_s,newton_per_step,linear_per_step,unconverged_steps,over_core_limit"
    );
    let body: Vec<&str> = lines.collect();
    assert_eq!(body.len(), s.rows.len());
    assert!(body.len() > 100, "{} rows", body.len());
    for l in &body {
        assert_eq!(l.split(',').count(), 14, "{l}");
    }
    for sweep in [",h,", ",tolerance,", ",peer,"] {
        assert!(body.iter().any(|l| l.contains(sweep)), "no {sweep} rows");
    }
    // A run whose end state is further from the reference than twice the motion's size has
    // grown out of it, whatever its method: counted unstable (here the cloth's ros34pw2 at
    // h = 6.25e-2, error 3.3 with the guards off, was counted stable before the bound
    // applied to implicit methods too; the stable rows of the full study end at most 1.3).
    for l in &body {
        let f: Vec<&str> = l.split(',').collect();
        let error: f64 = f[7].parse().unwrap_or(f64::INFINITY);
        assert!(
            !(f[6] == "true" && error > 2.0),
            "counted stable with error {error}: {l}"
        );
    }

    let report = fs::read_to_string(dir.join("report.md")).expect("report.md");
    for section in [
        "## Observed order of convergence",
        "## Stability of the explicit methods",
        "## Cheapest method per error level",
        "## Solver tolerance",
        "## Peer: diffsol",
        "## Unstable runs",
        "work-precision.svg",
    ] {
        assert!(report.contains(section), "report.md lacks {section}");
    }

    let svg = fs::read_to_string(dir.join("work-precision.svg")).expect("work-precision.svg");
    assert!(svg.trim_start().starts_with("<svg"), "not an SVG");
    assert!(svg.trim_end().ends_with("</svg>"), "SVG not closed");
    for label in ["rk4", "bdf2", "diffsol-bdf", "decay-1d", "spring-chain"] {
        assert!(svg.contains(label), "the plot lacks {label}");
    }

    // Orders on the smooth problems with closed forms.
    for problem in [
        "decay-1d",
        "oscillator",
        "damped-oscillator",
        "particle-on-line",
    ] {
        for (method, lo, hi) in [
            ("implicit-euler", 0.8, 1.2),
            ("bdf2", 1.7, 2.3),
            ("rk4", 3.5, 4.5),
        ] {
            let order = s.analysis.order(problem, method);
            assert!(
                order.is_some_and(|o| (lo..=hi).contains(&o)),
                "{problem}, {method}: order {order:?}, expected {lo}..{hi}"
            );
        }
    }

    // The seed's speed limit: explicit Euler on x' = -10 x is stable for h < 2/k = 0.2.
    let probe = s
        .probes
        .iter()
        .find(|p| p.problem == "decay-1d" && p.method.name() == "explicit-euler")
        .expect("a probe of explicit Euler on decay-1d");
    let h = probe.probe.largest_stable_h.expect("a stable h");
    assert!((0.195..=0.2005).contains(&h), "largest stable h {h}");
    let u = probe.probe.smallest_unstable_h.expect("an unstable h");
    assert!(u > 0.2 && u < 0.21, "smallest unstable h {u}");

    let _ = fs::remove_dir_all(&dir);
}

/// A bad `--out` is named before any run, not after the whole sweep (which took minutes).
#[test]
fn a_bad_out_is_named_before_the_study_runs() {
    use keel_study::{study, AccuracyArgs, StudyCommand};
    // The messages are the pre-run checks' (after a run they were the write's: `cannot
    // create`, `Is a directory (os error 21)`, `No space left on device`).
    for (command, says) in [
        (
            StudyCommand::Accuracy(AccuracyArgs {
                out: Some("/proc/keel-study-nope".into()),
                quick: true,
                problems: Vec::new(),
            }),
            "--out /proc/keel-study-nope: cannot write there",
        ),
        (
            StudyCommand::StiffCloth {
                out: std::env::temp_dir(),
            },
            "is a directory",
        ),
        (
            StudyCommand::StiffCloth {
                out: "/dev/full".into(),
            },
            "not a regular file",
        ),
    ] {
        let e = study(&command).expect_err("refused");
        assert!(e.contains(says), "{e}");
    }
}
