//! `vocam bench ipc`: latency of the stack's messages between two processes, beside a plain
//! iceoryx2 reference measured in the same run.
//!
//! Method: this process (ping) and a peer process it starts (`vocam bench ipc-peer`) take
//! turns: ping stamps a message with the monotonic clock right before `send`, the peer
//! busy-polls `receive`, takes the clock again (one-way latency; CLOCK_MONOTONIC is shared
//! by all processes of a machine) and answers with a small acknowledgement carrying that
//! figure; ping waits for it (round trip) before the next message, so messages never queue.
//!
//! Kinds:
//! - `raw-state`, `raw-image`: byte arrays of the size of a robot state and of a camera
//!   frame through iceoryx2 directly (own services, same QoS), no shm-schema code;
//! - `schema-state`: `RobotState` through `shm_schema::open_channel`;
//! - `schema-image-W`: `CameraFrame` of W x W pixels, loaned and written in place.
//!
//! Images are zero-copy: only the header is written for a transfer (the pixels were written
//! in place by the renderer before), so transfer time should not depend on the image size.

use std::process::{Child, Command, Stdio};

use anyhow::{Context, bail};
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections as _;
use iceoryx2::prelude::*;
use indicatif::{ProgressBar, ProgressStyle};
use realtime::clock::monotonic_ns;
use realtime::{Percentiles, histogram, percentiles};
use serde::Serialize;
use shm_schema::messages::{CameraFrame, RobotState};
use shm_schema::{Channel, StackNames, publisher, subscriber};

/// A robot state's worth of bytes, for the raw reference.
#[repr(C)]
#[derive(Debug, ZeroCopySend)]
#[type_name("vocam.bench.RawState")]
pub struct RawState {
    pub bytes: [u8; size_of::<RobotState>()],
}

/// A camera frame's worth of bytes, for the raw reference.
#[repr(C)]
#[derive(Debug, ZeroCopySend)]
#[type_name("vocam.bench.RawImage")]
pub struct RawImage {
    pub bytes: [u8; size_of::<CameraFrame>()],
}

const STOP: u64 = u64::MAX;
const READY: u64 = u64::MAX - 1;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    RawState,
    SchemaState,
    RawImage,
    SchemaImage(u32),
}

impl Kind {
    pub fn name(self) -> String {
        match self {
            Kind::RawState => "raw-state".into(),
            Kind::SchemaState => "schema-state".into(),
            Kind::RawImage => "raw-image".into(),
            Kind::SchemaImage(w) => format!("schema-image-{w}"),
        }
    }

    pub fn parse(s: &str) -> anyhow::Result<Self> {
        Ok(match s {
            "raw-state" => Kind::RawState,
            "schema-state" => Kind::SchemaState,
            "raw-image" => Kind::RawImage,
            _ => match s.strip_prefix("schema-image-").and_then(|w| w.parse().ok()) {
                Some(w) if w > 0 && w as usize <= shm_schema::messages::IMAGE_MAX_WIDTH => {
                    Kind::SchemaImage(w)
                }
                _ => bail!(
                    "unknown kind '{s}': raw-state, schema-state, raw-image or schema-image-W (W <= 128)"
                ),
            },
        })
    }

