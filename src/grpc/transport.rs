//! The gRPC port's connections, before HTTP/2 takes them: accepted, handshaken and counted.
//!
//! - **Handshake.** A connection's handshake is its TLS handshake (with TLS) followed by the
//!   client's HTTP/2 preface; it must finish within `security.handshake_timeout_ms`, else the
//!   connection is closed. The preface is part of it because a client that completes TLS and then
//!   stays silent would otherwise hold a place for ever: HTTP/2's keepalive starts only after it.
//!   Every handshake runs on a task of its own, so slow ones never hold up the accept loop.
//! - **Cap.** At most `limits.max_connections` connections are open, in their handshake or
//!   established. At the cap a new connection takes the place of the oldest one still in its
//!   handshake; when every one is established, the new one is closed at once. So idle handshakes
//!   can never keep a real client out, and an established client is never dropped for a newcomer.

use std::collections::VecDeque;
use std::io;
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::Duration;
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio_rustls::rustls::ServerConfig;
use tokio_rustls::server::TlsStream;
use tokio_stream::wrappers::ReceiverStream;
use tokio_util::sync::CancellationToken;
use tonic::transport::server::{Connected, TcpConnectInfo};

/// What every HTTP/2 client sends first (RFC 9113 §3.4).
const PREFACE: &[u8; 24] = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n";

/// How the port takes connections.
#[derive(Debug, Clone)]
pub struct Admission {
    /// TLS, when the server has a certificate.
    pub tls: Option<Arc<ServerConfig>>,
    /// A connection's whole handshake (TLS and the HTTP/2 preface) within this.
    pub handshake_timeout: Duration,
    /// Open connections at most, in their handshake or established.
    pub max_connections: usize,
}

/// The connections now open: established ones by count, those in their handshake in the order
/// they came (each with the token that drops it).
#[derive(Debug, Default)]
struct Open {
    established: usize,
    handshaking: VecDeque<(u64, CancellationToken)>,
    next_id: u64,
}

#[derive(Debug, Default)]
struct Counts(Mutex<Open>);

impl Counts {
    fn lock(&self) -> std::sync::MutexGuard<'_, Open> {
        // the critical sections only count: a panic inside one leaves consistent numbers
        self.0.lock().unwrap_or_else(|e| e.into_inner())
    }
}

/// An established connection's place under the cap, given back when the connection ends.
struct Place(Arc<Counts>);

impl Drop for Place {
    fn drop(&mut self) {
        self.0.lock().established -= 1;
    }
}

enum Io {
    Plain(TcpStream),
    Tls(Box<TlsStream<TcpStream>>),
}

/// An established connection: the bytes read during the handshake (the preface) are read again
/// first, then the stream's.
pub struct Conn {
    io: Io,
    read_first: Vec<u8>,
    read_at: usize,
    _place: Place,
}

impl Connected for Conn {
    type ConnectInfo = TcpConnectInfo;

    fn connect_info(&self) -> TcpConnectInfo {
        match &self.io {
            Io::Plain(s) => s.connect_info(),
            Io::Tls(s) => s.get_ref().0.connect_info(),
        }
    }
}

impl AsyncRead for Conn {
    fn poll_read(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        let this = self.get_mut();
        if this.read_at < this.read_first.len() {
            let rest = &this.read_first[this.read_at..];
            let n = rest.len().min(buf.remaining());
            buf.put_slice(&rest[..n]);
            this.read_at += n;
            if this.read_at == this.read_first.len() {
                this.read_first = Vec::new();
                this.read_at = 0;
            }
            return Poll::Ready(Ok(()));
        }
        match &mut this.io {
            Io::Plain(s) => Pin::new(s).poll_read(cx, buf),
            Io::Tls(s) => Pin::new(s.as_mut()).poll_read(cx, buf),
        }
    }
}

impl AsyncWrite for Conn {
    fn poll_write(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        match &mut self.get_mut().io {
            Io::Plain(s) => Pin::new(s).poll_write(cx, buf),
            Io::Tls(s) => Pin::new(s.as_mut()).poll_write(cx, buf),
        }
    }

    fn poll_write_vectored(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        match &mut self.get_mut().io {
            Io::Plain(s) => Pin::new(s).poll_write_vectored(cx, bufs),
            Io::Tls(s) => Pin::new(s.as_mut()).poll_write_vectored(cx, bufs),
        }
    }

    fn is_write_vectored(&self) -> bool {
        match &self.io {
            Io::Plain(s) => s.is_write_vectored(),
            Io::Tls(s) => s.is_write_vectored(),
        }
    }

    fn poll_flush(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        match &mut self.get_mut().io {
            Io::Plain(s) => Pin::new(s).poll_flush(cx),
            Io::Tls(s) => Pin::new(s.as_mut()).poll_flush(cx),
        }
    }

