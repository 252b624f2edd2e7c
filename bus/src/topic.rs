//! Typed topics: a [`Sender`] encodes and puts one message type; a [`Receiver`] takes frames
//! off a subscription and decodes them, counting and logging the ones that fail (the
//! "decode, count, warn, continue" rule of ARCHITECTURE.md, written once).

use std::marker::PhantomData;
use std::time::{Duration, Instant};

use proto::Message;
use tracing::warn;
use zenoh::Wait;
use zenoh::handlers::{FifoChannelHandler, RingChannelHandler};
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::sample::Sample;

use crate::BusError;
use crate::error::zenoh_err;

/// How a [`Sender`] delivers.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Qos {
    /// Block on a full queue instead of dropping (every data topic; a status may drop).
    pub block: bool,
    /// Highest priority, sent at once without batching (the A2A intents of a step).
    pub interactive: bool,
}

impl Qos {
    /// Reliable data: blocks rather than drops.
    pub const RELIABLE: Qos = Qos {
        block: true,
        interactive: false,
    };
    /// A step's intents: reliable, highest priority, express.
    pub const INTENT: Qos = Qos {
        block: true,
        interactive: true,
    };
    /// A periodic status that may be dropped under load (the next one replaces it).
    pub const DROPPABLE: Qos = Qos {
        block: false,
        interactive: false,
    };
}

/// How a [`Receiver`] queues what arrived and was not read yet.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Queue {
    /// Every frame, in order, up to this many (the transport waits when it is full).
    Fifo(usize),
    /// Only the newest this many (older ones are overwritten): for statuses.
    Latest(usize),
    /// Every frame, in order, up to this many; past that, new frames are dropped and counted
    /// ([`Receiver::dropped`]), and nothing ever waits. For a subscription whose reader also
    /// publishes to it: with a [`Queue::Fifo`], a put into a full queue that only the putting
    /// thread drains would wait forever (an actor's A2A inbox under a flood).
    Dropping(usize),
}

/// A message encoded once, to be put and also kept (e.g. served to joining actors).
pub struct Encoded<M> {
    bytes: Vec<u8>,
    _m: PhantomData<fn(M)>,
}

impl<M: Message> Encoded<M> {
    /// Encode `m` with [`proto::encode`].
    pub fn new(m: &M) -> Result<Self, BusError> {
        Ok(Self {
            bytes: proto::encode(m)?,
            _m: PhantomData,
        })
    }

    /// The frame.
    pub fn bytes(&self) -> &[u8] {
        &self.bytes
    }
}

/// A typed publisher.
pub struct Sender<M> {
    pub(crate) publisher: Publisher<'static>,
    pub(crate) _m: PhantomData<fn(M)>,
}

impl<M: Message> Sender<M> {
    /// Encode and put `m`.
    pub fn put(&self, m: &M) -> Result<(), BusError> {
        let bytes = proto::encode(m)?;
        self.put_bytes(bytes)
    }

    /// Put a message encoded earlier.
    pub fn put_encoded(&self, frame: &Encoded<M>) -> Result<(), BusError> {
        self.put_bytes(frame.bytes.clone())
    }

    fn put_bytes(&self, bytes: Vec<u8>) -> Result<(), BusError> {
        self.publisher
            .put(bytes)
            .wait()
            .map_err(zenoh_err("publishing"))
    }
}

pub(crate) enum Inner {
    Fifo(Subscriber<FifoChannelHandler<Sample>>),
    Ring(Subscriber<RingChannelHandler<Sample>>),
    Dropping(DroppingQueue),
}

/// [`Queue::Dropping`]: the subscription's callback offers each frame to a bounded channel and
/// counts the ones that did not fit.
pub(crate) struct DroppingQueue {
    pub(crate) _sub: Subscriber<()>,
    pub(crate) rx: std::sync::mpsc::Receiver<Sample>,
    pub(crate) dropped: std::sync::Arc<std::sync::atomic::AtomicU64>,
}

impl DroppingQueue {
    fn try_recv(&self) -> Option<Sample> {
        self.rx.try_recv().ok()
    }

    fn recv_timeout(&self, timeout: Duration) -> Result<Option<Sample>, String> {
        use std::sync::mpsc::RecvTimeoutError;
        match self.rx.recv_timeout(timeout) {
            Ok(s) => Ok(Some(s)),
            Err(RecvTimeoutError::Timeout) => Ok(None),
            Err(RecvTimeoutError::Disconnected) => Err("the subscription is closed".into()),
        }
    }
}

/// One frame as it arrived, not decoded yet (a receiver that stages input keeps these).
pub struct Frame {
    sample: Sample,
}

