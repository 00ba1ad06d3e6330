//! A producer thread feeding a bounded channel, so the consumer (the training step) finds the
//! next item ready instead of waiting for disk and collation.

use std::sync::mpsc::{Receiver, sync_channel};
use std::thread::JoinHandle;

use crate::error::{DataError, Result};

pub(crate) struct Prefetch<T> {
    rx: Option<Receiver<T>>,
    handle: Option<JoinHandle<()>>,
}

impl<T: Send + 'static> Prefetch<T> {
    /// Runs `produce` on a new thread until it returns `None` or the consumer goes away;
    /// at most `depth` finished items wait in the channel.
    pub(crate) fn spawn(
        name: &str,
        depth: usize,
        mut produce: impl FnMut() -> Option<T> + Send + 'static,
    ) -> Result<Self> {
        let (tx, rx) = sync_channel(depth);
        let handle = std::thread::Builder::new()
            .name(name.to_owned())
            .spawn(move || {
                while let Some(item) = produce() {
                    if tx.send(item).is_err() {
                        break;
                    }
                }
            })
            .map_err(DataError::Spawn)?;
        Ok(Self {
            rx: Some(rx),
            handle: Some(handle),
        })
    }

    /// The next item; `None` once the producer has finished (or died).
    pub(crate) fn recv(&self) -> Option<T> {
        self.rx.as_ref()?.recv().ok()
    }
}

impl<T> Drop for Prefetch<T> {
    fn drop(&mut self) {
        // Dropping the receiver first makes a producer blocked in `send` return.
        drop(self.rx.take());
        if let Some(handle) = self.handle.take() {
            let _ = handle.join();
        }
    }
}
