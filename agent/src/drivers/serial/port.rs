//! Raw serial ports and pseudo-terminals (POSIX termios through `libc`).

use std::ffi::CStr;
use std::fs::File;
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd, RawFd};
use std::os::unix::fs::OpenOptionsExt;
use std::time::Duration;

use crate::drivers::DriverError;

fn serial_err(path: &str, what: &str) -> DriverError {
    DriverError::Serial {
        path: path.to_string(),
        reason: format!("{what}: {}", std::io::Error::last_os_error()),
    }
}

fn baud_constant(baud: u32) -> Option<libc::speed_t> {
    Some(match baud {
        9600 => libc::B9600,
        19200 => libc::B19200,
        38400 => libc::B38400,
        57600 => libc::B57600,
        115200 => libc::B115200,
        230400 => libc::B230400,
        460800 => libc::B460800,
        921600 => libc::B921600,
        1000000 => libc::B1000000,
        2000000 => libc::B2000000,
        _ => return None,
    })
}

/// Puts a tty in raw mode (no echo, no line editing, no CR/LF translation, 8N1) at `baud`
/// (pseudo-terminals and USB CDC links ignore the rate).
pub fn make_raw(fd: RawFd, baud: u32, path: &str) -> Result<(), DriverError> {
    let speed = baud_constant(baud).ok_or_else(|| DriverError::InvalidConfig {
        field: "baud",
        reason: format!("{baud} is not a standard rate (9600 .. 2000000)"),
    })?;
    // SAFETY: termios is plain data; tcgetattr fills it for a valid fd and we check the result.
    let mut t: libc::termios = unsafe { std::mem::zeroed() };
    if unsafe { libc::tcgetattr(fd, &mut t) } != 0 {
        return Err(serial_err(path, "not a terminal (tcgetattr)"));
    }
    // SAFETY: t is a valid termios obtained above.
    unsafe {
        libc::cfmakeraw(&mut t);
        libc::cfsetispeed(&mut t, speed);
        libc::cfsetospeed(&mut t, speed);
    }
    t.c_cflag |= libc::CLOCAL | libc::CREAD;
    t.c_cc[libc::VMIN] = 0;
    t.c_cc[libc::VTIME] = 0;
    // SAFETY: valid fd and termios.
    if unsafe { libc::tcsetattr(fd, libc::TCSANOW, &t) } != 0 {
        return Err(serial_err(path, "cannot set raw mode (tcsetattr)"));
    }
    Ok(())
}

/// Opens a serial device read-only-ish (read/write, no controlling tty, non-blocking) in raw mode.
pub fn open_raw(path: &str, baud: u32) -> Result<File, DriverError> {
    let f = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .custom_flags(libc::O_NOCTTY | libc::O_NONBLOCK)
        .open(path)
        .map_err(|e| DriverError::Serial { path: path.to_string(), reason: format!("cannot open: {e}") })?;
    make_raw(f.as_raw_fd(), baud, path)?;
    Ok(f)
}

/// Waits up to `timeout` for `fd` to be readable. `Ok(false)` on timeout; `Err` on hang-up or error.
pub fn wait_readable(fd: RawFd, timeout: Duration) -> std::io::Result<bool> {
    let mut p = libc::pollfd { fd, events: libc::POLLIN, revents: 0 };
    let ms = timeout.as_millis().min(i32::MAX as u128) as libc::c_int;
    // SAFETY: one valid pollfd.
    let r = unsafe { libc::poll(&mut p, 1, ms) };
    if r < 0 {
        let e = std::io::Error::last_os_error();
        return if e.kind() == std::io::ErrorKind::Interrupted { Ok(false) } else { Err(e) };
    }
    if r == 0 {
        return Ok(false);
    }
    if p.revents & libc::POLLIN != 0 {
        return Ok(true);
    }
    if p.revents & (libc::POLLHUP | libc::POLLERR | libc::POLLNVAL) != 0 {
        return Err(std::io::Error::new(std::io::ErrorKind::BrokenPipe, "serial line hung up"));
    }
    Ok(false)
}

/// A pseudo-terminal pair: the simulator writes to `master`; drivers open [`Pty::path`], the slave.
/// The slave stays open here too, so the pair survives drivers closing and reopening it.
pub struct Pty {
    pub master: File,
    _slave: OwnedFd,
    path: String,
}

impl Pty {
    /// Opens a pair with the slave in raw mode and the master non-blocking.
    pub fn open() -> Result<Self, DriverError> {
        let (mut m, mut s): (libc::c_int, libc::c_int) = (-1, -1);
        // SAFETY: out-pointers to two ints; null name/termios/winsize are allowed.
        let r = unsafe {
            libc::openpty(&mut m, &mut s, std::ptr::null_mut(), std::ptr::null(), std::ptr::null())
        };
        if r != 0 {
            return Err(serial_err("/dev/ptmx", "openpty failed"));
        }
        // SAFETY: openpty returned two fresh fds we now own.
        let (master, slave) = unsafe { (File::from_raw_fd(m), OwnedFd::from_raw_fd(s)) };
        let mut name = [0 as libc::c_char; 128];
        // SAFETY: buffer and its length are valid.
        if unsafe { libc::ttyname_r(slave.as_raw_fd(), name.as_mut_ptr(), name.len()) } != 0 {
            return Err(serial_err("pty slave", "ttyname_r failed"));
        }
        // SAFETY: ttyname_r NUL-terminated the buffer on success.
        let path = unsafe { CStr::from_ptr(name.as_ptr()) }.to_string_lossy().into_owned();
        make_raw(slave.as_raw_fd(), 921600, &path)?;
        // SAFETY: valid fd; F_SETFL with O_NONBLOCK.
        unsafe {
            let fl = libc::fcntl(master.as_raw_fd(), libc::F_GETFL);
            libc::fcntl(master.as_raw_fd(), libc::F_SETFL, fl | libc::O_NONBLOCK);
        }
        Ok(Self { master, _slave: slave, path })
    }

    /// The slave device path (e.g. `/dev/pts/7`).
    pub fn path(&self) -> &str {
        &self.path
    }
}