impl Frame {
    /// The key it was published under.
    pub fn key(&self) -> &str {
        self.sample.key_expr().as_str()
    }

    /// Payload size in bytes.
    pub fn len(&self) -> usize {
        self.sample.payload().len()
    }

    /// Whether the payload is empty.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// A message and the key it came under.
pub struct Delivery<M> {
    /// The key it was published under.
    pub key: String,
    /// The decoded, validated message.
    pub msg: M,
}

/// What waiting on a [`Receiver`] gave.
pub enum Next<M> {
    /// A message arrived.
    Msg(Delivery<M>),
    /// Nothing (valid) arrived in time.
    Timeout,
    /// The subscription is closed (the session went away).
    Closed,
}

/// A typed subscriber; bad frames are counted in [`Receiver::decode_errors`], logged (at
/// counts 1, 2, 4, 8, …), skipped.
pub struct Receiver<M> {
    inner: Inner,
    decode_errors: u64,
    _m: PhantomData<fn() -> M>,
}

impl<M: Message> Receiver<M> {
    pub(crate) fn new(inner: Inner) -> Self {
        Self {
            inner,
            decode_errors: 0,
            _m: PhantomData,
        }
    }

    /// Frames that failed to decode or validate so far.
    pub fn decode_errors(&self) -> u64 {
        self.decode_errors
    }

    /// Frames dropped because the queue was full ([`Queue::Dropping`]; 0 for the others).
    pub fn dropped(&self) -> u64 {
        match &self.inner {
            Inner::Dropping(q) => q.dropped.load(std::sync::atomic::Ordering::Relaxed),
            _ => 0,
        }
    }

    /// The next frame already queued, undecoded.
    pub fn try_frame(&self) -> Option<Frame> {
        let got = match &self.inner {
            Inner::Fifo(s) => s.try_recv().ok().flatten(),
            Inner::Ring(s) => s.try_recv().ok().flatten(),
            Inner::Dropping(q) => q.try_recv(),
        };
        got.map(|sample| Frame { sample })
    }

    /// Wait up to `timeout` for a frame, undecoded; `Err` when the subscription is closed.
    pub fn frame_timeout(&self, timeout: Duration) -> Result<Option<Frame>, BusError> {
        let got = match &self.inner {
            Inner::Fifo(s) => s.recv_timeout(timeout).map_err(|e| e.to_string()),
            Inner::Ring(s) => s.recv_timeout(timeout).map_err(|e| e.to_string()),
            Inner::Dropping(q) => q.recv_timeout(timeout),
        };
        got.map(|s| s.map(|sample| Frame { sample }))
            .map_err(|message| BusError::Zenoh {
                what: "receiving",
                message,
            })
    }

    /// Decode a frame of this topic; a bad one is counted, logged with its key and `None`.
    pub fn decode(&mut self, frame: &Frame) -> Option<M> {
        match proto::decode::<M>(&frame.sample.payload().to_bytes()) {
            Ok(m) => Some(m),
            Err(e) => {
                self.decode_errors += 1;
                // Rate-limited: the 1st, 2nd, 4th, 8th … bad frame is logged, with the count
                // (a flood of junk must not become a flood of log lines).
                if self.decode_errors.is_power_of_two() {
                    warn!(
                        key = %frame.key(),
                        error = %e,
                        count = self.decode_errors,
                        "dropped a bad {} ({} so far; logged at powers of two)",
                        M::NAME,
                        self.decode_errors
                    );
                }
                None
            }
        }
    }

    /// The next valid message already queued (bad frames before it are skipped).
    pub fn try_next(&mut self) -> Option<Delivery<M>> {
        while let Some(frame) = self.try_frame() {
            if let Some(msg) = self.decode(&frame) {
                return Some(Delivery {
                    key: frame.key().to_string(),
                    msg,
                });
            }
        }
        None
    }

    /// Wait up to `timeout` for the next valid message.
    pub fn next_timeout(&mut self, timeout: Duration) -> Next<M> {
        let start = Instant::now();
        loop {
            let left = timeout.saturating_sub(start.elapsed());
            if left.is_zero() {
                return Next::Timeout;
            }
            match self.frame_timeout(left) {
                Ok(Some(frame)) => {
                    if let Some(msg) = self.decode(&frame) {
                        return Next::Msg(Delivery {
                            key: frame.key().to_string(),
                            msg,
                        });
                    }
                }
                Ok(None) => return Next::Timeout,
                Err(e) => {
                    warn!(error = %e, "{} subscription closed", M::NAME);
                    return Next::Closed;
                }
            }
        }
    }
}
