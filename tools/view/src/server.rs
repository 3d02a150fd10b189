//! The page's server on 127.0.0.1: static files over HTTP (the page, three.js and the URDF
//! loader from the npm packages `tools/setup` installs, the robot's URDF) and, on `/ws`, a
//! WebSocket that gets every new [`crate::sample::ViewState`] as JSON text.
//!
//! A thread per connection; a slow or gone browser only ends its own thread (a send that
//! fails closes it), and the sampler never waits for one: it replaces the latest message,
//! and each WebSocket thread sends whatever is latest when it is ready.

use std::io::{BufRead, BufReader, Write};
use std::net::{TcpListener, TcpStream};
use std::path::{Component, Path, PathBuf};
use std::sync::{Arc, Condvar, Mutex};
use std::time::Duration;

use tungstenite::protocol::Role;
use tungstenite::{Message, WebSocket};

/// The latest message and its number, for the WebSocket threads to wait on.
#[derive(Default)]
pub struct Latest {
    message: Mutex<(u64, Arc<String>)>,
    changed: Condvar,
}

impl Latest {
    pub fn publish(&self, text: String) {
        let mut m = self.message.lock().unwrap_or_else(|e| e.into_inner());
        *m = (m.0 + 1, Arc::new(text));
        self.changed.notify_all();
    }

    /// The message after `seen` (waits up to `timeout`; `None` if none came).
    fn next_after(&self, seen: u64, timeout: Duration) -> Option<(u64, Arc<String>)> {
        let m = self.message.lock().unwrap_or_else(|e| e.into_inner());
        let (m, _) = self
            .changed
            .wait_timeout_while(m, timeout, |m| m.0 == seen)
            .unwrap_or_else(|e| e.into_inner());
        (m.0 != seen).then(|| m.clone())
    }
}

/// Where the served files come from.
#[derive(Debug, Clone)]
pub struct Files {
    /// The page (`index.html`, `app.js`).
    pub web: PathBuf,
    /// `node_modules` holding `three` and `urdf-loader`.
    pub node_modules: PathBuf,
    pub urdf: PathBuf,
}

impl Files {
    /// The file for a request path, or `None` (404). Only below the folders named here.
    fn resolve(&self, path: &str) -> Option<PathBuf> {
        let path = path.split('?').next().unwrap_or("");
        let below = |root: &Path, rest: &str| -> Option<PathBuf> {
            let rel = Path::new(rest);
            rel.components()
                .all(|c| matches!(c, Component::Normal(_)))
                .then(|| root.join(rel))
        };
        match path {
            "/" | "/index.html" => Some(self.web.join("index.html")),
            "/robot.urdf" => Some(self.urdf.clone()),
            _ => {
                if let Some(rest) = path.strip_prefix("/vendor/three/") {
                    below(&self.node_modules.join("three"), rest)
                } else if let Some(rest) = path.strip_prefix("/vendor/urdf-loader/") {
                    below(&self.node_modules.join("urdf-loader/src"), rest)
                } else {
                    below(&self.web, path.strip_prefix('/')?)
                }
            }
        }
    }
}

fn content_type(path: &Path) -> &'static str {
    match path.extension().and_then(|e| e.to_str()) {
        Some("html") => "text/html; charset=utf-8",
        Some("js" | "mjs") => "text/javascript; charset=utf-8",
        Some("urdf" | "xml") => "application/xml",
        Some("json") => "application/json",
        Some("css") => "text/css",
        _ => "application/octet-stream",
    }
}

/// Serves `listener` until the process ends.
pub fn serve(listener: TcpListener, files: Files, latest: Arc<Latest>) {
    for stream in listener.incoming().flatten() {
        let (files, latest) = (files.clone(), latest.clone());
        let _ = std::thread::Builder::new()
            .name("view-connection".into())
            .spawn(move || {
                let _ = handle(stream, &files, &latest);
            });
    }
}

fn handle(stream: TcpStream, files: &Files, latest: &Latest) -> std::io::Result<()> {
    stream.set_read_timeout(Some(Duration::from_secs(10)))?;
    let mut reader = BufReader::new(stream.try_clone()?);
    let mut request_line = String::new();
    reader.read_line(&mut request_line)?;
    let mut key = None;
    let mut upgrade = false;
    loop {
        let mut line = String::new();
        if reader.read_line(&mut line)? == 0 || line == "\r\n" || line == "\n" {
            break;
        }
        if let Some((name, value)) = line.split_once(':') {
            let (name, value) = (name.trim().to_ascii_lowercase(), value.trim());
            if name == "sec-websocket-key" {
                key = Some(value.to_string());
            }
            if name == "upgrade" && value.eq_ignore_ascii_case("websocket") {
                upgrade = true;
            }
        }
    }
    let mut parts = request_line.split_whitespace();
    let (method, path) = (parts.next().unwrap_or(""), parts.next().unwrap_or(""));
    let mut stream = stream;
    if path == "/ws" {
        let Some(key) = key.filter(|_| upgrade) else {
            return respond(
                &mut stream,
                "400 Bad Request",
                "text/plain",
                b"WebSocket only",
            );
        };
        write!(
            stream,
            "HTTP/1.1 101 Switching Protocols\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n\
             Sec-WebSocket-Accept: {}\r\n\r\n",
            tungstenite::handshake::derive_accept_key(key.as_bytes())
        )?;
        stream.set_read_timeout(None)?;
        let mut ws = WebSocket::from_raw_socket(stream, Role::Server, None);
        let mut seen = 0;
        loop {
            let Some((n, text)) = latest.next_after(seen, Duration::from_secs(1)) else {
                continue;
            };
            seen = n;
            if ws.send(Message::text(text.as_str())).is_err() {
                return Ok(());
            }
        }
    }
    if method != "GET" {
        return respond(
            &mut stream,
            "405 Method Not Allowed",
            "text/plain",
            b"GET only",
        );
    }
    match files.resolve(path).map(|p| (std::fs::read(&p), p)) {
        Some((Ok(body), p)) => respond(&mut stream, "200 OK", content_type(&p), &body),
        _ => respond(&mut stream, "404 Not Found", "text/plain", b"not found"),
    }
}

fn respond(stream: &mut TcpStream, status: &str, kind: &str, body: &[u8]) -> std::io::Result<()> {
    write!(
        stream,
        "HTTP/1.1 {status}\r\nContent-Type: {kind}\r\nContent-Length: {}\r\nCache-Control: no-store\r\nConnection: close\r\n\r\n",
        body.len()
    )?;
    stream.write_all(body)?;
    stream.flush()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn requests_resolve_only_below_the_served_folders() {
        let files = Files {
            web: "/w".into(),
            node_modules: "/n".into(),
            urdf: "/r.urdf".into(),
        };
        assert_eq!(files.resolve("/"), Some("/w/index.html".into()));
        assert_eq!(files.resolve("/app.js?x=1"), Some("/w/app.js".into()));
        assert_eq!(
            files.resolve("/vendor/three/build/three.module.js"),
            Some("/n/three/build/three.module.js".into())
        );
        assert_eq!(
            files.resolve("/vendor/urdf-loader/URDFLoader.js"),
            Some("/n/urdf-loader/src/URDFLoader.js".into())
        );
        assert_eq!(files.resolve("/robot.urdf"), Some("/r.urdf".into()));
        for bad in [
            "/../etc/passwd",
            "/vendor/three/../../x",
            "//etc/passwd",
            "/a/../../b",
        ] {
            assert_eq!(files.resolve(bad), None, "{bad}");
        }
    }
}
