//! What the server benchmarks share (`bench_cmd`, `bench_abort`): a small HTTP/1.1 client for the
//! server's JSON routes over loopback, and the percentile of a sample.
use anyhow::Context;
use serde_json::Value;
use tokio::io::{AsyncReadExt, AsyncWriteExt};

pub(super) fn percentile(v: &mut [f64], p: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let i = ((p / 100.0) * (v.len() - 1) as f64).round() as usize;
    v[i.min(v.len() - 1)]
}

/// A keep-alive HTTP/1.1 client for JSON bodies with Content-Length (what axum sends here).
pub(super) struct Client {
    s: tokio::net::TcpStream,
    buf: Vec<u8>,
}

impl Client {
    pub(super) async fn connect(addr: &str) -> anyhow::Result<Self> {
        let s = tokio::net::TcpStream::connect(addr).await?;
        Self::of(s)
    }

    /// Connects from the local address `from` (any of 127/8 on loopback).
    pub(super) async fn connect_from(
        server: std::net::SocketAddr,
        from: std::net::IpAddr,
    ) -> anyhow::Result<Self> {
        let sock = tokio::net::TcpSocket::new_v4()?;
        sock.bind(std::net::SocketAddr::new(from, 0))?;
        Self::of(sock.connect(server).await?)
    }

    fn of(s: tokio::net::TcpStream) -> anyhow::Result<Self> {
        s.set_nodelay(true)?;
        Ok(Client {
            s,
            buf: Vec::with_capacity(64 * 1024),
        })
    }

    pub(super) async fn call(
        &mut self,
        method: &str,
        path: &str,
        cookie: Option<&str>,
        body: Option<Value>,
    ) -> anyhow::Result<(u16, Value)> {
        let (status, _, body) = self.request(method, path, cookie, body).await?;
        Ok((status, serde_json::from_slice(&body).unwrap_or(Value::Null)))
    }

    pub(super) async fn call_full(
        &mut self,
        method: &str,
        path: &str,
        cookie: Option<&str>,
        body: Option<Value>,
    ) -> anyhow::Result<(u16, Option<String>)> {
        let (status, set_cookie, _) = self.request(method, path, cookie, body).await?;
        Ok((status, set_cookie))
    }

    async fn request(
        &mut self,
        method: &str,
        path: &str,
        cookie: Option<&str>,
        body: Option<Value>,
    ) -> anyhow::Result<(u16, Option<String>, Vec<u8>)> {
        let body = body.map(|b| b.to_string()).unwrap_or_default();
        let mut req = format!("{method} {path} HTTP/1.1\r\nHost: bench\r\nContent-Length: {}\r\nContent-Type: application/json\r\n", body.len());
        if let Some(c) = cookie {
            req.push_str(&format!("Cookie: {c}\r\n"));
        }
        req.push_str("\r\n");
        req.push_str(&body);
        self.s.write_all(req.as_bytes()).await?;
        self.buf.clear();
        let mut chunk = [0u8; 16384];
        loop {
            if let Some(split) = self.buf.windows(4).position(|w| w == b"\r\n\r\n") {
                let head = String::from_utf8_lossy(&self.buf[..split]).to_string();
                let mut lines = head.lines();
                let status: u16 = lines
                    .next()
                    .and_then(|l| l.split(' ').nth(1))
                    .and_then(|c| c.parse().ok())
                    .context("status")?;
                let mut len = 0usize;
                let mut set_cookie = None;
                for l in lines {
                    if let Some((k, v)) = l.split_once(':') {
                        match k.trim().to_ascii_lowercase().as_str() {
                            "content-length" => len = v.trim().parse()?,
                            "set-cookie" => {
                                set_cookie = v.trim().split(';').next().map(str::to_string)
                            }
                            _ => {}
                        }
                    }
                }
                while self.buf.len() < split + 4 + len {
                    let n = self.s.read(&mut chunk).await?;
                    anyhow::ensure!(n > 0, "connection closed");
                    self.buf.extend_from_slice(&chunk[..n]);
                }
                return Ok((
                    status,
                    set_cookie,
                    self.buf[split + 4..split + 4 + len].to_vec(),
                ));
            }
            let n = self.s.read(&mut chunk).await?;
            anyhow::ensure!(n > 0, "connection closed");
            self.buf.extend_from_slice(&chunk[..n]);
        }
    }
}
