//! What every `cpml` subcommand that talks to a running system shares: key prefix, timeout and
//! the Zenoh endpoint.

use std::time::Duration;

use cpml_endpoint::EndpointArgs;
use cpml_proto::keys::Keys;

/// A Zenoh client of a running CPML system.
#[derive(Debug, clap::Args)]
pub struct ClientArgs {
    /// Key expression prefix.
    #[arg(long, default_value = "cpml")]
    pub key_prefix: String,
    /// How long to wait for an answer, milliseconds.
    #[arg(long, default_value_t = 2000)]
    pub timeout_ms: u64,
    #[command(flatten)]
    pub endpoint: EndpointArgs,
}

impl ClientArgs {
    /// The keys, the open session and the timeout.
    pub async fn open(&self) -> anyhow::Result<(Keys, zenoh::Session, Duration)> {
        let keys = Keys::new(&self.key_prefix)?;
        let zenoh = self.endpoint.open_session(self.endpoint.to_zenoh_config()?, Duration::ZERO).await?;
        Ok((keys, zenoh, Duration::from_millis(self.timeout_ms)))
    }
}

/// Closes a session, naming the failure.
pub async fn close(zenoh: zenoh::Session) -> anyhow::Result<()> {
    zenoh.close().await.map_err(|e| anyhow::anyhow!("closing the zenoh session: {e}"))
}
