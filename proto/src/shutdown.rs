//! The stop signal both binaries obey: SIGTERM (what Kubernetes and the
//! tests send) or Ctrl-C.

/// Completes at SIGTERM or Ctrl-C; never panics. Where a SIGTERM handler
/// cannot be installed (or off Unix) it logs a warning and waits for
/// Ctrl-C only; if Ctrl-C cannot be watched either, it never completes.
pub async fn shutdown_signal() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{SignalKind, signal};
        match signal(SignalKind::terminate()) {
            Ok(mut term) => {
                tokio::select! {
                    _ = term.recv() => {}
                    _ = ctrl_c() => {}
                }
                return;
            }
            Err(e) => {
                tracing::warn!(error = %e, "cannot watch SIGTERM; stopping on Ctrl-C only");
            }
        }
    }
    ctrl_c().await;
}

/// Completes at Ctrl-C; never, if Ctrl-C cannot be watched.
async fn ctrl_c() {
    if let Err(e) = tokio::signal::ctrl_c().await {
        tracing::warn!(error = %e, "cannot watch Ctrl-C");
        std::future::pending::<()>().await;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn it_waits_for_a_signal() {
        let waited =
            tokio::time::timeout(std::time::Duration::from_millis(50), shutdown_signal()).await;
        assert!(waited.is_err(), "completed without a signal");
    }
}
