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

/// Completes on SIGTERM (systemd stop) or Ctrl-C. The handlers are installed when this is
/// called (inside a Tokio runtime), so a stop that arrives while models are loading is
/// kept, not fatal.
pub fn terminated() -> impl std::future::Future<Output = ()> {
    #[cfg(unix)]
    let term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()).ok();
    let ctrl_c = tokio::signal::ctrl_c();
    async move {
        #[cfg(unix)]
        match term {
            Some(mut term) => {
                tokio::select! {
                    _ = term.recv() => {}
                    _ = ctrl_c => {}
                }
            }
            None => {
                let _ = ctrl_c.await;
            }
        }
        #[cfg(not(unix))]
        let _ = ctrl_c.await;
        tracing::info!("shutdown requested");
    }
}

/// Replace a daemon's status file with `status` as JSON (written aside, then renamed, so
/// a reader never sees half a file); a failure is logged, never fatal.
pub fn write_status<T: serde::Serialize>(path: &std::path::Path, status: &T) {
    let text = serde_json::to_string_pretty(status).unwrap_or_default();
    if let Err(e) = replace_file(path, &text) {
        tracing::warn!(file = %path.display(), "cannot write the status file: {e}");
    }
}

/// Replace a file a reader may be reading: written aside (`<path>.tmp`), then renamed.
pub fn replace_file(path: &std::path::Path, text: &str) -> std::io::Result<()> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, text).and_then(|_| std::fs::rename(&tmp, path))
}

/// The problems a status view lists for its operator: "problems: none", or one per line.
pub fn problems_text(problems: &[String]) -> String {
    if problems.is_empty() {
        return "problems: none".into();
    }
    let mut out = "problems:".to_string();
    for p in problems {
        out += &format!("\n  - {p}");
    }
    out
}

/// Print a command's result on standard output. A reader that went away (`| head`)
/// ends the output quietly instead of panicking as `println!` does.
pub fn print(text: &str) -> std::io::Result<()> {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    match writeln!(out, "{text}").and_then(|()| out.flush()) {
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => Ok(()),
        r => r,
    }
}
