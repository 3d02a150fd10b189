//! view binary: serves the live view of a stack on 127.0.0.1:PORT until SIGINT/SIGTERM.

use std::net::TcpListener;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use clap::Parser;
use realtime::clock::monotonic_ns;
use shm_schema::messages::{Heartbeat, command_mode};
use shm_schema::{Channel, StackNames, open_channel};
use view::sample::Sampler;
use view::server::{Files, Latest, serve};

#[derive(Parser)]
#[command(about = "The live view of the vocam stack: a page on 127.0.0.1 fed over a WebSocket")]
struct Args {
    #[arg(long, default_value = "vocam_")]
    prefix: String,
    #[arg(long, default_value = "vocam")]
    root: String,
    /// TCP port on 127.0.0.1 (0: any free one, written to view.json in --run-dir).
    #[arg(long, default_value_t = 8765)]
    port: u16,
    /// Samples a second sent to the page.
    #[arg(long, default_value_t = 30.0)]
    rate_hz: f64,
    /// The page's files.
    #[arg(long, default_value = "tools/view/web")]
    web: PathBuf,
    /// The npm packages (three, urdf-loader) tools/setup installs.
    #[arg(long, default_value = ".deps/npm/node_modules")]
    node_modules: PathBuf,
    #[arg(long, default_value = "assets/iiwa14.urdf")]
    urdf: PathBuf,
    /// Folder for view.json (the page's address) and the event log.
    #[arg(long)]
    run_dir: Option<PathBuf>,
    /// Accepted from the supervisor and ignored: the view runs at normal priority.
    #[arg(long, hide = true)]
    cpu: Option<usize>,
    #[arg(long, hide = true)]
    priority: Option<i32>,
}

fn main() -> std::process::ExitCode {
    match run(Args::parse()) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("view: error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn run(args: Args) -> anyhow::Result<()> {
    anyhow::ensure!(
        args.rate_hz.is_finite() && args.rate_hz > 0.0 && args.rate_hz <= 1000.0,
        "--rate-hz {}: must lie in (0, 1000]",
        args.rate_hz
    );
    for package in [
        "three/build/three.module.js",
        "urdf-loader/src/URDFLoader.js",
    ] {
        let path = args.node_modules.join(package);
        anyhow::ensure!(
            path.is_file(),
            "{} is missing: the page's npm packages are not installed (run tools/setup)",
            path.display()
        );
    }
    for file in [args.web.join("index.html"), args.urdf.clone()] {
        anyhow::ensure!(file.is_file(), "{} is missing", file.display());
    }
    let model = robot_model::Model::from_urdf_file(&args.urdf)
        .with_context(|| format!("loading {}", args.urdf.display()))?;
    let listener = TcpListener::bind(("127.0.0.1", args.port))
        .with_context(|| format!("listening on 127.0.0.1:{}", args.port))?;
    let port = listener.local_addr()?.port();
    let url = format!("http://127.0.0.1:{port}/");
    if let Some(dir) = &args.run_dir {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let path = dir.join("view.json");
        realtime::report::write_json(&path, &serde_json::json!({ "url": url, "port": port }))
            .with_context(|| format!("writing {}", path.display()))?;
    }
    let names = StackNames::new(args.prefix, args.root);
    let node = names.node()?;
    let heartbeat = open_channel::<Heartbeat>(&node, &names, Channel::Heartbeat)?.publisher()?;
    let mut sampler = Sampler::new(&node, &names, model)?;
    let latest = Arc::new(Latest::default());
    let files = Files {
        web: args.web,
        node_modules: args.node_modules,
        urdf: args.urdf,
    };
    {
        let latest = latest.clone();
        std::thread::Builder::new()
            .name("view-server".into())
            .spawn(move || serve(listener, files, latest))
            .context("starting the server thread")?;
    }
    eprintln!("view: {url} (stack {})", names.prefix);
    let period = Duration::from_secs_f64(1.0 / args.rate_hz);
    let mut hb = Heartbeat::of_this_process("view", command_mode::TRACK);
    let mut next_beat = 0;
    // node.wait fails on SIGINT/SIGTERM: the orderly stop.
    while node.wait(period).is_ok() {
        let now = monotonic_ns();
        let state = sampler.sample(now);
        hb.cycles = state.sample;
        hb.loop_passes = state.sample;
        latest.publish(serde_json::to_string(&state)?);
        if now >= next_beat {
            hb.seq += 1;
            hb.publish_time_ns = now;
            // A heartbeat lost while a peer restarts is sent again next second.
            let _ = heartbeat.send_copy(hb);
            next_beat = now + 1_000_000_000;
        }
    }
    eprintln!("view: stopped");
    Ok(())
}
