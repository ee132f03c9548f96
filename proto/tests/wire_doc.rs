//! docs/protocol.md is the wire's specification: its tables must be the code. This test parses
//! every table of it (the layout of each type, the values of each enum, the settings of each
//! service) and compares them with the code: `size_of`, `align_of`, `offset_of!`, each field's
//! width and Rust type, the iceoryx2 type names, the constants, and the settings of services
//! created with keel-proto's own builders, read back from iceoryx2. A field that moves, grows
//! or is renamed, a constant that changes, or a setting that changes, fails it until the doc
//! follows. The doctored copies at the end show that the check does fail.

use std::collections::BTreeMap;
use std::mem::{align_of, offset_of, size_of};

use iceoryx2::prelude::*;
use iceoryx2::service::static_config::message_type_details::{TypeDetail, TypeVariant};
use keel_proto::services::{self, update};
use keel_proto::*;

fn doc() -> String {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../docs/protocol.md");
    std::fs::read_to_string(path).expect("docs/protocol.md")
}

// ---- the code's side ------------------------------------------------------------------------

#[derive(Debug, PartialEq)]
struct Field {
    offset: usize,
    name: String,
    ty: String,
    width: usize,
}

#[derive(Debug)]
struct Layout {
    type_name: String,
    rust: String,
    size: usize,
    align: usize,
    fields: Vec<Field>,
}

/// A field's width and its type as the doc writes it (this crate's types by their own name).
fn width_of<T, F>(_: impl Fn(&T) -> &F) -> (usize, String) {
    let ty = std::any::type_name::<F>().replace("keel_proto::types::", "");
    (size_of::<F>(), ty)
}

macro_rules! layout {
    ($t:ident, [$($f:ident),* $(,)?]) => {
        Layout {
            // SAFETY: only reads the name the derive gave the type.
            type_name: unsafe { <$t as ZeroCopySend>::type_name() }.to_string(),
            rust: concat!("keel_proto::", stringify!($t)).to_string(),
            size: size_of::<$t>(),
            align: align_of::<$t>(),
            fields: vec![$({
                let (width, ty) = width_of(|s: &$t| &s.$f);
                Field {
                    offset: offset_of!($t, $f),
                    name: stringify!($f).to_string(),
                    ty,
                    width,
                }
            }),*],
        }
    };
}

fn layouts() -> Vec<Layout> {
    vec![
        layout!(Particle, [position, velocity]),
        layout!(
            StateHeader,
            [
                tick,
                steps,
                sim_time,
                generation,
                particle_count,
                sent_unix_ns,
                paused,
                substeps,
                error_estimate,
                budget_limited,
                _reserved
            ]
        ),
        layout!(
            SceneHeader,
            [
                generation,
                particle_count,
                edge_count,
                constraint_count,
                tick_seconds,
                name_len,
                _reserved,
                name,
                effect_count,
                drag_stiffness,
                drag_max_force
            ]
        ),
        layout!(SceneItem, [kind, a, b, _reserved, direction, point, value]),
        layout!(
            Stats,
            [
                tick,
                steps,
                sim_time,
                generation,
                particle_count,
                step_seconds,
                assemble_seconds,
                solve_seconds,
                tick_seconds,
                iterations,
                newton_iterations,
                residual,
                energy,
                converged,
                paused,
                overruns,
                real_time_factor,
                rate_hz,
                active_drags,
                stalled,
                rejected_drags,
                rejected_controls,
                expired_drags,
                rejected_steps,
                stalls,
                missed_ticks,
                max_tick_gap_seconds,
                rejected_drags_by,
                error_estimate,
                max_error_estimate,
                substeps,
                budget_limited,
                budget_limited_ticks,
                substep_limit,
                error_rejections,
                step_budget,
                substep_seconds,
                held_drags
            ]
        ),
        layout!(HeldDrag, [publisher, handle, _reserved]),
        layout!(ControlRequest, [op, text_len, count, value, text]),
        layout!(
            ControlResponse,
            [
                ok,
                paused,
                tick,
                steps,
                generation,
                particle_count,
                rate_hz,
                server_node,
                message_len,
                _reserved,
                message
            ]
        ),
        layout!(
            DragCommand,
            [
                client_node,
                handle,
                action,
                kind,
                _reserved,
                particle,
                vector,
                stiffness,
                max_force,
                seq
            ]
        ),
    ]
}

