//! Where the workers meet: rank 0 hosts a small key-value store over TCP, every rank (rank 0
//! included) talks to it through a blocking client. The store carries what the ranks must agree
//! on before any collective exists: who arrived, the NCCL unique id, the CPU ring's addresses,
//! barriers.
//!
//! The server runs a single-threaded tokio runtime on its own thread, so a rank blocked waiting
//! for a key never stops the store from serving the others. The client is plain blocking
//! `std::net` with a deadline on every call, which is what the synchronous training loop wants.

use std::collections::HashMap;
use std::io::{self, Read, Write};
use std::net::{IpAddr, Ipv4Addr, Ipv6Addr, SocketAddr, TcpStream, ToSocketAddrs};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::sync::{Notify, oneshot};

use crate::error::{DistError, Secs};
use crate::ranks::{LaunchPlan, WorkerRank, endpoint};

/// Sent first on every connection, so a stranger on the port (another job's store) is told
/// apart from ours instead of answering garbage.
const HELLO: &[u8] = b"corrmoe-store/1";
/// Largest request or reply; the store only carries ids, addresses and small blobs.
const MAX_FRAME: usize = 64 << 20;
/// How long a request that does not wait may take to be answered.
const ANSWER_SLACK: Duration = Duration::from_secs(30);

const OP_SET: u8 = 1;
const OP_GET: u8 = 2;
const OP_WAIT: u8 = 3;
const OP_CREATE: u8 = 4;

/// Where to meet and who this rank is.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RendezvousConfig {
    pub master_addr: String,
    pub master_port: u16,
    pub rank: usize,
    pub world_size: usize,
    /// How long to wait for the other ranks, at joining and at every barrier or get
    /// (`dist.rendezvous_timeout_s`).
    pub timeout: Duration,
}

impl RendezvousConfig {
    /// The rendezvous of `worker` under `plan`.
    pub fn for_worker(plan: &LaunchPlan, worker: &WorkerRank, timeout: Duration) -> Self {
        RendezvousConfig {
            master_addr: plan.master_addr.clone(),
            master_port: plan.master_port,
            rank: worker.rank,
            world_size: worker.world_size,
            timeout,
        }
    }

    fn endpoint(&self) -> String {
        endpoint(&self.master_addr, self.master_port)
    }
}

/// A rank's membership of the group: its store connection (and, on rank 0, the store itself).
///
/// Keep it alive as long as any rank may still use the store: the collectives take it over for
/// that reason. Dropping it says goodbye; rank 0 waits briefly for everyone's goodbye before it
/// stops the store, so a slower rank's last request is still answered.
pub struct Rendezvous {
    config: RendezvousConfig,
    client: StoreClient,
    server: Option<StoreServer>,
    barriers: HashMap<String, u64>,
    /// The group failed: leave without waiting for the others' goodbyes.
    abandoned: bool,
}

impl std::fmt::Debug for Rendezvous {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Rendezvous")
            .field("addr", &self.client.addr)
            .field("rank", &self.config.rank)
            .field("world_size", &self.config.world_size)
            .finish()
    }
}

impl Rendezvous {
    /// Joins the group: rank 0 first starts the store on the master port, every rank connects
    /// (retrying until the deadline, as rank 0 may start last), announces itself and waits for
    /// all `world_size` ranks. Fails naming the ranks that did not arrive.
    pub fn join(config: RendezvousConfig) -> Result<Self, DistError> {
        let server = if config.rank == 0 {
            Some(StoreServer::bind(listen_addr(&config)?)?)
        } else {
            None
        };
        Self::join_inner(config, server)
    }

    /// Rank 0's [`join`](Self::join) with a store already bound, e.g. on port 0 so that tests
    /// run in parallel: give the other ranks `server.local_addr()`'s port.
    pub fn join_hosting(server: StoreServer, config: RendezvousConfig) -> Result<Self, DistError> {
        if config.rank != 0 {
            return Err(DistError::Store {
                addr: config.endpoint(),
                rank: config.rank,
                what: "only rank 0 hosts the store".into(),
            });
        }
        Self::join_inner(config, Some(server))
    }

