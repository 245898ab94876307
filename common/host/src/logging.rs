//! Logging (tracing-subscriber) and progress bars (indicatif) for the binaries.
//!
//! [`init_logging`] installs a stderr subscriber whose filter is `RUST_LOG` when it is set (the ecosystem's
//! developer override, e.g. `RUST_LOG=swab_agent=debug,zenoh=warn`), else the `[log] level` setting
//! (default, file, or `SWAB__LOG__LEVEL`) with zenoh's own targets at `error` unless it names them.
//! Under systemd with stderr connected to the journal (`JOURNAL_STREAM` names stderr's device and inode,
//! systemd.exec(5)), lines carry no timestamp or colour (the journal stamps them) and start with the
//! sd-daemon(3) priority prefix (`<3>` error, `<4>` warning, `<6>` info, `<7>` debug and trace), which
//! journald turns into the entry's priority: `journalctl -u swab-agent -p warning` shows warnings and worse.
//! [`Progress`] draws a bar on stderr only when stderr is a terminal, so services under systemd and CI logs
//! stay quiet.

use std::io::IsTerminal;
use std::time::Duration;

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use serde::{Deserialize, Serialize};
use tracing::{Event, Level, Subscriber};
use tracing_subscriber::fmt::format::{FormatEvent, FormatFields, Writer};
use tracing_subscriber::fmt::FmtContext;
use tracing_subscriber::registry::LookupSpan;
use tracing_subscriber::EnvFilter;

/// How log lines look.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LogFormat {
    /// Timestamp, level, target, fields.
    Full,
    /// Shorter lines for a terminal.
    Compact,
}

/// The `[log]` section.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LogSettings {
    /// An `EnvFilter` directive: a level (`info`) or per-target levels (`info,swab_agent::fleet=debug`).
    pub level: String,
    pub format: LogFormat,
}

impl Default for LogSettings {
    fn default() -> Self {
        LogSettings { level: "info".into(), format: LogFormat::Full }
    }
}

/// Why logging could not start.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LogError {
    #[error("log filter {directive:?} from {from} is invalid: {detail}")]
    BadFilter { directive: String, from: &'static str, detail: String },
    #[error("a global tracing subscriber is already installed")]
    AlreadyInstalled,
}

/// Zenoh's own targets (`zenoh`, `zenoh_transport`, ... : a directive matches by prefix) at default
/// verbosity: its warnings (a router not up yet, a scouting hiccup) are noise at a terminal.
pub const ZENOH_DEFAULT: &str = "zenoh=error";

/// The filter [`init_logging`] uses: `rust_log` when set and non-empty, else `settings.level` with zenoh's
/// targets at `error` unless the level names them; the second value names which one it was.
pub fn log_filter(
    settings: &LogSettings,
    rust_log: Option<&str>,
) -> Result<(EnvFilter, &'static str), LogError> {
    let (directive, from) = match rust_log.map(str::trim).filter(|s| !s.is_empty()) {
        Some(r) => (r.to_string(), "RUST_LOG"),
        None => (settings.level.trim().to_string(), "log.level"),
    };
    let effective = if from == "RUST_LOG" || directive.contains("zenoh") {
        directive.clone()
    } else if directive.is_empty() {
        ZENOH_DEFAULT.to_string()
    } else {
        format!("{directive},{ZENOH_DEFAULT}")
    };
    let filter = EnvFilter::builder().parse(&effective).map_err(|e| LogError::BadFilter {
        directive: directive.clone(),
        from,
        detail: e.to_string(),
    })?;
    Ok((filter, from))
}

/// Installs the global stderr subscriber; call once, early in `main`. Journal-friendly lines when stderr
/// is the journal ([`stderr_is_journal`]), whatever `[log] format` says.
pub fn init_logging(settings: &LogSettings) -> Result<(), LogError> {
    let rust_log = std::env::var("RUST_LOG").ok();
    let (filter, _) = log_filter(settings, rust_log.as_deref())?;
    let ansi = std::io::stderr().is_terminal();
    let builder =
        tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).with_ansi(ansi);
    let r = if stderr_is_journal() {
        let format = tracing_subscriber::fmt::format().without_time().with_ansi(false);
        builder.with_ansi(false).event_format(JournalPriority(format)).try_init()
    } else {
        match settings.format {
            LogFormat::Full => builder.try_init(),
            LogFormat::Compact => builder.compact().try_init(),
        }
    };
    r.map_err(|_| LogError::AlreadyInstalled)
}

