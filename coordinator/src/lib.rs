//! The fleet coordinator. (Being written: see issue 6.)
