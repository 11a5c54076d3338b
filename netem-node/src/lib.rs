//! The `netem` service: emulated links ([`netem::proxy::Proxy`]) with their control and
//! statistics on Zenoh, so a sweep can drive links in another process or container as easily
//! as in its own.
//!
//! Per link `<name>`, under the key prefix:
//! - `netem/<name>/config`: a put or a query whose payload is a control message (a shipped
//!   profile's name, or a link profile as TOML) changes the profile; a query with a payload
//!   is answered with the new status (JSON) or an error; a query without one returns the
//!   profile in force (TOML). A malformed message is counted and refused; the link keeps its
//!   last good profile.
//! - `netem/<name>/stats`: a query returns the [`control::NetemStatus`] (JSON).
#![deny(missing_docs)]

pub mod config;
pub mod control;
