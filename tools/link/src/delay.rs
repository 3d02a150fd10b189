//! A TCP relay that delays every byte by a set time, each way: a slow network between the
//! two ends of the link, for tests and benchmarks on one machine (this kernel has no
//! `tc netem`). The delay can change while it runs (a link that turns slow, then recovers).
//!
//! Each direction of each connection is a reader thread, which stamps every chunk it reads
//! with its due time, and a writer thread, which writes the chunks in order once due. Bytes
//! are never reordered or dropped; a lowered delay lets waiting chunks out at once.

use std::io::{Read as _, Write as _};
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc;
use std::time::{Duration, Instant};

/// The running relay; dropping it stops accepting (open connections end with their peers).
pub struct DelayProxy {
    address: SocketAddr,
    delay_ns: Arc<AtomicU64>,
    stop: Arc<AtomicBool>,
}

impl DelayProxy {
    /// Listens on `listen` (port 0: any free one) and relays every connection to `upstream`
    /// with `delay` each way.
    pub fn start(
        listen: SocketAddr,
        upstream: SocketAddr,
        delay: Duration,
    ) -> std::io::Result<Self> {
        let listener = TcpListener::bind(listen)?;
        listener.set_nonblocking(true)?;
        let address = listener.local_addr()?;
        let delay_ns = Arc::new(AtomicU64::new(delay.as_nanos() as u64));
        let stop = Arc::new(AtomicBool::new(false));
        let (d, s) = (delay_ns.clone(), stop.clone());
        std::thread::Builder::new()
            .name("delay-accept".into())
            .spawn(move || accept(listener, upstream, d, s))?;
        Ok(Self {
            address,
            delay_ns,
            stop,
        })
    }

    /// Where the relay listens.
    pub fn address(&self) -> SocketAddr {
        self.address
    }

    /// Changes the delay of bytes read from now on.
    pub fn set_delay(&self, delay: Duration) {
        self.delay_ns
            .store(delay.as_nanos() as u64, Ordering::Relaxed);
    }
}

impl Drop for DelayProxy {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
    }
}

fn accept(
    listener: TcpListener,
    upstream: SocketAddr,
    delay_ns: Arc<AtomicU64>,
    stop: Arc<AtomicBool>,
) {
    while !stop.load(Ordering::Relaxed) {
        match listener.accept() {
            Ok((client, _)) => {
                // The far end not (yet) listening: the client sees the connection close and
                // retries, as it would against the real endpoint.
                let Ok(server) = TcpStream::connect(upstream) else {
                    continue;
                };
                for (from, to) in [(&client, &server), (&server, &client)] {
                    if let (Ok(from), Ok(to)) = (from.try_clone(), to.try_clone()) {
                        relay(from, to, delay_ns.clone());
                    }
                }
            }
            Err(_) => std::thread::sleep(Duration::from_millis(5)),
        }
    }
}

/// One direction of one connection: a reader and a writer thread.
fn relay(mut from: TcpStream, mut to: TcpStream, delay_ns: Arc<AtomicU64>) {
    let _ = from.set_nodelay(true);
    let _ = to.set_nodelay(true);
    let (send, receive) = mpsc::channel::<(Instant, Vec<u8>)>();
    let reader = std::thread::Builder::new()
        .name("delay-read".into())
        .spawn(move || {
            let mut buffer = vec![0u8; 64 * 1024];
            loop {
                match from.read(&mut buffer) {
                    Ok(0) | Err(_) => break,
                    Ok(n) => {
                        let due =
                            Instant::now() + Duration::from_nanos(delay_ns.load(Ordering::Relaxed));
                        if send.send((due, buffer[..n].to_vec())).is_err() {
                            break;
                        }
                    }
                }
            }
        });
    if reader.is_err() {
        return;
    }
    let _ = std::thread::Builder::new()
        .name("delay-write".into())
        .spawn(move || {
            for (due, bytes) in receive {
                let now = Instant::now();
                if due > now {
                    std::thread::sleep(due - now);
                }
                if to.write_all(&bytes).is_err() {
                    break;
                }
            }
            let _ = to.shutdown(Shutdown::Write);
        });
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bytes_arrive_in_order_and_no_sooner_than_the_delay() {
        let server = TcpListener::bind("127.0.0.1:0").unwrap();
        let upstream = server.local_addr().unwrap();
        let echo = std::thread::spawn(move || {
            let (mut s, _) = server.accept().unwrap();
            let mut buffer = [0u8; 1024];
            loop {
                match s.read(&mut buffer) {
                    Ok(0) | Err(_) => break,
                    Ok(n) => s.write_all(&buffer[..n]).unwrap(),
                }
            }
        });
        let delay = Duration::from_millis(30);
        let proxy = DelayProxy::start("127.0.0.1:0".parse().unwrap(), upstream, delay).unwrap();
        let mut client = TcpStream::connect(proxy.address()).unwrap();
        let sent = Instant::now();
        client.write_all(b"first ").unwrap();
        client.write_all(b"second").unwrap();
        let mut got = [0u8; 12];
        client.read_exact(&mut got).unwrap();
        // There and back: at least twice the delay, whatever the machine's speed.
        assert!(sent.elapsed() >= 2 * delay, "{:?}", sent.elapsed());
        assert_eq!(&got, b"first second");
        drop(client);
        echo.join().unwrap();
    }
}