/// Every enum value the doc must give, by its constant's path.
fn constants() -> BTreeMap<String, u64> {
    let c = [
        ("update::STATE", update::STATE as u64),
        ("update::SCENE", update::SCENE as u64),
        ("update::STATS", update::STATS as u64),
        ("update::BYE", update::BYE as u64),
        ("item::EDGE", item::EDGE as u64),
        ("item::PIN", item::PIN as u64),
        ("item::LINE", item::LINE as u64),
        ("item::PLANE", item::PLANE as u64),
        ("item::PENALTY_LINE", item::PENALTY_LINE as u64),
        ("item::GROUND", item::GROUND as u64),
        ("item::ANCHOR", item::ANCHOR as u64),
        ("op::PING", op::PING as u64),
        ("op::PAUSE", op::PAUSE as u64),
        ("op::RESUME", op::RESUME as u64),
        ("op::STEP", op::STEP as u64),
        ("op::RESET", op::RESET as u64),
        ("op::LOAD_PATH", op::LOAD_PATH as u64),
        ("op::LOAD_TEXT", op::LOAD_TEXT as u64),
        ("op::SET_RATE", op::SET_RATE as u64),
        ("op::SET_VALUE", op::SET_VALUE as u64),
        ("op::SHUTDOWN", op::SHUTDOWN as u64),
        ("op::RECORD_START", op::RECORD_START as u64),
        ("op::RECORD_STOP", op::RECORD_STOP as u64),
        ("action::START", action::START as u64),
        ("action::UPDATE", action::UPDATE as u64),
        ("action::END", action::END as u64),
        ("drag_kind::FORCE", drag_kind::FORCE as u64),
        ("drag_kind::SPRING", drag_kind::SPRING as u64),
        ("refusal::LAYOUT", refusal::LAYOUT as u64),
        ("refusal::UNKNOWN_ACTION", refusal::UNKNOWN_ACTION as u64),
        ("refusal::UNKNOWN_KIND", refusal::UNKNOWN_KIND as u64),
        (
            "refusal::PARTICLE_OUT_OF_RANGE",
            refusal::PARTICLE_OUT_OF_RANGE as u64,
        ),
        ("refusal::NON_FINITE", refusal::NON_FINITE as u64),
        (
            "refusal::FORCE_OVER_LIMIT",
            refusal::FORCE_OVER_LIMIT as u64,
        ),
        (
            "refusal::STIFFNESS_OUT_OF_RANGE",
            refusal::STIFFNESS_OUT_OF_RANGE as u64,
        ),
        (
            "refusal::MAX_FORCE_OUT_OF_RANGE",
            refusal::MAX_FORCE_OUT_OF_RANGE as u64,
        ),
        ("refusal::TARGET_TOO_FAR", refusal::TARGET_TOO_FAR as u64),
        ("refusal::TOO_MANY_DRAGS", refusal::TOO_MANY_DRAGS as u64),
        (
            "refusal::NOT_SENDERS_NODE",
            refusal::NOT_SENDERS_NODE as u64,
        ),
        ("refusal::UNKNOWN_SENDER", refusal::UNKNOWN_SENDER as u64),
        ("refusal::REPLAY", refusal::REPLAY as u64),
    ];
    // Every code in use is listed here (and so must be in the doc).
    assert_eq!(
        c.iter().filter(|(k, _)| k.starts_with("refusal::")).count() as u32,
        refusal::LAST
    );
    c.iter().map(|(k, v)| (k.to_string(), *v)).collect()
}

// ---- the doc's side -------------------------------------------------------------------------

