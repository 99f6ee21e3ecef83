//! What one client may hold of `learner serve`: open connections are capped
//! (one past the cap is closed at once), and a connection that has not sent
//! the HTTP/2 preface and one complete request within the handshake
//! timeout is closed — an idle TCP connection or one that trickles its
//! first frame holds nothing for long. Streams per connection, the idle
//! time between a push's frames and the wait for a queue place are limited
//! where the service is built and where it reads (see `mod.rs`,
//! `service.rs`).
//!
//! [`incoming`] accepts connections for tonic; each is a [`Guarded`]
//! stream that holds a place under the cap until it closes and watches its
//! first bytes with a [`PrefaceScan`].

use std::future::Future;
use std::io;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;

use futures_util::Stream;
use prometheus::IntCounterVec;
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use tokio::time::Sleep;
use tonic::transport::server::{Connected, TcpConnectInfo};

/// A limit that refused or ended something, as the label of
/// `dialnav_learner_limited_total`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Limit {
    /// A connection past `--max-connections`, closed at once.
    Connections,
    /// A connection without a complete first request within
    /// `--handshake-timeout`, closed.
    Handshake,
    /// A push stream without a frame for `--push-idle-timeout`, ended.
    PushIdle,
    /// A push that found no queue place within `--push-queue-wait`, refused
    /// with RESOURCE_EXHAUSTED.
    QueueFull,
}

impl Limit {
    /// Every limit, for registering the label values up front.
    pub const ALL: [Limit; 4] = [
        Limit::Connections,
        Limit::Handshake,
        Limit::PushIdle,
        Limit::QueueFull,
    ];

    /// The label value.
    pub fn as_str(self) -> &'static str {
        match self {
            Limit::Connections => "connections",
            Limit::Handshake => "handshake",
            Limit::PushIdle => "push_idle",
            Limit::QueueFull => "queue_full",
        }
    }
}

/// The connection limits.
#[derive(Debug, Clone, Copy)]
pub struct ConnectionLimits {
    /// Open connections at most.
    pub max_connections: usize,
    /// How long a connection has to send the preface and a first request.
    pub handshake_timeout: Duration,
}

/// HTTP/2's client connection preface.
const PREFACE_LEN: usize = 24;
/// HTTP/2's frame header: length (24 bits), type, flags, stream id.
const FRAME_HEADER_LEN: usize = 9;
/// The HEADERS frame type: a request's start.
const HEADERS: u8 = 0x1;

/// Reads a connection's first bytes as they arrive, in any pieces: the
/// 24-byte preface, then frames, until the first complete HEADERS frame.
#[derive(Debug, Default, Clone)]
pub struct PrefaceScan {
    preface: usize,
    header: [u8; FRAME_HEADER_LEN],
    header_len: usize,
    payload_left: usize,
    in_headers: bool,
    done: bool,
}

impl PrefaceScan {
    /// Takes the next bytes; true once the preface and a whole HEADERS
    /// frame have been read (and from then on).
    pub fn feed(&mut self, mut bytes: &[u8]) -> bool {
        while !self.done && !bytes.is_empty() {
            if self.preface < PREFACE_LEN {
                let n = (PREFACE_LEN - self.preface).min(bytes.len());
                self.preface += n;
                bytes = &bytes[n..];
            } else if self.payload_left > 0 {
                let n = self.payload_left.min(bytes.len());
                self.payload_left -= n;
                bytes = &bytes[n..];
                self.done = self.payload_left == 0 && self.in_headers;
            } else {
                let n = (FRAME_HEADER_LEN - self.header_len).min(bytes.len());
                self.header[self.header_len..self.header_len + n].copy_from_slice(&bytes[..n]);
                self.header_len += n;
                bytes = &bytes[n..];
                if self.header_len == FRAME_HEADER_LEN {
                    let h = self.header;
                    self.header_len = 0;
                    self.payload_left = u32::from_be_bytes([0, h[0], h[1], h[2]]) as usize;
                    self.in_headers = h[3] == HEADERS;
                    self.done = self.payload_left == 0 && self.in_headers;
                }
            }
        }
        self.done
    }
}

/// An accepted connection: it holds a place under the connection cap until
/// it is dropped, and fails its reads once the handshake timeout passes
/// before a complete first request (so the server closes it).
#[derive(Debug)]
pub struct Guarded {
    tcp: TcpStream,
    _place: OwnedSemaphorePermit,
    /// Until the first request: the deadline and the scan.
    handshake: Option<(Pin<Box<Sleep>>, PrefaceScan)>,
    limited: IntCounterVec,
}

