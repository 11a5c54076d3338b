//! Asking a queryable and taking its first answer: what every CPML client does (server stats,
//! netem links, the map).

use std::time::{Duration, Instant};

/// Pause before a query that ended early with no reply is asked again.
///
/// Zenoh (1.10) can end a query at once with no reply while a router rebuilds its routes, e.g.
/// as other sessions join or leave it (eclipse-zenoh/zenoh#2767, #2517); seen here as stats
/// and map queries unanswered while the servers were up. A query that ends empty before its
/// timeout is therefore asked again until the timeout.
pub const ASK_AGAIN_AFTER: Duration = Duration::from_millis(50);

/// Whether there is time for another try before `deadline`.
pub fn time_for_another_try(deadline: Instant) -> bool {
    Instant::now() + ASK_AGAIN_AFTER < deadline
}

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
    let deadline = Instant::now() + timeout;
    loop {
        let replies = session
            .get(selector)
            .target(zenoh::query::QueryTarget::All)
            .consolidation(zenoh::query::ConsolidationMode::None)
            .timeout(deadline.saturating_duration_since(Instant::now()))
            .await
            .map_err(|e| QueryError::Query { key: key.clone(), message: e.to_string() })?;
        let mut out = Vec::new();
        while let Ok(reply) = replies.recv_async().await {
            match reply.result() {
                Ok(sample) => out.push(sample.payload().to_bytes().into_owned()),
                Err(e) => return Err(bad_reply(key, e)),
            }
        }
        match (out.is_empty(), time_for_another_try(deadline)) {
            (false, _) => return Ok(out),
            (true, true) => tokio::time::sleep(ASK_AGAIN_AFTER).await,
            (true, false) => return Err(QueryError::NoAnswer { key, timeout_ms: timeout.as_millis() }),
        }
    }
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
    let deadline = Instant::now() + timeout;
    loop {
        let mut get = session.get(selector).timeout(deadline.saturating_duration_since(Instant::now()));
        if let Some(p) = &payload {
            get = get.payload(p.clone());
        }
        let replies = get.await.map_err(|e| QueryError::Query { key: key.clone(), message: e.to_string() })?;
        match replies.recv_async().await {
            Ok(reply) => {
                return match reply.result() {
                    Ok(sample) => Ok(sample.payload().to_bytes().into_owned()),
                    Err(e) => Err(bad_reply(key, e)),
                }
            }
            Err(_) if time_for_another_try(deadline) => tokio::time::sleep(ASK_AGAIN_AFTER).await,
            Err(_) => return Err(QueryError::NoAnswer { key, timeout_ms: timeout.as_millis() }),
        }
    }
}