/// The rows of the table whose header row starts with `header`, for every such table.
fn tables<'a>(doc: &'a str, header: &str) -> Vec<Vec<Vec<&'a str>>> {
    let lines: Vec<&str> = doc.lines().collect();
    let mut out = Vec::new();
    for (i, l) in lines.iter().enumerate() {
        if l.starts_with(header) {
            let rows = lines[i + 2..]
                .iter()
                .take_while(|l| l.starts_with('|'))
                .map(|l| cells(l))
                .collect();
            out.push(rows);
        }
    }
    out
}

fn cells(row: &str) -> Vec<&str> {
    let inner = row.trim().trim_start_matches('|').trim_end_matches('|');
    inner.split(" | ").map(|c| c.trim()).collect()
}

fn unquote(s: &str) -> &str {
    s.trim_matches('`')
}

const LAYOUT_HEADER: &str = "| offset | field | type | width | meaning |";

/// The layout tables of the doc, by iceoryx2 type name: (rust name, size, align, fields).
fn doc_layouts(doc: &str) -> Result<BTreeMap<String, Layout>, String> {
    let lines: Vec<&str> = doc.lines().collect();
    let mut out = BTreeMap::new();
    for (i, l) in lines.iter().enumerate() {
        let Some(name) = l.strip_prefix("### `keel::") else {
            continue;
        };
        let name = format!("keel::{}", name.trim_end_matches('`'));
        let intro = lines
            .get(i + 2)
            .ok_or_else(|| format!("{name}: no line after the heading"))?;
        // "Rust `keel_proto::X`: N bytes, alignment A. ..."
        let parse = || -> Option<(String, usize, usize)> {
            let rest = intro.strip_prefix("Rust `")?;
            let (rust, rest) = rest.split_once("`: ")?;
            let (size, rest) = rest.split_once(" bytes, alignment ")?;
            let align = rest.split(['.', ' ']).next()?;
            Some((rust.to_string(), size.parse().ok()?, align.parse().ok()?))
        };
        let (rust, size, align) = parse().ok_or_else(|| {
            format!("{name}: the line after the heading must be `Rust `keel_proto::X`: N bytes, alignment A.`, got {intro:?}")
        })?;
        let start = lines[i..]
            .iter()
            .position(|l| l.starts_with(LAYOUT_HEADER))
            .ok_or_else(|| format!("{name}: no layout table"))?
            + i;
        let mut fields = Vec::new();
        for l in lines[start + 2..].iter().take_while(|l| l.starts_with('|')) {
            let c = cells(l);
            if c.len() != 5 {
                return Err(format!("{name}: a row of {} cells: {l}", c.len()));
            }
            let num = |s: &str| {
                s.parse::<usize>()
                    .map_err(|e| format!("{name}: `{s}` in {l}: {e}"))
            };
            fields.push(Field {
                offset: num(c[0])?,
                name: unquote(c[1]).to_string(),
                ty: c[2].to_string(),
                width: num(c[3])?,
            });
        }
        let layout = Layout {
            type_name: name.clone(),
            rust,
            size,
            align,
            fields,
        };
        if out.insert(name.clone(), layout).is_some() {
            return Err(format!("{name}: two sections"));
        }
    }
    Ok(out)
}