    fn join_inner(
        config: RendezvousConfig,
        server: Option<StoreServer>,
    ) -> Result<Self, DistError> {
        let start = Instant::now();
        let (rank, world) = (config.rank, config.world_size);
        let addr = config.endpoint();
        if rank >= world {
            return Err(DistError::Store {
                addr,
                rank,
                what: format!("rank {rank} is outside the world of {world}"),
            });
        }
        let mut client = StoreClient::connect(&addr, rank, config.timeout)?;
        let me = format!("{world} {}", client.local_ip());
        if let Some(first) = client.create(&rank_key(rank), me.as_bytes())? {
            return Err(DistError::Store {
                addr,
                rank,
                what: format!(
                    "rank {rank} joined twice (first from {}); check RANK/SLURM_PROCID",
                    String::from_utf8_lossy(&first)
                ),
            });
        }
        let keys: Vec<String> = (0..world).map(rank_key).collect();
        let left = config.timeout.saturating_sub(start.elapsed());
        if let Err(missing) = client.wait(&keys, left)? {
            return Err(DistError::Missing {
                what: "rendezvous".into(),
                addr,
                missing,
                timeout: Secs(config.timeout),
            });
        }
        for (other, key) in keys.iter().enumerate() {
            let seen = client.get(key, config.timeout)?;
            let seen = String::from_utf8_lossy(&seen);
            let theirs = seen.split(' ').next().unwrap_or("");
            if theirs != world.to_string() {
                return Err(DistError::Store {
                    addr,
                    rank,
                    what: format!(
                        "rank {other} was started with a world of {theirs}, this rank with {world}"
                    ),
                });
            }
        }
        Ok(Rendezvous {
            config,
            client,
            server,
            barriers: HashMap::new(),
            abandoned: false,
        })
    }

    pub fn rank(&self) -> usize {
        self.config.rank
    }

    pub fn world_size(&self) -> usize {
        self.config.world_size
    }

    /// `host:port` of the store.
    pub fn addr(&self) -> &str {
        &self.client.addr
    }

    /// Marks the group as failed (a collective broke): dropping this no longer waits for the
    /// other ranks to say goodbye, so a worker whose peer died exits at once.
    pub fn abandon(&mut self) {
        self.abandoned = true;
    }

    /// The rendezvous timeout.
    pub fn timeout(&self) -> Duration {
        self.config.timeout
    }

    /// This host's address as the store sees it: the interface other ranks can reach.
    pub fn local_ip(&self) -> IpAddr {
        self.client.local_ip()
    }

    pub fn set(&mut self, key: &str, value: &[u8]) -> Result<(), DistError> {
        self.client.set(key, value)
    }

    /// The value of `key`, waiting up to the rendezvous timeout for some rank to set it.
    pub fn get(&mut self, key: &str) -> Result<Vec<u8>, DistError> {
        self.client.get(key, self.config.timeout)
    }

    /// Returns once every rank has reached the barrier called `name` (the n-th call with a name
    /// meets every rank's n-th call); otherwise fails naming the ranks that did not.
    pub fn barrier(&mut self, name: &str) -> Result<(), DistError> {
        let round = self.barriers.entry(name.to_string()).or_insert(0);
        let prefix = format!("barrier/{name}/{round}/");
        *round += 1;
        self.client
            .set(&format!("{prefix}{}", self.config.rank), b"")?;
        let keys: Vec<String> = (0..self.config.world_size)
            .map(|r| format!("{prefix}{r}"))
            .collect();
        match self.client.wait(&keys, self.config.timeout)? {
            Ok(()) => Ok(()),
            Err(missing) => Err(DistError::Missing {
                what: format!("barrier {name:?}"),
                addr: self.client.addr.clone(),
                missing,
                timeout: Secs(self.config.timeout),
            }),
        }
    }

    /// Shares a blob (the NCCL unique id, say) from `root`: the root passes `Some(bytes)`, the
    /// others `None`, and everyone gets the root's bytes.
    pub fn share(
        &mut self,
        key: &str,
        root: usize,
        value: Option<Vec<u8>>,
    ) -> Result<Vec<u8>, DistError> {
        let key = format!("share/{key}");
        if self.config.rank == root {
            let value = value.ok_or_else(|| DistError::Store {
                addr: self.client.addr.clone(),
                rank: root,
                what: format!("the root of {key:?} has nothing to share"),
            })?;
            self.client.set(&key, &value)?;
            Ok(value)
        } else {
            self.get(&key)
        }
    }
}

impl Drop for Rendezvous {
    fn drop(&mut self) {
        let rank = self.config.rank;
        let _ = self.client.set(&format!("left/{rank}"), b"");
        if self.server.is_some() && !self.abandoned {
            let keys: Vec<String> = (0..self.config.world_size)
                .map(|r| format!("left/{r}"))
                .collect();
            let grace = self.config.timeout.min(Duration::from_secs(10));
            let _ = self.client.wait(&keys, grace);
        }
    }
}

