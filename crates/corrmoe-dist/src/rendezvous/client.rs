//! A rank's blocking connection to the store.

use std::io;
use std::net::{IpAddr, Ipv4Addr, TcpStream, ToSocketAddrs};
use std::time::{Duration, Instant};

use super::wire::{
    HELLO, OP_CREATE, OP_GET, OP_SET, OP_WAIT, Reader, put_bytes, read_frame, write_frame,
};
use crate::error::{DistError, Secs};

/// How long a request that does not wait may take to be answered.
const ANSWER_SLACK: Duration = Duration::from_secs(30);

/// A blocking connection to the store. Every call has a deadline.
pub struct StoreClient {
    stream: TcpStream,
    pub(super) addr: String,
    rank: usize,
}

impl StoreClient {
    /// Connects to the store at `addr` (`host:port`), retrying refused or unresolvable
    /// addresses until `timeout` has passed: rank 0 may not be listening yet.
    pub fn connect(addr: &str, rank: usize, timeout: Duration) -> Result<Self, DistError> {
        let deadline = Instant::now() + timeout;
        let mut pause = Duration::from_millis(20);
        loop {
            let last = match try_connect(addr, deadline) {
                Ok(stream) => {
                    let mut client = StoreClient {
                        stream,
                        addr: addr.to_string(),
                        rank,
                    };
                    match client.hello() {
                        Ok(()) => return Ok(client),
                        Err(e) => e.to_string(),
                    }
                }
                Err(e) => e.to_string(),
            };
            let now = Instant::now();
            if now >= deadline {
                return Err(DistError::Connect {
                    addr: addr.to_string(),
                    rank,
                    timeout: Secs(timeout),
                    last,
                });
            }
            std::thread::sleep(pause.min(deadline - now));
            pause = (pause * 2).min(Duration::from_millis(500));
        }
    }

    fn hello(&mut self) -> io::Result<()> {
        self.stream.set_read_timeout(Some(Duration::from_secs(5)))?;
        write_frame(&mut self.stream, HELLO)?;
        let reply = read_frame(&mut self.stream)?;
        if reply != HELLO {
            return Err(io::Error::new(
                io::ErrorKind::InvalidData,
                "something else listens there (not a corrmoe store)",
            ));
        }
        Ok(())
    }

    pub(super) fn local_ip(&self) -> IpAddr {
        self.stream
            .local_addr()
            .map(|a| a.ip())
            .unwrap_or(IpAddr::V4(Ipv4Addr::LOCALHOST))
    }

    pub fn set(&mut self, key: &str, value: &[u8]) -> Result<(), DistError> {
        let mut req = vec![OP_SET];
        put_bytes(&mut req, key.as_bytes());
        put_bytes(&mut req, value);
        let reply = self.call(&req, Duration::ZERO, &format!("set {key:?}"))?;
        self.expect(reply.first() == Some(&0), &format!("set {key:?}"))
    }

    /// `key`'s value, waiting up to `timeout` for it to be set.
    pub fn get(&mut self, key: &str, timeout: Duration) -> Result<Vec<u8>, DistError> {
        let mut req = vec![OP_GET];
        put_bytes(&mut req, key.as_bytes());
        req.extend_from_slice(&millis(timeout).to_le_bytes());
        let what = format!("get {key:?}");
        let reply = self.call(&req, timeout, &what)?;
        let mut r = Reader(&reply);
        match r.u8() {
            Some(0) => match r.bytes() {
                Some(v) => Ok(v.to_vec()),
                None => Err(self.garbled(&what)),
            },
            Some(1) => Err(DistError::KeyTimeout {
                addr: self.addr.clone(),
                rank: self.rank,
                key: key.to_string(),
                timeout: Secs(timeout),
            }),
            _ => Err(self.garbled(&what)),
        }
    }

    /// Waits for all `keys`; `Ok(Err(missing))` lists the positions of those still unset.
    pub(super) fn wait(
        &mut self,
        keys: &[String],
        timeout: Duration,
    ) -> Result<Result<(), Vec<usize>>, DistError> {
        let mut req = vec![OP_WAIT];
        req.extend_from_slice(&(keys.len() as u32).to_le_bytes());
        keys.iter().for_each(|k| put_bytes(&mut req, k.as_bytes()));
        req.extend_from_slice(&millis(timeout).to_le_bytes());
        let reply = self.call(&req, timeout, "wait")?;
        let mut r = Reader(&reply);
        match r.u8() {
            Some(0) => Ok(Ok(())),
            Some(1) => {
                let n = r.u32().ok_or_else(|| self.garbled("wait"))?;
                let missing = (0..n)
                    .map(|_| r.u32().map(|i| i as usize))
                    .collect::<Option<Vec<_>>>()
                    .ok_or_else(|| self.garbled("wait"))?;
                Ok(Err(missing))
            }
            _ => Err(self.garbled("wait")),
        }
    }

    /// Sets `key` unless it exists; returns the existing value if it does.
    pub(super) fn create(&mut self, key: &str, value: &[u8]) -> Result<Option<Vec<u8>>, DistError> {
        let mut req = vec![OP_CREATE];
        put_bytes(&mut req, key.as_bytes());
        put_bytes(&mut req, value);
        let what = format!("create {key:?}");
        let reply = self.call(&req, Duration::ZERO, &what)?;
        let mut r = Reader(&reply);
        match r.u8() {
            Some(0) => Ok(None),
            Some(1) => r
                .bytes()
                .map(|v| Some(v.to_vec()))
                .ok_or_else(|| self.garbled(&what)),
            _ => Err(self.garbled(&what)),
        }
    }

    /// One request and its reply; the server may take `waits` to answer.
    fn call(&mut self, request: &[u8], waits: Duration, what: &str) -> Result<Vec<u8>, DistError> {
        let io_err = |e: io::Error| DistError::Store {
            addr: self.addr.clone(),
            rank: self.rank,
            what: match e.kind() {
                io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut => {
                    format!("{what}: the store did not answer (is rank 0 alive?)")
                }
                io::ErrorKind::UnexpectedEof => {
                    format!("{what}: the store closed the connection (did rank 0 exit?)")
                }
                _ => format!("{what}: {e}"),
            },
        };
        let budget = waits + ANSWER_SLACK;
        self.stream
            .set_read_timeout(Some(budget))
            .and_then(|_| self.stream.set_write_timeout(Some(ANSWER_SLACK)))
            .map_err(io_err)?;
        write_frame(&mut self.stream, request).map_err(io_err)?;
        read_frame(&mut self.stream).map_err(io_err)
    }

    fn expect(&self, ok: bool, what: &str) -> Result<(), DistError> {
        if ok { Ok(()) } else { Err(self.garbled(what)) }
    }

    fn garbled(&self, what: &str) -> DistError {
        DistError::Store {
            addr: self.addr.clone(),
            rank: self.rank,
            what: format!("{what}: the store sent a malformed reply"),
        }
    }
}

fn try_connect(addr: &str, deadline: Instant) -> io::Result<TcpStream> {
    let mut last = io::Error::new(io::ErrorKind::NotFound, "resolves to no address");
    for candidate in addr.to_socket_addrs()? {
        let left = deadline
            .saturating_duration_since(Instant::now())
            .clamp(Duration::from_millis(10), Duration::from_secs(2));
        match TcpStream::connect_timeout(&candidate, left) {
            Ok(stream) => {
                stream.set_nodelay(true)?;
                return Ok(stream);
            }
            Err(e) => last = e,
        }
    }
    Err(last)
}

fn millis(d: Duration) -> u64 {
    d.as_millis().min(u64::MAX as u128) as u64
}
