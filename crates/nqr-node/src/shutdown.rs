//! Stopping a daemon's tasks by signal, then awaiting them: each task selects on
//! [`Stop::stopped`] beside its work and ends after the item in hand, so nothing is
//! cut off half-way (a reply half sent, a message half handled).

use std::future::Future;

use tokio::sync::watch;

/// Held by a task: completes once the daemon stops.
#[derive(Clone)]
pub struct Stop(watch::Receiver<bool>);

/// Held by the daemon: stops every [`Stop`] made with it.
pub struct Stopper(watch::Sender<bool>);

pub fn channel() -> (Stopper, Stop) {
    let (tx, rx) = watch::channel(false);
    (Stopper(tx), Stop(rx))
}

impl Stop {
    pub async fn stopped(&mut self) {
        // An error means the Stopper is gone: stopped as well.
        let _ = self.0.wait_for(|s| *s).await;
    }

    /// What `recv` gives next; None once stopped or when the source has closed.
    pub async fn or<T, E>(&mut self, recv: impl Future<Output = Result<T, E>>) -> Option<T> {
        tokio::select! {
            _ = self.stopped() => None,
            r = recv => r.ok(),
        }
    }
}

impl Stopper {
    pub fn stop(&self) {
        let _ = self.0.send(true);
    }

    /// Stop, then wait for every task to end.
    pub async fn stop_and_await(&self, tasks: Vec<tokio::task::JoinHandle<()>>) {
        self.stop();
        for t in tasks {
            let _ = t.await;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn tasks_end_after_the_item_in_hand() {
        let (stopper, stop) = channel();
        let done = std::sync::Arc::new(std::sync::atomic::AtomicU32::new(0));
        let mut tasks = vec![];
        for _ in 0..3 {
            let (mut stop, done) = (stop.clone(), done.clone());
            tasks.push(tokio::spawn(async move {
                loop {
                    tokio::select! {
                        _ = stop.stopped() => break,
                        _ = tokio::time::sleep(std::time::Duration::from_millis(5)) => {}
                    }
                }
                done.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
            }));
        }
        stopper.stop_and_await(tasks).await;
        assert_eq!(done.load(std::sync::atomic::Ordering::SeqCst), 3);
    }
}