    fn poll_shutdown(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        match &mut self.get_mut().io {
            Io::Plain(s) => Pin::new(s).poll_shutdown(cx),
            Io::Tls(s) => Pin::new(s.as_mut()).poll_shutdown(cx),
        }
    }
}

/// Reads until the client's HTTP/2 preface is in: what was read (the preface and whatever came
/// with it), or an error when the client closed or sent something else.
async fn read_preface<S: AsyncRead + Unpin>(s: &mut S) -> io::Result<Vec<u8>> {
    let mut got = Vec::with_capacity(64);
    let mut buf = [0u8; 64];
    while got.len() < PREFACE.len() {
        let n = s.read(&mut buf).await?;
        if n == 0 {
            return Err(io::ErrorKind::UnexpectedEof.into());
        }
        got.extend_from_slice(&buf[..n]);
        let seen = got.len().min(PREFACE.len());
        if got[..seen] != PREFACE[..seen] {
            return Err(io::Error::new(
                io::ErrorKind::InvalidData,
                "not an HTTP/2 client",
            ));
        }
    }
    Ok(got)
}

async fn handshake(stream: TcpStream, tls: Option<Arc<ServerConfig>>) -> io::Result<(Io, Vec<u8>)> {
    match tls {
        None => {
            let mut stream = stream;
            let first = read_preface(&mut stream).await?;
            Ok((Io::Plain(stream), first))
        }
        Some(config) => {
            let mut tls = tokio_rustls::TlsAcceptor::from(config)
                .accept(stream)
                .await?;
            let first = read_preface(&mut tls).await?;
            Ok((Io::Tls(Box::new(tls)), first))
        }
    }
}

/// Accepts connections on `listener` until `stop`, and yields each one once its handshake is
/// done, for tonic's `serve_with_incoming`.
pub fn incoming(
    listener: TcpListener,
    admission: Admission,
    stop: CancellationToken,
) -> ReceiverStream<io::Result<Conn>> {
    // bounded by the cap: every connection in the channel holds a place
    let (tx, rx) = tokio::sync::mpsc::channel(admission.max_connections.max(1));
    let counts = Arc::new(Counts::default());
    tokio::spawn(async move {
        loop {
            let accepted = tokio::select! {
                _ = stop.cancelled() => break,
                a = listener.accept() => a,
            };
            let stream = match accepted {
                Ok((stream, _)) => stream,
                Err(e) => {
                    // out of descriptors and the like: let some connections end before trying
                    // again, rather than spin on the same error
                    tracing::warn!(error = %e, "accepting a connection");
                    tokio::select! {
                        _ = stop.cancelled() => break,
                        _ = tokio::time::sleep(Duration::from_millis(50)) => continue,
                    }
                }
            };
            let _ = stream.set_nodelay(true);
            let (id, dropped) = {
                let mut open = counts.lock();
                if open.established + open.handshaking.len() >= admission.max_connections {
                    match open.handshaking.pop_front() {
                        Some((_, oldest)) => oldest.cancel(),
                        None => {
                            tracing::debug!(
                                max = admission.max_connections,
                                "connection refused: every place is taken by an established one"
                            );
                            continue;
                        }
                    }
                }
                let id = open.next_id;
                open.next_id += 1;
                let dropped = stop.child_token();
                open.handshaking.push_back((id, dropped.clone()));
                (id, dropped)
            };
            let (tls, timeout, counts, tx) = (
                admission.tls.clone(),
                admission.handshake_timeout,
                counts.clone(),
                tx.clone(),
            );
            tokio::spawn(async move {
                let done = tokio::select! {
                    _ = dropped.cancelled() => None,
                    r = tokio::time::timeout(timeout, handshake(stream, tls)) => Some(r),
                };
                let outcome = match done {
                    Some(Ok(Ok(established))) => Some(established),
                    Some(Ok(Err(e))) => {
                        tracing::debug!(error = %e, "handshake failed");
                        None
                    }
                    Some(Err(_)) => {
                        tracing::debug!(?timeout, "handshake timed out");
                        None
                    }
                    None => None,
                };
                let (io, read_first, place) = {
                    let mut open = counts.lock();
                    let Some(at) = open.handshaking.iter().position(|(i, _)| *i == id) else {
                        // it made room for a newer connection as it finished
                        return;
                    };
                    open.handshaking.remove(at);
                    let Some((io, read_first)) = outcome else {
                        return;
                    };
                    open.established += 1;
                    (io, read_first, Place(counts.clone()))
                };
                let conn = Conn {
                    io,
                    read_first,
                    read_at: 0,
                    _place: place,
                };
                // the server has stopped when nobody receives: the connection just closes
                let _ = tx.send(Ok(conn)).await;
            });
        }
    });
    ReceiverStream::new(rx)
}
