//! The `link` process: checks its arguments, refuses to be a domain's second tunnel,
//! opens the forwarded channels, starts the tunnel and sees it come up in this domain,
//! then counts what crosses and beats every 200 ms until SIGINT/SIGTERM or the tunnel's
//! end, and writes `link-summary.json`.

use std::path::PathBuf;
use std::process::Stdio;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use iceoryx2::node::{Node, NodeState, NodeView};
use iceoryx2::prelude::{CallbackProgression, ipc};
use realtime::clock::monotonic_ns;
use realtime::events::EventFile;
use realtime::process::HeartbeatPort;
use serde::Serialize;
use shm_schema::messages::command_mode;
use shm_schema::{Channel, Signal, StackNames, open_signal};

use crate::flow::{ChannelFlow, Direction, Flow, forwarded};
use crate::tunnel::{Peer, TUNNEL_EXECUTABLE, TunnelSpec, default_binary, reaped_children_cpu_s};

/// What a link process forwards, and how (the `link` binary's arguments).
#[derive(Debug, Clone)]
pub struct LinkOptions {
    /// The process's name in the stack (its heartbeat, logs and summary).
    pub name: String,
    /// Listen on this Zenoh endpoint (the real-time host's side)...
    pub listen: Option<String>,
    /// ...or connect to the other side's (retried until it answers).
    pub connect: Option<String>,
    /// Channels published in this domain and carried to the other.
    pub out: Vec<String>,
    /// Channels published in the other domain and carried here.
    pub inbound: Vec<String>,
    /// The tunnel binary (default: the one tools/setup installs).
    pub tunnel: Option<PathBuf>,
    /// The tunnel's backstop poll (ms), besides waking on data from the peer.
    pub poll_ms: u64,
    /// The tunnel's discovery of new services and ports runs at most this often (ms).
    pub discover_ms: u64,
    /// How long the tunnel may take to appear in this domain (ms).
    pub up_timeout_ms: u64,
    pub names: StackNames,
    /// The tunnel's configuration files, the event log and link-summary.json.
    pub run_dir: Option<PathBuf>,
}

/// What `link-summary.json` holds.
#[derive(Serialize)]
struct Summary {
    name: String,
    prefix: String,
    peer: &'static str,
    endpoint: String,
    tunnel_pid: u32,
    lived_s: f64,
    end: String,
    channels: Vec<ChannelFlow>,
    /// Messages counted on the forwarded channels in this domain, both ways.
    messages: u64,
    /// The tunnel's CPU time (user + system) and that per message it saw in this domain.
    tunnel_cpu_s: f64,
    tunnel_cpu_us_per_message: f64,
}

/// The pids of the tunnels alive in the domain of `config`.
fn alive_tunnels(config: &iceoryx2::config::Config) -> anyhow::Result<Vec<i32>> {
    let mut pids = Vec::new();
    Node::<ipc::Service>::list(config, |state| {
        if let NodeState::Alive(view) = &state
            && let Some(details) = view.details()
            && details.executable() == TUNNEL_EXECUTABLE
        {
            pids.push(details.process_id().value());
        }
        CallbackProgression::Continue
    })
    .context("listing the domain's iceoryx2 nodes")?;
    Ok(pids)
}

