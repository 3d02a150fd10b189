//! The `view` process: the page's checks, the server thread, and the loop that samples
//! the stack at display rate and beats once a second, until SIGINT/SIGTERM.

use std::net::TcpListener;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use realtime::clock::monotonic_ns;
use realtime::process::HeartbeatPort;
use shm_schema::StackNames;
use shm_schema::messages::command_mode;

use crate::sample::Sampler;
use crate::server::{Files, Latest, serve};

/// What a view process serves, and where.
#[derive(Debug, Clone)]
pub struct ViewOptions {
    pub names: StackNames,
    /// TCP port on 127.0.0.1 (0: any free one, written to view.json in `run_dir`).
    pub port: u16,
    /// Samples a second sent to the page.
    pub rate_hz: f64,
    /// The page's files.
    pub web: PathBuf,
    /// The npm packages (three, urdf-loader) tools/setup installs.
    pub node_modules: PathBuf,
    pub urdf: PathBuf,
    /// Folder for view.json (the page's address).
    pub run_dir: Option<PathBuf>,
}

/// Serves the view until SIGINT/SIGTERM.
pub fn run(options: ViewOptions) -> anyhow::Result<()> {
    let ViewOptions {
        names,
        port,
        rate_hz,
        web,
        node_modules,
        urdf,
        run_dir,
    } = options;
    anyhow::ensure!(
        rate_hz.is_finite() && rate_hz > 0.0 && rate_hz <= 1000.0,
        "--rate-hz {rate_hz}: must lie in (0, 1000]"
    );
    for package in [
        "three/build/three.module.js",
        "urdf-loader/src/URDFLoader.js",
    ] {
        let path = node_modules.join(package);
        anyhow::ensure!(
            path.is_file(),
            "{} is missing: the page's npm packages are not installed (run tools/setup view)",
            path.display()
        );
    }
    for file in [web.join("index.html"), urdf.clone()] {
        anyhow::ensure!(file.is_file(), "{} is missing", file.display());
    }
    let model = robot_model::Model::from_urdf_file(&urdf)
        .with_context(|| format!("loading {}", urdf.display()))?;
    let listener = TcpListener::bind(("127.0.0.1", port))
        .with_context(|| format!("listening on 127.0.0.1:{port}"))?;
    let port = listener.local_addr()?.port();
    let url = format!("http://127.0.0.1:{port}/");
    if let Some(dir) = &run_dir {
        let path = dir.join("view.json");
        realtime::report::write_json(&path, &serde_json::json!({ "url": url, "port": port }))
            .with_context(|| format!("writing {}", path.display()))?;
    }
    let node = names.node()?;
    let mut heartbeat =
        HeartbeatPort::open(&node, &names, "view", command_mode::TRACK, 1_000_000_000)?;
    let mut sampler = Sampler::new(&node, &names, model)?;
    let latest = Arc::new(Latest::default());
    let files = Files {
        web,
        node_modules,
        urdf,
    };
    {
        let latest = latest.clone();
        std::thread::Builder::new()
            .name("view-server".into())
            .spawn(move || serve(listener, files, latest))
            .context("starting the server thread")?;
    }
    eprintln!("view: {url} (stack {})", names.prefix);
    let period = Duration::from_secs_f64(1.0 / rate_hz);
    // node.wait fails on SIGINT/SIGTERM: the orderly stop.
    while node.wait(period).is_ok() {
        let now = monotonic_ns();
        let state = sampler.sample(now);
        latest.publish(serde_json::to_string(&state)?);
        if heartbeat.due(now) {
            // A heartbeat lost while a peer restarts is sent again next second.
            let _ = heartbeat.send(now, |hb| {
                hb.cycles = state.sample;
                hb.loop_passes = state.sample;
            });
        }
    }
    eprintln!("view: stopped");
    Ok(())
}
