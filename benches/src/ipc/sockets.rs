//! Baselines: the same payload bytes over a Unix domain socket and TCP loopback. The server
//! reads the whole request, sums it ([`checksum`]) and answers a samtm-sized response with the
//! sum in its first bytes; the client checks it. Both sides either block in the kernel
//! (`Mode::Sleep`) or spin on non-blocking sockets (`Mode::Poll`).

use std::io::{ErrorKind, Read, Write};
use std::net::{TcpListener, TcpStream};
use std::os::unix::net::{UnixListener, UnixStream};
use std::time::{Duration, Instant};

use super::samtm::ObsBuffers;
use super::{checksum, Figures, Mode, Payload, RESPONSE_BYTES};

/// A non-blocking stream whose reads and writes spin until done: `read_exact` and `write_all`
/// then poll, as samtm's polling mode does.
struct Spinning<S>(S);

impl<S: Read> Read for Spinning<S> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        loop {
            match self.0.read(buf) {
                Err(e) if e.kind() == ErrorKind::WouldBlock => std::hint::spin_loop(),
                other => return other,
            }
        }
    }
}

impl<S: Write> Write for Spinning<S> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        loop {
            match self.0.write(buf) {
                Err(e) if e.kind() == ErrorKind::WouldBlock => std::hint::spin_loop(),
                other => return other,
            }
        }
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.0.flush()
    }
}

fn serve<S: Read + Write>(mut stream: S) -> std::io::Result<()> {
    let mut len = [0u8; 8];
    let mut buf = Vec::new();
    let mut response = vec![7u8; RESPONSE_BYTES];
    loop {
        if stream.read_exact(&mut len).is_err() {
            return Ok(()); // client closed
        }
        buf.resize(u64::from_le_bytes(len) as usize, 0);
        stream.read_exact(&mut buf)?;
        response[..4].copy_from_slice(&checksum(&buf).to_le_bytes());
        stream.write_all(&(RESPONSE_BYTES as u64).to_le_bytes())?;
        stream.write_all(&response)?;
    }
}

fn round_trips<S: Read + Write>(
    mut stream: S,
    payload: Payload,
    warmup: usize,
    iterations: usize,
) -> anyhow::Result<Vec<Duration>> {
    let request = ObsBuffers::new(payload).concatenated();
    let expected = checksum(&request).to_le_bytes();
    let mut response = vec![0u8; RESPONSE_BYTES];
    let mut len = [0u8; 8];
    let mut samples = Vec::with_capacity(iterations);
    for i in 0..warmup + iterations {
        let t = Instant::now();
        stream.write_all(&(request.len() as u64).to_le_bytes())?;
        stream.write_all(&request)?;
        stream.read_exact(&mut len)?;
        stream.read_exact(&mut response)?;
        if i >= warmup {
            samples.push(t.elapsed());
        }
        anyhow::ensure!(
            response[..4] == expected,
            "the server's checksum is not the payload's"
        );
    }
    Ok(samples)
}

/// The two socket kinds' `set_nonblocking`.
trait NonBlocking {
    fn set_nonblocking(&self) -> std::io::Result<()>;
}

impl NonBlocking for UnixStream {
    fn set_nonblocking(&self) -> std::io::Result<()> {
        UnixStream::set_nonblocking(self, true)
    }
}

impl NonBlocking for TcpStream {
    fn set_nonblocking(&self) -> std::io::Result<()> {
        TcpStream::set_nonblocking(self, true)
    }
}

/// One connected pair: the server thread runs `serve`, this thread the round trips.
fn measure<S: Read + Write + NonBlocking + Send + 'static>(
    server_side: impl FnOnce() -> std::io::Result<S> + Send + 'static,
    client_side: S,
    transport: &'static str,
    payload: Payload,
    mode: Mode,
    warmup: usize,
    iterations: usize,
) -> anyhow::Result<Figures> {
    anyhow::ensure!(
        mode != Mode::SpinThenSleep,
        "{transport}: spin-then-sleep is samtm's mode only"
    );
    let spin = mode == Mode::Poll;
    let server = std::thread::spawn(move || -> std::io::Result<()> {
        let stream = server_side()?;
        if spin {
            stream.set_nonblocking()?;
            serve(Spinning(stream))
        } else {
            serve(stream)
        }
    });
    let samples = if spin {
        client_side.set_nonblocking()?;
        round_trips(Spinning(client_side), payload, warmup, iterations)
    } else {
        round_trips(client_side, payload, warmup, iterations)
    };
    server
        .join()
        .map_err(|_| anyhow::anyhow!("{transport} server panicked"))??;
    let mut samples = samples?;
    Ok(Figures::from_samples(
        transport,
        mode.name(),
        payload.name(),
        &mut samples,
    ))
}

/// Unix domain socket round trips.
pub fn uds_latency(
    payload: Payload,
    mode: Mode,
    warmup: usize,
    iterations: usize,
) -> anyhow::Result<Figures> {
    let dir = tempfile::tempdir()?;
    let path = dir.path().join("echo.sock");
    let listener = UnixListener::bind(&path)?;
    let client = UnixStream::connect(&path)?;
    measure(
        move || listener.accept().map(|(s, _)| s),
        client,
        "uds",
        payload,
        mode,
        warmup,
        iterations,
    )
}

/// TCP loopback round trips (TCP_NODELAY).
pub fn tcp_latency(
    payload: Payload,
    mode: Mode,
    warmup: usize,
    iterations: usize,
) -> anyhow::Result<Figures> {
    let listener = TcpListener::bind("127.0.0.1:0")?;
    let client = TcpStream::connect(listener.local_addr()?)?;
    client.set_nodelay(true)?;
    measure(
        move || {
            let (stream, _) = listener.accept()?;
            stream.set_nodelay(true)?;
            Ok(stream)
        },
        client,
        "tcp",
        payload,
        mode,
        warmup,
        iterations,
    )
}
