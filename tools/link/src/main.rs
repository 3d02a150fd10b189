//! link binary: joins this domain to another over iceoryx2's Zenoh tunnel, forwarding the
//! channels given, until SIGINT/SIGTERM or the tunnel's end (then it exits with an error
//! and the supervisor restarts it): [`link::process::run`].

use std::path::PathBuf;

use clap::Parser;
use link::process::{LinkOptions, run};
use realtime::cli::{IgnoredLoopArgs, StackArgs};

#[derive(Parser)]
#[command(
    about = "Joins this iceoryx2 domain to another over Zenoh (iceoryx2's tunnel), forwarding the channels given"
)]
struct Args {
    /// The process's name in the stack (its heartbeat, logs and summary).
    #[arg(long, default_value = "link")]
    name: String,
    /// Listen on this Zenoh endpoint (the real-time host's side), e.g. tcp/127.0.0.1:7447.
    #[arg(long, conflicts_with = "connect", required_unless_present = "connect")]
    listen: Option<String>,
    /// Connect to the other side's endpoint (retried until it answers).
    #[arg(long)]
    connect: Option<String>,
    /// Channels published in this domain and carried to the other (e.g. robot_state,target).
    #[arg(long = "out", value_delimiter = ',')]
    out: Vec<String>,
    /// Channels published in the other domain and carried here (e.g. plan,plan_refusal).
    #[arg(long = "in", value_delimiter = ',')]
    inbound: Vec<String>,
    /// The tunnel binary (tools/setup installs it).
    #[arg(long)]
    tunnel: Option<PathBuf>,
    /// The tunnel's backstop poll (ms), besides waking on data from the peer.
    #[arg(long, default_value_t = 10)]
    poll_ms: u64,
    /// The tunnel's discovery of new services and ports runs at most this often (ms).
    #[arg(long, default_value_t = 100)]
    discover_ms: u64,
    /// How long the tunnel may take to appear in this domain (ms).
    #[arg(long, default_value_t = 10_000)]
    up_timeout_ms: u64,
    #[command(flatten)]
    stack: StackArgs,
    /// It runs at normal priority wherever the kernel puts it.
    #[command(flatten)]
    _placement: IgnoredLoopArgs,
}

fn main() -> std::process::ExitCode {
    let args = Args::parse();
    let name = args.name.clone();
    realtime::cli::main_of(&name, || {
        run(LinkOptions {
            names: args.stack.names(),
            run_dir: args.stack.run_dir,
            name: args.name,
            listen: args.listen,
            connect: args.connect,
            out: args.out,
            inbound: args.inbound,
            tunnel: args.tunnel,
            poll_ms: args.poll_ms,
            discover_ms: args.discover_ms,
            up_timeout_ms: args.up_timeout_ms,
        })
    })
}
