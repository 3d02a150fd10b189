//! vocam-zenoh-tunnel: iceoryx2's Zenoh link (`iceoryx2-link` with the tunnel backend over
//! the Zenoh carrier) between this iceoryx2 domain and another, for the vocam `link`
//! process, which writes its configuration files, starts it and supervises it.
//!
//! The same parts as iceoryx2's own `iox2-link-tunnel-zenoh`, with one difference in the
//! loop: discovery (listing every service of the domain and reading each one's TOML
//! description, to find new and gone ports) runs at a low rate of its own, while samples
//! are propagated on every wake. iceoryx2's binary discovers on every wake; woken by each
//! of the plant's 1 kHz states, its two ends took 1.65 cores between them (measured with
//! `perf`: mostly opening and parsing service files), on a 2-core machine whose other
//! core runs the controller and the plant.
//!
//! Wakes: every `--poll-ms`; data from the other side (the link's own listener); each
//! notification of a `--listener` event service of this domain.

use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Parser;
use iceoryx2::prelude::*;
use iceoryx2_integrations_zenoh_link_carrier::ZenohCarrier;
use iceoryx2_link::Link;
use iceoryx2_link_backend::AllowList;
use iceoryx2_link_tunnel::Tunnel;

#[derive(Parser)]
#[command(
    about = "iceoryx2's Zenoh link between this domain and another, discovering at a low rate"
)]
struct Args {
    /// The iceoryx2 configuration of this domain (its prefix).
    #[arg(long)]
    iceoryx_config: String,
    /// The Zenoh configuration (JSON5).
    #[arg(long)]
    zenoh_config: String,
    /// Services to bridge (wildcards '*' and '?'); repeatable.
    #[arg(long = "allow", required = true)]
    allow: Vec<String>,
    /// Event services of this domain whose notifications wake the tunnel; repeatable.
    #[arg(long = "listener")]
    listeners: Vec<String>,
    /// Propagation also runs every this many ms.
    #[arg(long, default_value_t = 10)]
    poll_ms: u64,
    /// Discovery runs at most every this many ms.
    #[arg(long, default_value_t = 100)]
    discover_ms: u64,
}

fn main() -> anyhow::Result<()> {
    iceoryx2_log::set_log_level_from_env_or(iceoryx2_log::LogLevel::Info);
    let args = Args::parse();
    let path = iceoryx2::prelude::FilePath::new(args.iceoryx_config.as_bytes())
        .map_err(|e| anyhow::anyhow!("--iceoryx-config {}: {e:?}", args.iceoryx_config))?;
    let config = iceoryx2::config::Config::from_file(&path)
        .map_err(|e| anyhow::anyhow!("reading {}: {e:?}", args.iceoryx_config))?;
    let zenoh_config = zenoh::Config::from_file(&args.zenoh_config)
        .map_err(|e| anyhow::anyhow!("reading {}: {e}", args.zenoh_config))?;
    let node = NodeBuilder::new()
        .config(&config)
        .create::<ipc::Service>()
        .map_err(|e| anyhow::anyhow!("creating the tunnel's node: {e:?}"))?;
    let carrier = ZenohCarrier::create(zenoh_config)
        .map_err(|e| anyhow::anyhow!("creating the Zenoh carrier: {e:?}"))?;
    let allow = AllowList::new(&args.allow);
    let mut link = Link::new(node, Tunnel::new(carrier, &config))
        .with_filter(move |name: &ServiceName| allow.admits(name.as_str()));

    let reactive = link
        .listener()
        .map_err(|e| anyhow::anyhow!("creating the tunnel's listener: {e:?}"))?;
    let mut listeners = Vec::new();
    for name in &args.listeners {
        let service_name =
            ServiceName::new(name).map_err(|e| anyhow::anyhow!("--listener {name}: {e:?}"))?;
        let service = link
            .node()
            .service_builder(&service_name)
            .event()
            .open_or_create()
            .map_err(|e| anyhow::anyhow!("opening the event service {name}: {e:?}"))?;
        listeners.push(
            service
                .listener_builder()
                .create()
                .map_err(|e| anyhow::anyhow!("listening on {name}: {e:?}"))?,
        );
    }
    let waitset = WaitSetBuilder::new()
        .create::<ipc::Service>()
        .map_err(|e| anyhow::anyhow!("creating the wait set: {e:?}"))?;
    let _interval = waitset
        .attach_interval(Duration::from_millis(args.poll_ms.max(1)))
        .map_err(|e| anyhow::anyhow!("attaching the poll interval: {e:?}"))?;
    let _reactive = waitset
        .attach_notification(&reactive)
        .map_err(|e| anyhow::anyhow!("attaching the tunnel's listener: {e:?}"))?;
    let mut guards = Vec::new();
    for l in &listeners {
        guards.push(
            waitset
                .attach_notification(l)
                .map_err(|e| anyhow::anyhow!("attaching a --listener: {e:?}"))?,
        );
    }
    let discover_every = Duration::from_millis(args.discover_ms.max(1));
    let mut discovered_at: Option<Instant> = None;
    eprintln!(
        "vocam-zenoh-tunnel: bridging {:?}; discovery every {} ms, propagation on every wake",
        args.allow, args.discover_ms
    );
    // Ends on SIGINT/SIGTERM (iceoryx2's signal handling), with Ok.
    waitset
        .wait_and_process(|_| {
            // Consume the wakes' notifications (none is kept for later).
            let _ = reactive.try_wait(|_| {});
            for l in &listeners {
                let _ = l.try_wait(|_| {});
            }
            if discovered_at.is_none_or(|t| t.elapsed() >= discover_every) {
                if let Err(e) = link.discover() {
                    eprintln!("vocam-zenoh-tunnel: discovery failed: {e}");
                }
                discovered_at = Some(Instant::now());
            }
            if let Err(e) = link.propagate() {
                eprintln!("vocam-zenoh-tunnel: propagation failed: {e}");
            }
            CallbackProgression::Continue
        })
        .map_err(|e| anyhow::anyhow!("the wait set failed: {e:?}"))
        .context("the tunnel stopped on an error")?;
    eprintln!("vocam-zenoh-tunnel: stopped");
    Ok(())
}
