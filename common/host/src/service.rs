//! What a long-running binary (`swab-agent run`, `swab-coordinator`) says to its supervisor.
//!
//! Under systemd (`Type=notify`, `NOTIFY_SOCKET` set) [`ready`] and [`stopping`] send `READY=1` and
//! `STOPPING=1` with a status line; elsewhere they do nothing. [`StopSignals`] waits for SIGTERM (what
//! `systemctl stop` sends) or SIGINT (Ctrl-C).

use sd_notify::NotifyState;

/// Tells systemd the service is up (no-op without `NOTIFY_SOCKET`); a failure to notify is logged, as the
/// service itself is fine.
pub fn ready(status: &str) {
    notify(&[NotifyState::Ready, NotifyState::Status(status)]);
}

/// Tells systemd the service is stopping, and why (no-op without `NOTIFY_SOCKET`).
pub fn stopping(status: &str) {
    notify(&[NotifyState::Stopping, NotifyState::Status(status)]);
}

/// A status line only (shown by `systemctl status`), e.g. each step of a graceful stop.
pub fn status(status: &str) {
    notify(&[NotifyState::Status(status)]);
}

fn notify(states: &[NotifyState<'_>]) {
    if std::env::var_os("NOTIFY_SOCKET").is_none() {
        return;
    }
    if let Err(e) = sd_notify::notify(states) {
        tracing::warn!("systemd notification not sent: {e}");
    }
}

/// Which stop signal arrived.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StopSignal {
    Terminate,
    Interrupt,
}

impl StopSignal {
    pub fn name(self) -> &'static str {
        match self {
            StopSignal::Terminate => "SIGTERM",
            StopSignal::Interrupt => "SIGINT",
        }
    }
}

/// Listens for SIGTERM and SIGINT; must be made inside a tokio runtime. Each [`StopSignals::next`] waits
/// for the next one, so a binary can act on a second signal too.
pub struct StopSignals {
    term: tokio::signal::unix::Signal,
    int: tokio::signal::unix::Signal,
}

impl StopSignals {
    /// Installs the handlers: from here on these signals no longer kill the process.
    pub fn install() -> std::io::Result<Self> {
        use tokio::signal::unix::{signal, SignalKind};
        Ok(StopSignals { term: signal(SignalKind::terminate())?, int: signal(SignalKind::interrupt())? })
    }

    pub async fn next(&mut self) -> StopSignal {
        tokio::select! {
            _ = self.term.recv() => StopSignal::Terminate,
            _ = self.int.recv() => StopSignal::Interrupt,
        }
    }
}