fn rank_key(rank: usize) -> String {
    format!("rdzv/rank/{rank}")
}

/// Rank 0 listens on loopback for a loopback master, else on every interface (the master name
/// may be a hostname that other nodes resolve to this host's address).
fn listen_addr(config: &RendezvousConfig) -> Result<SocketAddr, DistError> {
    let endpoint = config.endpoint();
    let resolved = endpoint
        .to_socket_addrs()
        .map_err(|source| DistError::Bind {
            addr: endpoint.clone(),
            source,
        })?
        .next()
        .ok_or_else(|| DistError::Bind {
            addr: endpoint.clone(),
            source: io::Error::new(io::ErrorKind::NotFound, "resolves to no address"),
        })?;
    Ok(match resolved.ip() {
        ip if ip.is_loopback() => resolved,
        IpAddr::V4(_) => SocketAddr::new(IpAddr::V4(Ipv4Addr::UNSPECIFIED), config.master_port),
        IpAddr::V6(_) => SocketAddr::new(IpAddr::V6(Ipv6Addr::UNSPECIFIED), config.master_port),
    })
}

/// The store, served from a thread of its own until dropped.
pub struct StoreServer {
    addr: SocketAddr,
    stop: Option<oneshot::Sender<()>>,
    thread: Option<JoinHandle<()>>,
}

impl std::fmt::Debug for StoreServer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StoreServer")
            .field("addr", &self.addr)
            .finish()
    }
}

impl StoreServer {
    /// Listens on `addr` (port 0 picks a free port; see [`local_addr`](Self::local_addr)).
    /// `SO_REUSEADDR` is set so a restarted rank 0 gets its port back at once.
    pub fn bind(addr: SocketAddr) -> Result<Self, DistError> {
        let bind_err = |source| DistError::Bind {
            addr: addr.to_string(),
            source,
        };
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .map_err(bind_err)?;
        let listener = runtime
            .block_on(async {
                let socket = match addr {
                    SocketAddr::V4(_) => tokio::net::TcpSocket::new_v4()?,
                    SocketAddr::V6(_) => tokio::net::TcpSocket::new_v6()?,
                };
                socket.set_reuseaddr(true)?;
                socket.bind(addr)?;
                socket.listen(1024)
            })
            .map_err(bind_err)?;
        let local = listener.local_addr().map_err(bind_err)?;
        let (stop, stopped) = oneshot::channel();
        let thread = std::thread::Builder::new()
            .name("corrmoe-store".into())
            .spawn(move || runtime.block_on(serve(listener, stopped)))
            .map_err(bind_err)?;
        Ok(StoreServer {
            addr: local,
            stop: Some(stop),
            thread: Some(thread),
        })
    }

    /// The address actually bound.
    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }
}

