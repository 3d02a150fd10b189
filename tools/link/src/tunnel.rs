//! The tunnel child: `vocam-zenoh-tunnel` (`tools/link/tunnel`: iceoryx2's Zenoh link, with
//! discovery at a low rate), configured for one domain.
//!
//! Each tunnel gets a folder of its own (the link's run folder) holding its iceoryx2
//! configuration (`config/iceoryx2.toml`: the domain's prefix) and its Zenoh configuration.
//! Zenoh runs in peer mode with scouting off: one side listens on an endpoint, the other
//! connects to it, and nothing else on the network is discovered or joined. The child gets
//! SIGKILL when the link process dies (PR_SET_PDEATHSIG): two tunnels in one domain would
//! forward every message twice.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

/// The executable name iceoryx2 records for the tunnel's node.
pub const TUNNEL_EXECUTABLE: &str = "vocam-zenoh-tunnel";

/// Which end of the Zenoh session this tunnel is.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Peer {
    /// Listens on the endpoint (e.g. `tcp/127.0.0.1:7447`; on the real-time host).
    Listen(String),
    /// Connects to the other tunnel's endpoint (retried until it is there).
    Connect(String),
}

#[derive(Debug, thiserror::Error)]
pub enum TunnelError {
    #[error(
        "the Zenoh tunnel {path} is not installed (tools/setup builds it from tools/link/tunnel)"
    )]
    Missing { path: String },
    #[error(
        "--endpoint '{endpoint}': a Zenoh endpoint is <protocol>/<address>:<port>, e.g. tcp/127.0.0.1:7447"
    )]
    BadEndpoint { endpoint: String },
    #[error("writing the tunnel's configuration {path}: {source}")]
    WriteConfig {
        path: String,
        source: std::io::Error,
    },
    #[error("serialising the iceoryx2 configuration: {0}")]
    Serialise(#[from] toml::ser::Error),
    #[error("starting the tunnel {path}: {source}")]
    Spawn {
        path: String,
        source: std::io::Error,
    },
}

/// Everything the tunnel is started with.
#[derive(Debug, Clone)]
pub struct TunnelSpec {
    pub binary: PathBuf,
    /// The tunnel's working directory: `config/iceoryx2.toml` and `zenoh.json5` go there.
    pub work_dir: PathBuf,
    pub peer: Peer,
    /// The full service names it may forward (iceoryx2 names, e.g. `vocam/plan`).
    pub services: Vec<String>,
    /// Its propagation also runs every this many ms (besides waking on data from the peer
    /// and on the listeners): a backstop.
    pub poll_ms: u64,
    /// Its discovery of new services and ports runs at most every this many ms.
    pub discover_ms: u64,
    /// Local event services that wake it (e.g. `vocam/robot_state_ready`: each state goes
    /// out when it is published, not at the next poll).
    pub listeners: Vec<String>,
}

impl Peer {
    pub fn endpoint(&self) -> &str {
        match self {
            Peer::Listen(e) | Peer::Connect(e) => e,
        }
    }

    /// `listen` or `connect`.
    pub fn kind(&self) -> &'static str {
        match self {
            Peer::Listen(_) => "listen",
            Peer::Connect(_) => "connect",
        }
    }

    /// What this end does, e.g. `listening on tcp/127.0.0.1:7447`.
    pub fn describe(&self) -> String {
        match self {
            Peer::Listen(e) => format!("listening on {e}"),
            Peer::Connect(e) => format!("connecting to {e}"),
        }
    }

    /// Checks the endpoint's shape (Zenoh checks the rest, and the tunnel fails on it).
    pub fn check(&self) -> Result<(), TunnelError> {
        let e = self.endpoint();
        let well_formed = e.split_once('/').is_some_and(|(protocol, address)| {
            !protocol.is_empty()
                && address
                    .rsplit_once(':')
                    .is_some_and(|(host, port)| !host.is_empty() && port.parse::<u16>().is_ok())
        });
        if well_formed {
            Ok(())
        } else {
            Err(TunnelError::BadEndpoint {
                endpoint: e.to_string(),
            })
        }
    }
}

impl TunnelSpec {
    /// The Zenoh configuration (JSON5): peer mode, the one endpoint, no scouting.
    pub fn zenoh_config(&self) -> String {
        let (listen, connect) = match &self.peer {
            Peer::Listen(e) => (format!("[\"{e}\"]"), "[]".to_string()),
            Peer::Connect(e) => ("[]".to_string(), format!("[\"{e}\"]")),
        };
        format!(
            "// Written by the vocam link process for its tunnel.\n{{\n  mode: \"peer\",\n  listen: {{ endpoints: {listen} }},\n  connect: {{ endpoints: {connect} }},\n  scouting: {{ multicast: {{ enabled: false }}, gossip: {{ enabled: false }} }},\n}}\n"
        )
    }

