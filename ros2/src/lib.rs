//! ROS 2 interop without a ROS installation: the message types CPML exchanges with ROS 2
//! tools ([`msgs`], encoded as [`cdr`]), their definitions and type hashes ([`types`]), MCAP
//! files in the ROS 2 profile ([`export`] from a recording, [`import`] into one), and the key
//! expressions, attachments and liveliness tokens of rmw_zenoh ([`rmw_zenoh`]). Pure and
//! synchronous: the servers' async shells do the I/O.

pub mod cdr;
pub mod cloud;
pub mod convert;
pub mod export;
pub mod import;
pub mod msgs;
pub mod rmw_zenoh;
pub mod types;
