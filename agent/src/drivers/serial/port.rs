//! Raw serial ports and pseudo-terminals: POSIX termios, poll and ptys through `rustix` (no `unsafe`).

use std::fs::File;
use std::os::fd::{AsFd, BorrowedFd};
use std::time::Duration;

use rustix::event::{PollFd, PollFlags, Timespec};
use rustix::fs::{Mode, OFlags};
use rustix::io::Errno;
use rustix::pty::OpenptFlags;
use rustix::termios::{self, ControlModes, OptionalActions, SpecialCodeIndex};

use crate::drivers::DriverError;

fn serial_err(path: &str, what: &str, e: Errno) -> DriverError {
    DriverError::Serial { path: path.to_string(), reason: format!("{what}: {}", std::io::Error::from(e)) }
}

/// The standard rates the sensors' UARTs and USB bridges agree on; anything else is a typo in a setting.
const STANDARD_BAUDS: [u32; 10] =
    [9600, 19200, 38400, 57600, 115200, 230400, 460800, 921600, 1_000_000, 2_000_000];

/// Puts a tty in raw mode (no echo, no line editing, no CR/LF translation, 8N1) at `baud`
/// (pseudo-terminals and USB CDC links ignore the rate); reads return at once with what is there.
pub fn make_raw(fd: BorrowedFd<'_>, baud: u32, path: &str) -> Result<(), DriverError> {
    if !STANDARD_BAUDS.contains(&baud) {
        return Err(DriverError::InvalidConfig {
            field: "baud",
            reason: format!("{baud} is not a standard rate (9600 .. 2000000)"),
        });
    }
    let mut t = termios::tcgetattr(fd).map_err(|e| serial_err(path, "not a terminal (tcgetattr)", e))?;
    t.make_raw();
    t.set_speed(baud).map_err(|e| serial_err(path, "cannot set the rate", e))?;
    t.control_modes |= ControlModes::CLOCAL | ControlModes::CREAD;
    t.special_codes[SpecialCodeIndex::VMIN] = 0;
    t.special_codes[SpecialCodeIndex::VTIME] = 0;
    termios::tcsetattr(fd, OptionalActions::Now, &t)
        .map_err(|e| serial_err(path, "cannot set raw mode (tcsetattr)", e))
}

/// Opens a serial device read/write, without making it the controlling tty, non-blocking, in raw mode.
pub fn open_raw(path: &str, baud: u32) -> Result<File, DriverError> {
    let flags = OFlags::RDWR | OFlags::NOCTTY | OFlags::NONBLOCK | OFlags::CLOEXEC;
    let fd = rustix::fs::open(path, flags, Mode::empty()).map_err(|e| serial_err(path, "cannot open", e))?;
    make_raw(fd.as_fd(), baud, path)?;
    Ok(File::from(fd))
}

/// Waits up to `timeout` for `fd` to be readable. `Ok(false)` on timeout; `Err` on hang-up or error.
pub fn wait_readable(fd: BorrowedFd<'_>, timeout: Duration) -> std::io::Result<bool> {
    let mut fds = [PollFd::new(&fd, PollFlags::IN)];
    let timeout = Timespec::try_from(timeout).unwrap_or(Timespec { tv_sec: i64::MAX, tv_nsec: 0 });
    match rustix::event::poll(&mut fds, Some(&timeout)) {
        Err(Errno::INTR) | Ok(0) => return Ok(false),
        Err(e) => return Err(e.into()),
        Ok(_) => {}
    }
    let revents = fds[0].revents();
    if revents.contains(PollFlags::IN) {
        return Ok(true);
    }
    if revents.intersects(PollFlags::HUP | PollFlags::ERR | PollFlags::NVAL) {
        return Err(std::io::Error::new(std::io::ErrorKind::BrokenPipe, "serial line hung up"));
    }
    Ok(false)
}

/// A pseudo-terminal pair: the simulator writes to `master`; drivers open [`Pty::path`], the slave.
/// The slave stays open here too, so the pair survives drivers closing and reopening it.
pub struct Pty {
    pub master: File,
    _slave: File,
    path: String,
}

impl Pty {
    /// Opens a pair with the slave in raw mode and the master non-blocking.
    pub fn open() -> Result<Self, DriverError> {
        let ptmx = "/dev/ptmx";
        let master = rustix::pty::openpt(OpenptFlags::RDWR | OpenptFlags::NOCTTY | OpenptFlags::CLOEXEC)
            .map_err(|e| serial_err(ptmx, "cannot open a pseudo-terminal", e))?;
        rustix::pty::grantpt(&master).map_err(|e| serial_err(ptmx, "grantpt", e))?;
        rustix::pty::unlockpt(&master).map_err(|e| serial_err(ptmx, "unlockpt", e))?;
        let name = rustix::pty::ptsname(&master, Vec::new()).map_err(|e| serial_err(ptmx, "ptsname", e))?;
        let path = name.to_string_lossy().into_owned();
        let flags = OFlags::RDWR | OFlags::NOCTTY | OFlags::CLOEXEC;
        let slave = rustix::fs::open(name.as_c_str(), flags, Mode::empty())
            .map_err(|e| serial_err(&path, "cannot open the pty slave", e))?;
        make_raw(slave.as_fd(), 921600, &path)?;
        rustix::io::ioctl_fionbio(&master, true)
            .map_err(|e| serial_err(ptmx, "cannot make it non-blocking", e))?;
        Ok(Self { master: File::from(master), _slave: File::from(slave), path })
    }

    /// The slave device path (e.g. `/dev/pts/7`).
    pub fn path(&self) -> &str {
        &self.path
    }
}
