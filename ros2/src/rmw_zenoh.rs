//! What rmw_zenoh (ROS 2's Zenoh middleware, Jazzy and later) expects on the wire, so that a
//! ROS 2 node subscribes to CPML's topics without a bridge (rmw_zenoh's `docs/design.md`):
//!
//! - data on `<domain>/<topic without leading slash>/<DDS type name>/<RIHS01 type hash>`, the
//!   payload CDR;
//! - an attachment on every sample: sequence number (i64 LE), source timestamp (ns since the
//!   Unix epoch, i64 LE), the GID's length (one byte, 16) and the 16-byte publisher GID;
//! - liveliness tokens that put the node and each publisher in the ROS graph:
//!   `@ros2_lv/<domain>/<zid>/<node id>/<node id>/NN/<enclave>/<namespace>/<node>` and
//!   `@ros2_lv/<domain>/<zid>/<node id>/<entity id>/MP/<enclave>/<namespace>/<node>/<topic>/<type>/<hash>/<qos>`,
//!   every `/` inside a name replaced by `%`.
//!
//! rmw_zenoh derives a GID from an XXH3-128 hash of the entity's liveliness key; here it is
//! the first 16 bytes of its SHA-256. Subscribers only compare GIDs, so either is valid.

use sha2::{Digest, Sha256};

use crate::types::{dds_type_name, rihs01, UnknownType};

/// The QoS part of a publisher's token: every policy at rmw_zenoh's default except a history
/// depth of 10 (as rmw_zenoh writes a `KEEP_LAST(10)` publisher).
pub const DEFAULT_QOS_KEYEXPR: &str = "::,10:,:,:,,";

/// A topic name that cannot be a ROS 2 topic.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum TopicError {
    /// Not `/`-rooted, or with an empty or non-identifier segment.
    #[error("{0:?} is not a fully qualified ROS 2 topic name (/segment/segment, each [A-Za-z0-9_], not starting with a digit)")]
    BadName(String),
    /// The type is not known here.
    #[error(transparent)]
    UnknownType(#[from] UnknownType),
}

/// A ROS 2 name segment (a node name, a namespace or topic part): `[A-Za-z_][A-Za-z0-9_]*`.
pub fn is_name_segment(s: &str) -> bool {
    !s.is_empty()
        && !s.starts_with(|c: char| c.is_ascii_digit())
        && s.chars().all(|c| c.is_ascii_alphanumeric() || c == '_')
}

/// Checks a fully qualified topic (or namespace) name: `/segment/segment…`.
pub fn check_topic_name(name: &str) -> Result<(), TopicError> {
    match name.strip_prefix('/') {
        Some(rest) if rest.split('/').all(is_name_segment) => Ok(()),
        _ => Err(TopicError::BadName(name.to_owned())),
    }
}

fn mangle(name: &str) -> String {
    name.replace('/', "%")
}

/// The node that owns the publishers.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Node {
    /// `ROS_DOMAIN_ID`.
    pub domain_id: u32,
    /// The Zenoh session id (hex, as Zenoh prints it).
    pub zid: String,
    /// The node's id within its session.
    pub node_id: u32,
    /// Namespace (`/` for none).
    pub namespace: String,
    /// Node name.
    pub name: String,
}

impl Node {
    fn prefix(&self, entity_id: u32, kind: &str) -> String {
        format!(
            "@ros2_lv/{}/{}/{}/{entity_id}/{kind}/%/{}/{}",
            self.domain_id,
            self.zid,
            self.node_id,
            mangle(&self.namespace),
            mangle(&self.name)
        )
    }

    /// The node's liveliness token.
    pub fn token(&self) -> String {
        self.prefix(self.node_id, "NN")
    }
}

/// One ROS 2 publisher as rmw_zenoh would declare it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Publisher {
    /// The key expression samples are put on.
    pub key_expr: String,
    /// Its liveliness token.
    pub token: String,
    /// Its GID (in every attachment).
    pub gid: [u8; 16],
}

impl Publisher {
    /// A publisher of `type_name` (`package/msg/Name`) on `topic` (fully qualified), entity
    /// `entity_id` of `node`.
    pub fn new(node: &Node, entity_id: u32, topic: &str, type_name: &str) -> Result<Publisher, TopicError> {
        check_topic_name(topic)?;
        let (dds, hash) = (dds_type_name(type_name), rihs01(type_name)?);
        let key_expr = format!("{}/{}/{dds}/{hash}", node.domain_id, &topic[1..]);
        let token = format!("{}/{}/{dds}/{hash}/{DEFAULT_QOS_KEYEXPR}", node.prefix(entity_id, "MP"), mangle(topic));
        let digest = Sha256::digest(token.as_bytes());
        let mut gid = [0u8; 16];
        gid.copy_from_slice(&digest[..16]);
        Ok(Publisher { key_expr, token, gid })
    }

    /// The attachment of sample `seq` sent at `source_timestamp_ns`.
    pub fn attachment(&self, seq: i64, source_timestamp_ns: i64) -> [u8; 33] {
        let mut out = [0u8; 33];
        out[..8].copy_from_slice(&seq.to_le_bytes());
        out[8..16].copy_from_slice(&source_timestamp_ns.to_le_bytes());
        out[16] = 16;
        out[17..].copy_from_slice(&self.gid);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_and_tokens_follow_the_design_document() {
        // the design document's talker: domain 2, node "talker", publisher entity 10 on chatter
        let node = Node {
            domain_id: 2,
            zid: "8b20917502ee955ac4476e0266340d5c".into(),
            node_id: 0,
            namespace: "/".into(),
            name: "talker".into(),
        };
        assert_eq!(node.token(), "@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/0/NN/%/%/talker");
        let p = Publisher::new(&node, 10, "/chatter", "std_msgs/msg/String").unwrap();
        let hash = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18";
        assert_eq!(p.key_expr, format!("2/chatter/std_msgs::msg::dds_::String_/{hash}"));
        assert_eq!(
            p.token,
            format!(
                "@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/std_msgs::msg::dds_::String_/{hash}/::,10:,:,:,,"
            )
        );
        let a = p.attachment(7, -2);
        assert_eq!(&a[..8], &7i64.to_le_bytes());
        assert_eq!(&a[8..16], &(-2i64).to_le_bytes());
        assert_eq!((a[16], &a[17..]), (16, &p.gid[..]));
        let nested = Publisher::new(&node, 11, "/cpml/map", "nav_msgs/msg/OccupancyGrid").unwrap();
        assert!(nested.key_expr.starts_with("2/cpml/map/nav_msgs::msg::dds_::OccupancyGrid_/RIHS01_"));
        assert!(nested.token.contains("/%cpml%map/"));
        assert_ne!(nested.gid, p.gid);
        for bad in ["map", "/", "/a//b", "/a/1b", "/a b", "/a/"] {
            assert!(
                matches!(Publisher::new(&node, 1, bad, "std_msgs/msg/String"), Err(TopicError::BadName(_))),
                "{bad}"
            );
        }
    }
}
