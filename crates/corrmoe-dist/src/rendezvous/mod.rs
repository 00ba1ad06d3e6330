//! Where the workers meet: rank 0 hosts a small key-value store over TCP, every rank (rank 0
//! included) talks to it through a blocking client. The store carries what the ranks must agree
//! on before any collective exists: who arrived, the NCCL unique id, the CPU ring's addresses,
//! barriers.
//!
//! The server runs a single-threaded tokio runtime on its own thread, so a rank blocked waiting
//! for a key never stops the store from serving the others. The client is plain blocking
//! `std::net` with a deadline on every call, which is what the synchronous training loop wants.

mod client;
mod server;
mod wire;

use std::collections::HashMap;
use std::io;
use std::net::{IpAddr, Ipv4Addr, Ipv6Addr, SocketAddr, ToSocketAddrs};
use std::time::{Duration, Instant};

pub use client::StoreClient;
pub use server::StoreServer;

use crate::error::{DistError, Secs};
use crate::ranks::{LaunchPlan, WorkerRank, endpoint};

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
    use std::sync::Arc;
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