impl Drop for StoreServer {
    fn drop(&mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

#[derive(Default)]
struct Shared {
    map: Mutex<HashMap<String, Vec<u8>>>,
    changed: Notify,
}

async fn serve(listener: tokio::net::TcpListener, mut stopped: oneshot::Receiver<()>) {
    let shared = Arc::new(Shared::default());
    loop {
        tokio::select! {
            _ = &mut stopped => break,
            accepted = listener.accept() => match accepted {
                Ok((socket, _)) => {
                    let _ = socket.set_nodelay(true);
                    tokio::spawn(connection(socket, shared.clone()));
                }
                // Out of file descriptors and the like: back off instead of spinning.
                Err(_) => tokio::time::sleep(Duration::from_millis(20)).await,
            },
        }
    }
}

/// One client's requests, answered in order.
async fn connection(mut socket: tokio::net::TcpStream, shared: Arc<Shared>) {
    match read_frame_async(&mut socket).await {
        Ok(hello) if hello == HELLO => {}
        _ => return,
    }
    if write_frame_async(&mut socket, HELLO).await.is_err() {
        return;
    }
    while let Ok(request) = read_frame_async(&mut socket).await {
        let reply = match answer(&shared, &request).await {
            Some(reply) => reply,
            None => return, // malformed: drop the connection, the client reports it
        };
        if write_frame_async(&mut socket, &reply).await.is_err() {
            return;
        }
    }
}

async fn answer(shared: &Shared, request: &[u8]) -> Option<Vec<u8>> {
    let mut r = Reader(request);
    match r.u8()? {
        OP_SET => {
            let key = r.string()?;
            let value = r.bytes()?.to_vec();
            shared.map.lock().ok()?.insert(key, value);
            shared.changed.notify_waiters();
            Some(vec![0])
        }
        OP_CREATE => {
            let key = r.string()?;
            let value = r.bytes()?.to_vec();
            let existing = {
                let mut map = shared.map.lock().ok()?;
                match map.get(&key) {
                    Some(v) => Some(v.clone()),
                    None => {
                        map.insert(key, value);
                        None
                    }
                }
            };
            match existing {
                Some(v) => {
                    let mut out = vec![1];
                    put_bytes(&mut out, &v);
                    Some(out)
                }
                None => {
                    shared.changed.notify_waiters();
                    Some(vec![0])
                }
            }
        }
        OP_GET => {
            let key = r.string()?;
            let deadline = tokio::time::Instant::now() + Duration::from_millis(r.u64()?);
            let found = wait_for(shared, deadline, |map| map.get(&key).cloned()).await?;
            Some(match found {
                Some(v) => {
                    let mut out = vec![0];
                    put_bytes(&mut out, &v);
                    out
                }
                None => vec![1],
            })
        }
        OP_WAIT => {
            let n = r.u32()? as usize;
            let keys = (0..n).map(|_| r.string()).collect::<Option<Vec<_>>>()?;
            let deadline = tokio::time::Instant::now() + Duration::from_millis(r.u64()?);
            let all = |map: &HashMap<String, Vec<u8>>| keys.iter().all(|k| map.contains_key(k));
            let done = wait_for(shared, deadline, |map| all(map).then_some(())).await?;
            Some(match done {
                Some(()) => vec![0],
                None => {
                    let map = shared.map.lock().ok()?;
                    let mut out = vec![1];
                    let missing: Vec<u32> = (0..keys.len() as u32)
                        .filter(|&i| !map.contains_key(&keys[i as usize]))
                        .collect();
                    out.extend_from_slice(&(missing.len() as u32).to_le_bytes());
                    missing
                        .iter()
                        .for_each(|i| out.extend_from_slice(&i.to_le_bytes()));
                    out
                }
            })
        }
        _ => None,
    }
}

/// Re-evaluates `check` on every change of the map until it yields or the deadline passes.
/// `Some(None)` is a timeout; `None` a poisoned lock.
async fn wait_for<T>(
    shared: &Shared,
    deadline: tokio::time::Instant,
    check: impl Fn(&HashMap<String, Vec<u8>>) -> Option<T>,
) -> Option<Option<T>> {
    loop {
        // Registered before the check, so a set between check and await is not missed.
        let changed = shared.changed.notified();
        let mut changed = std::pin::pin!(changed);
        changed.as_mut().enable();
        if let Some(found) = check(&*shared.map.lock().ok()?) {
            return Some(Some(found));
        }
        if tokio::time::timeout_at(deadline, changed).await.is_err() {
            return Some(check(&*shared.map.lock().ok()?));
        }
    }
}

async fn read_frame_async(socket: &mut tokio::net::TcpStream) -> io::Result<Vec<u8>> {
    let mut len = [0u8; 4];
    socket.read_exact(&mut len).await?;
    let len = u32::from_le_bytes(len) as usize;
    if len > MAX_FRAME {
        return Err(io::Error::new(
            io::ErrorKind::InvalidData,
            "frame too large",
        ));
    }
    let mut body = vec![0u8; len];
    socket.read_exact(&mut body).await?;
    Ok(body)
}

async fn write_frame_async(socket: &mut tokio::net::TcpStream, body: &[u8]) -> io::Result<()> {
    let mut frame = Vec::with_capacity(4 + body.len());
    frame.extend_from_slice(&(body.len() as u32).to_le_bytes());
    frame.extend_from_slice(body);
    socket.write_all(&frame).await
}

/// A blocking connection to the store. Every call has a deadline.
pub struct StoreClient {
    stream: TcpStream,
    addr: String,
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

    fn local_ip(&self) -> IpAddr {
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
    fn wait(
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
    fn create(&mut self, key: &str, value: &[u8]) -> Result<Option<Vec<u8>>, DistError> {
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

fn read_frame(stream: &mut TcpStream) -> io::Result<Vec<u8>> {
    let mut len = [0u8; 4];
    stream.read_exact(&mut len)?;
    let len = u32::from_le_bytes(len) as usize;
    if len > MAX_FRAME {
        return Err(io::Error::new(
            io::ErrorKind::InvalidData,
            "frame too large",
        ));
    }
    let mut body = vec![0u8; len];
    stream.read_exact(&mut body)?;
    Ok(body)
}

fn write_frame(stream: &mut TcpStream, body: &[u8]) -> io::Result<()> {
    let mut frame = Vec::with_capacity(4 + body.len());
    frame.extend_from_slice(&(body.len() as u32).to_le_bytes());
    frame.extend_from_slice(body);
    stream.write_all(&frame)
}

fn put_bytes(out: &mut Vec<u8>, bytes: &[u8]) {
    out.extend_from_slice(&(bytes.len() as u32).to_le_bytes());
    out.extend_from_slice(bytes);
}

/// Reads the little-endian fields of a request or reply; `None` when it runs short.
struct Reader<'a>(&'a [u8]);

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Option<&'a [u8]> {
        if self.0.len() < n {
            return None;
        }
        let (head, rest) = self.0.split_at(n);
        self.0 = rest;
        Some(head)
    }
    fn u8(&mut self) -> Option<u8> {
        self.take(1).map(|b| b[0])
    }
    fn u32(&mut self) -> Option<u32> {
        self.take(4)
            .map(|b| u32::from_le_bytes(b.try_into().unwrap()))
    }
    fn u64(&mut self) -> Option<u64> {
        self.take(8)
            .map(|b| u64::from_le_bytes(b.try_into().unwrap()))
    }
    fn bytes(&mut self) -> Option<&'a [u8]> {
        let n = self.u32()? as usize;
        self.take(n)
    }
    fn string(&mut self) -> Option<String> {
        self.bytes()
            .and_then(|b| std::str::from_utf8(b).ok())
            .map(str::to_string)
    }
}

/// Tests: `f` on `world` ranks (threads) met at a store on a free loopback port.
#[cfg(test)]
pub(crate) fn on_threads<T: Send + 'static>(
    world: usize,
    timeout: Duration,
    f: impl Fn(Rendezvous) -> T + Send + Sync + 'static,
) -> Vec<T> {
    let server = StoreServer::bind("127.0.0.1:0".parse().unwrap()).unwrap();
    let port = server.local_addr().port();
    let mut server = Some(server);
    let f = std::sync::Arc::new(f);
    let threads: Vec<_> = (0..world)
        .map(|rank| {
            let (f, server) = (f.clone(), if rank == 0 { server.take() } else { None });
            std::thread::spawn(move || {
                let config = RendezvousConfig {
                    master_addr: "127.0.0.1".into(),
                    master_port: port,
                    rank,
                    world_size: world,
                    timeout,
                };
                let rdzv = match server {
                    Some(s) => Rendezvous::join_hosting(s, config),
                    None => Rendezvous::join(config),
                }
                .unwrap();
                f(rdzv)
            })
        })
        .collect();
    threads.into_iter().map(|t| t.join().unwrap()).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::thread;

    fn loopback_store() -> (StoreServer, u16) {
        let server = StoreServer::bind("127.0.0.1:0".parse().unwrap()).unwrap();
        let port = server.local_addr().port();
        (server, port)
    }

    fn config(port: u16, rank: usize, world: usize, timeout: Duration) -> RendezvousConfig {
        RendezvousConfig {
            master_addr: "127.0.0.1".into(),
            master_port: port,
            rank,
            world_size: world,
            timeout,
        }
    }

    /// Runs `f` as `world` ranks on threads, rank 0 hosting the store.
    fn run_ranks<T: Send + 'static>(
        world: usize,
        timeout: Duration,
        f: impl Fn(Rendezvous) -> T + Send + Sync + 'static,
    ) -> Vec<T> {
        let (server, port) = loopback_store();
        let f = Arc::new(f);
        let mut server = Some(server);
        let handles: Vec<_> = (0..world)
            .map(|rank| {
                let f = f.clone();
                let server = if rank == 0 { server.take() } else { None };
                thread::spawn(move || {
                    let cfg = config(port, rank, world, timeout);
                    let rdzv = match server {
                        Some(s) => Rendezvous::join_hosting(s, cfg),
                        None => Rendezvous::join(cfg),
                    }
                    .unwrap();
                    f(rdzv)
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    }

    #[test]
    fn three_ranks_set_get_barrier_and_share_an_id() {
        let out = run_ranks(3, Duration::from_secs(10), |mut rdzv| {
            let rank = rdzv.rank();
            rdzv.set(&format!("hello/{rank}"), format!("from {rank}").as_bytes())
                .unwrap();
            let next = (rank + 1) % 3;
            let got = rdzv.get(&format!("hello/{next}")).unwrap();
            assert_eq!(got, format!("from {next}").as_bytes());
            rdzv.barrier("a").unwrap();
            rdzv.barrier("a").unwrap();
            // An NCCL-id-like blob: 128 bytes, every value of a byte.
            let id: Vec<u8> = (0..128u8).map(|i| i.wrapping_mul(37)).collect();
            let shared = rdzv
                .share("nccl-id", 0, (rank == 0).then(|| id.clone()))
                .unwrap();
            assert_eq!(shared, id);
            rdzv.barrier("end").unwrap();
            (rank, rdzv.local_ip())
        });
        assert_eq!(out.len(), 3);
        assert!(out.iter().all(|(_, ip)| ip.is_loopback()));
    }

    #[test]
    fn a_rank_that_never_joins_is_named() {
        let (server, port) = loopback_store();
        let timeout = Duration::from_millis(700);
        let one = thread::spawn(move || Rendezvous::join(config(port, 2, 3, timeout)));
        let start = Instant::now();
        let err = Rendezvous::join_hosting(server, config(port, 0, 3, timeout)).unwrap_err();
        let elapsed = start.elapsed();
        let msg = err.to_string();
        assert_eq!(
            msg,
            format!("rendezvous at 127.0.0.1:{port}: ranks [1] did not arrive within 700ms")
        );
        assert!(elapsed < Duration::from_secs(5), "took {elapsed:?}");
        // Rank 2 saw the same (or lost the store when rank 0 gave up).
        let other = one.join().unwrap().unwrap_err().to_string();
        assert!(
            other.contains("ranks [1] did not arrive") || other.contains("store"),
            "{other}"
        );
    }

    #[test]
    fn a_barrier_names_the_ranks_that_stay_away() {
        let out = run_ranks(3, Duration::from_millis(500), |mut rdzv| {
            rdzv.barrier("start").unwrap();
            if rdzv.rank() == 1 {
                return None;
            }
            let err = rdzv.barrier("late").unwrap_err().to_string();
            Some(err)
        });
        for msg in out.into_iter().flatten() {
            assert!(
                msg.starts_with("barrier \"late\" at 127.0.0.1:")
                    && msg.ends_with("ranks [1] did not arrive within 500ms"),
                "{msg}"
            );
        }
    }

    #[test]
    fn a_missing_store_is_reported_with_its_address() {
        // A port nobody listens on: bind, note it, close.
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let err = Rendezvous::join(config(port, 1, 2, Duration::from_millis(300))).unwrap_err();
        let msg = err.to_string();
        assert!(
            msg.starts_with(&format!(
                "rendezvous at 127.0.0.1:{port}: rank 1 could not reach the store within 300ms"
            )),
            "{msg}"
        );
    }

    #[test]
    fn get_times_out_naming_the_key() {
        let (server, port) = loopback_store();
        let mut rdzv =
            Rendezvous::join_hosting(server, config(port, 0, 1, Duration::from_millis(200)))
                .unwrap();
        let err = rdzv.get("never").unwrap_err().to_string();
        assert!(err.contains("key \"never\", which nobody set"), "{err}");
    }

    #[test]
    fn a_rank_joining_twice_is_refused() {
        let (server, port) = loopback_store();
        let t = Duration::from_secs(2);
        let first = thread::spawn(move || Rendezvous::join(config(port, 1, 2, t)).map(|_| ()));
        // Let the first rank 1 announce itself before the impostor.
        thread::sleep(Duration::from_millis(300));
        let dup = Rendezvous::join(config(port, 1, 2, t))
            .unwrap_err()
            .to_string();
        assert!(dup.contains("rank 1 joined twice"), "{dup}");
        let host = Rendezvous::join_hosting(server, config(port, 0, 2, t)).unwrap();
        first.join().unwrap().unwrap();
        drop(host);
    }

    #[test]
    fn mismatched_world_sizes_are_refused() {
        let (server, port) = loopback_store();
        let t = Duration::from_millis(500);
        let other = thread::spawn(move || Rendezvous::join(config(port, 1, 2, t)).map(|_| ()));
        let mine = Rendezvous::join_hosting(server, config(port, 0, 3, t));
        let msgs = [
            mine.map(|_| ()).unwrap_err().to_string(),
            other.join().unwrap().unwrap_err().to_string(),
        ];
        assert!(msgs.iter().any(|m| m.contains("world")), "{msgs:?}");
    }
}
