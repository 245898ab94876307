//! Harness for end-to-end fleet tests. (Being written: see issue 6.)
