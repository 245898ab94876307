//! Serial devices.
