//! Asking a running server over Zenoh, as any client would.

use std::time::Duration;

use prost::Message;

use cpml_endpoint::query::{first_reply, QueryError};
use cpml_proto::keys::Keys;
use cpml_proto::v1::ServerStats;

/// Queries `<prefix>/server/stats` and decodes the first reply.
pub async fn query_stats(session: &zenoh::Session, keys: &Keys, timeout: Duration) -> Result<ServerStats, QueryError> {
    let key = keys.server_stats();
    let bytes = first_reply(session, &key, None, timeout).await?;
    ServerStats::decode(&*bytes).map_err(|e| QueryError::BadReply { key, message: e.to_string() })
}
