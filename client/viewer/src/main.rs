//! keel-viewer: a desktop window on a running keel-server. Draws the particles and springs,
//! drags a particle with the mouse (a spring to the cursor; Shift: a constant force), shows
//! the stats and controls the run; survives the server going away and coming back.

mod app;
mod camera;
mod link;
mod penalty;
mod probe;

use std::path::PathBuf;
use std::sync::OnceLock;

use clap::Parser;
use eframe::egui;

/// The namespace, for the window's labels.
static NAMESPACE: OnceLock<String> = OnceLock::new();

/// The Keel viewer: watch and drag a running keel-server.
#[derive(Debug, Parser)]
#[command(name = "keel-viewer", version)]
struct Args {
    /// The server's namespace.
    #[arg(long, default_value = keel_proto::DEFAULT_NAMESPACE)]
    namespace: String,
    /// Where the scene picker looks for *.toml files (default: ./scenes, else the
    /// repository's scenes/).
    #[arg(long)]
    scenes: Option<PathBuf>,
    /// Window size in pixels, WIDTHxHEIGHT.
    #[arg(long, default_value = "1100x720")]
    size: String,
    /// Write what is drawn (particle screen positions, connection) to this file, for tests.
    #[arg(long)]
    probe: Option<PathBuf>,
}

fn parse_size(s: &str) -> Option<[f32; 2]> {
    let (w, h) = s.split_once('x')?;
    let (w, h) = (w.trim().parse::<f32>().ok()?, h.trim().parse::<f32>().ok()?);
    (w >= 200.0 && h >= 200.0 && w <= 8192.0 && h <= 8192.0).then_some([w, h])
}

fn main() -> std::process::ExitCode {
    let args = Args::parse();
    if let Err(e) = keel_proto::Namespace::new(&args.namespace) {
        eprintln!("keel-viewer: {e}");
        return std::process::ExitCode::from(2);
    }
    let Some(size) = parse_size(&args.size) else {
        eprintln!(
            "keel-viewer: --size {}: give WIDTHxHEIGHT, 200 to 8192 each",
            args.size
        );
        return std::process::ExitCode::from(2);
    };
    if let Some(dir) = args.scenes.as_ref().filter(|d| !d.is_dir()) {
        eprintln!("keel-viewer: --scenes {}: not a directory", dir.display());
        return std::process::ExitCode::from(2);
    }
    let probe = args.probe.map(|path| probe::Probe { path });
    if let Some(e) = probe.as_ref().and_then(|p| p.check().err()) {
        eprintln!("keel-viewer: {e}");
        return std::process::ExitCode::from(2);
    }
    let scenes = args.scenes.unwrap_or_else(|| {
        let here = PathBuf::from("scenes");
        if here.is_dir() {
            here
        } else {
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../scenes")
        }
    });
    let _ = NAMESPACE.set(args.namespace.clone());
    let title = format!("keel-viewer: {}", args.namespace);
    let options = eframe::NativeOptions {
        viewport: egui::ViewportBuilder::default()
            .with_title(title.clone())
            .with_inner_size(size),
        ..Default::default()
    };
    let ns = args.namespace.clone();
    let result = eframe::run_native(
        &title,
        options,
        Box::new(move |cc| {
            let ctx = cc.egui_ctx.clone();
            let link = link::Link::start(
                ns,
                Box::new(move |terminate| {
                    if terminate {
                        ctx.send_viewport_cmd(egui::ViewportCommand::Close);
                    }
                    ctx.request_repaint();
                }),
            );
            Ok(Box::new(app::ViewerApp::new(link, scenes, probe)))
        }),
    );
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("keel-viewer: cannot open the window: {e}");
            std::process::ExitCode::FAILURE
        }
    }
}