impl AsyncRead for Guarded {
    fn poll_read(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        let this = self.get_mut();
        if let Some((deadline, _)) = &mut this.handshake
            && deadline.as_mut().poll(cx).is_ready()
        {
            this.handshake = None;
            this.limited
                .with_label_values(&[Limit::Handshake.as_str()])
                .inc();
            tracing::warn!(peer = ?this.tcp.peer_addr().ok(), "connection without a complete first request within the handshake timeout; closing it");
            return Poll::Ready(Err(io::Error::new(
                io::ErrorKind::TimedOut,
                "no complete HTTP/2 request within the handshake timeout",
            )));
        }
        let before = buf.filled().len();
        let read = Pin::new(&mut this.tcp).poll_read(cx, buf);
        if let (Poll::Ready(Ok(())), Some((_, scan))) = (&read, &mut this.handshake)
            && scan.feed(&buf.filled()[before..])
        {
            this.handshake = None;
        }
        read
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
    type ConnectInfo = TcpConnectInfo;

    fn connect_info(&self) -> TcpConnectInfo {
        self.tcp.connect_info()
    }
}

/// The connections `listener` accepts, under `limits`: past the cap a
/// connection is closed at once (counted in `limited`). An accept error
/// (out of file descriptors, say) is logged and accepting goes on after a
/// pause, as hyper's own accept loop does.
pub fn incoming(
    listener: TcpListener,
    limits: ConnectionLimits,
    limited: IntCounterVec,
) -> impl Stream<Item = io::Result<Guarded>> {
    let places = Arc::new(Semaphore::new(limits.max_connections.max(1)));
    futures_util::stream::unfold(
        (listener, places, limited),
        move |(listener, places, limited)| async move {
            loop {
                match listener.accept().await {
                    Ok((tcp, peer)) => match places.clone().try_acquire_owned() {
                        Ok(place) => {
                            let _ = tcp.set_nodelay(true);
                            let guarded = Guarded {
                                tcp,
                                _place: place,
                                handshake: Some((
                                    Box::pin(tokio::time::sleep(limits.handshake_timeout)),
                                    PrefaceScan::default(),
                                )),
                                limited: limited.clone(),
                            };
                            return Some((Ok(guarded), (listener, places, limited)));
                        }
                        Err(_) => {
                            limited
                                .with_label_values(&[Limit::Connections.as_str()])
                                .inc();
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

    /// The client preface, a SETTINGS frame and a HEADERS frame with a
    /// 5-byte payload.
    fn opening() -> Vec<u8> {
        let mut b = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n".to_vec();
        assert_eq!(b.len(), PREFACE_LEN);
        b.extend([0, 0, 6, 0x4, 0, 0, 0, 0, 0]); // SETTINGS, 6 bytes
        b.extend([0, 3, 0, 0, 0, 100]);
        b.extend([0, 0, 5, HEADERS, 0x4, 0, 0, 0, 1]); // HEADERS, stream 1
        b.extend([1, 2, 3, 4, 5]);
        b
    }

    #[test]
    fn the_scan_ends_with_the_first_whole_headers_frame_in_any_pieces() {
        let all = opening();
        let mut whole = PrefaceScan::default();
        assert!(whole.feed(&all));
        for piece in [1, 2, 7, 9, 10] {
            let mut scan = PrefaceScan::default();
            let mut done_at = None;
            for (i, chunk) in all.chunks(piece).enumerate() {
                if scan.feed(chunk) && done_at.is_none() {
                    done_at = Some((i + 1) * piece);
                }
            }
            assert!(done_at.unwrap() >= all.len(), "piece {piece}");
        }
        // Everything but the last payload byte: not yet a request.
        let mut scan = PrefaceScan::default();
        assert!(!scan.feed(&all[..all.len() - 1]));
        assert!(scan.feed(&all[all.len() - 1..]));
        // The preface alone, or the preface and SETTINGS: no request.
        assert!(!PrefaceScan::default().feed(&all[..PREFACE_LEN + 15]));
    }

    #[test]
    fn every_limit_has_a_label() {
        let labels: Vec<&str> = Limit::ALL.iter().map(|l| l.as_str()).collect();
        assert_eq!(
            labels,
            ["connections", "handshake", "push_idle", "queue_full"]
        );
    }
}