    pub fn bytes(self) -> usize {
        match self {
            Kind::RawState | Kind::SchemaState => size_of::<RobotState>(),
            Kind::RawImage | Kind::SchemaImage(_) => size_of::<CameraFrame>(),
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct IpcRow {
    pub kind: String,
    pub message_bytes: usize,
    pub messages: u64,
    pub one_way_ns: Percentiles,
    pub round_trip_ns: Percentiles,
}

/// A message we can stamp and read back, and the plumbing to send it.
trait Probe: std::fmt::Debug + ZeroCopySend + Sized + 'static {
    /// Writes seq and stamp into a loaned, not yet sent sample.
    fn stamp(payload: &mut std::mem::MaybeUninit<Self>, seq: u64, stamp_ns: u64, width: u32);
    fn seq(&self) -> u64;
    fn stamp_ns(&self) -> u64;
}

fn write_u64(bytes: *mut u8, offset: usize, value: u64) {
    // SAFETY: callers pass offsets inside the payload.
    unsafe { std::ptr::copy_nonoverlapping(value.to_le_bytes().as_ptr(), bytes.add(offset), 8) }
}

fn read_u64(bytes: &[u8], offset: usize) -> u64 {
    u64::from_le_bytes(bytes[offset..offset + 8].try_into().expect("8 bytes"))
}

/// The raw byte arrays carry seq in bytes 0..8 and the stamp in bytes 8..16.
macro_rules! raw_probe {
    ($($raw:ty),*) => {$(
        impl Probe for $raw {
            fn stamp(p: &mut std::mem::MaybeUninit<Self>, seq: u64, stamp_ns: u64, _: u32) {
                let bytes = p.as_mut_ptr() as *mut u8;
                write_u64(bytes, 0, seq);
                write_u64(bytes, 8, stamp_ns);
            }
            fn seq(&self) -> u64 {
                read_u64(&self.bytes, 0)
            }
            fn stamp_ns(&self) -> u64 {
                read_u64(&self.bytes, 8)
            }
        }
    )*};
}

raw_probe!(RawState, RawImage);

/// The schema's messages carry seq and the stamp in their header fields; `$header` writes
/// what else a probe's header needs.
macro_rules! schema_probe {
    ($($message:ty => |$m:ident, $width:ident| $header:block),*) => {$(
        impl Probe for $message {
            fn stamp(p: &mut std::mem::MaybeUninit<Self>, seq: u64, stamp_ns: u64, $width: u32) {
                let $m = p.as_mut_ptr();
                // SAFETY: header field writes through the raw pointer into the loaned
                // payload (a frame's pixels stay as the renderer left them in place).
                unsafe {
                    (*$m).seq = seq;
                    (*$m).publish_time_ns = stamp_ns;
                    $header
                }
            }
            fn seq(&self) -> u64 {
                self.seq
            }
            fn stamp_ns(&self) -> u64 {
                self.publish_time_ns
            }
        }
    )*};
}

schema_probe!(
    RobotState => |_state, _width| {},
    CameraFrame => |frame, width| {
        (*frame).width = width;
        (*frame).height = width;
    }
);

/// Sends a probe through a loan, writing only its header.
fn send_probe<T: Probe>(
    publisher: &Publisher<ipc::Service, T, ()>,
    seq: u64,
    width: u32,
) -> anyhow::Result<()> {
    let mut sample = publisher.loan_uninit().context("loan")?;
    T::stamp(sample.payload_mut(), seq, monotonic_ns(), width);
    // SAFETY: iceoryx2 zero-fills its shared memory at creation and chunks only ever hold
    // earlier payloads, so every byte of the payload is initialised.
    let sample = unsafe { sample.assume_init() };
    sample.send().context("send")?;
    Ok(())
}

struct Ports<T: Probe, A: Probe> {
    ping: Publisher<ipc::Service, T, ()>,
    pong: Subscriber<ipc::Service, A, ()>,
}

struct PeerPorts<T: Probe, A: Probe> {
    ping: Subscriber<ipc::Service, T, ()>,
    pong: Publisher<ipc::Service, A, ()>,
}

fn raw_service<T: Probe>(
    node: &Node<ipc::Service>,
    name: &str,
) -> anyhow::Result<
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, T, ()>,
> {
    let name: ServiceName = name
        .try_into()
        .with_context(|| format!("service name '{name}'"))?;
    node.service_builder(&name)
        .publish_subscribe::<T>()
        .subscriber_max_buffer_size(1)
        .history_size(1)
        .enable_safe_overflow(true)
        .open_or_create()
        .context("raw service")
}

/// The raw kinds' ports of the pinging side: pings out, pongs in.
fn raw_ports<T: Probe, A: Probe>(node: &Node<ipc::Service>) -> anyhow::Result<Ports<T, A>> {
    Ok(Ports {
        ping: raw_service(node, "bench/raw_ping")?
            .publisher_builder()
            .create()?,
        pong: raw_service(node, "bench/raw_pong")?
            .subscriber_builder()
            .create()?,
    })
}

/// The raw kinds' ports of the peer: pings in, pongs out.
fn raw_peer_ports<T: Probe, A: Probe>(
    node: &Node<ipc::Service>,
) -> anyhow::Result<PeerPorts<T, A>> {
    Ok(PeerPorts {
        ping: raw_service(node, "bench/raw_ping")?
            .subscriber_builder()
            .create()?,
        pong: raw_service(node, "bench/raw_pong")?
            .publisher_builder()
            .create()?,
    })
}

fn stack(prefix: &str) -> (StackNames, StackNames) {
    (
        StackNames::new(prefix, "bench_ping"),
        StackNames::new(prefix, "bench_pong"),
    )
}

/// Options of one `vocam bench ipc` run.
#[derive(Debug, Clone)]
pub struct IpcBenchConfig {
    pub messages: u64,
    pub warmup: u64,
    pub kinds: Vec<Kind>,
    /// The `vocam` binary to start as the peer.
    pub peer_exe: std::path::PathBuf,
}

pub fn bench_ipc(cfg: &IpcBenchConfig) -> anyhow::Result<Vec<IpcRow>> {
    let bar = ProgressBar::new(cfg.kinds.len() as u64 * (cfg.messages + cfg.warmup));
    bar.set_style(
        ProgressStyle::with_template(
            "{msg:18} [{bar:30}] {human_pos}/{human_len} {per_sec} ETA {eta}",
        )
        .expect("constant template")
        .progress_chars("=> "),
    );
    let mut rows = Vec::new();
    for &kind in &cfg.kinds {
        bar.set_message(kind.name());
        let prefix = format!("vbench{}_", std::process::id());
        let (ping, pong) = stack(&prefix);
        let result = (|| {
            let node = ping.node()?;
            match kind {
                Kind::RawState => {
                    let ports: Ports<RawState, RawState> = raw_ports(&node)?;
                    run_ping(cfg, kind, 0, &ports, &prefix, &bar)
                }
                Kind::RawImage => {
                    let ports: Ports<RawImage, RawState> = raw_ports(&node)?;
                    run_ping(cfg, kind, 0, &ports, &prefix, &bar)
                }
                Kind::SchemaState => {
                    let ports = Ports::<RobotState, RobotState> {
                        ping: publisher(&node, &ping, Channel::RobotState)?,
                        pong: subscriber(&node, &pong, Channel::RobotState)?,
                    };
                    run_ping(cfg, kind, 0, &ports, &prefix, &bar)
                }
                Kind::SchemaImage(w) => {
                    let ports = Ports::<CameraFrame, RobotState> {
                        ping: publisher(&node, &ping, Channel::CameraFrame)?,
                        pong: subscriber(&node, &pong, Channel::RobotState)?,
                    };
                    run_ping(cfg, kind, w, &ports, &prefix, &bar)
                }
            }
        })();
        ping.remove_shared_memory_files();
        rows.push(result.with_context(|| format!("bench ipc {}", kind.name()))?);
    }
    bar.finish_and_clear();
    Ok(rows)
}

struct PeerGuard(Child);

impl Drop for PeerGuard {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn run_ping<T: Probe, A: Probe>(
    cfg: &IpcBenchConfig,
    kind: Kind,
    width: u32,
    ports: &Ports<T, A>,
    prefix: &str,
    bar: &ProgressBar,
) -> anyhow::Result<IpcRow> {
    let mut peer = PeerGuard(
        Command::new(&cfg.peer_exe)
            .args([
                "bench",
                "ipc-peer",
                "--kind",
                &kind.name(),
                "--prefix",
                prefix,
            ])
            .stdout(Stdio::null())
            .spawn()
            .with_context(|| format!("starting the peer {}", cfg.peer_exe.display()))?,
    );
    // The peer announces itself on the pong channel once its ports exist.
    wait_for(ports, READY, &mut peer, true)?;
    let mut one_way = histogram();
    let mut round_trip = histogram();
    for seq in 0..cfg.warmup + cfg.messages {
        let t0 = monotonic_ns();
        send_probe(&ports.ping, seq, width)?;
        let ack = wait_for(ports, seq, &mut peer, false)?;
        let rtt = monotonic_ns() - t0;
        if seq >= cfg.warmup {
            // The peer returns its one-way figure in the acknowledgement's stamp field.
            one_way.saturating_record(ack.max(1));
            round_trip.saturating_record(rtt.max(1));
        }
        if seq.is_multiple_of(1000) {
            bar.inc(1000.min(cfg.warmup + cfg.messages - seq));
        }
    }
    send_probe(&ports.ping, STOP, width)?;
    let status = peer.0.wait()?;
    anyhow::ensure!(status.success(), "the peer failed: {status}");
    Ok(IpcRow {
        kind: kind.name(),
        message_bytes: kind.bytes(),
        messages: cfg.messages,
        one_way_ns: percentiles(&one_way),
        round_trip_ns: percentiles(&round_trip),
    })
}

/// Spins until the acknowledgement `seq` arrives; returns the one-way latency it carries.
fn wait_for<T: Probe, A: Probe>(
    ports: &Ports<T, A>,
    seq: u64,
    peer: &mut PeerGuard,
    update: bool,
) -> anyhow::Result<u64> {
    let give_up = monotonic_ns() + 10_000_000_000;
    let mut spins = 0u64;
    loop {
        if let Some(ack) = ports.pong.receive().context("receive")?
            && ack.seq() == seq
        {
            return Ok(ack.stamp_ns());
        }
        spins += 1;
        if spins.is_multiple_of(4096) {
            if update {
                let _ = ports.ping.update_connections();
            }
            if let Some(status) = peer.0.try_wait()? {
                bail!("the peer exited early: {status}");
            }
            if monotonic_ns() > give_up {
                bail!("no acknowledgement {seq} within 10 s");
            }
        }
        std::hint::spin_loop();
    }
}

/// The peer side: echo acknowledgements until the stop message.
pub fn ipc_peer(kind: Kind, prefix: &str) -> anyhow::Result<()> {
    let (ping, pong) = stack(prefix);
    let node = ping.node()?;
    match kind {
        Kind::RawState => peer_loop(&raw_peer_ports::<RawState, RawState>(&node)?),
        Kind::RawImage => peer_loop(&raw_peer_ports::<RawImage, RawState>(&node)?),
        Kind::SchemaState => peer_loop(&PeerPorts::<RobotState, RobotState> {
            ping: subscriber(&node, &ping, Channel::RobotState)?,
            pong: publisher(&node, &pong, Channel::RobotState)?,
        }),
        Kind::SchemaImage(_) => peer_loop(&PeerPorts::<CameraFrame, RobotState> {
            ping: subscriber(&node, &ping, Channel::CameraFrame)?,
            pong: publisher(&node, &pong, Channel::RobotState)?,
        }),
    }
}

fn peer_loop<T: Probe, A: Probe>(ports: &PeerPorts<T, A>) -> anyhow::Result<()> {
    let ack = |seq: u64, latency: u64| -> anyhow::Result<()> {
        let mut sample = ports.pong.loan_uninit().context("peer: loan")?;
        A::stamp(sample.payload_mut(), seq, latency, 0);
        // SAFETY: as in `send_probe`.
        let sample = unsafe { sample.assume_init() };
        sample.send().context("peer: send")?;
        Ok(())
    };
    ack(READY, 0)?;
    let give_up = monotonic_ns() + 600_000_000_000;
    let mut spins = 0u64;
    loop {
        if let Some(sample) = ports.ping.receive().context("peer: receive")? {
            let now = monotonic_ns();
            if sample.seq() == STOP {
                return Ok(());
            }
            ack(sample.seq(), now.saturating_sub(sample.stamp_ns()))?;
            continue;
        }
        spins += 1;
        if spins.is_multiple_of(65536) && monotonic_ns() > give_up {
            bail!("no stop message within 10 minutes");
        }
        std::hint::spin_loop();
    }
}

/// The figures as a Markdown table (microseconds).
pub fn to_markdown(rows: &[IpcRow]) -> String {
    let us = |ns: u64| format!("{:.2}", ns as f64 / 1000.0);
    let mut out = String::from(
        "| kind | bytes | messages | one-way p50 | p99 | p99.9 | max | round trip p50 | p99 | p99.9 | max |\n|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n",
    );
    for r in rows {
        let (o, t) = (&r.one_way_ns, &r.round_trip_ns);
        out += &format!(
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
            r.kind,
            r.message_bytes,
            r.messages,
            us(o.p50),
            us(o.p99),
            us(o.p99_9),
            us(o.max),
            us(t.p50),
            us(t.p99),
            us(t.p99_9),
            us(t.max)
        );
    }
    out
}

/// Latency of state and image messages between two processes, with a raw iceoryx2
/// reference in the same run.
#[derive(Debug, clap::Args)]
pub struct IpcBenchArgs {
    /// Messages per kind (after the warm-up).
    #[arg(long, default_value_t = 100_000)]
    messages: u64,
    #[arg(long, default_value_t = 2_000)]
    warmup: u64,
    /// Kinds to measure, comma separated.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "raw-state,schema-state,raw-image,schema-image-16,schema-image-64,schema-image-128"
    )]
    kinds: Vec<String>,
    /// Also write the figures as JSON here.
    #[arg(long)]
    json: Option<std::path::PathBuf>,
}

impl IpcBenchArgs {
    pub fn run(self) -> anyhow::Result<()> {
        let (messages, warmup) = (self.messages, self.warmup);
        anyhow::ensure!(messages > 0, "--messages must be > 0");
        realtime::cli::warn_if_debug_build();
        let kinds = self
            .kinds
            .iter()
            .map(|k| Kind::parse(k))
            .collect::<anyhow::Result<Vec<_>>>()?;
        let cfg = IpcBenchConfig {
            messages,
            warmup,
            kinds,
            peer_exe: std::env::current_exe().context("locating the vocam binary")?,
        };
        let rows = bench_ipc(&cfg)?;
        println!(
            "bench ipc: {messages} messages per kind after {warmup} warm-up, ping-pong between two processes, busy-polling; microseconds\n"
        );
        print!("{}", to_markdown(&rows));
        Ok(realtime::cli::write_json_to(self.json.as_deref(), &rows)?)
    }
}

/// The peer process of `vocam bench ipc` (started by it).
#[derive(Debug, clap::Args)]
pub struct IpcPeerArgs {
    #[arg(long)]
    kind: String,
    #[arg(long)]
    prefix: String,
}

impl IpcPeerArgs {
    pub fn run(self) -> anyhow::Result<()> {
        ipc_peer(Kind::parse(&self.kind)?, &self.prefix)
    }
}
