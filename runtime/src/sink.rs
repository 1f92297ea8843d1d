//! Where actions go (`--sink`): JSON lines on stdout (default) or UDP datagrams, one JSON
//! object per action, the same object in both:
//! `{"step":0,"t":0.0123,"action":[...],"latency_ms":3.1,"safe":false}`
//! (`t`: seconds since the run started; `safe`: the safe action replaced the policy's).

use std::io::Write;
use std::net::UdpSocket;

#[derive(Debug, serde::Serialize)]
pub struct ActionRecord<'a> {
    pub step: u64,
    pub t: f64,
    pub action: &'a [f32],
    pub latency_ms: f64,
    pub safe: bool,
}

pub trait ActionSink: Send {
    fn emit(&mut self, rec: &ActionRecord) -> std::io::Result<()>;
}

/// JSON lines to a writer, flushed per line (a controller reads them as they come).
pub struct JsonLines<W: Write + Send> {
    out: W,
    buf: Vec<u8>,
}

impl<W: Write + Send> JsonLines<W> {
    pub fn new(out: W) -> Self {
        JsonLines {
            out,
            buf: Vec::with_capacity(256),
        }
    }
}

impl<W: Write + Send> ActionSink for JsonLines<W> {
    fn emit(&mut self, rec: &ActionRecord) -> std::io::Result<()> {
        self.buf.clear();
        serde_json::to_writer(&mut self.buf, rec)?;
        self.buf.push(b'\n');
        self.out.write_all(&self.buf)?;
        self.out.flush()
    }
}

/// One datagram per action to `addr` (e.g. 127.0.0.1:9870).
pub struct Udp {
    socket: UdpSocket,
    buf: Vec<u8>,
}

impl Udp {
    pub fn connect(addr: &str) -> std::io::Result<Udp> {
        let socket = UdpSocket::bind(if addr.starts_with('[') { "[::]:0" } else { "0.0.0.0:0" })?;
        socket.connect(addr)?;
        Ok(Udp {
            socket,
            buf: Vec::with_capacity(256),
        })
    }
}

impl ActionSink for Udp {
    fn emit(&mut self, rec: &ActionRecord) -> std::io::Result<()> {
        self.buf.clear();
        serde_json::to_writer(&mut self.buf, rec)?;
        self.socket.send(&self.buf).map(|_| ())
    }
}

/// Parse `--sink`: `stdout` or `udp:HOST:PORT`.
pub fn open(spec: &str) -> Result<Box<dyn ActionSink>, String> {
    if spec == "stdout" {
        return Ok(Box::new(JsonLines::new(std::io::stdout())));
    }
    if let Some(addr) = spec.strip_prefix("udp:") {
        return Udp::connect(addr)
            .map(|u| Box::new(u) as Box<dyn ActionSink>)
            .map_err(|e| format!("udp sink {addr}: {e}"));
    }
    Err(format!("unknown sink {spec:?}: use stdout or udp:HOST:PORT"))
}
