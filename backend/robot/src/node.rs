//! A ROS node on a zenoh session: publishers and subscriptions on a robot's topics in either key style.
//!
//! In the rmw_zenoh style the node and each of its endpoints declare a liveliness token (so ROS 2
//! tools see them), publishers stamp every sample with the attachment rmw_zenoh requires, and
//! subscriptions decode the attachment of samples that have one. In the bridge style none of that
//! exists and a sample is its CDR payload alone.
//!
//! Every sample a node publishes carries a zenoh timestamp of its session, so a subscriber can tell
//! publishers apart ([`Received::source`]) in either style. A node's [`Reach`] keeps its traffic
//! inside its own session (the built-in simulated robot and the server that drives it) or lets it
//! onto the network.

use std::borrow::Cow;
use std::sync::Arc;
use std::sync::atomic::{AtomicI64, AtomicU64, Ordering};
use std::time::Instant;

use zenoh::Wait;
use zenoh::bytes::{Encoding, ZBytes};
use zenoh::liveliness::LivelinessToken;
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::qos::{CongestionControl, Priority};
use zenoh::sample::Sample;

use crate::RobotError;
use crate::keys::{self, KeyStyle, MessageType, TopicName, TypeHashMode};
use crate::msgs::RosMessage;
use crate::rmw::{Attachment, AttachmentError, EntityKind, GID_LEN, NodeIdentity, Qos, gid_for_token};

/// Node and entity ids, unique within the process and so within any session it opens.
static NEXT_ENTITY_ID: AtomicU64 = AtomicU64::new(0);

fn next_entity_id() -> u64 {
    NEXT_ENTITY_ID.fetch_add(1, Ordering::Relaxed)
}

fn zenoh_error(what: impl Into<String>) -> impl FnOnce(zenoh::Error) -> RobotError {
    let what = what.into();
    move |source| RobotError::Zenoh { what, source }
}

/// A ROS node declared on a zenoh session.
#[derive(Debug)]
pub struct RosNode {
    session: zenoh::Session,
    style: KeyStyle,
    identity: NodeIdentity,
    reach: Reach,
    _token: Option<LivelinessToken>,
}

/// Whom a node's publishers reach and whose samples its subscriptions take.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Reach {
    /// Only entities of the same zenoh session: nothing goes out, nothing comes in.
    Process,
    /// Anyone on the zenoh network.
    #[default]
    Network,
}

impl Reach {
    fn locality(self) -> zenoh::sample::Locality {
        match self {
            Reach::Process => zenoh::sample::Locality::SessionLocal,
            Reach::Network => zenoh::sample::Locality::Any,
        }
    }
}

/// How a topic's samples are sent.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Delivery {
    /// Dropped rather than queued when the link is congested (camera frames: only the newest matters).
    Latest,
    /// Sent ahead of bulk data (velocity commands, odometry).
    Urgent,
}

impl RosNode {
    /// Declares node `name` in `namespace` (`""` or `/` for the root) on `session`.
    pub fn new(
        session: &zenoh::Session,
        style: KeyStyle,
        namespace: &str,
        name: &str,
    ) -> Result<Self, RobotError> {
        let namespace = keys::normalise_namespace(namespace)?;
        let (domain, _) = rmw_parts(style);
        let identity = NodeIdentity {
            domain,
            zid: session.zid().to_string(),
            node_id: next_entity_id(),
            namespace,
            name: name.to_string(),
        };
        let token = if style.is_rmw() {
            let key = identity.node_token();
            Some(
                session
                    .liveliness()
                    .declare_token(key.clone())
                    .wait()
                    .map_err(zenoh_error(format!("declaring liveliness token {key}")))?,
            )
        } else {
            None
        };
        Ok(Self {
            session: session.clone(),
            style,
            identity,
            reach: Reach::Network,
            _token: token,
        })
    }

    /// The node with its endpoints kept to `reach` (declare them after this).
    pub fn with_reach(mut self, reach: Reach) -> Self {
        self.reach = reach;
        self
    }

    pub fn session(&self) -> &zenoh::Session {
        &self.session
    }

