//! Process setup for the command-line tools.

/// Restores the default disposition of `SIGPIPE` (terminate quietly), so that `swabctl status | head`
/// ends when `head` closes the pipe instead of failing on a write error. Rust's runtime ignores SIGPIPE;
/// a CLI whose output is piped wants the Unix default. Call first thing in `main`; a no-op off Unix.
pub fn restore_sigpipe() {
    #[cfg(unix)]
    // SAFETY: `signal` with `SIG_DFL` installs no handler; it only sets the process's disposition of
    // SIGPIPE, which no other part of the program changes.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}