/// Compares the doc's layouts and enum values with the code; the list of every difference.
fn check_types(doc: &str) -> Vec<String> {
    let mut errors = Vec::new();
    let documented = match doc_layouts(doc) {
        Ok(d) => d,
        Err(e) => return vec![e],
    };
    let code = layouts();
    for l in &code {
        // The code's own list must cover every byte of the type, in order, or it misses a
        // field (a new field grows the type): no implicit padding either.
        let mut end = 0;
        for f in &l.fields {
            if f.offset != end {
                errors.push(format!(
                    "{}: `{}` at {} but the previous field ends at {end} (implicit padding, or a field missing from this test's list)",
                    l.rust, f.name, f.offset
                ));
            }
            end = f.offset + f.width;
        }
        if end != l.size {
            errors.push(format!(
                "{}: the fields end at {end} of {} bytes (a field missing from this test's list?)",
                l.rust, l.size
            ));
        }
        let Some(d) = documented.get(&l.type_name) else {
            errors.push(format!(
                "{} (`{}`) has no section in docs/protocol.md",
                l.type_name, l.rust
            ));
            continue;
        };
        if (d.rust.as_str(), d.size, d.align) != (l.rust.as_str(), l.size, l.align) {
            errors.push(format!(
                "{}: the doc says {} of {} bytes, alignment {}; the code has {} of {} bytes, alignment {}",
                l.type_name, d.rust, d.size, d.align, l.rust, l.size, l.align
            ));
        }
        let n = d.fields.len().max(l.fields.len());
        for k in 0..n {
            match (d.fields.get(k), l.fields.get(k)) {
                (Some(df), Some(cf)) if df == cf => {}
                (df, cf) => errors.push(format!(
                    "{}: row {k}: the doc has {df:?}, the code {cf:?}",
                    l.type_name
                )),
            }
        }
    }
    for name in documented.keys() {
        if !code.iter().any(|l| &l.type_name == name) {
            errors.push(format!(
                "the doc describes {name}, which the code does not have"
            ));
        }
    }

    // Enum values: every constant once, with its value.
    let mut doc_values = BTreeMap::new();
    for t in tables(doc, "| value | constant | meaning |") {
        for row in t {
            let (Some(v), Some(c)) = (row.first(), row.get(1)) else {
                continue;
            };
            match v.parse::<u64>() {
                Ok(v) => {
                    if doc_values.insert(unquote(c).to_string(), v).is_some() {
                        errors.push(format!("{c} is given twice"));
                    }
                }
                Err(e) => errors.push(format!("{c}: value `{v}`: {e}")),
            }
        }
    }
    let code_values = constants();
    for (c, v) in &code_values {
        match doc_values.get(c) {
            Some(d) if d == v => {}
            Some(d) => errors.push(format!("{c}: the doc says {d}, the code {v}")),
            None => errors.push(format!("{c} = {v} is not in the doc's value tables")),
        }
    }
    for c in doc_values.keys() {
        if !code_values.contains_key(c) {
            errors.push(format!("the doc gives {c}, which the code does not have"));
        }
    }
    errors
}

#[test]
fn the_type_tables_of_protocol_md_are_the_code() {
    let errors = check_types(&doc());
    assert!(
        errors.is_empty(),
        "docs/protocol.md and keel-proto differ:\n{}",
        errors.join("\n")
    );
}

// ---- service settings -----------------------------------------------------------------------

/// How the doc names a type detail: `keel::X`, `[keel::X]` for a slice of them, `()`.
fn detail_name(d: &TypeDetail) -> String {
    let name = d.type_name().to_string();
    match d.variant() {
        TypeVariant::Dynamic => format!("[{name}]"),
        TypeVariant::FixedSize => name,
    }
}