    pub fn style(&self) -> KeyStyle {
        self.style
    }

    pub fn identity(&self) -> &NodeIdentity {
        &self.identity
    }

    fn endpoint_token(
        &self,
        kind: EntityKind,
        topic: &TopicName,
        ty: MessageType,
        qos: Qos,
    ) -> Result<Option<(String, LivelinessToken)>, RobotError> {
        if !self.style.is_rmw() {
            return Ok(None);
        }
        let (_, hashes) = rmw_parts(self.style);
        let key = self
            .identity
            .endpoint_token(next_entity_id(), kind, topic, ty, hashes, qos);
        let token = self
            .session
            .liveliness()
            .declare_token(key.clone())
            .wait()
            .map_err(zenoh_error(format!("declaring liveliness token {key}")))?;
        Ok(Some((key, token)))
    }

    /// A publisher of `ty` on `topic`.
    pub fn publisher(
        &self,
        topic: &TopicName,
        ty: MessageType,
        qos: Qos,
        delivery: Delivery,
    ) -> Result<TopicPublisher, RobotError> {
        let key = keys::publication_key(self.style, topic, ty);
        let (congestion, priority, express) = match delivery {
            Delivery::Latest => (CongestionControl::Drop, Priority::DataHigh, false),
            Delivery::Urgent => (CongestionControl::Drop, Priority::InteractiveHigh, true),
        };
        let publisher = self
            .session
            .declare_publisher(key.clone())
            .encoding(Encoding::APPLICATION_CDR)
            .congestion_control(congestion)
            .priority(priority)
            .express(express)
            .allowed_destination(self.reach.locality())
            .wait()
            .map_err(zenoh_error(format!("declaring publisher {key}")))?;
        let token = self.endpoint_token(EntityKind::Publisher, topic, ty, qos)?;
        let rmw = token.map(|(token_key, token)| RmwPublication {
            gid: gid_for_token(&token_key),
            sequence: AtomicI64::new(0),
            _token: token,
        });
        Ok(TopicPublisher {
            publisher,
            session: self.session.clone(),
            key,
            topic: topic.clone(),
            rmw,
        })
    }

    /// A subscription to `ty` on `topic`; `on_sample` runs on zenoh's receive thread for every sample,
    /// so it should hand work off rather than do it.
    pub fn subscribe<F>(
        &self,
        topic: &TopicName,
        ty: MessageType,
        qos: Qos,
        on_sample: F,
    ) -> Result<TopicSubscription, RobotError>
    where
        F: Fn(Received<'_>) + Send + Sync + 'static,
    {
        let key = keys::subscription_key(self.style, topic, ty);
        let subscriber = self
            .session
            .declare_subscriber(key.clone())
            .allowed_origin(self.reach.locality())
            .callback(move |sample: Sample| {
                let received_at = Instant::now();
                let attachment = sample.attachment().map(|a| Attachment::decode(&a.to_bytes()));
                let source = sample_source(&sample, attachment.as_ref());
                on_sample(Received {
                    key: sample.key_expr().as_str(),
                    payload: sample.payload().to_bytes(),
                    attachment,
                    source,
                    received_at,
                });
            })
            .wait()
            .map_err(zenoh_error(format!("declaring subscriber {key}")))?;
        let token = self.endpoint_token(EntityKind::Subscription, topic, ty, qos)?;
        Ok(TopicSubscription {
            _subscriber: subscriber,
            key,
            _token: token.map(|(_, t)| t),
        })
    }
}

fn rmw_parts(style: KeyStyle) -> (u32, TypeHashMode) {
    match style {
        KeyStyle::Bridge => (0, TypeHashMode::Rihs01),
        KeyStyle::Rmw { domain, hashes } => (domain, hashes),
    }
}

/// One received sample, borrowed for the duration of the callback.
#[derive(Debug)]
pub struct Received<'a> {
    pub key: &'a str,
    pub payload: Cow<'a, [u8]>,
    /// `None` when the sample had no attachment (the bridge style sends none).
    pub attachment: Option<Result<Attachment, AttachmentError>>,
    /// Who published it, as far as the sample tells: see [`sample_source`].
    pub source: Option<String>,
    pub received_at: Instant,
}

