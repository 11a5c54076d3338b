//! How starting or stopping a system fails.

use std::time::Duration;

use fusion_server::shell::ServerError;
use robot_agent::agent::AgentError;

/// How long a session may take to connect to the hub.
pub(crate) const CONNECT_TIMEOUT: Duration = Duration::from_secs(5);

/// Why a system did not start, or did not stop cleanly.
#[derive(Debug, thiserror::Error)]
pub enum SystemError {
    /// A part's configuration is invalid (the message names the field).
    #[error("{0}")]
    Config(String),
    /// Zenoh refused something.
    #[error("{what}: {message}")]
    Zenoh {
        /// What was being done.
        what: &'static str,
        /// Zenoh's message.
        message: String,
    },
    /// A session did not connect to the hub in time.
    #[error("{session} did not connect to the server's session at {endpoint} within {CONNECT_TIMEOUT:?}")]
    NotConnected {
        /// Which session.
        session: String,
        /// Where it connected to.
        endpoint: String,
    },
    /// A socket or link could not be set up.
    #[error("{what}: {source}")]
    Io {
        /// What was being done.
        what: String,
        /// The cause.
        source: std::io::Error,
    },
    /// The server stopped with an error.
    #[error("fusion server: {0}")]
    Server(#[from] ServerError),
    /// An agent stopped with an error.
    #[error("robot {robot}: {source}")]
    Agent {
        /// The robot.
        robot: u32,
        /// The cause.
        source: AgentError,
    },
    /// A task panicked or was cancelled.
    #[error("{0} task failed: {1}")]
    Task(&'static str, tokio::task::JoinError),
    /// A link's control over Zenoh failed.
    #[error("link control: {0}")]
    Control(String),
    /// Waited in vain.
    #[error("{0}")]
    Timeout(String),
}

pub(crate) fn zenoh_error(what: &'static str) -> impl Fn(zenoh::Error) -> SystemError {
    move |e| SystemError::Zenoh { what, message: e.to_string() }
}