/// The settings of every service as created by keel-proto's builders, read back from
/// iceoryx2, as doc rows: service -> cells after the name.
fn actual_settings() -> BTreeMap<String, Vec<String>> {
    iceoryx2::prelude::set_log_level(LogLevel::Error);
    let ns = Namespace::new(&format!("t-wiredoc-{}", std::process::id())).expect("a namespace");
    let node = NodeBuilder::new()
        .config(&ns.config())
        .create::<ipc::Service>()
        .expect("a node");
    let mut out = BTreeMap::new();
    {
        let b = |x: bool| x.to_string();
        let n = |x: usize| x.to_string();
        macro_rules! pubsub {
            ($name:literal, $builder:expr) => {{
                let s = $builder.create().expect($name);
                let c = s.static_config();
                let t = c.message_type_details();
                // The user header of a service without one is `()` of size 0.
                out.insert(
                    $name.to_string(),
                    vec![
                        format!("`{}`", detail_name(&t.payload)),
                        format!("`{}`", detail_name(&t.user_header)),
                        n(c.history_size()),
                        n(c.subscriber_max_buffer_size()),
                        n(c.subscriber_max_borrowed_samples()),
                        b(c.has_safe_overflow()),
                        n(c.max_publishers()),
                        n(c.max_subscribers()),
                        n(c.max_nodes()),
                    ],
                );
                s
            }};
        }
        let _state = pubsub!("state", services::state(&node, &ns));
        let _scene = pubsub!("scene", services::scene(&node, &ns));
        let _stats = pubsub!("stats", services::stats(&node, &ns));
        let _drag = pubsub!("drag", services::drag(&node, &ns));
        let control = services::control(&node, &ns).create().expect("control");
        let c = control.static_config();
        assert_eq!(
            c.request_message_type_details()
                .user_header
                .type_name()
                .to_string(),
            "()"
        );
        assert_eq!(
            c.response_message_type_details()
                .user_header
                .type_name()
                .to_string(),
            "()"
        );
        out.insert(
            "control".to_string(),
            vec![
                format!(
                    "`{}`",
                    detail_name(&c.request_message_type_details().payload)
                ),
                format!(
                    "`{}`",
                    detail_name(&c.response_message_type_details().payload)
                ),
                n(c.max_active_requests_per_client()),
                n(c.max_response_buffer_size()),
                n(c.max_servers()),
                n(c.max_clients()),
                n(c.max_nodes()),
            ],
        );
        let mut events = Vec::new();
        for (name, builder) in [
            ("updates", services::updates(&node, &ns)),
            ("control-request", services::control_request(&node, &ns)),
            ("control-reply", services::control_reply(&node, &ns)),
        ] {
            let s = builder.create().expect(name);
            let c = s.static_config();
            out.insert(
                name.to_string(),
                vec![
                    n(c.max_notifiers()),
                    n(c.max_listeners()),
                    n(c.max_nodes()),
                    n(c.event_id_max_value()),
                ],
            );
            events.push(s);
        }
    }
    drop(node);
    services::remove_node_counter(&ns, 0);
    out
}

fn check_settings(doc: &str, actual: &BTreeMap<String, Vec<String>>) -> Vec<String> {
    let mut errors = Vec::new();
    let mut seen = BTreeMap::new();
    for header in [
        "| service | payload | user header | history | subscriber buffer | borrowed samples | safe overflow | publishers | subscribers | nodes |",
        "| service | request | response | active requests per client | response buffer | servers | clients | nodes |",
        "| service | notifiers | listeners | nodes | event id max |",
    ] {
        let t = tables(doc, header);
        if t.len() != 1 {
            errors.push(format!("{} tables with the header {header}", t.len()));
            continue;
        }
        for row in &t[0] {
            let name = unquote(row[0]).to_string();
            let rest: Vec<String> = row[1..].iter().map(|c| c.to_string()).collect();
            seen.insert(name, rest);
        }
    }
    for (name, want) in actual {
        match seen.get(name) {
            Some(d) if d == want => {}
            Some(d) => errors.push(format!(
                "service `{name}`: the doc says {d:?}, the service has {want:?}"
            )),
            None => errors.push(format!(
                "service `{name}` is not in the doc's settings tables"
            )),
        }
    }
    for name in seen.keys() {
        if !actual.contains_key(name) {
            errors.push(format!(
                "the doc lists a service `{name}` the server does not create"
            ));
        }
    }
    errors
}

#[test]
fn the_settings_tables_of_protocol_md_are_the_services_keel_proto_creates() {
    let actual = actual_settings();
    assert_eq!(actual.len(), 8, "eight services: {actual:?}");
    let doc = doc();
    let errors = check_settings(&doc, &actual);
    assert!(
        errors.is_empty(),
        "docs/protocol.md's settings and the services differ:\n{}",
        errors.join("\n")
    );
    // A doctored setting is caught.
    let doctored = doc.replacen(
        "| `state` | `[keel::Particle]` | `keel::StateHeader` | 1 | 2 | 2 | true | 2 | 20 | 64 |",
        "| `state` | `[keel::Particle]` | `keel::StateHeader` | 1 | 2 | 2 | true | 2 | 8 | 64 |",
        1,
    );
    assert_ne!(doctored, doc, "the state row is where this test expects it");
    let errors = check_settings(&doctored, &actual);
    assert!(
        errors.iter().any(|e| e.contains("service `state`")),
        "{errors:?}"
    );
}

