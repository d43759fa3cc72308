//! Putting `flotilla.v1` messages on keys with their encoding, and taking them off.

use std::marker::PhantomData;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::Result;
use flotilla_proto::{WireError, WireMessage, decode, encode};
use zenoh::Session;
use zenoh::bytes::Encoding;
use zenoh::qos::CongestionControl;
use zenoh::sample::Sample;

/// The zenoh encoding of message `M`: `application/protobuf` with the message's full name
/// as schema.
#[must_use]
pub fn encoding_of<M: WireMessage>() -> Encoding {
    Encoding::APPLICATION_PROTOBUF.with_schema(M::FULL_NAME)
}

/// A publisher of one message type on one key, counting sequence numbers. Samples are
/// sent reliably and block rather than drop under congestion (in lockstep every sample is
/// needed). Not express: zenoh batches the plant's per-tick burst (every state, then the
/// clock) into few writes, which measured faster for lockstep than express sends.
pub struct MessagePublisher<M> {
    publisher: zenoh::pubsub::Publisher<'static>,
    next_sequence: u64,
    /// Whether any subscriber matches the key, for a publisher declared
    /// [`MessagePublisher::on_demand`] (kept current by zenoh's matching listener).
    matched: Option<Arc<AtomicBool>>,
    _message: PhantomData<M>,
}

impl<M: WireMessage> MessagePublisher<M> {
    /// Declares the publisher on `key`.
    pub async fn declare(session: &Session, key: String) -> Result<Self> {
        let declared = declare_route(session, &key).await?;
        let publisher = session
            .declare_publisher(declared)
            .encoding(encoding_of::<M>())
            .congestion_control(CongestionControl::Block)
            .await
            .map_err(|e| anyhow::anyhow!("cannot declare publisher on {key}: {e}"))?;
        Ok(Self { publisher, next_sequence: 0, matched: None, _message: PhantomData })
    }

    /// Declares the publisher on `key` for messages that are worth sending only while some
    /// subscriber matches the key ([`MessagePublisher::wanted`]): zenoh tells the publisher
    /// when the first subscriber comes and the last goes, wherever they are in the network.
    pub async fn on_demand(session: &Session, key: String) -> Result<Self> {
        let mut this = Self::declare(session, key.clone()).await?;
        let matched = Arc::new(AtomicBool::new(false));
        let flag = Arc::clone(&matched);
        this.publisher
            .matching_listener()
            .callback(move |status| flag.store(status.matching(), Ordering::Release))
            .background()
            .await
            .map_err(|e| anyhow::anyhow!("cannot watch the subscribers of {key}: {e}"))?;
        let now = this
            .publisher
            .matching_status()
            .await
            .map_err(|e| anyhow::anyhow!("cannot ask for the subscribers of {key}: {e}"))?;
        matched.fetch_or(now.matching(), Ordering::AcqRel);
        this.matched = Some(matched);
        Ok(this)
    }

    /// Whether a message put now would reach anyone: always for a publisher declared with
    /// [`MessagePublisher::declare`].
    #[must_use]
    pub fn wanted(&self) -> bool {
        self.matched.as_ref().is_none_or(|m| m.load(Ordering::Acquire))
    }

    /// The sequence number the next message must carry; call once per message.
    pub fn take_sequence(&mut self) -> u64 {
        let s = self.next_sequence;
        self.next_sequence += 1;
        s
    }

    /// Publishes `message`.
    pub async fn put(&self, message: &M) -> Result<()> {
        self.publisher.put(encode(message)).await.map_err(|e| anyhow::anyhow!("publish failed: {e}"))
    }
}

/// The plant's clock a sample carries, if it decodes and passes `ClockTick`'s checks.
#[must_use]
pub fn decode_clock(sample: &Sample) -> Option<flotilla_proto::ClockTick> {
    decode_sample::<flotilla_proto::v1::Clock>(sample).ok().and_then(|c| c.try_into().ok())
}

/// Decodes a sample's payload as `M`.
pub fn decode_sample<M: WireMessage>(sample: &Sample) -> Result<M, WireError> {
    decode::<M>(&sample.payload().to_bytes())
}

/// Declares `key` to the routing tables of this session and of the peers it talks to, and
/// returns it declared.
///
/// Zenoh keeps a message's route (which subscribers match its key) only for keys its
/// tables hold a resource for; a key they do not hold is matched, on every message, against
/// every resource they know (`Resource::get_matches`). A fleet of a thousand robots has
/// thousands of per-robot keys, so that matching is most of a large fleet's CPU unless
/// every key a process sends or receives is declared.
pub async fn declare_route(session: &Session, key: &str) -> Result<zenoh::key_expr::KeyExpr<'static>> {
    session
        .declare_keyexpr(key.to_owned())
        .await
        .map_err(|e| anyhow::anyhow!("cannot declare key expression {key}: {e}"))
}

/// Declares ([`declare_route`]) the key `robot/<id>/<kind>` of fleet `keys` for every robot
/// of `robots` and every kind of `kinds` (`state`, `cmd`, …): what a process that receives
/// or routes per-robot samples declares once at start. Keep the result while the session
/// is in use.
pub async fn declare_robot_routes<'r>(
    session: &Session,
    keys: &crate::FleetKeys,
    robots: impl IntoIterator<Item = &'r str>,
    kinds: &[&str],
) -> Result<Vec<zenoh::key_expr::KeyExpr<'static>>> {
    let mut routes = Vec::new();
    for robot in robots {
        for kind in kinds {
            routes.push(declare_route(session, &format!("{}/robot/{robot}/{kind}", keys.root())).await?);
        }
    }
    Ok(routes)
}
