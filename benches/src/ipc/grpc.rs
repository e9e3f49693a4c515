//! Baseline: gRPC (tonic + prost) unary calls carrying the payload as protobuf `bytes`, with a
//! minimal service written by hand (no protoc, no build script) that sums the payload
//! ([`checksum`]) and answers a samtm-sized response with the sum in its first bytes. Both
//! sides sleep (tokio waits in epoll); there is no polling variant.

use std::net::SocketAddr;
use std::time::{Duration, Instant};

use tonic::codegen::{http, Body, BoxFuture, Context, Poll, Service, StdError};

use super::samtm::ObsBuffers;
use super::{checksum, Figures, Mode, Payload, RESPONSE_BYTES};

/// `message Blob { bytes data = 1; }`
#[derive(Clone, PartialEq, prost::Message)]
pub struct Blob {
    /// The payload.
    #[prost(bytes = "vec", tag = "1")]
    pub data: Vec<u8>,
}

const PATH: &str = "/samtm.bench.Echo/Echo";

#[derive(Debug, Clone, Copy)]
struct EchoServer;

#[derive(Debug, Clone, Copy)]
struct EchoMethod;

impl tonic::server::UnaryService<Blob> for EchoMethod {
    type Response = Blob;
    type Future = BoxFuture<tonic::Response<Blob>, tonic::Status>;
    fn call(&mut self, request: tonic::Request<Blob>) -> Self::Future {
        let sum = checksum(&request.into_inner().data);
        let mut data = vec![7u8; RESPONSE_BYTES];
        data[..4].copy_from_slice(&sum.to_le_bytes());
        Box::pin(async move { Ok(tonic::Response::new(Blob { data })) })
    }
}

impl<B> Service<http::Request<B>> for EchoServer
where
    B: Body + Send + 'static,
    B::Error: Into<StdError> + Send + 'static,
{
    type Response = http::Response<tonic::body::Body>;
    type Error = std::convert::Infallible;
    type Future = BoxFuture<Self::Response, Self::Error>;

    fn poll_ready(&mut self, _cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        Poll::Ready(Ok(()))
    }

    fn call(&mut self, req: http::Request<B>) -> Self::Future {
        if req.uri().path() == PATH {
            Box::pin(async move {
                let mut grpc =
                    tonic::server::Grpc::new(tonic_prost::ProstCodec::<Blob, Blob>::default())
                        .apply_max_message_size_config(Some(64 << 20), Some(64 << 20));
                Ok(grpc.unary(EchoMethod, req).await)
            })
        } else {
            Box::pin(async move {
                let mut response = http::Response::new(tonic::body::Body::default());
                response.headers_mut().insert(
                    tonic::Status::GRPC_STATUS,
                    (tonic::Code::Unimplemented as i32).into(),
                );
                Ok(response)
            })
        }
    }
}

impl tonic::server::NamedService for EchoServer {
    const NAME: &'static str = "samtm.bench.Echo";
}

/// gRPC unary round trips over TCP loopback (server and client on their own runtimes).
pub fn latency(
    payload: Payload,
    mode: Mode,
    warmup: usize,
    iterations: usize,
) -> anyhow::Result<Figures> {
    anyhow::ensure!(mode == Mode::Sleep, "gRPC: tokio only sleeps");
    let server_rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    let listener = server_rt.block_on(tokio::net::TcpListener::bind("127.0.0.1:0"))?;
    let addr: SocketAddr = listener.local_addr()?;
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let server = std::thread::spawn(move || -> anyhow::Result<()> {
        server_rt.block_on(async move {
            let incoming =
                tonic::transport::server::TcpIncoming::from(listener).with_nodelay(Some(true));
            tonic::transport::Server::builder()
                .add_service(EchoServer)
                .serve_with_incoming_shutdown(incoming, async {
                    let _ = stop_rx.await;
                })
                .await
        })?;
        Ok(())
    });

    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    let samples = rt.block_on(async move {
        let channel = tonic::transport::Endpoint::from_shared(format!("http://{addr}"))?
            .tcp_nodelay(true)
            .connect()
            .await?;
        let mut grpc = tonic::client::Grpc::new(channel)
            .max_encoding_message_size(64 << 20)
            .max_decoding_message_size(64 << 20);
        let request_data = ObsBuffers::new(payload).concatenated();
        let expected = checksum(&request_data).to_le_bytes();
        let mut samples: Vec<Duration> = Vec::with_capacity(iterations);
        for i in 0..warmup + iterations {
            let t = Instant::now();
            grpc.ready()
                .await
                .map_err(|e| anyhow::anyhow!("grpc not ready: {e}"))?;
            // The client owns its message: one copy of the payload per call, as a real client.
            let request = tonic::Request::new(Blob {
                data: request_data.clone(),
            });
            let path = http::uri::PathAndQuery::from_static(PATH);
            let response: tonic::Response<Blob> = grpc
                .unary(
                    request,
                    path,
                    tonic_prost::ProstCodec::<Blob, Blob>::default(),
                )
                .await?;
            let data = &response.get_ref().data;
            anyhow::ensure!(
                data.len() == RESPONSE_BYTES && data[..4] == expected,
                "short gRPC response, or its checksum is not the payload's"
            );
            if i >= warmup {
                samples.push(t.elapsed());
            }
        }
        anyhow::Ok(samples)
    });
    // The client's connection task lives on its runtime: drop that first, or the server's
    // graceful shutdown waits for the connection forever.
    drop(rt);
    let _ = stop_tx.send(());
    server
        .join()
        .map_err(|_| anyhow::anyhow!("gRPC server panicked"))??;
    let mut samples = samples?;
    Ok(Figures::from_samples(
        "grpc",
        mode.name(),
        payload.name(),
        &mut samples,
    ))
}