/// Runs the link until SIGINT/SIGTERM or the tunnel's end (an error: the supervisor
/// restarts it).
pub fn run(options: LinkOptions) -> anyhow::Result<()> {
    let args = options;
    let peer = match (&args.listen, &args.connect) {
        (Some(e), None) => Peer::Listen(e.clone()),
        (None, Some(e)) => Peer::Connect(e.clone()),
        _ => bail!("give one of --listen and --connect"),
    };
    peer.check()?;
    let channels = forwarded(&args.out, &args.inbound)?;
    anyhow::ensure!(
        !channels.is_empty(),
        "nothing to forward: give --out and/or --in"
    );
    for (flag, value) in [
        ("--poll-ms", args.poll_ms),
        ("--discover-ms", args.discover_ms),
    ] {
        anyhow::ensure!(
            (1..=10_000).contains(&value),
            "{flag} {value}: must lie in 1..=10000"
        );
    }
    let names = args.names.clone();
    let config = names.config()?;
    let binary = args
        .tunnel
        .clone()
        .unwrap_or_else(|| default_binary(&std::env::current_dir().unwrap_or_default()));
    let work_dir = match &args.run_dir {
        Some(dir) => dir.clone(),
        None => std::env::temp_dir().join(format!("vocam-link-{}", std::process::id())),
    };
    std::fs::create_dir_all(&work_dir)
        .with_context(|| format!("creating {}", work_dir.display()))?;
    let mut events = EventFile::create(args.run_dir.as_deref(), &args.name)
        .with_context(|| format!("creating the event log in {}", work_dir.display()))?;

    // Two tunnels in one domain forward everything twice: refuse to be the second.
    let others = alive_tunnels(&config)?;
    anyhow::ensure!(
        others.is_empty(),
        "a Zenoh tunnel already runs in domain '{}' (pid {:?}): one link per domain",
        names.prefix,
        others
    );
    let node = names.node()?;
    // Every 200 ms: the link's beat is its tunnel's sign of life too.
    let mut heartbeat =
        HeartbeatPort::open(&node, &names, &args.name, command_mode::TRACK, 200_000_000)?;
    let mut flow = Flow::open(&node, &names, &channels)?;
    // States going out wake the tunnel as the plant publishes them (its poll alone would
    // add up to a poll period to every state's age). The event service is opened here
    // first, with the stack's settings, and held.
    let states_out = channels.contains(&(Channel::RobotState, Direction::Out));
    let _state_ready = states_out
        .then(|| open_signal(&node, &names, Signal::StateReady))
        .transpose()?;
    let spec = TunnelSpec {
        binary,
        work_dir: work_dir.clone(),
        peer: peer.clone(),
        services: channels
            .iter()
            .map(|(c, _)| names.service_name(*c))
            .collect(),
        poll_ms: args.poll_ms,
        discover_ms: args.discover_ms,
        listeners: if states_out {
            vec![names.signal_name(Signal::StateReady)]
        } else {
            Vec::new()
        },
    };
    spec.write_configs(&config)?;
    let mut tunnel = spec.start(Stdio::inherit(), Stdio::inherit())?;
    let started = Instant::now();
    let pid = tunnel.pid();
    events.say(&format!(
        "tunnel started, pid {pid} ({}; {})",
        peer.describe(),
        spec.services.join(", ")
    ));
    eprintln!(
        "{}: tunnel pid {pid} in domain '{}', {}",
        args.name,
        names.prefix,
        peer.describe()
    );

    // Up when its node is alive in this domain: it read the prefix we gave it.
    let up_deadline = started + Duration::from_millis(args.up_timeout_ms);
    loop {
        if alive_tunnels(&config)?.contains(&(pid as i32)) {
            break;
        }
        if let Some(status) = tunnel.exited() {
            bail!(
                "the tunnel ended ({status}) before it came up in domain '{}'",
                names.prefix
            );
        }
        if Instant::now() > up_deadline || node.wait(Duration::from_millis(10)).is_err() {
            tunnel.stop(Duration::from_secs(2));
            bail!(
                "the tunnel (pid {pid}) did not appear in domain '{}' within {} ms (or the start was interrupted)",
                names.prefix,
                args.up_timeout_ms
            );
        }
    }
    events.say(&format!(
        "tunnel up in domain '{}' after {:.3} s",
        names.prefix,
        started.elapsed().as_secs_f64()
    ));

    let mut loop_passes = 0;
    let mut inbound_seen = false;
    // node.wait fails on SIGINT/SIGTERM: the orderly stop.
    let end = loop {
        if node.wait(Duration::from_millis(10)).is_err() {
            break None;
        }
        if let Some(status) = tunnel.exited() {
            break Some(status);
        }
        let now = monotonic_ns();
        flow.poll();
        if !inbound_seen && flow.inbound() > 0 {
            inbound_seen = true;
            events.say("first message from the other domain");
        }
        loop_passes += 1;
        if heartbeat.due(now) {
            // A heartbeat lost while a peer restarts is sent again next time.
            let _ = heartbeat.send(now, |hb| {
                hb.loop_passes = loop_passes;
                hb.cycles = flow.inbound();
            });
        }
    };
    let (end, failed) = match end {
        None => {
            let status = tunnel.stop(Duration::from_secs(2));
            (
                format!(
                    "stopped (tunnel: {})",
                    status.map_or("killed".into(), |s| s.to_string())
                ),
                false,
            )
        }
        Some(status) => (format!("the tunnel ended on its own ({status})"), true),
    };
    events.say(&end);
    let counts = flow.channels();
    let messages: u64 = counts.iter().map(|c| c.received).sum();
    let cpu = reaped_children_cpu_s();
    let summary = Summary {
        name: args.name.clone(),
        prefix: names.prefix.clone(),
        peer: peer.kind(),
        endpoint: peer.endpoint().to_string(),
        tunnel_pid: pid,
        lived_s: started.elapsed().as_secs_f64(),
        end: end.clone(),
        channels: counts,
        messages,
        tunnel_cpu_s: cpu,
        tunnel_cpu_us_per_message: cpu * 1e6 / messages.max(1) as f64,
    };
    if let Some(dir) = &args.run_dir {
        let path = dir.join("link-summary.json");
        realtime::report::write_json(&path, &summary)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    if failed {
        bail!("{end}");
    }
    eprintln!("{}: {end}", args.name);
    Ok(())
}
