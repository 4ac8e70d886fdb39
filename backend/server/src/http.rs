//! The HTTP listener: hyper's connections with the limits a server on a network needs, which
//! `axum::serve` does not set — a deadline for a request's headers, a connection idle limit, and a
//! cap on open connections (past it a connection gets a 503 and is closed). Request bodies have
//! their own deadline in the router ([`crate::api::router`]).
//!
//! WebSocket upgrades leave the cap and the idle limit when they upgrade: their sessions bound
//! themselves ([`crate::ws::MAX_VIEWERS`], pings).
//!
//! Requests hyper cannot parse (a garbled request line, a bad `Content-Length`, a URI or headers
//! too long) never reach the router: hyper answers them itself with an empty 4xx. The connection's
//! stream recognises that answer on its way out and sends it with the usual error body instead, so
//! every response has one shape ([`with_error_body`]).

use std::convert::Infallible;
use std::future::Future;
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use anyhow::Result;
use axum::Router;
use axum::extract::ConnectInfo;
use hyper_util::rt::{TokioExecutor, TokioIo, TokioTimer};
use hyper_util::server::conn::auto;
use tokio::io::{AsyncRead, AsyncWrite, AsyncWriteExt, ReadBuf};
use tokio::net::TcpStream;
use tower::ServiceExt;

/// `mast3r-nav serve`'s HTTP limits.
#[derive(Debug, Clone, clap::Args)]
pub struct HttpArgs {
    /// Seconds a client has to send a request's headers.
    #[arg(long, default_value_t = 10.0, value_name = "SECONDS")]
    pub header_timeout: f64,
    /// Seconds a client has to send a request's whole body.
    #[arg(long, default_value_t = 30.0, value_name = "SECONDS")]
    pub body_timeout: f64,
    /// Seconds a connection may stay open with nothing sent either way.
    #[arg(long, default_value_t = 60.0, value_name = "SECONDS")]
    pub idle_timeout: f64,
    /// Open HTTP connections at most (WebSockets not counted once upgraded).
    #[arg(long, default_value_t = 256, value_name = "N")]
    pub max_connections: usize,
}

impl HttpArgs {
    pub fn limits(&self) -> HttpLimits {
        let seconds = |s: f64| Duration::from_secs_f64(s.clamp(0.05, 86_400.0));
        HttpLimits {
            header_timeout: seconds(self.header_timeout),
            body_timeout: seconds(self.body_timeout),
            idle_timeout: seconds(self.idle_timeout),
            max_connections: self.max_connections.max(1),
        }
    }
}

/// The limits in force.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HttpLimits {
    pub header_timeout: Duration,
    pub body_timeout: Duration,
    pub idle_timeout: Duration,
    pub max_connections: usize,
}

impl Default for HttpLimits {
    fn default() -> Self {
        HttpArgs {
            header_timeout: 10.0,
            body_timeout: 30.0,
            idle_timeout: 60.0,
            max_connections: 256,
        }
        .limits()
    }
}

