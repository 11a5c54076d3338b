//! `cpml ping`: succeeds (exit 0) when a Zenoh session opens — and, if asked, a liveliness
//! token exists or a queryable answers. What the containers' health checks run.

use anyhow::Context;

use crate::client_args::{close, ClientArgs};

/// Arguments of `cpml ping`.
#[derive(Debug, clap::Args)]
pub struct PingArgs {
    /// Also require a liveliness token matching this key (e.g. `cpml/alive/server`).
    #[arg(long, value_name = "KEY")]
    alive: Option<String>,
    /// Also require an answer from a queryable (e.g. `cpml/server/stats`).
    #[arg(long, value_name = "SELECTOR")]
    query: Option<String>,
    #[command(flatten)]
    client: ClientArgs,
}

pub async fn run(args: PingArgs) -> anyhow::Result<()> {
    let (_keys, zenoh, timeout) = args.client.open().await?;
    let checked = async {
        if let Some(key) = &args.alive {
            let replies = zenoh
                .liveliness()
                .get(key.as_str())
                .timeout(timeout)
                .await
                .map_err(|e| anyhow::anyhow!("asking for {key}: {e}"))?;
            let token = replies.recv_async().await.ok().and_then(|r| r.result().ok().map(|_| ()));
            token.with_context(|| format!("no liveliness token {key} within {} ms", timeout.as_millis()))?;
        }
        if let Some(selector) = &args.query {
            cpml_endpoint::query::first_reply(&zenoh, selector, None, timeout).await?;
        }
        anyhow::Ok(())
    }
    .await;
    close(zenoh).await?;
    checked
}