/// The sd-daemon(3) priority of a level: `<3>` error, `<4>` warning, `<6>` info, `<7>` debug and trace.
pub fn journal_priority(level: &Level) -> u8 {
    match *level {
        Level::ERROR => 3,
        Level::WARN => 4,
        Level::INFO => 6,
        _ => 7,
    }
}

/// Whether `journal_stream` (the value of `JOURNAL_STREAM`, `DEVICE:INODE`) names the file `stderr`
/// (its device and inode): systemd sets the variable for a service whose stderr goes to the journal; a
/// child whose stderr was redirected elsewhere inherits the variable but not the stream.
pub fn journal_stream_is(journal_stream: Option<&str>, stderr: Option<(u64, u64)>) -> bool {
    let parsed = journal_stream.and_then(|v| {
        let (dev, ino) = v.trim().split_once(':')?;
        Some((dev.parse::<u64>().ok()?, ino.parse::<u64>().ok()?))
    });
    matches!((parsed, stderr), (Some(j), Some(s)) if j == s)
}

/// Whether this process's stderr is the journal's stream ([`journal_stream_is`]).
pub fn stderr_is_journal() -> bool {
    use std::os::fd::AsFd;
    use std::os::unix::fs::MetadataExt;
    let Ok(var) = std::env::var("JOURNAL_STREAM") else { return false };
    let stderr = std::io::stderr()
        .as_fd()
        .try_clone_to_owned()
        .ok()
        .and_then(|fd| std::fs::File::from(fd).metadata().ok())
        .map(|m| (m.dev(), m.ino()));
    journal_stream_is(Some(&var), stderr)
}

/// An event format with the journal's priority prefix in front of each line.
struct JournalPriority<F>(F);

impl<S, N, F> FormatEvent<S, N> for JournalPriority<F>
where
    S: Subscriber + for<'a> LookupSpan<'a>,
    N: for<'a> FormatFields<'a> + 'static,
    F: FormatEvent<S, N>,
{
    fn format_event(
        &self,
        ctx: &FmtContext<'_, S, N>,
        mut writer: Writer<'_>,
        event: &Event<'_>,
    ) -> std::fmt::Result {
        write!(writer, "<{}>", journal_priority(event.metadata().level()))?;
        self.0.format_event(ctx, writer, event)
    }
}

/// A progress bar for long work (identify, experiments, demo, report), drawn only on a terminal.
#[derive(Debug, Clone)]
pub struct Progress {
    bar: ProgressBar,
}

impl Progress {
    /// A bar of `len` steps labelled `what`; hidden when stderr is not a terminal.
    pub fn new(len: u64, what: &str) -> Self {
        Self::for_terminal(len, what, std::io::stderr().is_terminal())
    }

    /// A spinner for work of unknown length; hidden when stderr is not a terminal.
    pub fn spinner(what: &str) -> Self {
        let p = Self::build(None, what, std::io::stderr().is_terminal());
        p.bar.enable_steady_tick(Duration::from_millis(120));
        p
    }

    /// [`Progress::new`] with the terminal test made by the caller.
    pub fn for_terminal(len: u64, what: &str, terminal: bool) -> Self {
        Self::build(Some(len), what, terminal)
    }

    fn build(len: Option<u64>, what: &str, terminal: bool) -> Self {
        let target = if terminal { ProgressDrawTarget::stderr() } else { ProgressDrawTarget::hidden() };
        let bar = ProgressBar::with_draw_target(len, target);
        let template = if len.is_some() {
            "{prefix} [{bar:30}] {pos}/{len} {msg} ({elapsed}, eta {eta})"
        } else {
            "{prefix} {spinner} {msg} ({elapsed})"
        };
        // The templates are constants; a typo would show as indicatif's default style, never a panic.
        if let Ok(style) = ProgressStyle::with_template(template) {
            bar.set_style(style.progress_chars("=> "));
        }
        bar.set_prefix(what.to_string());
        Progress { bar }
    }

