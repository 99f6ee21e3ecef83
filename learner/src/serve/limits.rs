//! What one client may hold of `learner serve`: open connections are capped
//! (one past the cap is closed at once), and a connection that has not
//! completed its (TLS and) HTTP/2 handshake and one request within the
//! handshake timeout is closed — an idle TCP connection or one that
//! trickles its first frame holds nothing for long. Streams per connection,
//! the idle time between a push's frames and the wait for a queue place are
//! limited where the service is built and where it reads (see `mod.rs`,
//! `service.rs`).
//!
//! [`incoming`] accepts connections for tonic; each is a [`Guarded`]
//! stream that holds a place under the cap until it closes. Its connection
//! info ([`GuardInfo`]) reaches every request's extensions, where
//! [`mark_requested`] (an interceptor on every service) notes the first
//! request; until then the connection's reads fail once the deadline
//! passes, which closes it.

use std::future::Future;
use std::io;
use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::task::{Context, Poll};
use std::time::Duration;

use futures_util::Stream;
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use tokio::time::Sleep;
use tonic::transport::server::{Connected, TcpConnectInfo, TlsConnectInfo};

use crate::serve::metrics::{LearnerMetrics, Limit};

/// The connection limits.
#[derive(Debug, Clone, Copy)]
pub struct ConnectionLimits {
    /// Open connections at most.
    pub max_connections: usize,
    /// How long a connection has to send the preface and a first request.
    pub handshake_timeout: Duration,
}

/// A connection's info in each request's extensions: its TCP info, and
/// whether a request has arrived on it.
#[derive(Debug, Clone)]
pub struct GuardInfo {
    /// The TCP connection's addresses.
    pub tcp: TcpConnectInfo,
    requested: Arc<AtomicBool>,
}

/// An interceptor for every service: notes that the request's connection
/// has completed its handshake and sent a request (plain or TLS).
pub fn mark_requested(req: tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> {
    let ext = req.extensions();
    let info = ext
        .get::<GuardInfo>()
        .or_else(|| ext.get::<TlsConnectInfo<GuardInfo>>().map(|t| t.get_ref()));
    if let Some(info) = info {
        info.requested.store(true, Ordering::Release);
    }
    Ok(req)
}

/// An accepted connection: it holds a place under the connection cap until
/// it is dropped, and fails its reads once the handshake timeout passes
/// before a complete first request (so the server closes it).
#[derive(Debug)]
pub struct Guarded {
    tcp: TcpStream,
    _place: OwnedSemaphorePermit,
    /// Until the first request: its deadline.
    handshake: Option<Pin<Box<Sleep>>>,
    requested: Arc<AtomicBool>,
    metrics: Arc<LearnerMetrics>,
}

impl AsyncRead for Guarded {
    fn poll_read(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        let this = self.get_mut();
        if this.handshake.is_some() && this.requested.load(Ordering::Acquire) {
            this.handshake = None;
        }
        if let Some(deadline) = &mut this.handshake
            && deadline.as_mut().poll(cx).is_ready()
        {
            this.handshake = None;
            this.metrics.limited(Limit::Handshake);
            tracing::warn!(peer = ?this.tcp.peer_addr().ok(), "connection without a complete first request within the handshake timeout; closing it");
            return Poll::Ready(Err(io::Error::new(
                io::ErrorKind::TimedOut,
                "no complete request within the handshake timeout",
            )));
        }
        Pin::new(&mut this.tcp).poll_read(cx, buf)
    }
}

impl AsyncWrite for Guarded {
    fn poll_write(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.get_mut().tcp).poll_write(cx, buf)
    }

    fn poll_flush(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().tcp).poll_flush(cx)
    }

    fn poll_shutdown(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().tcp).poll_shutdown(cx)
    }

    fn poll_write_vectored(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.get_mut().tcp).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.tcp.is_write_vectored()
    }
}

impl Connected for Guarded {
    type ConnectInfo = GuardInfo;

    fn connect_info(&self) -> GuardInfo {
        GuardInfo {
            tcp: self.tcp.connect_info(),
            requested: self.requested.clone(),
        }
    }
}

/// The connections `listener` accepts, under `limits`: past the cap a
/// connection is closed at once (counted in `limited`). An accept error
/// (out of file descriptors, say) is logged and accepting goes on after a
/// pause, as hyper's own accept loop does.
pub fn incoming(
    listener: TcpListener,
    limits: ConnectionLimits,
    metrics: Arc<LearnerMetrics>,
) -> impl Stream<Item = io::Result<Guarded>> {
    let places = Arc::new(Semaphore::new(limits.max_connections.max(1)));
    futures_util::stream::unfold(
        (listener, places, metrics),
        move |(listener, places, metrics)| async move {
            loop {
                match listener.accept().await {
                    Ok((tcp, peer)) => match places.clone().try_acquire_owned() {
                        Ok(place) => {
                            let _ = tcp.set_nodelay(true);
                            let guarded = Guarded {
                                tcp,
                                _place: place,
                                handshake: Some(Box::pin(tokio::time::sleep(
                                    limits.handshake_timeout,
                                ))),
                                requested: Arc::new(AtomicBool::new(false)),
                                metrics: metrics.clone(),
                            };
                            return Some((Ok(guarded), (listener, places, metrics)));
                        }
                        Err(_) => {
                            metrics.limited(Limit::Connections);
                            tracing::warn!(%peer, max = limits.max_connections, "connection past --max-connections; closed");
                            drop(tcp);
                        }
                    },
                    Err(e) => {
                        tracing::warn!(error = %e, "accept failed; pausing");
                        tokio::time::sleep(Duration::from_millis(100)).await;
                    }
                }
            }
        },
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_limit_has_a_label() {
        let labels: Vec<&str> = Limit::ALL.iter().map(|l| l.as_str()).collect();
        assert_eq!(
            labels,
            ["connections", "handshake", "push_idle", "queue_full"]
        );
    }
}
