//! Asking a running server over Zenoh, as any client would.

use std::time::Duration;

use prost::Message;

use cpml_proto::keys::Keys;
use cpml_proto::v1::ServerStats;

/// Why no statistics came back.
#[derive(Debug, thiserror::Error)]
pub enum StatsQueryError {
    /// The query could not be sent.
    #[error("querying {key}: {message}")]
    Query {
        /// Key expression.
        key: String,
        /// Zenoh's message.
        message: String,
    },
    /// Nobody answered in time.
    #[error("no fusion server answered on {key} within {timeout_ms} ms")]
    NoAnswer {
        /// Key expression.
        key: String,
        /// The timeout.
        timeout_ms: u128,
    },
    /// The server replied with an error or undecodable bytes.
    #[error("bad reply on {key}: {message}")]
    BadReply {
        /// Key expression.
        key: String,
        /// What was wrong.
        message: String,
    },
}

/// Queries `<prefix>/server/stats` and decodes the first reply.
pub async fn query_stats(
    session: &zenoh::Session,
    keys: &Keys,
    timeout: Duration,
) -> Result<ServerStats, StatsQueryError> {
    let key = keys.server_stats();
    let replies = session
        .get(&key)
        .timeout(timeout)
        .await
        .map_err(|e| StatsQueryError::Query { key: key.clone(), message: e.to_string() })?;
    let reply = replies
        .recv_async()
        .await
        .map_err(|_| StatsQueryError::NoAnswer { key: key.clone(), timeout_ms: timeout.as_millis() })?;
    let sample = reply.result().map_err(|e| StatsQueryError::BadReply {
        key: key.clone(),
        message: e.payload().try_to_string().map(|s| s.into_owned()).unwrap_or_else(|_| "an error reply".into()),
    })?;
    ServerStats::decode(&*sample.payload().to_bytes())
        .map_err(|e| StatsQueryError::BadReply { key, message: e.to_string() })
}
