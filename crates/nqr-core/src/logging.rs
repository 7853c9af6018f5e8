//! Daemon logging and shutdown, shared by nqr-grower and nqr-seeder.

/// Log to stderr with `tracing`: level from `NQR_LOG` (default `info`); under systemd
/// (`JOURNAL_STREAM` set) without timestamps or colours, which journald adds itself.
pub fn init() {
    use tracing_subscriber::EnvFilter;
    let filter =
        EnvFilter::try_from_env("NQR_LOG").unwrap_or_else(|_| EnvFilter::new("info,zenoh=warn"));
    let b = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_target(false);
    let _ = if std::env::var_os("JOURNAL_STREAM").is_some() {
        b.without_time().with_ansi(false).try_init()
    } else {
        b.with_ansi(false).try_init()
    };
}

/// Completes on SIGTERM (systemd stop) or Ctrl-C.
pub async fn terminated() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{SignalKind, signal};
        match signal(SignalKind::terminate()) {
            Ok(mut term) => {
                tokio::select! {
                    _ = term.recv() => {}
                    _ = tokio::signal::ctrl_c() => {}
                }
            }
            Err(_) => {
                let _ = tokio::signal::ctrl_c().await;
            }
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
    }
    tracing::info!("shutdown requested");
}