    pub fn is_hidden(&self) -> bool {
        self.bar.is_hidden()
    }

    pub fn inc(&self, n: u64) {
        self.bar.inc(n);
    }

    pub fn position(&self) -> u64 {
        self.bar.position()
    }

    /// Sets the total (e.g. a download's size once it is known).
    pub fn set_length(&self, len: u64) {
        self.bar.set_length(len);
    }

    pub fn set_position(&self, pos: u64) {
        self.bar.set_position(pos);
    }

    /// A bar of `len` bytes labelled `what` (sizes and rates in binary units); hidden off a terminal.
    pub fn bytes(len: u64, what: &str) -> Self {
        let p = Self::new(len, what);
        if let Ok(style) = ProgressStyle::with_template(
            "{prefix} [{bar:30}] {bytes}/{total_bytes} {msg} ({binary_bytes_per_sec}, eta {eta})",
        ) {
            p.bar.set_style(style.progress_chars("=> "));
        }
        p
    }

    pub fn set_message(&self, msg: impl Into<String>) {
        self.bar.set_message(msg.into());
    }

    /// Runs `f` (e.g. a log line) with the bar cleared, so the two do not interleave.
    pub fn suspend<R>(&self, f: impl FnOnce() -> R) -> R {
        self.bar.suspend(f)
    }

    /// Leaves the finished bar on screen with `msg`.
    pub fn finish(&self, msg: impl Into<String>) {
        self.bar.finish_with_message(msg.into());
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rust_log_wins_over_the_level_setting_and_bad_filters_are_named() {
        let s = LogSettings { level: "warn".into(), ..Default::default() };
        let (f, from) = log_filter(&s, None).unwrap();
        assert_eq!(from, "log.level");
        let mut directives: Vec<String> = f.to_string().split(',').map(str::to_string).collect();
        directives.sort();
        assert_eq!(directives, ["warn", "zenoh=error"], "zenoh is quiet at the default verbosity");
        let loud = LogSettings { level: "info,zenoh=warn".into(), ..Default::default() };
        let (f, _) = log_filter(&loud, None).unwrap();
        assert!(!f.to_string().contains("zenoh=error"), "a level naming zenoh is kept: {f}");
        let (f, from) = log_filter(&s, Some("swab_agent=debug")).unwrap();
        assert_eq!((f.to_string().as_str(), from), ("swab_agent=debug", "RUST_LOG"));
        let (_, from) = log_filter(&s, Some("  ")).unwrap();
        assert_eq!(from, "log.level", "an empty RUST_LOG is unset");
        let bad = LogSettings { level: "swab_agent=loud".into(), ..Default::default() };
        match log_filter(&bad, None) {
            Err(LogError::BadFilter { directive, from, .. }) => {
                assert_eq!((directive.as_str(), from), ("swab_agent=loud", "log.level"))
            }
            other => panic!("expected a bad filter, got {other:?}"),
        }
    }

    #[test]
    fn the_journal_is_detected_by_stderrs_device_and_inode_only() {
        assert!(journal_stream_is(Some("8:1234"), Some((8, 1234))));
        assert!(!journal_stream_is(Some("8:1234"), Some((8, 999))), "stderr redirected elsewhere");
        assert!(!journal_stream_is(None, Some((8, 1234))), "not under systemd");
        assert!(!journal_stream_is(Some("junk"), Some((8, 1234))));
        assert!(!journal_stream_is(Some("8:1234"), None));
        let levels = [Level::ERROR, Level::WARN, Level::INFO, Level::DEBUG, Level::TRACE];
        assert_eq!(levels.map(|l| journal_priority(&l)), [3, 4, 6, 7, 7]);
    }

    #[test]
    fn progress_is_hidden_off_a_terminal_and_still_counts() {
        let p = Progress::for_terminal(10, "identify", false);
        assert!(p.is_hidden());
        p.inc(3);
        p.inc(4);
        assert_eq!(p.position(), 7);
        p.set_position(2);
        assert_eq!(p.position(), 2);
        let b = Progress::bytes(1 << 20, "recording");
        b.set_position(1 << 19);
        assert_eq!(b.position(), 1 << 19);
        p.finish("done");
    }
}
