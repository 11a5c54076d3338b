//! CPML's offline pipeline: simulated sessions replayed through the fusion core in virtual
//! time, and graph datasets built from a protocol file (`datasets/thesis-protocol.toml`).
//!
//! - [`replay`]: simulator → wire bytes → simulated network → core, no sleeping.
//! - [`protocol`]: which sessions, which split.
//! - [`builder`]: writes `manifest.json`, `protocol.toml` and `graphs/<id>.bin`; reads them back.
#![deny(missing_docs)]

pub mod builder;
pub mod protocol;
pub mod replay;