// ---- the check can fail ---------------------------------------------------------------------

#[test]
fn a_moved_field_a_wrong_width_type_name_or_value_fails_the_check() {
    let doc = doc();
    let cases = [
        // A field moved.
        (
            "| 48 | `paused` | u32 | 4 |",
            "| 52 | `paused` | u32 | 4 |",
            "keel::StateHeader: row 6",
        ),
        // A width.
        (
            "| 72 | `iterations` | u32 | 4 |",
            "| 72 | `iterations` | u64 | 8 |",
            "keel::Stats: row 9",
        ),
        // The size of a type.
        (
            "Rust `keel_proto::DragCommand`: 88 bytes",
            "Rust `keel_proto::DragCommand`: 96 bytes",
            "keel::DragCommand: the doc says",
        ),
        // A type name.
        (
            "### `keel::Particle`",
            "### `keel::Particles`",
            "keel::Particle (`keel_proto::Particle`) has no section",
        ),
        // An enum value.
        (
            "| 4 | `update::BYE` |",
            "| 5 | `update::BYE` |",
            "update::BYE",
        ),
        // A row left out.
        (
            "| 80 | `seq` | u64 | 8 | counts up per client, for diagnostics (not checked) |\n",
            "",
            "keel::DragCommand: row 9",
        ),
    ];
    for (from, to, expect) in cases {
        let doctored = doc.replacen(from, to, 1);
        assert_ne!(doctored, doc, "`{from}` is in the doc");
        let errors = check_types(&doctored);
        assert!(
            errors.iter().any(|e| e.contains(expect)),
            "changing `{from}` to `{to}`: expected an error with `{expect}`, got {errors:?}"
        );
    }
}

/// What the doc says an opener must match: type details always; a setting only if it sets
/// it, and then at most the service's value (maxima) or the same (safe overflow).
#[test]
fn an_opener_need_not_repeat_a_setting_but_may_not_ask_for_more() {
    iceoryx2::prelude::set_log_level(LogLevel::Error);
    let ns = Namespace::new(&format!("t-wireopen-{}", std::process::id())).expect("a namespace");
    let node = NodeBuilder::new()
        .config(&ns.config())
        .create::<ipc::Service>()
        .expect("a node");
    {
        let _state = services::state(&node, &ns).create().expect("state");
        let bare = || {
            node.service_builder(&ns.service_name("state"))
                .publish_subscribe::<[Particle]>()
                .user_header::<StateHeader>()
        };
        assert!(bare().open().is_ok(), "no setting repeated");
        assert!(
            bare().max_subscribers(8).max_nodes(20).open().is_ok(),
            "less"
        );
        assert!(
            bare()
                .max_subscribers(services::MAX_SUBSCRIBERS + 1)
                .open()
                .is_err(),
            "more subscribers"
        );
        assert!(bare().history_size(2).open().is_err(), "more history");
        assert!(
            bare().enable_safe_overflow(false).open().is_err(),
            "another safe overflow"
        );
        // The type details always count: another payload or no user header fails.
        let other = node
            .service_builder(&ns.service_name("state"))
            .publish_subscribe::<[StateHeader]>()
            .user_header::<StateHeader>()
            .open();
        assert!(other.is_err(), "another payload type");
        let headerless = node
            .service_builder(&ns.service_name("state"))
            .publish_subscribe::<[Particle]>()
            .open();
        assert!(headerless.is_err(), "no user header");
    }
    drop(node);
    services::remove_node_counter(&ns, 0);
}
