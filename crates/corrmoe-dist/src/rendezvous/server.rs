//! The store itself: a key-value map served by a single-threaded tokio runtime on a thread of
//! its own.

use std::collections::HashMap;
use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use tokio::sync::{Notify, oneshot};

use super::wire::{
    HELLO, OP_CREATE, OP_GET, OP_SET, OP_WAIT, Reader, put_bytes, read_frame_async,
    write_frame_async,
};
use crate::error::DistError;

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
