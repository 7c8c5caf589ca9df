//! Support for the project's tests, public so that every crate's tests can use it:
//! where the licensed real scenes are ([`real_data`], read in place through
//! `PROPHNET_REAL_DATA`, or the test says SKIPPED) and seeded corruption of files
//! ([`corrupt`], for the reader campaigns). Nothing here is used by the library itself.

pub mod corrupt;
pub mod real_data;