    /// Writes `config/iceoryx2.toml` (`iceoryx`, the domain's configuration) and
    /// `zenoh.json5` into the work folder.
    pub fn write_configs(&self, iceoryx: &iceoryx2::config::Config) -> Result<(), TunnelError> {
        let config_dir = self.work_dir.join("config");
        std::fs::create_dir_all(&config_dir).map_err(|source| TunnelError::WriteConfig {
            path: config_dir.display().to_string(),
            source,
        })?;
        let write = |path: PathBuf, text: String| {
            realtime::report::write_atomically(&path, text.as_bytes()).map_err(|source| {
                TunnelError::WriteConfig {
                    path: path.display().to_string(),
                    source,
                }
            })
        };
        write(config_dir.join("iceoryx2.toml"), toml::to_string(iceoryx)?)?;
        write(self.work_dir.join("zenoh.json5"), self.zenoh_config())
    }

    /// The tunnel's arguments.
    pub fn args(&self) -> Vec<String> {
        let mut args: Vec<String> = [
            "--iceoryx-config",
            "config/iceoryx2.toml",
            "--zenoh-config",
            "zenoh.json5",
            "--poll-ms",
            &self.poll_ms.to_string(),
            "--discover-ms",
            &self.discover_ms.to_string(),
        ]
        .map(String::from)
        .into();
        for s in &self.services {
            args.extend(["--allow".to_string(), s.clone()]);
        }
        for l in &self.listeners {
            args.extend(["--listener".to_string(), l.clone()]);
        }
        args
    }

    /// Starts the tunnel in its work folder, its output into `log` (the link's own log).
    pub fn start(&self, log: Stdio, log_err: Stdio) -> Result<Tunnel, TunnelError> {
        if !self.binary.is_file() {
            return Err(TunnelError::Missing {
                path: self.binary.display().to_string(),
            });
        }
        let mut command = Command::new(&self.binary);
        command
            .args(self.args())
            .current_dir(&self.work_dir)
            .stdin(Stdio::null())
            .stdout(log)
            .stderr(log_err);
        // SAFETY: prctl is async-signal-safe; nothing else runs between fork and exec.
        unsafe {
            use std::os::unix::process::CommandExt as _;
            command.pre_exec(|| {
                libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL);
                Ok(())
            });
        }
        let child = command.spawn().map_err(|source| TunnelError::Spawn {
            path: self.binary.display().to_string(),
            source,
        })?;
        Ok(Tunnel { child })
    }
}

/// The running tunnel.
pub struct Tunnel {
    child: Child,
}

impl Tunnel {
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Its end, if it has ended.
    pub fn exited(&mut self) -> Option<ExitStatus> {
        self.child.try_wait().ok().flatten()
    }

    /// SIGTERM, then SIGKILL after `timeout`; waits for the end.
    pub fn stop(mut self, timeout: Duration) -> Option<ExitStatus> {
        // SAFETY: kill(2) on our own child's pid.
        unsafe { libc::kill(self.child.id() as libc::pid_t, libc::SIGTERM) };
        let asked = Instant::now();
        while asked.elapsed() < timeout {
            if let Some(status) = self.exited() {
                return Some(status);
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        let _ = self.child.kill();
        self.child.wait().ok()
    }
}

/// CPU time (user + system, s) of the children this process has waited for: the tunnel's,
/// once it has ended.
pub fn reaped_children_cpu_s() -> f64 {
    // SAFETY: getrusage fills the struct we own.
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    if unsafe { libc::getrusage(libc::RUSAGE_CHILDREN, &mut usage) } != 0 {
        return f64::NAN;
    }
    let s = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
    s(usage.ru_utime) + s(usage.ru_stime)
}

/// The default place of the tunnel binary: where `tools/setup` puts it in the repository.
pub fn default_binary(repo: &Path) -> PathBuf {
    repo.join(".deps/zenoh-link").join(TUNNEL_EXECUTABLE)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn endpoints_are_checked_for_their_shape() {
        for good in [
            "tcp/127.0.0.1:7447",
            "tcp/[::1]:7447",
            "udp/robot-host:9000",
        ] {
            assert!(Peer::Listen(good.into()).check().is_ok(), "{good}");
        }
        for bad in [
            "127.0.0.1:7447",
            "tcp/127.0.0.1",
            "tcp/:7447",
            "tcp/h:port",
            "/h:1",
        ] {
            let e = Peer::Connect(bad.into()).check().unwrap_err().to_string();
            assert!(e.contains(bad), "{e}");
        }
    }

    #[test]
    fn the_zenoh_configuration_has_one_endpoint_and_no_scouting() {
        let spec = TunnelSpec {
            binary: "t".into(),
            work_dir: "w".into(),
            peer: Peer::Connect("tcp/127.0.0.1:7447".into()),
            services: vec!["vocam/plan".into(), "vocam/robot_state".into()],
            poll_ms: 10,
            discover_ms: 100,
            listeners: vec!["vocam/robot_state_ready".into()],
        };
        let text = spec.zenoh_config();
        assert!(
            text.contains("connect: { endpoints: [\"tcp/127.0.0.1:7447\"] }"),
            "{text}"
        );
        assert!(text.contains("listen: { endpoints: [] }"), "{text}");
        assert!(text.contains("multicast: { enabled: false }"), "{text}");
        let args = spec.args().join(" ");
        assert_eq!(
            args,
            "--iceoryx-config config/iceoryx2.toml --zenoh-config zenoh.json5 --poll-ms 10 --discover-ms 100 --allow vocam/plan --allow vocam/robot_state --listener vocam/robot_state_ready"
        );
    }
}
