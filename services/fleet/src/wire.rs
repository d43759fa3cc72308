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

/// What a publisher does when a link cannot take its samples as fast as they come.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Delivery {
    /// Wait for room (zenoh's `Block`): lockstep needs every sample, and the fleet waits
    /// for its slowest peer anyway.
    #[default]
    Lossless,
    /// Drop the sample for that link only (zenoh's `Drop`): in real time a slow peer (a
    /// recorder on a poor link, say) must not hold up the plant or the controllers, and a
    /// late sample is worth nothing. Its receiver counts what it missed from the sequence
    /// numbers.
    Latest,
}

impl Delivery {
    /// The delivery a fleet running on `mode`'s clock needs.
    #[must_use]
    pub fn of(mode: flotilla_proto::ClockMode) -> Self {
        match mode {
            flotilla_proto::ClockMode::Lockstep => Self::Lossless,
            flotilla_proto::ClockMode::RealTime => Self::Latest,
        }
    }

    fn congestion_control(self) -> CongestionControl {
        match self {
            Self::Lossless => CongestionControl::Block,
            Self::Latest => CongestionControl::Drop,
        }
    }
}

/// A publisher of one message type on one key, counting sequence numbers. Samples are
/// sent reliably; under congestion they wait or are dropped as its [`Delivery`] says
/// (a process that learns the fleet's clock mode later changes it with
/// [`MessagePublisher::set_delivery`]). Not express: zenoh batches the plant's per-tick
/// burst (every state, then the clock) into few writes, which measured faster for lockstep
/// than express sends.
pub struct MessagePublisher<M> {
    publisher: zenoh::pubsub::Publisher<'static>,
    delivery: Delivery,
    next_sequence: u64,
    /// Whether any subscriber matches the key, for a publisher declared
    /// [`MessagePublisher::on_demand`] (kept current by zenoh's matching listener).
    matched: Option<Arc<AtomicBool>>,
    _message: PhantomData<M>,
}

impl<M: WireMessage> MessagePublisher<M> {
    /// Declares the publisher on `key`, [`Delivery::Lossless`].
    pub async fn declare(session: &Session, key: String) -> Result<Self> {
        Self::declare_delivered(session, key, Delivery::Lossless).await
    }

    /// Declares the publisher on `key` with `delivery`.
    pub async fn declare_delivered(session: &Session, key: String, delivery: Delivery) -> Result<Self> {
        let publisher = publisher_for::<M>(session, &key, delivery).await?;
        Ok(Self { publisher, delivery, next_sequence: 0, matched: None, _message: PhantomData })
    }

    /// Changes how samples meet congestion from now on (zenoh fixes it when a publisher is
    /// declared, so the key is declared again); the sequence numbers go on. Does nothing
    /// when `delivery` is already this publisher's. Not for a publisher declared
    /// [`MessagePublisher::on_demand`] (its matching listener belongs to the first).
    pub async fn set_delivery(&mut self, session: &Session, delivery: Delivery) -> Result<()> {
        if delivery == self.delivery || self.matched.is_some() {
            return Ok(());
        }
        let key = self.publisher.key_expr().to_string();
        self.publisher = publisher_for::<M>(session, &key, delivery).await?;
        self.delivery = delivery;
        Ok(())
    }

    /// How samples meet congestion.
    #[must_use]
    pub fn delivery(&self) -> Delivery {
        self.delivery
    }

    /// Declares the publisher on `key` for messages that are worth sending only while some
    /// subscriber matches the key ([`MessagePublisher::wanted`]): zenoh tells the publisher
    /// when the first subscriber comes and the last goes, wherever they are in the network.
    pub async fn on_demand(session: &Session, key: String, delivery: Delivery) -> Result<Self> {
        let mut this = Self::declare_delivered(session, key.clone(), delivery).await?;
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

async fn publisher_for<M: WireMessage>(
    session: &Session,
    key: &str,
    delivery: Delivery,
) -> Result<zenoh::pubsub::Publisher<'static>> {
    let declared = declare_route(session, key).await?;
    session
        .declare_publisher(declared)
        .encoding(encoding_of::<M>())
        .congestion_control(delivery.congestion_control())
        .await
        .map_err(|e| anyhow::anyhow!("cannot declare publisher on {key}: {e}"))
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
