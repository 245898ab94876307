//! Loopback ports for servers a test starts.

use std::collections::HashSet;
use std::net::TcpListener;
use std::sync::Mutex;

/// A free loopback TCP port, never the same twice in one process.
///
/// The port is bound then released, so the server that takes it binds it a little later; handing out each
/// port once keeps two tests of one binary from racing for the same one.
///
/// # Panics
/// If no loopback port can be bound (the test cannot run).
pub fn free_port() -> u16 {
    static GIVEN: Mutex<Option<HashSet<u16>>> = Mutex::new(None);
    let mut given = GIVEN.lock().unwrap_or_else(|p| p.into_inner());
    let given = given.get_or_insert_with(HashSet::new);
    // Hold every candidate until a fresh one comes up, so the kernel cannot offer a given one again.
    let mut held = Vec::new();
    loop {
        let listener = TcpListener::bind("127.0.0.1:0").expect("bind a loopback port");
        let port = listener.local_addr().expect("local address of a bound listener").port();
        if given.insert(port) {
            return port;
        }
        held.push(listener);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn never_the_same_port_twice() {
        let ports: HashSet<u16> = (0..200).map(|_| free_port()).collect();
        assert_eq!(ports.len(), 200);
    }
}
