//! Asking a running server over Zenoh, as any client would.

use std::time::Duration;

use prost::Message;

use cpml_endpoint::query::{all_replies, first_reply, time_for_another_try, QueryError, ASK_AGAIN_AFTER};
use cpml_proto::keys::Keys;
use cpml_proto::v1::{OccupancyMapReply, ServerStats};

/// Queries `<prefix>/server/stats` and decodes the first reply.
pub async fn query_stats(session: &zenoh::Session, keys: &Keys, timeout: Duration) -> Result<ServerStats, QueryError> {
    let key = keys.server_stats();
    let bytes = first_reply(session, &key, None, timeout).await?;
    decode(&key, &bytes)
}

/// A reply's bytes as message `M`; bytes that do not decode are a `BadReply` on `key`.
fn decode<M: Message + Default>(key: &str, bytes: &[u8]) -> Result<M, QueryError> {
    M::decode(bytes).map_err(|e| QueryError::BadReply { key: key.to_owned(), message: e.to_string() })
}

/// Asks every fusion server for its statistics (a hall split into regions has several), in the
/// order of their regions' names.
pub async fn query_all_stats(
    session: &zenoh::Session,
    keys: &Keys,
    timeout: Duration,
) -> Result<Vec<ServerStats>, QueryError> {
    let key = keys.server_stats();
    let mut all = all_replies(session, &key, timeout)
        .await?
        .iter()
        .map(|bytes| decode::<ServerStats>(&key, bytes))
        .collect::<Result<Vec<_>, _>>()?;
    all.sort_by(|a, b| a.regions.cmp(&b.regions));
    Ok(all)
}

/// Queries `<prefix>/occupancy/map` with selector `parameters` (e.g. `box=0,0,0,2,2,1`; syntax
/// in `docs/map.md`): every server that answers for part of the hall replies, and the replies
/// are merged into one answer (`occupancy_map::merge`; one server: its reply). While a region
/// of the hall is unanswered it asks again until `timeout`, then returns what it has
/// (`occupancy_map::merge::missing_regions` names the gap). A refused query is a `BadReply`
/// carrying the server's message.
pub async fn query_map(
    session: &zenoh::Session,
    keys: &Keys,
    parameters: &str,
    timeout: Duration,
) -> Result<OccupancyMapReply, QueryError> {
    let key =
        if parameters.is_empty() { keys.occupancy_map() } else { format!("{}?{parameters}", keys.occupancy_map()) };
    let bad = |key: &str, message: String| QueryError::BadReply { key: key.to_owned(), message };
    let deadline = std::time::Instant::now() + timeout;
    let mut partial = None;
    loop {
        let left = deadline.saturating_duration_since(std::time::Instant::now());
        let replies = match (all_replies(session, &key, left).await, partial) {
            (Ok(replies), _) => replies,
            (Err(_), Some(partial)) => return Ok(partial),
            (Err(e), None) => return Err(e),
        };
        let replies = replies.iter().map(|bytes| decode(&key, bytes)).collect::<Result<Vec<_>, _>>()?;
        let merged = occupancy_map::merge::merge_replies(replies).map_err(|e| bad(&key, e.to_string()))?;
        // a region of the hall unanswered: its server is down, or Zenoh lost its reply (see
        // `cpml_endpoint::query::ASK_AGAIN_AFTER`); ask again while there is time
        if occupancy_map::merge::missing_regions(&merged).is_empty() || !time_for_another_try(deadline) {
            return Ok(merged);
        }
        partial = Some(merged);
        tokio::time::sleep(ASK_AGAIN_AFTER).await;
    }
}
