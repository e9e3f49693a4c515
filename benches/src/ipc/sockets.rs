//! Baselines: the same payload bytes over a Unix domain socket and TCP loopback, each with a
//! minimal echo server (reads the whole request, answers a samtm-sized response).

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::os::unix::net::{UnixListener, UnixStream};
use std::time::{Duration, Instant};

use super::{Figures, Payload, RESPONSE_BYTES};

fn serve<S: Read + Write>(mut stream: S) -> std::io::Result<()> {
    let mut len = [0u8; 8];
    let mut buf = Vec::new();
    let response = vec![7u8; RESPONSE_BYTES];
    loop {
        if stream.read_exact(&mut len).is_err() {
            return Ok(()); // client closed
        }
        buf.resize(u64::from_le_bytes(len) as usize, 0);
        stream.read_exact(&mut buf)?;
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
    let request = vec![3u8; payload.bytes()];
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
    }
    Ok(samples)
}

/// Unix domain socket round trips.
pub fn uds_latency(payload: Payload, warmup: usize, iterations: usize) -> anyhow::Result<Figures> {
    let dir = tempfile::tempdir()?;
    let path = dir.path().join("echo.sock");
    let listener = UnixListener::bind(&path)?;
    let server = std::thread::spawn(move || -> std::io::Result<()> {
        let (stream, _) = listener.accept()?;
        serve(stream)
    });
    let stream = UnixStream::connect(&path)?;
    let mut samples = round_trips(stream, payload, warmup, iterations)?;
    server
        .join()
        .map_err(|_| anyhow::anyhow!("echo server panicked"))??;
    Ok(Figures::from_samples(
        "uds",
        "blocking",
        payload.name(),
        &mut samples,
    ))
}

/// TCP loopback round trips (TCP_NODELAY).
pub fn tcp_latency(payload: Payload, warmup: usize, iterations: usize) -> anyhow::Result<Figures> {
    let listener = TcpListener::bind("127.0.0.1:0")?;
    let addr = listener.local_addr()?;
    let server = std::thread::spawn(move || -> std::io::Result<()> {
        let (stream, _) = listener.accept()?;
        stream.set_nodelay(true)?;
        serve(stream)
    });
    let stream = TcpStream::connect(addr)?;
    stream.set_nodelay(true)?;
    let mut samples = round_trips(stream, payload, warmup, iterations)?;
    server
        .join()
        .map_err(|_| anyhow::anyhow!("echo server panicked"))??;
    Ok(Figures::from_samples(
        "tcp",
        "blocking",
        payload.name(),
        &mut samples,
    ))
}