/// The publisher of a sample: rmw_zenoh's publisher GID when it has an attachment, else the id of
/// the zenoh session (or router) that timestamped it; `None` for an unstamped bridge-style sample.
pub fn sample_source(
    sample: &Sample,
    attachment: Option<&Result<Attachment, AttachmentError>>,
) -> Option<String> {
    if let Some(Ok(a)) = attachment {
        return Some(format!(
            "gid:{}",
            a.gid.iter().map(|b| format!("{b:02x}")).collect::<String>()
        ));
    }
    sample.timestamp().map(|t| format!("zid:{}", t.get_id()))
}

#[derive(Debug)]
struct RmwPublication {
    gid: [u8; GID_LEN],
    sequence: AtomicI64,
    _token: LivelinessToken,
}

/// A declared publisher; undeclared (with its liveliness token) when dropped.
#[derive(Debug)]
pub struct TopicPublisher {
    publisher: Publisher<'static>,
    /// Stamps every sample (its id tells subscribers who published).
    session: zenoh::Session,
    key: String,
    topic: TopicName,
    rmw: Option<RmwPublication>,
}

impl TopicPublisher {
    /// The key expression samples go out on.
    pub fn key(&self) -> &str {
        &self.key
    }

    pub fn topic(&self) -> &TopicName {
        &self.topic
    }

    /// The rmw_zenoh GID of this publisher (`None` in the bridge style).
    pub fn gid(&self) -> Option<[u8; GID_LEN]> {
        self.rmw.as_ref().map(|r| r.gid)
    }

    /// Whether any subscription (in this process or another) matches this publisher's key.
    pub fn has_subscribers(&self) -> Result<bool, RobotError> {
        self.publisher
            .matching_status()
            .wait()
            .map(|status| status.matching())
            .map_err(zenoh_error(format!("matching status of {}", self.key)))
    }

    /// Waits up to `timeout` for a matching subscription; returns whether one appeared.
    pub fn wait_for_subscribers(&self, timeout: std::time::Duration) -> Result<bool, RobotError> {
        let deadline = Instant::now() + timeout;
        loop {
            if self.has_subscribers()? {
                return Ok(true);
            }
            if Instant::now() >= deadline {
                return Ok(false);
            }
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
    }

    /// Publishes a CDR payload.
    pub fn put_payload(&self, payload: Vec<u8>) -> Result<(), RobotError> {
        let mut put = self
            .publisher
            .put(ZBytes::from(payload))
            .timestamp(self.session.new_timestamp());
        if let Some(rmw) = &self.rmw {
            let attachment = Attachment {
                sequence_number: rmw.sequence.fetch_add(1, Ordering::Relaxed) + 1,
                source_timestamp_ns: crate::wall_clock_ns(),
                gid: rmw.gid,
            };
            put = put.attachment(ZBytes::from(attachment.encode().to_vec()));
        }
        put.wait()
            .map_err(zenoh_error(format!("publishing on {}", self.key)))
    }

    /// Encodes and publishes a message.
    pub fn put<M: RosMessage>(&self, message: &M) -> Result<(), RobotError> {
        let payload = message.to_cdr().map_err(|source| RobotError::Encode {
            topic: self.topic.to_string(),
            source,
        })?;
        self.put_payload(payload)
    }
}

/// A declared subscription; undeclared (with its liveliness token) when dropped.
#[derive(Debug)]
pub struct TopicSubscription {
    _subscriber: Subscriber<()>,
    key: String,
    _token: Option<LivelinessToken>,
}

impl TopicSubscription {
    /// The key expression subscribed to.
    pub fn key(&self) -> &str {
        &self.key
    }
}

/// Keeps values shared with subscription callbacks.
pub(crate) type Shared<T> = Arc<std::sync::Mutex<T>>;

/// Locks a mutex, taking over the data if a panicking thread poisoned it: every value guarded here
/// is replaced whole, so it is never left half-written.
pub(crate) fn lock<T>(mutex: &std::sync::Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    mutex.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}
