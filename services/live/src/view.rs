//! The live view: the fleet's samples on Foxglove WebSocket channels, the same topics,
//! schemas and derived messages as a recording ([`flotilla_record::Feed`]), so one
//! Foxglove layout shows a file and a running fleet alike.
//!
//! The server keeps a bounded backlog per client and drops what a slow client cannot take:
//! a viewer never holds the fleet back (the plant does not wait for this peer at all). A
//! view lives for one watch, while clients are connected; the server and its channels
//! outlive it.

use std::collections::{BTreeMap, HashMap};
use std::sync::Arc;
use std::time::Instant;

use flotilla_fleet::recorder::{SampleSink, unix_now_ns};
use flotilla_record::{Feed, FeedMessage, MESSAGE_ENCODING, RecordError, Sample, Summary, check_sample};
use foxglove::{Context, PartialMetadata, RawChannel, Schema, WebSocketServerHandle};

/// Scene updates and trails as in a recording's defaults.
const SCENE_EVERY_TICKS: u64 = 10;
const TRAIL_POINTS: usize = 100;

/// Samples in, Foxglove channels out.
pub struct LiveView {
    context: Arc<Context>,
    server: Arc<WebSocketServerHandle>,
    channels: HashMap<String, Arc<RawChannel>>,
    feed: Feed,
    /// Unix-epoch nanoseconds of simulated `t = 0`, placed by the first sample (the wall
    /// clock then, minus its simulated time), as a recorder joining a fleet places it.
    run_start_ns: Option<u64>,
    last_log_time: u64,
    messages: BTreeMap<String, u64>,
}

impl LiveView {
    /// A view serving its channels through `server`, whose context is `context`.
    #[must_use]
    pub fn new(context: Arc<Context>, server: Arc<WebSocketServerHandle>) -> Self {
        Self {
            context,
            server,
            channels: HashMap::new(),
            feed: Feed::new(SCENE_EVERY_TICKS, TRAIL_POINTS),
            run_start_ns: None,
            last_log_time: 0,
            messages: BTreeMap::new(),
        }
    }

    /// Publishes one message on its channel, advertising the channel on first use.
    fn publish(
        context: &Arc<Context>,
        channels: &mut HashMap<String, Arc<RawChannel>>,
        messages: &mut BTreeMap<String, u64>,
        message: &FeedMessage<'_>,
    ) -> Result<(), RecordError> {
        let topic = message.topic();
        // A channel of an earlier watch is still in the context (and advertised).
        if !channels.contains_key(&topic)
            && let Some(channel) = context.get_channel_by_topic(&topic)
        {
            channels.insert(topic.clone(), channel);
        }
        let channel = match channels.get(&topic) {
            Some(channel) => channel,
            None => {
                let (name, data) = message.schema()?;
                let channel = context
                    .channel_builder(topic.clone())
                    .message_encoding(MESSAGE_ENCODING)
                    .schema(Schema::new(name, MESSAGE_ENCODING, data))
                    .metadata(message.channel_metadata())
                    .build_raw()
                    .map_err(|e| RecordError::Encode {
                        schema: name,
                        topic: topic.clone(),
                        reason: e.to_string(),
                    })?;
                channels.entry(topic.clone()).or_insert(channel)
            }
        };
        channel.log_with_meta(message.data, PartialMetadata { log_time: Some(message.log_time) });
        *messages.entry(topic).or_default() += 1;
        Ok(())
    }
}

impl SampleSink for LiveView {
    fn record(&mut self, sample: Sample<'_>, _wall_now: Instant) -> Result<(), RecordError> {
        let sim_ns = check_sample(&sample)?;
        let start = *self.run_start_ns.get_or_insert_with(|| unix_now_ns().saturating_sub(sim_ns));
        // As in a file, time never goes back (a late sample is shown at the latest time).
        let time = start.saturating_add(sim_ns).max(self.last_log_time);
        self.last_log_time = time;
        let clock = matches!(sample, Sample::Clock(_));
        let (context, channels, messages) = (&self.context, &mut self.channels, &mut self.messages);
        self.feed.messages(sample, time, |m| Self::publish(context, channels, messages, &m))?;
        if clock {
            // The app's clock follows the fleet's.
            self.server.broadcast_time(time);
        }
        Ok(())
    }

    fn idle(&mut self, _wall_now: Instant) -> Result<(), RecordError> {
        Ok(())
    }

    /// The server stays up (it outlives each watch); what this watch showed.
    fn finish(self) -> Result<Summary, RecordError> {
        Ok(Summary { messages: self.messages, ..Summary::default() })
    }
}