/// Accepts connections on `listener` until `shutdown` completes; then lets the open ones finish
/// (for at most a few seconds).
pub async fn serve(
    listener: tokio::net::TcpListener,
    router: Router,
    limits: HttpLimits,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<()> {
    let slots = Arc::new(tokio::sync::Semaphore::new(limits.max_connections));
    let (closing, _) = tokio::sync::watch::channel(false);
    let mut connections = tokio::task::JoinSet::new();
    tokio::pin!(shutdown);
    loop {
        let (stream, peer) = tokio::select! {
            accepted = listener.accept() => match accepted {
                Ok(a) => a,
                Err(e) => {
                    // Out of file descriptors and the like: back off instead of spinning.
                    tracing::warn!("accepting a connection: {e}");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            },
            _ = &mut shutdown => break,
        };
        // Finished connections are reaped as we go.
        while connections.try_join_next().is_some() {}
        let Ok(slot) = slots.clone().try_acquire_owned() else {
            connections.spawn(refuse(stream, limits.max_connections));
            continue;
        };
        let _ = stream.set_nodelay(true);
        let router = router.clone();
        let closing = closing.subscribe();
        connections.spawn(async move {
            connection(stream, peer, router, limits, closing).await;
            drop(slot);
        });
    }
    let _ = closing.send(true);
    let drained = tokio::time::timeout(Duration::from_secs(5), async {
        while connections.join_next().await.is_some() {}
    })
    .await;
    if drained.is_err() {
        tracing::info!(
            "{} connection(s) still open at shutdown; closed",
            connections.len()
        );
        connections.abort_all();
    }
    Ok(())
}

/// A 503 with the usual error body, for a connection past the cap.
async fn refuse(mut stream: TcpStream, max: usize) {
    let body = serde_json::json!({
        "error": "unavailable",
        "reason": format!("the server has {max} connections open, its limit; try again shortly"),
    })
    .to_string();
    let response = format!(
        "HTTP/1.1 503 Service Unavailable\r\ncontent-type: application/json\r\ncontent-length: {}\r\nconnection: close\r\nretry-after: 1\r\n\r\n{body}",
        body.len()
    );
    let _ = tokio::time::timeout(Duration::from_secs(2), async {
        stream.write_all(response.as_bytes()).await?;
        stream.shutdown().await
    })
    .await;
}

async fn connection(
    stream: TcpStream,
    peer: SocketAddr,
    router: Router,
    limits: HttpLimits,
    mut closing: tokio::sync::watch::Receiver<bool>,
) {
    let started = Instant::now();
    let activity = Arc::new(AtomicU64::new(0));
    let io = TokioIo::new(Watched {
        inner: stream,
        started,
        activity: activity.clone(),
        pending: Vec::new(),
    });
    let service = hyper::service::service_fn(move |request: hyper::Request<hyper::body::Incoming>| {
        let mut request = request.map(axum::body::Body::new);
        request.extensions_mut().insert(ConnectInfo(peer));
        let router = router.clone();
        async move { Ok::<_, Infallible>(router.oneshot(request).await.unwrap_or_else(|e| match e {})) }
    });
    let mut builder = auto::Builder::new(TokioExecutor::new());
    builder
        .http1()
        .timer(TokioTimer::new())
        .header_read_timeout(limits.header_timeout);
    builder.http2().timer(TokioTimer::new());
    let conn = builder.serve_connection_with_upgrades(io, service);
    tokio::pin!(conn);
    let mut check = tokio::time::interval(limits.idle_timeout.min(Duration::from_secs(1)) / 2);
    let mut closing_sent = false;
    loop {
        tokio::select! {
            done = conn.as_mut() => {
                if let Err(e) = done {
                    tracing::debug!("connection from {peer}: {e}");
                }
                break;
            }
            _ = check.tick() => {
                let last = Duration::from_nanos(activity.load(Ordering::Relaxed));
                let idle = started.elapsed().saturating_sub(last);
                if idle >= limits.idle_timeout + limits.idle_timeout / 2 {
                    // Graceful shutdown did not close it (a request in flight that stalled).
                    break;
                }
                if idle >= limits.idle_timeout && !closing_sent {
                    conn.as_mut().graceful_shutdown();
                    closing_sent = true;
                }
            }
            changed = closing.changed(), if !closing_sent => {
                if changed.is_ok() {
                    conn.as_mut().graceful_shutdown();
                    closing_sent = true;
                }
            }
        }
    }
}

/// A stream that notes when bytes last went either way (nanoseconds since `started`) and gives
/// hyper's own error answers the usual body.
struct Watched {
    inner: TcpStream,
    started: Instant,
    activity: Arc<AtomicU64>,
    /// A rewritten answer still to be sent.
    pending: Vec<u8>,
}

impl Watched {
    fn touch(&self) {
        let nanos = u64::try_from(self.started.elapsed().as_nanos()).unwrap_or(u64::MAX);
        self.activity.store(nanos, Ordering::Relaxed);
    }

    /// When `data` is hyper's empty error answer, takes it whole and sends the rewritten one in its
    /// place ([`with_error_body`]); `None` for anything else.
    fn rewrite(&mut self, cx: &mut Context<'_>, data: &[u8]) -> Option<Poll<std::io::Result<usize>>> {
        self.pending = with_error_body(data)?;
        Some(match self.drain(cx) {
            Poll::Ready(Err(e)) => Poll::Ready(Err(e)),
            _ => Poll::Ready(Ok(data.len())),
        })
    }

    /// Sends what is pending; `Ready(Ok)` once nothing is.
    fn drain(&mut self, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        while !self.pending.is_empty() {
            match Pin::new(&mut self.inner).poll_write(cx, &self.pending) {
                Poll::Ready(Ok(0)) => return Poll::Ready(Err(std::io::ErrorKind::WriteZero.into())),
                Poll::Ready(Ok(n)) => {
                    self.pending.drain(..n);
                    self.touch();
                }
                Poll::Ready(Err(e)) => return Poll::Ready(Err(e)),
                Poll::Pending => return Poll::Pending,
            }
        }
        Poll::Ready(Ok(()))
    }
}

/// hyper's answer to a request it could not parse (`HTTP/1.1 4xx …`, `content-length: 0`, no
/// body) rewritten with an [`mnav_protocol::api::ApiErrorBody`]; `None` for anything else. The
/// router never sends an error without a body ([`crate::api::error::error_shape`]), so such an answer can
/// only be hyper's.
pub fn with_error_body(written: &[u8]) -> Option<Vec<u8>> {
    if written.len() > 1024 || !written.ends_with(b"\r\n\r\n") {
        return None;
    }
    let head = std::str::from_utf8(written).ok()?;
    let status_line = head.lines().next()?;
    let code: u16 = status_line.strip_prefix("HTTP/1.1 ")?.get(..3)?.parse().ok()?;
    let status = axum::http::StatusCode::from_u16(code).ok()?;
    let empty = head.lines().any(|l| l.eq_ignore_ascii_case("content-length: 0"));
    if !(status.is_client_error() || status.is_server_error()) || !empty {
        return None;
    }
    let body = serde_json::json!({
        "error": crate::api::error::code(status),
        "reason": format!(
            "malformed request: {} (the server could not parse it as HTTP/1.1)",
            status.canonical_reason().unwrap_or("error").to_lowercase()
        ),
    })
    .to_string();
    Some(
        format!(
            "{status_line}\r\ncontent-type: application/json\r\ncontent-length: {}\r\nconnection: close\r\n\r\n{body}",
            body.len()
        )
        .into_bytes(),
    )
}

impl AsyncRead for Watched {
    fn poll_read(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<std::io::Result<()>> {
        let this = self.get_mut();
        let before = buf.filled().len();
        let polled = Pin::new(&mut this.inner).poll_read(cx, buf);
        if buf.filled().len() > before {
            this.touch();
        }
        polled
    }
}

impl AsyncWrite for Watched {
    fn poll_write(self: Pin<&mut Self>, cx: &mut Context<'_>, data: &[u8]) -> Poll<std::io::Result<usize>> {
        let this = self.get_mut();
        match this.drain(cx) {
            Poll::Ready(Ok(())) => {}
            Poll::Ready(Err(e)) => return Poll::Ready(Err(e)),
            Poll::Pending => return Poll::Pending,
        }
        if let Some(taken) = this.rewrite(cx, data) {
            return taken;
        }
        let polled = Pin::new(&mut this.inner).poll_write(cx, data);
        if matches!(polled, Poll::Ready(Ok(n)) if n > 0) {
            this.touch();
        }
        polled
    }

    fn poll_flush(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        let this = self.get_mut();
        match this.drain(cx) {
            Poll::Ready(Ok(())) => Pin::new(&mut this.inner).poll_flush(cx),
            other => other,
        }
    }

    fn poll_shutdown(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        let this = self.get_mut();
        match this.drain(cx) {
            Poll::Ready(Ok(())) => Pin::new(&mut this.inner).poll_shutdown(cx),
            other => other,
        }
    }

    fn poll_write_vectored(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[std::io::IoSlice<'_>],
    ) -> Poll<std::io::Result<usize>> {
        let this = self.get_mut();
        match this.drain(cx) {
            Poll::Ready(Ok(())) => {}
            Poll::Ready(Err(e)) => return Poll::Ready(Err(e)),
            Poll::Pending => return Poll::Pending,
        }
        let total: usize = bufs.iter().map(|b| b.len()).sum();
        if total <= 1024 {
            let joined: Vec<u8> = bufs.iter().flat_map(|b| b.iter().copied()).collect();
            if let Some(taken) = this.rewrite(cx, &joined) {
                return taken;
            }
        }
        let polled = Pin::new(&mut this.inner).poll_write_vectored(cx, bufs);
        if matches!(polled, Poll::Ready(Ok(n)) if n > 0) {
            this.touch();
        }
        polled
    }

    fn is_write_vectored(&self) -> bool {
        self.inner.is_write_vectored()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hypers_empty_error_answers_get_the_error_body() {
        let hyper = b"HTTP/1.1 400 Bad Request\r\nconnection: close\r\ncontent-length: 0\r\ndate: Fri, 18 Dec 2026 18:03:49 GMT\r\n\r\n";
        let rewritten = String::from_utf8(with_error_body(hyper).unwrap()).unwrap();
        assert!(
            rewritten.starts_with("HTTP/1.1 400 Bad Request\r\n"),
            "{rewritten}"
        );
        let (head, body) = rewritten.split_once("\r\n\r\n").unwrap();
        assert!(
            head.contains(&format!("content-length: {}", body.len())),
            "{head}"
        );
        let body: serde_json::Value = serde_json::from_str(body).unwrap();
        assert_eq!(body["error"], "bad_request");
        let long = b"HTTP/1.1 414 URI Too Long\r\ncontent-length: 0\r\n\r\n";
        let rewritten = String::from_utf8(with_error_body(long).unwrap()).unwrap();
        assert!(rewritten.contains("\"error\":\"too_large\""), "{rewritten}");
        // Anything else passes untouched: answers with bodies, successes, partial heads.
        for other in [
            &b"HTTP/1.1 200 OK\r\ncontent-length: 0\r\n\r\n"[..],
            b"HTTP/1.1 404 Not Found\r\ncontent-length: 20\r\n\r\n",
            b"HTTP/1.1 400 Bad Request\r\ncontent-length: 0\r\n",
            b"{\"error\":\"x\"}",
        ] {
            assert_eq!(with_error_body(other), None, "{}", String::from_utf8_lossy(other));
        }
    }
}
