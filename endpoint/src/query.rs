//! Asking a queryable and taking its first answer: what every CPML client does (server stats,
//! netem links, the map).

use std::time::Duration;

/// Why a query got no usable answer.
#[derive(Debug, thiserror::Error)]
pub enum QueryError {
    /// The query could not be sent.
    #[error("querying {key}: {message}")]
    Query {
        /// Selector.
        key: String,
        /// Zenoh's message.
        message: String,
    },
    /// Nobody answered in time.
    #[error("nobody answered on {key} within {timeout_ms} ms")]
    NoAnswer {
        /// Selector.
        key: String,
        /// The timeout.
        timeout_ms: u128,
    },
    /// The queryable replied with an error, or bytes that did not decode.
    #[error("bad reply on {key}: {message}")]
    BadReply {
        /// Selector.
        key: String,
        /// The error reply's text, or why decoding failed.
        message: String,
    },
}

/// Sends a query on `selector` to every queryable that matches it (no consolidation: two
/// servers answering on the same key are two replies) and returns every reply's bytes, once
/// all have answered or `timeout` has passed. An error reply fails the whole query.
pub async fn all_replies(
    session: &zenoh::Session,
    selector: &str,
    timeout: Duration,
) -> Result<Vec<Vec<u8>>, QueryError> {
    let key = selector.to_owned();
    let replies = session
        .get(selector)
        .target(zenoh::query::QueryTarget::All)
        .consolidation(zenoh::query::ConsolidationMode::None)
        .timeout(timeout)
        .await
        .map_err(|e| QueryError::Query { key: key.clone(), message: e.to_string() })?;
    let mut out = Vec::new();
    while let Ok(reply) = replies.recv_async().await {
        match reply.result() {
            Ok(sample) => out.push(sample.payload().to_bytes().into_owned()),
            Err(e) => return Err(bad_reply(key, e)),
        }
    }
    if out.is_empty() {
        return Err(QueryError::NoAnswer { key, timeout_ms: timeout.as_millis() });
    }
    Ok(out)
}

fn bad_reply(key: String, e: &zenoh::query::ReplyError) -> QueryError {
    QueryError::BadReply {
        key,
        message: e.payload().try_to_string().map(|s| s.into_owned()).unwrap_or_else(|_| "an error reply".into()),
    }
}

/// Sends a query on `selector` (with `payload` if given) and returns the first reply's bytes.
pub async fn first_reply(
    session: &zenoh::Session,
    selector: &str,
    payload: Option<Vec<u8>>,
    timeout: Duration,
) -> Result<Vec<u8>, QueryError> {
    let key = selector.to_owned();
    let mut get = session.get(selector).timeout(timeout);
    if let Some(p) = payload {
        get = get.payload(p);
    }
    let replies = get.await.map_err(|e| QueryError::Query { key: key.clone(), message: e.to_string() })?;
    let reply = replies
        .recv_async()
        .await
        .map_err(|_| QueryError::NoAnswer { key: key.clone(), timeout_ms: timeout.as_millis() })?;
    match reply.result() {
        Ok(sample) => Ok(sample.payload().to_bytes().into_owned()),
        Err(e) => Err(bad_reply(key, e)),
    }
}
