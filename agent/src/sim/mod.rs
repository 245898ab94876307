//! The simulated swab cell. (Being written: see issue 4.)
